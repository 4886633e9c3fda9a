"""ExecutionConfig: every budget, tolerance and default of the execution path in one frozen value.

The service maps ``[services.execution]`` of the TOML config onto it. Units: seconds, radians,
metres. The defaults are our choices (not robot or standard data); docs/safety.md explains each.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from devices.iiwa.limits import N_JOINTS, JointLimits
from devices.iiwa.messages import Quality

Array = NDArray[np.float64]


class InvalidConfig(ValueError):
    """An execution config that cannot be safe: a non-positive budget, a pose outside the limits."""


class UnknownPose(KeyError):
    """A named pose that the config does not define."""


def _deg(*values: float) -> tuple[float, ...]:
    return tuple(math.radians(v) for v in values)


#: Sunrise's default HOME (all axes at zero, the arm straight up) and a folded park pose with the
#: flange low and inside the base footprint. Lab data: override them in the config.
DEFAULT_POSES: Mapping[str, tuple[float, ...]] = MappingProxyType(
    {
        "home": _deg(0, 0, 0, 0, 0, 0, 0),
        "park": _deg(0, 30, 0, -100, 0, 50, 0),
    }
)


@dataclass(frozen=True)
class ExecutionConfig:
    # -- freshness budgets (s): an input older than its budget counts as lost ---------------
    fri_budget: float = 0.05  # FRI state, by its measurement stamp (10 periods at 5 ms)
    operator_budget: float = 1.0  # the lease holder's last frame (keepalives count)
    patient_marker_budget: float = 0.2  # last frame in which the patient marker was seen
    tool_marker_budget: float = 0.2  # ... the tool marker
    deviation_budget: float = 0.05  # the tracking-deviation figure
    avatar_budget: float = 0.25  # the operator's head/hand sample (only for plans that watch it)
    decision_budget: float = 0.05  # heartbeat only while the supervisor was stepped this recently
    future_tolerance: float = 0.02  # a stamp this far ahead of now is not trusted (lost)
    # -- health thresholds -----------------------------------------------------------------
    min_quality: Quality = Quality.GOOD  # FRI connection quality needed to move
    joint_deviation_tolerance: float = 0.05  # rad, commanded vs measured joint position
    tool_deviation_tolerance: float = 0.01  # m, tracked tool vs the robot's kinematics
    patient_motion_tolerance: float = 0.002  # m, patient marker vs its pose at plan time
    patient_rotation_tolerance: float = math.radians(1.0)  # rad, the same
    # -- confirm-time re-validation --------------------------------------------------------
    start_tolerance: float = 0.01  # rad, plan start vs measured joints (max over joints)
    position_margin: float = 0.03  # rad inside each joint limit
    velocity_scale: float = 0.85  # of the velocity limits (below the FRI guard's 0.9)
    acceleration_scale: float = 0.85  # of the acceleration limits (below the guard's 0.9)
    command_period: float = 0.005  # s, the FRI command period the trajectory is checked at
    # -- joint moves -----------------------------------------------------------------------
    speed_factor: float = 0.2  # of the margined velocity, acceleration and jerk limits
    jerk_ramp: float = 0.1  # s: jerk limit = acceleration limit / jerk_ramp
    sample_period: float = 0.05  # s between samples; profile breakpoints are added (exact)
    named_poses: Mapping[str, tuple[float, ...]] = field(default_factory=lambda: DEFAULT_POSES)

    def __post_init__(self) -> None:
        budgets = {
            name: getattr(self, name)
            for name in (
                "fri_budget",
                "operator_budget",
                "patient_marker_budget",
                "tool_marker_budget",
                "deviation_budget",
                "avatar_budget",
                "decision_budget",
                "joint_deviation_tolerance",
                "tool_deviation_tolerance",
                "patient_motion_tolerance",
                "patient_rotation_tolerance",
                "start_tolerance",
                "command_period",
                "jerk_ramp",
                "sample_period",
            )
        }
        bad = {k: v for k, v in budgets.items() if not (math.isfinite(v) and v > 0)}
        if bad:
            raise InvalidConfig(f"must be finite and > 0: {bad}")
        if not (math.isfinite(self.future_tolerance) and self.future_tolerance >= 0):
            raise InvalidConfig(f"future_tolerance must be >= 0, got {self.future_tolerance}")
        if not 0 < self.speed_factor <= 1:
            raise InvalidConfig(f"speed_factor must be in (0, 1], got {self.speed_factor}")
        try:
            limits = self.limits()
        except ValueError as e:
            raise InvalidConfig(str(e)) from e
        poses: dict[str, tuple[float, ...]] = {}
        for name, q in self.named_poses.items():
            qa = np.asarray(q, dtype=np.float64)
            if qa.shape != (N_JOINTS,) or not np.all(np.isfinite(qa)):
                raise InvalidConfig(f"pose {name!r} must be 7 finite joint values, got {q!r}")
            out = np.flatnonzero((qa < limits.q_min) | (qa > limits.q_max))
            if out.size:
                j = int(out[0])
                raise InvalidConfig(
                    f"pose {name!r}: A{j + 1} = {qa[j]:.4f} rad is outside the margined limits "
                    f"[{limits.q_min[j]:.4f}, {limits.q_max[j]:.4f}]"
                )
            poses[name] = tuple(float(v) for v in qa)
        object.__setattr__(self, "named_poses", MappingProxyType(poses))

    def limits(self, base: JointLimits | None = None) -> JointLimits:
        """The robot's limits with this config's margins: every plan must stay within them."""
        return (base or JointLimits.iiwa7()).with_margins(
            self.position_margin, self.velocity_scale, self.acceleration_scale
        )

    def pose(self, name: str) -> Array:
        """A named pose, (7,) rad."""
        try:
            return np.array(self.named_poses[name], dtype=np.float64)
        except KeyError:
            raise UnknownPose(
                f"no pose named {name!r}; known: {sorted(self.named_poses)}"
            ) from None
