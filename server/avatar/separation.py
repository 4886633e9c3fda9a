"""Separation between the operator's shapes and the robot's link capsules, and the ISO/TS 15066
protective separation distance.

Distances: a sphere is a capsule with a zero-length straight part, so every pair is a
segment-segment distance minus both radii (negative: the shapes overlap by that much). The squared
distance between P(s) = p0 + s d1 and Q(t) = q0 + t d2 is a convex quadratic on [0, 1]^2; its
minimum is the interior stationary point (when the segments are not parallel and it lies inside)
or lies on one of the four edges s = 0, s = 1, t = 0, t = 1, where it is a clamped projection of
an end point onto the other segment (Ericson, *Real-Time Collision Detection*, 2005, sec. 5.1.9).
All five candidates are evaluated for every pair at once and the smallest kept: exact, with no
case analysis, vectorised over N x M pairs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from server.avatar import _checks as chk
from server.avatar._checks import F64
from server.avatar.errors import InvalidInput
from server.avatar.shapes import Shape

#: assumed approach speed of the operator when it is not measured (ISO 13855, m/s)
V_HUMAN = 1.6


@dataclass(frozen=True)
class CapsuleSet:
    """N capsules (spheres: a == b): straight parts a -> b (N, 3) m and radii (N,) m."""

    a: F64
    b: F64
    radius: F64
    names: tuple[str, ...]

    def __post_init__(self) -> None:
        a = chk.finite(self.a, "a")
        b = chk.finite(self.b, "b")
        r = chk.finite(self.radius, "radius")
        if a.ndim != 2 or a.shape[1] != 3 or b.shape != a.shape or r.shape != (a.shape[0],):
            raise InvalidInput(
                f"capsules: a {a.shape}, b {b.shape}, radius {r.shape}: expected (N, 3), "
                "(N, 3), (N,)"
            )
        if a.shape[0] == 0:
            raise InvalidInput("capsules: the set is empty")
        if (r < 0).any():
            raise InvalidInput("capsules: a radius is negative", index=int(np.argmin(r)))
        if len(self.names) != a.shape[0]:
            raise InvalidInput(f"capsules: {len(self.names)} names for {a.shape[0]} capsules")
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "radius", r)

    @classmethod
    def of(
        cls, a: ArrayLike, b: ArrayLike, radius: ArrayLike, names: Sequence[str] | None = None
    ) -> CapsuleSet:
        n = np.shape(a)[0] if np.ndim(a) >= 1 else 0
        return cls(
            np.asarray(a, dtype=np.float64),
            np.asarray(b, dtype=np.float64),
            np.asarray(radius, dtype=np.float64),
            tuple(names) if names is not None else tuple(str(i) for i in range(n)),
        )

    @classmethod
    def from_shapes(cls, shapes: Sequence[Shape]) -> CapsuleSet:
        return cls.of(
            [s.a for s in shapes],
            [s.b for s in shapes],
            [s.radius for s in shapes],
            [s.name for s in shapes],
        )

    def __len__(self) -> int:
        return int(self.a.shape[0])


def segment_distance(p0: F64, p1: F64, q0: F64, q1: F64) -> tuple[F64, F64, F64]:
    """Distance between segments p0-p1 and q0-q1 and the parameters (s, t) of a closest pair;
    arrays (..., 3) broadcast together, results (...)."""
    p0, p1, q0, q1 = np.broadcast_arrays(p0, p1, q0, q1)
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    b = np.einsum("...i,...i->...", d1, d2)
    c = np.einsum("...i,...i->...", d1, r)
    f = np.einsum("...i,...i->...", d2, r)

    def ratio(num: F64, den: F64) -> F64:  # clamp(num / den, 0, 1); 0 for a point segment
        safe = den > 0.0
        return np.where(safe, np.clip(num / np.where(safe, den, 1.0), 0.0, 1.0), 0.0)

    # interior stationary point of |r + s d1 - t d2|^2 (Cramer's rule), where not parallel
    denom = a * e - b * b
    ok = denom > 1e-12 * a * e
    dsafe = np.where(ok, denom, 1.0)
    s_in, t_in = (b * f - c * e) / dsafe, (a * f - b * c) / dsafe
    ok &= (s_in >= 0.0) & (s_in <= 1.0) & (t_in >= 0.0) & (t_in <= 1.0)
    zero, one = np.zeros_like(a), np.ones_like(a)
    S = np.stack(
        [
            np.where(ok, s_in, 0.0),
            zero,  # s = 0: p0 onto segment q
            one,  # s = 1: p1 onto segment q
            ratio(-c, a),  # t = 0: q0 onto segment p
            ratio(b - c, a),  # t = 1: q1 onto segment p
        ]
    )
    T = np.stack(
        [np.where(ok, t_in, 0.0), ratio(f, e), ratio(f + b, e), zero, one],
    )
    gap = r[None] + S[..., None] * d1[None] - T[..., None] * d2[None]
    dist = np.linalg.norm(gap, axis=-1)
    dist = np.where(np.stack([ok, *([np.ones_like(ok)] * 4)]), dist, np.inf)
    k = np.argmin(dist, axis=0)[None]
    return (
        np.take_along_axis(dist, k, 0)[0],
        np.take_along_axis(S, k, 0)[0],
        np.take_along_axis(T, k, 0)[0],
    )


def pairwise_distances(x: CapsuleSet, y: CapsuleSet) -> F64:
    """(N, M) surface distances between every capsule of ``x`` and of ``y`` (m; negative where
    they overlap)."""
    d, _, _ = segment_distance(x.a[:, None], x.b[:, None], y.a[None], y.b[None])
    return d - x.radius[:, None] - y.radius[None]


@dataclass(frozen=True)
class Separation:
    distance: float  # m between the closest pair's surfaces (negative: overlap depth)
    first: str  # the closest shape of the first set
    second: str  # ... and of the second
    index_first: int
    index_second: int
    point_first: F64  # (3,) the closest point on the first shape's surface
    point_second: F64  # (3,) ... on the second's
    distances: F64  # (N, M) every pair


def minimum_separation(x: CapsuleSet, y: CapsuleSet) -> Separation:
    """The closest pair between two sets of capsules, with witness points on their surfaces."""
    d, s, t = segment_distance(x.a[:, None], x.b[:, None], y.a[None], y.b[None])
    surf = d - x.radius[:, None] - y.radius[None]
    i, j = (int(v) for v in np.unravel_index(int(np.argmin(surf)), surf.shape))
    cp = x.a[i] + s[i, j] * (x.b[i] - x.a[i])
    cq = y.a[j] + t[i, j] * (y.b[j] - y.a[j])
    n = cq - cp
    L = float(np.linalg.norm(n))
    n = n / L if L > 0 else np.array([1.0, 0.0, 0.0])
    return Separation(
        distance=float(surf[i, j]),
        first=x.names[i],
        second=y.names[j],
        index_first=i,
        index_second=j,
        point_first=cp + x.radius[i] * n,
        point_second=cq - y.radius[j] * n,
        distances=surf,
    )


@dataclass(frozen=True)
class ProtectiveSeparation:
    """The terms of S_p (m). ``total`` is their sum."""

    S_h: float  # the operator's travel toward the robot during T_r + T_s
    S_r: float  # the robot's travel during its reaction time T_r
    S_s: float  # the robot's stopping distance (B)
    C: float  # intrusion distance: reach past the sensing field before detection
    Z_d: float  # operator position uncertainty (sensing tolerance)
    Z_r: float  # robot position uncertainty
    total: float


def protective_separation_distance(
    *,
    v_r: float,
    T_r: float,
    T_s: float,
    stopping_distance: float,
    v_h: float = V_HUMAN,
    C: float = 0.0,
    Z_d: float = 0.0,
    Z_r: float = 0.0,
) -> ProtectiveSeparation:
    """ISO/TS 15066 sec. 5.5.4 speed and separation monitoring, constant-speed form:

        S_p = v_h (T_r + T_s) + v_r T_r + B + C + Z_d + Z_r

    v_h, v_r: operator and robot speeds toward each other (m/s; v_h 1.6 m/s when the operator's
    speed is not measured, from ISO 13855); T_r: time to detect the operator, process and trigger
    the stop, excluding the stopping time (every headset, network and daemon latency belongs
    here); T_s: the robot's stopping time; B = ``stopping_distance``: the robot's travel while
    stopping. Not a safety rating: headset tracking is not safety-rated sensing."""
    v_h = chk.non_negative(v_h, "v_h")
    v_r = chk.non_negative(v_r, "v_r")
    T_r = chk.non_negative(T_r, "T_r")
    T_s = chk.non_negative(T_s, "T_s")
    B = chk.non_negative(stopping_distance, "stopping_distance")
    C = chk.non_negative(C, "C")
    Z_d = chk.non_negative(Z_d, "Z_d")
    Z_r = chk.non_negative(Z_r, "Z_r")
    S_h = v_h * (T_r + T_s)
    S_r = v_r * T_r
    return ProtectiveSeparation(
        S_h=S_h, S_r=S_r, S_s=B, C=C, Z_d=Z_d, Z_r=Z_r, total=S_h + S_r + B + C + Z_d + Z_r
    )
