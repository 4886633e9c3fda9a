"""Time-parameterised joint trajectories: sampled positions (and optionally velocities).

``sample(t)`` interpolates piecewise cubic Hermite when velocities are given (C1: positions and
velocities continuous), piecewise linear otherwise; before 0 it holds the first point and after
the end the last. Pure numpy.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class TrajectoryError(ValueError):
    """A trajectory that cannot be followed (shape, order of times, non-finite values)."""


@dataclass(frozen=True, eq=False)
class JointTrajectory:
    times: Array  # (N,) s, strictly increasing, times[0] == 0
    positions: Array  # (N, 7) rad
    velocities: Array | None = None  # (N, 7) rad/s, or None for linear interpolation
    _coef: Array = field(default_factory=lambda: np.zeros((0, 4, 7)), init=False, repr=False)
    _times_l: list[float] = field(default_factory=list, init=False, repr=False)

    def __post_init__(self) -> None:
        t = np.asarray(self.times, dtype=np.float64)
        p = np.asarray(self.positions, dtype=np.float64)
        if t.ndim != 1 or t.shape[0] < 1:
            raise TrajectoryError(f"times must be (N,) with N >= 1, got shape {t.shape}")
        if p.shape != (t.shape[0], 7):
            raise TrajectoryError(f"positions must be ({t.shape[0]}, 7), got {p.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise TrajectoryError("times and positions must be finite")
        if t[0] != 0.0:
            raise TrajectoryError(f"times must start at 0, got {t[0]}")
        if np.any(np.diff(t) <= 0):
            raise TrajectoryError("times must be strictly increasing")
        object.__setattr__(self, "times", t.copy())
        object.__setattr__(self, "positions", p.copy())
        if self.velocities is not None:
            v = np.asarray(self.velocities, dtype=np.float64)
            if v.shape != p.shape or not np.all(np.isfinite(v)):
                raise TrajectoryError(f"velocities must be finite {p.shape}, got {v.shape}")
            object.__setattr__(self, "velocities", v.copy())
        self._segments()

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def sample(self, t: float) -> tuple[Array, Array]:
        """Position (7,) and velocity (7,) at time ``t`` (s from the start)."""
        ts, ps = self.times, self.positions
        if t <= 0.0 or ts.shape[0] == 1:
            return ps[0].copy(), np.zeros(7)
        if t >= ts[-1]:
            return ps[-1].copy(), np.zeros(7)
        i = bisect.bisect_right(self._times_l, t) - 1
        h = self._times_l[i + 1] - self._times_l[i]
        s = (t - self._times_l[i]) / h
        c0, c1, c2, c3 = self._coef[i]  # q(s) = c0 + c1 s + c2 s^2 + c3 s^3 on this segment
        q = c0 + s * (c1 + s * (c2 + s * c3))
        dq = (c1 + s * (2.0 * c2 + s * (3.0 * c3))) / h
        return q, dq

    def _segments(self) -> None:
        """Per-segment cubic coefficients (Hermite, or linear when no velocities), vectorised:
        building a 5000-point trajectory takes ~1 ms, not a Python loop per segment."""
        ts, ps = self.times, self.positions
        n = ts.shape[0] - 1
        coef = np.zeros((max(n, 0), 4, 7))
        if n > 0:
            p0, p1 = ps[:-1], ps[1:]
            coef[:, 0] = p0
            if self.velocities is None:
                coef[:, 1] = p1 - p0
            else:
                h = np.diff(ts)[:, None]
                m0, m1 = self.velocities[:-1] * h, self.velocities[1:] * h
                coef[:, 1] = m0
                coef[:, 2] = 3 * (p1 - p0) - 2 * m0 - m1
                coef[:, 3] = 2 * (p0 - p1) + m0 + m1
        object.__setattr__(self, "_coef", coef)
        object.__setattr__(self, "_times_l", ts.tolist())
