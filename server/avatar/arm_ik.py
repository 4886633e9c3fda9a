"""Analytic two-bone IK (shoulder -> elbow -> wrist) with an elbow pole vector.

Shoulder S, wrist target W, upper arm a, forearm b, pole p (a direction, not a point):

    d = |W - S| clamped to [|a - b|, a + b]
    u = (W - S) / |W - S|
    alpha = acos((a^2 + d^2 - b^2) / (2 a d))      law of cosines, the angle at the shoulder
    theta = acos((a^2 + b^2 - d^2) / (2 a b))      the interior angle at the elbow
    v = normalize(p - (p . u) u)                   the pole projected perpendicular to u
    E = S + a (cos alpha u + sin alpha v)

E lies in the plane (S, W, p), on the pole's side of the line S-W, and for a reachable wrist
|E - S| = a and |W - E| = b. A wrist farther than a + b is unreachable: the arm points straight
at it (alpha = 0) and the reached wrist S + (a + b) u falls short by ``miss``; a wrist closer than
|a - b| folds the arm along u (also flagged ``reachable`` False). The elbow's anatomical range
(about 13-175 degrees) is not enforced. Vectorised: every point argument is (3,) or (N, 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from server.avatar import _checks as chk
from server.avatar._checks import F64
from server.avatar.errors import DegenerateInput, InvalidInput

#: a pole closer than this (sine of the angle) to the arm's axis does not fix the elbow's plane
POLE_MIN_SINE = 1e-6


@dataclass(frozen=True)
class ArmIK:
    """One arm (arrays (3,)) or N arms (arrays (N, 3), flags and figures (N,))."""

    shoulder: F64
    elbow: F64
    wrist: F64  # the wrist reached: the target itself when reachable
    target: F64
    reachable: NDArray[np.bool_]
    elbow_angle: F64  # interior angle at the elbow, rad (pi = straight)
    miss: F64  # |wrist - target|, m (0 when reachable)


def two_bone_ik(
    shoulder: ArrayLike,
    target: ArrayLike,
    upper: float,
    forearm: float,
    pole: ArrayLike,
    fallback_pole: ArrayLike | None = None,
) -> ArmIK:
    """Elbow and wrist of the arm from ``shoulder`` toward ``target`` with bone lengths ``upper``
    and ``forearm`` (m). ``fallback_pole`` replaces ``pole`` where the pole is along the arm;
    without it (or if it is along the arm too) that is a ``DegenerateInput``."""
    S0 = chk.vectors(shoulder, "shoulder")
    W0 = chk.vectors(target, "target")
    P0 = chk.vectors(pole, "pole")
    F0 = None if fallback_pole is None else chk.vectors(fallback_pole, "fallback_pole")
    a = chk.positive(upper, "upper")
    b = chk.positive(forearm, "forearm")
    single = S0.ndim == W0.ndim == P0.ndim == 1 and (F0 is None or F0.ndim == 1)
    try:
        parts = np.broadcast_arrays(*(x for x in (S0, W0, P0, F0) if x is not None))
    except ValueError:
        raise InvalidInput(
            f"shoulder {S0.shape}, target {W0.shape} and pole {P0.shape} do not broadcast"
        ) from None
    S, W, P = (np.atleast_2d(x) for x in parts[:3])
    F = None if F0 is None else np.atleast_2d(parts[3])
    ik = solve(S, W, a, b, P, F)
    if not single:
        return ik
    return ArmIK(
        shoulder=ik.shoulder[0],
        elbow=ik.elbow[0],
        wrist=ik.wrist[0],
        target=ik.target[0],
        reachable=ik.reachable[0],
        elbow_angle=ik.elbow_angle[0],
        miss=ik.miss[0],
    )


def solve(S: F64, W: F64, a: float, b: float, P: F64, F: F64 | None) -> ArmIK:
    """``two_bone_ik`` on validated (N, 3) arrays (P and F (N, 3) or (3,)) and bone lengths."""
    D = W - S
    dist = np.sqrt(np.einsum("ij,ij->i", D, D))
    close = dist < 1e-9 * (a + b)
    if close.any():
        i = int(np.flatnonzero(close)[0])
        raise DegenerateInput(
            f"target[{i}] is on the shoulder ({dist[i]:.2e} m): no arm direction",
            index=i,
            distance=float(dist[i]),
        )
    u = D / dist[:, None]
    v = _pole(np.broadcast_to(P, u.shape), u, "pole")
    bad = ~np.isfinite(v[:, 0])
    if bad.any():
        if F is None:
            i = int(np.flatnonzero(bad)[0])
            raise DegenerateInput(
                f"pole[{i}] is along the arm: it does not fix the elbow's plane",
                index=i,
                sine=float(_sine(np.broadcast_to(P, u.shape)[i], u[i])),
            )
        Fb = np.broadcast_to(F, u.shape)
        v[bad] = _pole(Fb[bad], u[bad], "fallback_pole")
        still = ~np.isfinite(v[:, 0])
        if still.any():
            i = int(np.flatnonzero(still)[0])
            raise DegenerateInput(
                f"pole[{i}] and fallback_pole[{i}] are both along the arm",
                index=i,
                sine=float(_sine(Fb[i], u[i])),
            )

    d = np.minimum(np.maximum(dist, abs(a - b)), a + b)
    slack = 1e-12 * (a + b)  # rounding of a target placed at exactly full stretch
    reachable = (dist >= abs(a - b) - slack) & (dist <= a + b + slack)
    cos_alpha = np.minimum(np.maximum((a * a + d * d - b * b) / (2.0 * a * d), -1.0), 1.0)
    cos_theta = np.minimum(np.maximum((a * a + b * b - d * d) / (2.0 * a * b), -1.0), 1.0)
    sin_alpha = np.sqrt(1.0 - cos_alpha * cos_alpha)
    E = S + a * (cos_alpha[:, None] * u + sin_alpha[:, None] * v)
    reached = np.where(reachable[:, None], W, S + d[:, None] * u)
    gap = reached - W
    return ArmIK(
        shoulder=S.copy(),
        elbow=E,
        wrist=reached,
        target=W.copy(),
        reachable=reachable,
        elbow_angle=np.arccos(cos_theta),
        miss=np.sqrt(np.einsum("ij,ij->i", gap, gap)),
    )


def _sine(p: F64, u: F64) -> float:
    n = float(np.linalg.norm(p))
    return float(np.linalg.norm(np.cross(p, u))) / n if n > 0 else 0.0


def _pole(P: F64, u: F64, name: str) -> F64:
    """Unit pole components perpendicular to u; NaN rows where the pole is along u."""
    norm = np.sqrt(np.einsum("ij,ij->i", P, P))
    zero = norm == 0.0
    if zero.any():
        raise InvalidInput(f"{name}[{int(np.flatnonzero(zero)[0])}] is a zero vector")
    perp = P - np.einsum("ij,ij->i", P, u)[:, None] * u
    n = np.sqrt(np.einsum("ij,ij->i", perp, perp))
    ok = n > POLE_MIN_SINE * norm
    v = np.full_like(P, np.nan)
    v[ok] = perp[ok] / n[ok, None]
    return v
