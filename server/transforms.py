"""Rigid transforms: 4x4 float64 homogeneous matrices, metres, quaternions ``[x, y, z, w]``.

Pure numpy. ``T_a_b`` maps coordinates in frame ``b`` to frame ``a`` (``p_a = T_a_b @ p_b``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

Mat4 = NDArray[np.float64]
_I3 = np.eye(3)


class InvalidTransform(ValueError):
    """A matrix that is not a finite rigid transform."""


def identity() -> Mat4:
    return np.eye(4)


def quat_to_matrix(q: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrix of a unit quaternion ``[x, y, z, w]``."""
    x, y, z, w = (float(v) for v in np.asarray(q, dtype=np.float64))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: ArrayLike) -> NDArray[np.float64]:
    """Unit quaternion ``[x, y, z, w]`` (w >= 0) of a rotation matrix (Shepperd's method)."""
    m = np.asarray(R, dtype=np.float64)[:3, :3]
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    qa = np.asarray(q, dtype=np.float64)
    qa /= np.linalg.norm(qa)
    return -qa if qa[3] < 0 else qa


def from_pos_quat(p: ArrayLike, q: ArrayLike) -> Mat4:
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q)
    T[:3, 3] = np.asarray(p, dtype=np.float64)
    return T


def to_pos_quat(T: ArrayLike) -> tuple[list[float], list[float]]:
    m = np.asarray(T, dtype=np.float64)
    return [float(v) for v in m[:3, 3]], [float(v) for v in matrix_to_quat(m[:3, :3])]


def from_rotation_translation(R: ArrayLike, p: ArrayLike) -> Mat4:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(p, dtype=np.float64)
    return T


def translation(x: float, y: float, z: float) -> Mat4:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def rot_axis(axis: Sequence[float], angle: float) -> Mat4:
    """Rotation about a unit ``axis`` by ``angle`` radians (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)
    return T


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike, forward_axis: str = "-z") -> Mat4:
    """Pose at ``eye`` whose ``forward_axis`` ("-z" or "+z") points at ``target``; ``up`` ~ +y."""
    e = np.asarray(eye, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - e
    f /= np.linalg.norm(f)
    z = -f if forward_axis == "-z" else f
    x = np.cross(np.asarray(up, dtype=np.float64), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return from_rotation_translation(np.column_stack([x, y, z]), e)


def invert(T: ArrayLike) -> Mat4:
    m = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    R = m[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ m[:3, 3]
    return out


def validate(T: ArrayLike, name: str = "T", atol: float = 1e-6) -> Mat4:
    """Return ``T`` as a float64 4x4 after checking it is a finite rigid transform."""
    m = np.asarray(T, dtype=np.float64)
    if m.shape != (4, 4):
        raise InvalidTransform(f"{name}: expected shape (4, 4), got {m.shape}")
    if not np.isfinite(m).all():
        raise InvalidTransform(f"{name}: contains NaN or infinity")
    # plain floats: the same tests as np.allclose (rtol 1e-5) and det(R), ~10x cheaper
    # (set() is on the tracker's 60 Hz path)
    last = m[3].tolist()
    if not (
        abs(last[0]) <= atol
        and abs(last[1]) <= atol
        and abs(last[2]) <= atol
        and abs(last[3] - 1.0) <= atol + 1e-5
    ):
        raise InvalidTransform(f"{name}: last row is {last}, not [0, 0, 0, 1]")
    R = m[:3, :3]
    err = float(np.abs(R.T @ R - _I3).max())
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if err > atol or det < 0:
        raise InvalidTransform(f"{name}: rotation part not orthonormal (error {err:.2e})")
    return m
