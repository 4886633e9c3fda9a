"""The final tracker-based correction of a placement: a closed loop on the tool marker.

After a placement's trajectory has ended and the robot rests, the tracker measures where the
instrument truly is and where its goal truly is, both in the tracker frame ``N``, each marker
pose the mean of a short window of fresh readings (:func:`window_mean`):

    tool_in_N = (N <- O_tool) . (flange <- O_tool)^-1 . (flange <- tcp)
    goal_in_N = (N <- O_head) . (O_head <- MRI) . (MRI <- instrument_target)

The error ``E = tool_in_N^-1 . goal_in_N`` is the goal seen from the measured tool. Applied in
the robot's own TCP frame at the measured joints,

    corrected goal (robot_base <- tcp) = (robot_base <- tcp)(FK of the measured joints) . E

it no longer depends on the registration ``N <- robot_base`` nor on the robot's absolute
accuracy (both cancel: the robot is asked to move by ``E`` from where it is, in its own tool
frame); what remains is the tracker's noise (averaged down), the hand-eye calibration
``flange <- O_tool`` and the patient registration ``O_head <- MRI``.

:func:`decide` turns a measurement into the next step: on target (within the tolerance), a
correction toward the corrected goal (below the bound, steps left; one move goes at most
``step_m`` and turns at most ``step_rad``, :func:`limited_step`), out of bounds (stop: plan
again), or steps exhausted. Pure: numpy in, frozen results out, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from server import transforms as tf
from server.calibration.averaging import PoseAverage, average_poses, rotation_angles

Array = NDArray[np.float64]


class CorrectionUnavailable(ValueError):
    """The measurement cannot be made (too few fresh readings, a missing transform)."""


@dataclass(frozen=True)
class CorrectionConfig:
    """Tolerances (on target below them), bounds (above them: plan again), steps. m, rad."""

    tolerance_m: float = 0.5e-3
    tolerance_rad: float = math.radians(0.2)
    bound_m: float = 5e-3
    bound_rad: float = math.radians(2.0)
    max_steps: int = 3
    step_m: float = 2e-3  # one correction move goes at most this far ...
    step_rad: float = math.radians(1.0)  # ... and turns at most this much (toward the goal)

    def __post_init__(self) -> None:
        for name in ("tolerance_m", "tolerance_rad", "bound_m", "bound_rad", "step_m", "step_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if self.bound_m <= self.tolerance_m or self.bound_rad <= self.tolerance_rad:
            raise ValueError("the bounds must exceed the tolerances")
        if not 0 <= self.max_steps <= 10:
            raise ValueError(f"max_steps must be in [0, 10], got {self.max_steps}")


@dataclass(frozen=True)
class PatientTarget:
    """What a placement's correction aims at: its goal in the anatomy, and its instrument."""

    T_MRI_goal: Array  # (4, 4) MRI <- instrument_target when the plan was made
    T_flange_tcp: Array  # (4, 4) the instrument's TCP on the flange


@dataclass(frozen=True, eq=False)
class Measurement:
    tool_in_N: Array  # (4, 4)
    goal_in_N: Array  # (4, 4)
    error: Array  # (4, 4) E = tool_in_N^-1 goal_in_N: the goal in the measured TCP frame
    translation: float  # m, |E| translation
    rotation: float  # rad, E's rotation angle
    readings: int  # tool marker readings averaged (the patient's: ``patient_readings``)
    patient_readings: int
    patient_marker: Array  # (4, 4) N <- O_head the goal was measured with

    def describe(self) -> str:
        return f"{self.translation * 1e3:.2f} mm / {math.degrees(self.rotation):.2f} deg"


class Verdict(StrEnum):
    ON_TARGET = "on_target"  # within the tolerance: done
    CORRECT = "correct"  # above the tolerance, below the bound: move to the corrected goal
    OUT_OF_BOUNDS = "out_of_bounds"  # above the bound: stop, plan again
    EXHAUSTED = "exhausted"  # above the tolerance after the last step: done, with the residual


@dataclass(frozen=True)
class Decision:
    verdict: Verdict
    code: str  # machine code for the operator's display
    message: str


def pose_distance(A: Array, B: Array) -> tuple[float, float]:
    """(translation m, rotation rad) between two poses in one frame."""
    d = float(np.linalg.norm(np.asarray(A)[:3, 3] - np.asarray(B)[:3, 3]))
    R = np.asarray(A)[:3, :3].T @ np.asarray(B)[:3, :3]
    return d, float(rotation_angles(R[None], np.eye(3))[0])


def head_motion(T_ref: Array, T_now: Array, point: Array | None = None) -> tuple[float, float]:
    """How far the patient moved from ``T_ref`` to ``T_now`` (both ``N <- O_head``): (the
    translation of ``point``, given in the marker's frame, e.g. the goal on the head, else of
    the marker's origin, m; the marker's rotation, rad)."""
    d, a = pose_distance(T_ref, T_now)
    if point is not None:
        p = np.asarray(point, dtype=np.float64).reshape(3)
        A, B = np.asarray(T_ref), np.asarray(T_now)
        d = float(np.linalg.norm((A[:3, :3] - B[:3, :3]) @ p + A[:3, 3] - B[:3, 3]))
    return d, a


