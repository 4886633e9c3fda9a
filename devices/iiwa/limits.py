"""Joint limits of the LBR iiwa 7 R800 as the driver, guard and simulator use them.

All limits come from the robot model (``devices.iiwa.model``, the one source of truth, spec
section 11). The acceleration limits are not KUKA data: the spec quotes RobotLocomotion's estimate
derived from the iiwa 14 (8.65 ... 13.17 rad/s^2); the guard uses them as its acceleration bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from devices.iiwa.model import Q_MAX, Q_MIN, QD_MAX, QDD_MAX, TAU_MAX

N_JOINTS = 7


@dataclass(frozen=True, eq=False)
class JointLimits:
    """Per-joint limits, (7,) float64 each: rad, rad/s, rad/s^2, Nm."""

    q_min: NDArray[np.float64]
    q_max: NDArray[np.float64]
    qd_max: NDArray[np.float64]
    qdd_max: NDArray[np.float64]
    tau_max: NDArray[np.float64]

    @classmethod
    def iiwa7(cls) -> JointLimits:
        return cls(
            q_min=np.asarray(Q_MIN, dtype=np.float64).copy(),
            q_max=np.asarray(Q_MAX, dtype=np.float64).copy(),
            qd_max=np.asarray(QD_MAX, dtype=np.float64).copy(),
            qdd_max=np.asarray(QDD_MAX, dtype=np.float64).copy(),
            tau_max=np.asarray(TAU_MAX, dtype=np.float64).copy(),
        )

    def with_margins(
        self, position: float = 0.0, velocity_scale: float = 1.0, acceleration_scale: float = 1.0
    ) -> JointLimits:
        """Tighter limits: ``position`` rad off each end, velocity and acceleration scaled."""
        if position < 0 or not 0 < velocity_scale <= 1 or not 0 < acceleration_scale <= 1:
            raise ValueError(
                f"margins must tighten: position {position} >= 0, scales in (0, 1], "
                f"got {velocity_scale}, {acceleration_scale}"
            )
        if np.any(self.q_max - self.q_min <= 2 * position):
            raise ValueError(f"position margin {position} rad leaves no joint range")
        return JointLimits(
            q_min=self.q_min + position,
            q_max=self.q_max - position,
            qd_max=self.qd_max * velocity_scale,
            qdd_max=self.qdd_max * acceleration_scale,
            tau_max=self.tau_max.copy(),
        )
