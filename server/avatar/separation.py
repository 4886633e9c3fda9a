"""Separation between the operator's shapes and the robot's link capsules, and the ISO/TS 15066
protective separation distance.

Distances: a sphere is a capsule with a zero-length straight part, so every pair is a
segment-segment distance minus both radii (negative: the shapes overlap by that much). The
closest points of P(s) = p0 + s d1 and Q(t) = q0 + t d2, s, t in [0, 1], follow Ericson,
*Real-Time Collision Detection*, 2005, sec. 5.1.9: with r = p0 - q0, a = d1.d1, b = d1.d2,
c = d1.r, e = d2.d2, f = d2.r,

    s = clamp((b f - c e) / (a e - b^2), 0, 1)      (0 when the segments are parallel)
    t = (b s + f) / e
    t < 0: t = 0, s = clamp(-c / a, 0, 1);  t > 1: t = 1, s = clamp((b - c) / a, 0, 1)

(the squared distance is a convex quadratic on [0, 1]^2, so clamping s, solving t for it and
re-solving s for a clamped t reaches its minimum), with a point segment (a or e zero) handled
as a projection. Exact up to rounding, branch-free with ``np.where``, vectorised over N x M pairs.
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


def segment_distance(
    p0: ArrayLike, p1: ArrayLike, q0: ArrayLike, q1: ArrayLike
) -> tuple[F64, F64, F64]:
    """Distance between segments p0-p1 and q0-q1 and the parameters (s, t) of a closest pair;
    arrays (..., 3) broadcast together, results (...)."""
    P0, Q0 = np.asarray(p0, dtype=np.float64), np.asarray(q0, dtype=np.float64)
    d1 = np.asarray(p1, dtype=np.float64) - P0
    d2 = np.asarray(q1, dtype=np.float64) - Q0
    r = P0 - Q0
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    b = np.einsum("...i,...i->...", d1, d2)
    c = np.einsum("...i,...i->...", d1, r)
    f = np.einsum("...i,...i->...", d2, r)
    a, b, c, e, f = np.broadcast_arrays(a, b, c, e, f)
    p_line, q_line = a > _POINT, e > _POINT  # False: the segment is a point
    a_s, e_s = np.where(p_line, a, 1.0), np.where(q_line, e, 1.0)

    denom = a * e - b * b
    skew = denom > 1e-12 * a * e
    s = np.where(skew, _clamp((b * f - c * e) / np.where(skew, denom, 1.0)), 0.0)
    t = (b * s + f) / e_s
    s = np.where(t < 0.0, _clamp(-c / a_s), np.where(t > 1.0, _clamp((b - c) / a_s), s))
    t = _clamp(t)
    # a point p: t from projecting p0; a point q: s from projecting q0; both points: 0, 0
    s = np.where(p_line, np.where(q_line, s, _clamp(-c / a_s)), 0.0)
    t = np.where(q_line, np.where(p_line, t, _clamp(f / e_s)), 0.0)
    gap = r + s[..., None] * d1 - t[..., None] * d2
    return np.sqrt(np.einsum("...i,...i->...", gap, gap)), s, t


_POINT = 1e-24  # m^2: a straight part shorter than 1e-12 m is a point


def _clamp(x: F64) -> F64:
    return np.minimum(np.maximum(x, 0.0), 1.0)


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
