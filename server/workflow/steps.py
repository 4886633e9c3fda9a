"""The procedures' steps, their order, and what the operator is asked to do at each.

Both procedures follow the paper's policy: calibrate the headset, the clicker, register the
patient and the robot (the instrument's hand-eye calibration), then target with the clicker,
look at the instrument's preview, plan with the operator standing in the scene, look at and edit
the trajectory, confirm, execute. They differ in the anatomy (the head or the femur), the
instrument (a TMS coil or a drill with its injector) and the words the operator reads.
"""

from __future__ import annotations

from enum import StrEnum
from types import MappingProxyType


class Procedure(StrEnum):
    TMS = "tms"
    FEMOROPLASTY = "femoroplasty"


class Step(StrEnum):
    HMD_CALIBRATION = "hmd_calibration"
    CLICKER_CALIBRATION = "clicker_calibration"
    PATIENT_REGISTRATION = "patient_registration"
    ROBOT_REGISTRATION = "robot_registration"
    TARGET = "target"
    INSTRUMENT_PREVIEW = "instrument_preview"
    PLAN = "plan"
    TRAJECTORY_PREVIEW = "trajectory_preview"
    CONFIRM = "confirm"
    EXECUTE = "execute"
    DONE = "done"
    ABORTED = "aborted"


#: every procedure walks the steps in this order (``ABORTED`` is reached from any of them)
ORDER: tuple[Step, ...] = (
    Step.HMD_CALIBRATION,
    Step.CLICKER_CALIBRATION,
    Step.PATIENT_REGISTRATION,
    Step.ROBOT_REGISTRATION,
    Step.TARGET,
    Step.INSTRUMENT_PREVIEW,
    Step.PLAN,
    Step.TRAJECTORY_PREVIEW,
    Step.CONFIRM,
    Step.EXECUTE,
    Step.DONE,
)
FIRST = ORDER[0]
TERMINAL: frozenset[Step] = frozenset({Step.DONE, Step.ABORTED})

#: the calibration run (``calibration_start`` procedure) whose stored result completes the step
CALIBRATION_OF: MappingProxyType[Step, str] = MappingProxyType(
    {
        Step.HMD_CALIBRATION: "hmd",
        Step.CLICKER_CALIBRATION: "pivot",
        Step.PATIENT_REGISTRATION: "patient",
        Step.ROBOT_REGISTRATION: "robot",
    }
)
STEP_OF_CALIBRATION: MappingProxyType[str, Step] = MappingProxyType(
    {v: k for k, v in CALIBRATION_OF.items()}
)

#: steps whose results live in the store and so survive a restart of the daemon; a restored
#: workflow resumes at the first step after the last of these it completed
DURABLE: frozenset[Step] = frozenset(CALIBRATION_OF)


def index(step: Step) -> int:
    return ORDER.index(step)


_WORDS = {
    Procedure.TMS: {"anatomy": "head", "instrument": "coil", "target": "the cortical target"},
    Procedure.FEMOROPLASTY: {
        "anatomy": "femur",
        "instrument": "drill and injector",
        "target": "the entry point",
    },
}


def hint(procedure: Procedure, step: Step) -> str:
    """What the operator should do next at ``step``, in the procedure's words."""
    w = _WORDS[procedure]
    a, i = w["anatomy"], w["instrument"]
    if step is Step.HMD_CALIBRATION:
        return (
            "calibrate the headset: look at the reference marker and move your head slowly "
            "(calibration_start hmd); or accept the stored calibration (workflow_advance)"
        )
    if step is Step.CLICKER_CALIBRATION:
        return (
            "calibrate the clicker: keep its tip in the divot and tilt it (calibration_start "
            "pivot); or accept the stored calibration (workflow_advance)"
        )
    if step is Step.PATIENT_REGISTRATION:
        return (
            f"register the {a}: touch each fiducial with the clicker tip, then trace the "
            f"surface (calibration_start patient); or accept the stored registration "
            "(workflow_advance)"
        )
    if step is Step.ROBOT_REGISTRATION:
        return (
            f"calibrate the {i} on the robot: confirm each proposed robot pose "
            "(calibration_start robot); or accept the stored calibration (workflow_advance)"
        )
    if step is Step.TARGET:
        return f"point the clicker at {w['target']} on the {a} and press (or set_target)"
    if step is Step.INSTRUMENT_PREVIEW:
        return (
            f"check the {i} preview on the {a}; nudge the target with the joystick if needed, "
            "then accept it (workflow_advance) or plan at once (plan_request)"
        )
    if step is Step.PLAN:
        return (
            "stand where you will stay during the motion, hands visible, and request the plan "
            "(plan_request with target navigation)"
        )
    if step is Step.TRAJECTORY_PREVIEW:
        return (
            "check the robot's trajectory; move a waypoint if it passes too close "
            "(edit_waypoint), then accept it (workflow_advance) or confirm it (confirm_execute)"
        )
    if step is Step.CONFIRM:
        return "confirm the previewed trajectory (confirm_execute); the robot then moves"
    if step is Step.EXECUTE:
        return f"the robot is placing the {i}: stay clear; stop_motion stops it"
    if step is Step.DONE:
        return f"the {i} is in place: the procedure is complete"
    return "the procedure was aborted: start a new one (workflow_start)"