def window_mean(
    samples: Sequence[tuple[float, Array]],
    start: float,
    end: float,
    min_count: int,
    what: str,
) -> PoseAverage:
    """The mean (outliers rejected) of the readings stamped in ``[start, end]``.

    ``samples``: (stamp, T) pairs, e.g. a frame graph edge's history. Raises
    :class:`CorrectionUnavailable` with the count when fewer than ``min_count`` fall inside."""
    if not (math.isfinite(start) and math.isfinite(end) and start <= end):
        raise ValueError(f"the window [{start}, {end}] is not an interval")
    if min_count < 3:
        raise ValueError(f"min_count must be >= 3 (outlier rejection), got {min_count}")
    inside = [T for stamp, T in samples if start <= stamp <= end]
    if len(inside) < min_count:
        raise CorrectionUnavailable(
            f"the {what} was seen in {len(inside)} readings of the last {end - start:.2f} s "
            f"(at least {min_count} needed)"
        )
    return average_poses(np.array(inside))


def measure(
    T_N_tool_marker: Array,
    T_flange_tool_marker: Array,
    T_N_patient_marker: Array,
    T_patient_MRI: Array,
    target: PatientTarget,
    readings: int = 1,
    patient_readings: int = 1,
) -> Measurement:
    """The instrument and its goal as the tracker sees them, and the error between them."""
    tool = (
        tf.validate(T_N_tool_marker, "N <- O_tool")
        @ tf.invert(tf.validate(T_flange_tool_marker, "flange <- O_tool"))
        @ tf.validate(target.T_flange_tcp, "flange <- tcp")
    )
    head = tf.validate(T_N_patient_marker, "N <- O_head")
    goal = (
        head
        @ tf.validate(T_patient_MRI, "O_head <- MRI")
        @ tf.validate(target.T_MRI_goal, "MRI <- instrument_target")
    )
    E = tf.invert(tool) @ goal
    d, a = pose_distance(np.eye(4), E)
    return Measurement(tool, goal, E, d, a, readings, patient_readings, head.copy())


def limited_step(error: Array, config: CorrectionConfig) -> tuple[Array, float]:
    """The part of ``error`` (a small pose) one correction move makes: all of it, or the
    fraction ``s`` of its translation and of its rotation (about the same axis) that keeps the
    move within ``step_m`` and ``step_rad``. Returns (the move, s)."""
    E = tf.validate(error, "error")
    t = E[:3, 3]
    rv = Rotation.from_matrix(E[:3, :3]).as_rotvec()
    d, a = float(np.linalg.norm(t)), float(np.linalg.norm(rv))
    s = 1.0
    if d > config.step_m:
        s = config.step_m / d
    if a > config.step_rad:
        s = min(s, config.step_rad / a)
    if s >= 1.0:
        return E.copy(), 1.0
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(s * rv).as_matrix()
    out[:3, 3] = s * t
    return out, s


def corrected_goal(
    T_base_tcp_now: Array, m: Measurement, config: CorrectionConfig | None = None
) -> Array:
    """The TCP goal in robot_base: where the robot puts its TCP now, moved by the measured error
    in its own TCP frame (the base registration cancels); with ``config``, by at most one step of
    it (:func:`limited_step`)."""
    E = m.error if config is None else limited_step(m.error, config)[0]
    T = tf.validate(T_base_tcp_now, "robot_base <- tcp") @ E
    # re-orthonormalise: the product of validated transforms drifts at rounding level only
    U, _, Vt = np.linalg.svd(T[:3, :3])
    T[:3, :3] = U @ Vt
    return T


def decide(m: Measurement, steps_done: int, config: CorrectionConfig) -> Decision:
    """The next step after a measurement, ``steps_done`` corrections having been made."""
    c = config
    figures = m.describe()
    tol = f"{c.tolerance_m * 1e3:.2f} mm / {math.degrees(c.tolerance_rad):.2f} deg"
    if m.translation <= c.tolerance_m and m.rotation <= c.tolerance_rad:
        after = f" after {steps_done} correction{'s' if steps_done != 1 else ''}"
        return Decision(
            Verdict.ON_TARGET,
            "on_target",
            f"on target: the tracker measures {figures}{after if steps_done else ''} "
            f"(tolerance {tol})",
        )
    if m.translation > c.bound_m or m.rotation > c.bound_rad:
        bound = f"{c.bound_m * 1e3:.1f} mm / {math.degrees(c.bound_rad):.1f} deg"
        return Decision(
            Verdict.OUT_OF_BOUNDS,
            "correction_out_of_bounds",
            f"the tracker measures the instrument {figures} from its goal, beyond the "
            f"correction's bound ({bound}): not corrected; check the registrations and plan again",
        )
    if steps_done >= c.max_steps:
        return Decision(
            Verdict.EXHAUSTED,
            "correction_residual",
            f"the tracker measures {figures} from the goal after {steps_done} corrections "
            f"(tolerance {tol}, at most {c.max_steps} steps)",
        )
    _, s = limited_step(m.error, c)
    part = "" if s >= 1.0 else f"; this move makes {s:.0%} of it (at most {_step(c)} a move)"
    return Decision(
        Verdict.CORRECT,
        "correcting",
        f"correction {steps_done + 1}/{c.max_steps}: the tracker measures {figures} "
        f"(tolerance {tol}){part}",
    )


def _step(c: CorrectionConfig) -> str:
    return f"{c.step_m * 1e3:.1f} mm / {math.degrees(c.step_rad):.1f} deg"
