"""Input validation shared by the avatar functions (before any computation)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from server import transforms as tf
from server.avatar.errors import InvalidInput

F64 = NDArray[np.float64]

#: largest accepted | |q| - 1 | of a joint quaternion (float32 on the wire; normalised after)
QUAT_TOL = 1e-3


def finite(a: ArrayLike, name: str, shape: tuple[int, ...] | None = None) -> F64:
    """``a`` as a finite float64 array, of ``shape`` when given."""
    try:
        v = np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InvalidInput(f"{name}: not an array of numbers ({e})") from None
    if shape is not None and v.shape != shape:
        raise InvalidInput(f"{name}: expected shape {shape}, got {v.shape}")
    if not np.isfinite(v).all():
        n = int((~np.isfinite(v)).sum())
        raise InvalidInput(f"{name}: {n} values are NaN or infinite", non_finite=n)
    return v


def vectors(a: ArrayLike, name: str) -> F64:
    """``a`` as a finite float64 array of shape (3,) or (N, 3)."""
    v = finite(a, name)
    if v.ndim not in (1, 2) or v.shape[-1] != 3:
        raise InvalidInput(f"{name}: expected shape (3,) or (N, 3), got {v.shape}")
    return v


def pose(T: ArrayLike, name: str) -> F64:
    """A finite 4x4 rigid transform (``server.transforms.validate``), as a fresh float64 array."""
    m = finite(T, name, (4, 4))
    try:
        return tf.validate(m, name).copy()
    except tf.InvalidTransform as e:
        raise InvalidInput(str(e)) from None


def unit_quaternion(q: ArrayLike, name: str) -> F64:
    """A quaternion ``[x, y, z, w]`` whose norm is 1 within ``QUAT_TOL``, normalised."""
    v = finite(q, name, (4,))
    n = float(np.linalg.norm(v))
    if abs(n - 1.0) > QUAT_TOL:
        raise InvalidInput(
            f"{name}: quaternion norm {n:.6g} is not 1 within {QUAT_TOL} (order [x, y, z, w])",
            norm=n,
        )
    return v / n


def positive(value: float, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InvalidInput(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0.0:
        raise InvalidInput(f"{name} must be a finite positive number, got {value!r}")
    return v


def non_negative(value: float, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InvalidInput(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(v) or v < 0.0:
        raise InvalidInput(f"{name} must be a finite number >= 0, got {value!r}")
    return v


def unit(v: ArrayLike, name: str) -> F64:
    """``v`` (3,) scaled to unit length; a zero vector is refused."""
    a = finite(v, name, (3,))
    n = float(np.linalg.norm(a))
    if n < 1e-9:
        raise InvalidInput(f"{name}: zero-length direction", norm=n)
    return a / n
