"""Single 3-vector helpers: a few times cheaper than np.cross / np.linalg.norm on (3,) arrays
(the avatar runs at the headset's rate, inside the event loop's 1 ms budget)."""

from __future__ import annotations

import math

import numpy as np

from server.avatar._checks import F64


def cross(a: F64, b: F64) -> F64:
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def norm(a: F64) -> float:
    return math.sqrt(float(a @ a))
