"""Tracked hand joints: validation, and the capsule that bounds their spheres.

A hand arrives as a mapping from OpenXR joint name (``XR_EXT_hand_tracking``, lower case) to
(position (3,) m, orientation quaternion [x, y, z, w], radius m); joints that are not tracked are
absent. The radius is the joint-to-skin distance, so each joint is a sphere.

The bounding capsule: axis the principal direction of the joint positions (the first right
singular vector of the centred positions), radius R = max_i(rho_i + r_i) with rho_i the distance
of joint i from the axis line; then the straight part is shortened as far as the caps allow:
joint i at axial coordinate t_i fits the end e1 iff (t_i - e1)^2 + rho_i^2 <= (R - r_i)^2, so
e1 = max_i(t_i - s_i) and e0 = min_i(t_i + s_i) with s_i = sqrt((R - r_i)^2 - rho_i^2) (a
sphere at their midpoint when e0 > e1). Every joint sphere is inside by construction and the
caps end at the extreme fingertip spheres instead of a radius past them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from server.avatar import _checks as chk
from server.avatar._checks import F64
from server.avatar.errors import InvalidInput

#: the 26 OpenXR hand joints in XR_EXT_hand_tracking order (PALM = 0, WRIST = 1)
HAND_JOINTS: tuple[str, ...] = (
    "palm",
    "wrist",
    *(f"thumb_{j}" for j in ("metacarpal", "proximal", "distal", "tip")),
    *(
        f"{finger}_{j}"
        for finger in ("index", "middle", "ring", "little")
        for j in ("metacarpal", "proximal", "intermediate", "distal", "tip")
    ),
)
_KNOWN = frozenset(HAND_JOINTS)
MAX_JOINT_RADIUS = 0.2  # m

JointRow = tuple[ArrayLike, ArrayLike, float]


@dataclass(frozen=True)
class HandJoints:
    """The tracked joints of one hand, in ``HAND_JOINTS`` order."""

    names: tuple[str, ...]
    positions: F64  # (K, 3)
    radii: F64  # (K,)

    def get(self, name: str) -> F64 | None:
        return self.positions[self.names.index(name)] if name in self.names else None

    @property
    def wrist(self) -> F64 | None:
        """The wrist joint, or the palm when only the palm is tracked, or None."""
        w = self.get("wrist")
        return w if w is not None else self.get("palm")


def hand_rows(rows: ArrayLike, side: str) -> HandJoints | None:
    """One hand from a (26, 8) array in ``HAND_JOINTS`` order, each row px, py, pz (m), qx, qy,
    qz, qw, radius (m) (the layout of the protocol's packed hand); a row of NaN is a joint that
    is not tracked. Validated as one block; None when no joint is tracked."""
    a = np.asarray(rows, dtype=np.float64)
    if a.shape != (len(HAND_JOINTS), 8):
        raise InvalidInput(f"{side} hand rows: expected shape (26, 8), got {a.shape}")
    nan = np.isnan(a)
    tracked = ~nan.all(axis=1)
    partial = tracked & ~np.isfinite(a).all(axis=1)
    if partial.any():
        i = int(np.flatnonzero(partial)[0])
        raise InvalidInput(
            f"{side}.{HAND_JOINTS[i]}: a row must be all finite or all NaN (not tracked)", index=i
        )
    if not tracked.any():
        return None
    idx = np.flatnonzero(tracked)
    t = a[idx]
    norm = np.sqrt(np.einsum("ij,ij->i", t[:, 3:7], t[:, 3:7]))
    bad = np.flatnonzero(
        (np.abs(norm - 1.0) > chk.QUAT_TOL) | (t[:, 7] < 0.0) | (t[:, 7] > MAX_JOINT_RADIUS)
    )
    if bad.size:
        i = int(idx[bad[0]])
        _check_row(f"{side}.{HAND_JOINTS[i]}", (a[i, :3], a[i, 3:7], float(a[i, 7])))
    return HandJoints(
        names=tuple(HAND_JOINTS[i] for i in idx), positions=t[:, :3].copy(), radii=t[:, 7].copy()
    )


def hand_joints(joints: Mapping[str, JointRow] | HandJoints | None, side: str) -> HandJoints | None:
    """Validate one hand's joints; None (or an empty mapping) means the hand is not tracked. A
    ``HandJoints`` (from ``hand_rows``) is already validated and passes through."""
    if joints is None or isinstance(joints, HandJoints):
        return joints
    if not isinstance(joints, Mapping):
        raise InvalidInput(f"{side} hand: expected a mapping of joint name -> row")
    if len(joints) == 0:
        return None
    unknown = sorted(str(k) for k in joints if k not in _KNOWN)
    if unknown:
        raise InvalidInput(f"{side} hand: not OpenXR joint names: {unknown}", count=len(unknown))
    names = tuple(n for n in HAND_JOINTS if n in joints)
    rows = [joints[n] for n in names]
    try:  # the whole hand as three blocks, validated at once (the 60 Hz path)
        pos = np.array([row[0] for row in rows], dtype=np.float64)
        quat = np.array([row[1] for row in rows], dtype=np.float64)
        radii = np.array([row[2] for row in rows], dtype=np.float64)
        blocks = all(len(row) == 3 for row in rows) and pos.shape == (len(rows), 3)
        blocks = blocks and quat.shape == (len(rows), 4) and radii.shape == (len(rows),)
    except (TypeError, ValueError, IndexError):
        blocks = False
    if not blocks or not (
        np.isfinite(pos).all() and np.isfinite(quat).all() and np.isfinite(radii).all()
    ):
        for n, row in zip(names, rows, strict=True):
            _check_row(f"{side}.{n}", row)  # names the first bad joint
        raise InvalidInput(f"{side} hand: malformed joint rows")  # pragma: no cover
    norm = np.sqrt(np.einsum("ij,ij->i", quat, quat))
    bad = np.flatnonzero(
        (np.abs(norm - 1.0) > chk.QUAT_TOL) | (radii < 0.0) | (radii > MAX_JOINT_RADIUS)
    )
    if bad.size:
        i = int(bad[0])
        _check_row(f"{side}.{names[i]}", rows[i])
    return HandJoints(names=names, positions=pos, radii=radii)


def _check_row(label: str, row: Any) -> None:
    try:
        p, q, r = row
    except (TypeError, ValueError):
        raise InvalidInput(f"{label}: expected (position, quaternion, radius)") from None
    chk.finite(p, f"{label}.position", (3,))
    chk.unit_quaternion(q, f"{label}.orientation")
    radius = chk.non_negative(r, f"{label}.radius")
    if radius > MAX_JOINT_RADIUS:
        raise InvalidInput(
            f"{label}.radius {radius} m is above {MAX_JOINT_RADIUS} m", radius=radius
        )


def bounding_capsule(positions: ArrayLike, radii: ArrayLike) -> tuple[F64, F64, float]:
    """(a, b, radius) of a capsule containing the spheres (positions (K, 3), radii (K,))."""
    p = chk.finite(positions, "positions")
    r = chk.finite(radii, "radii")
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0 or r.shape != (p.shape[0],):
        raise InvalidInput(f"positions {p.shape} and radii {r.shape}: expected (K, 3) and (K,)")
    if (r < 0.0).any():
        raise InvalidInput("radii: a radius is negative", index=int(np.argmin(r)))
    return bound_spheres(p, r)


def bound_spheres(p: F64, r: F64) -> tuple[F64, F64, float]:
    """``bounding_capsule`` on validated arrays: finite (K, 3) positions, (K,) radii >= 0."""
    c = p.sum(axis=0) / p.shape[0]
    if p.shape[0] == 1:
        axis = np.array([1.0, 0.0, 0.0])
    else:
        axis = np.linalg.svd(p - c, full_matrices=False)[2][0]
    t = (p - c) @ axis
    off = (p - c) - t[:, None] * axis
    rho = np.sqrt(np.einsum("ij,ij->i", off, off))
    R = float((rho + r).max())
    slack = np.sqrt(np.clip((R - r) ** 2 - rho**2, 0.0, None))
    e1, e0 = float((t - slack).max()), float((t + slack).min())
    if e0 > e1:
        e0 = e1 = 0.5 * (e0 + e1)
    return c + e0 * axis, c + e1 * axis, R
