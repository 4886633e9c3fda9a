"""Topic samples: what a subscription streams. The message ``type`` is the topic's name.

Each topic has a QoS class: ``latest`` topics (poses, state) keep only the newest sample per
client, so a slow client never sees a backlog; ``reliable`` topics (events) queue up to a bound.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, Literal, TypeVar

from pydantic import BaseModel, Field

from protocol.common import Bool, Float, FrameName, Hand, Int, Name, Pose, Stamp, Vec3, WireModel


class TopicSample(WireModel):
    seq: Int = Field(
        default=0,
        ge=0,
        description="the daemon's counter of this topic, one per topic (one per subscription for "
        "frames): a gap means samples a latest-only topic replaced before they were sent",
    )
    stamp: Stamp = 0.0


# -- status (1.0) --------------------------------------------------------------------------------
class DeviceHealth(WireModel):
    name: Name
    state: str
    ok: Bool
    simulated: Bool
    rate_hz: Float = 0.0
    detail: str = ""
    counters: dict[str, Int] = Field(default_factory=dict)


class ServiceHealth(WireModel):
    name: Name
    state: str
    ok: Bool
    rate_hz: Float = 0.0
    detail: str = ""
    counters: dict[str, Int] = Field(default_factory=dict)


class ClientInfo(WireModel):
    session_id: str
    client: str
    role: Literal["operator", "viewer"]
    lease: Bool
    address: str
    topics: list[str] = Field(default_factory=list)
    clock_synchronised: Bool = Field(
        default=False, description="the daemon maps this client's stamps onto its clock"
    )
    clock_offset_s: Float | None = Field(
        default=None, description="client clock minus daemon clock, seconds"
    )
    clock_rtt_ms: Float | None = Field(default=None, description="fastest probe round trip")
    clock_drift_ppm: Float | None = None


class StatusMessage(TopicSample):
    type: Literal["status"] = "status"
    server_version: str
    protocol_version: str
    uptime_s: Float
    simulated: Bool
    devices: list[DeviceHealth] = Field(default_factory=list)
    services: list[ServiceHealth] = Field(default_factory=list)
    clients: list[ClientInfo] = Field(default_factory=list)
    lease_generation: Int = Field(default=0, ge=0)
    server_time: Float = Field(default=0.0, description="the daemon's clock at this sample")
    unix_time: Float = Field(default=0.0, description="Unix time at the same instant")


# -- frames (1.0) --------------------------------------------------------------------------------
class FrameSample(WireModel):
    target: FrameName
    source: FrameName
    available: Bool
    pose: Pose | None = Field(default=None, description="T_target_source: source in target")
    age_s: Float | None = None
    sources: list[str] = Field(default_factory=list)
    reason: str = ""


class FramesMessage(TopicSample):
    type: Literal["frames"] = "frames"
    transforms: list[FrameSample]


# -- hmd (1.0): the operator's head and hands, as the daemon received them ------------------------
class HmdMessage(TopicSample):
    type: Literal["hmd"] = "hmd"
    client: str
    head: Pose
    left: Hand | None = None
    right: Hand | None = None


def _hmd_before_1_6(msg: TopicSample) -> TopicSample:
    """A subscriber older than 1.6 knows only the ``joints`` form of a hand."""
    assert isinstance(msg, HmdMessage)
    if (msg.left is None or msg.left.packed is None) and (
        msg.right is None or msg.right.packed is None
    ):
        return msg
    return msg.model_copy(
        update={
            "left": None if msg.left is None else msg.left.unpacked(),
            "right": None if msg.right is None else msg.right.unpacked(),
        }
    )


# -- sim (1.0): ground truth of the simulated world ----------------------------------------------
class TruthEdge(WireModel):
    parent: FrameName
    child: FrameName
    pose: Pose = Field(description="T_parent_child: child expressed in parent")


class SimMessage(TopicSample):
    type: Literal["sim"] = "sim"
    edges: list[TruthEdge]
    joint_positions: list[Float] = Field(default_factory=list, description="radians")
    occluded: list[str] = Field(default_factory=list)


# -- tracking (1.1): NDI tool poses --------------------------------------------------------------
ToolStatus = Literal["ok", "missing", "partially_out_of_volume", "out_of_volume", "disabled"]


class TrackedTool(WireModel):
    name: Name
    role: Literal["patient", "clicker", "tool", "hmd", "reference"]
    frame: FrameName = "N"
    child_frame: FrameName
    visible: Bool
    pose: Pose | None = Field(default=None, description="null when not visible: never stale")
    rms_error_m: Float | None = Field(default=None, ge=0.0)
    status: ToolStatus
    reason: str = Field(
        default="",
        description="why the tool is not ok: e.g. 'invalid: translation 10000 m is outside the "
        "measurement volume', 'stale: frame counter stopped' (both are sent as status missing)",
    )


class TrackingMessage(TopicSample):
    type: Literal["tracking"] = "tracking"
    frame_number: Int = Field(ge=0)
    tools: list[TrackedTool]
    system_status: list[str] = Field(default_factory=list)


# -- robot_state (1.2): KUKA iiwa ----------------------------------------------------------------
Joints7 = tuple[Float, Float, Float, Float, Float, Float, Float]


class RobotStateMessage(TopicSample):
    type: Literal["robot_state"] = "robot_state"
    session_state: str
    quality: str
    safety_state: str = "NORMAL_OPERATION"
    control_mode: str = ""
    client_command_mode: str = ""
    q: Joints7 = Field(description="measured joint positions, radians")
    torque: Joints7 = Field(description="measured joint torques, Nm")
    external_torque: Joints7 = Field(description="estimated external torques, Nm")
    commanded_q: Joints7 | None = None
    flange: Pose | None = Field(default=None, description="flange in robot_base")
    follower: str = "idle"


# -- clicker (1.3) -------------------------------------------------------------------------------
ClickerEvent = Literal["select_target", "nudge", "long_press", "confirm", "cancel", "lost", "found"]


class ClickerMessage(TopicSample):
    type: Literal["clicker"] = "clicker"
    device_id: Int = Field(ge=0)
    event: ClickerEvent
    velocity_m_s: tuple[Float, Float] | None = Field(
        default=None, description="nudge velocity in the target's tangent plane, m/s"
    )
    buttons: Int = Field(default=0, ge=0)
    battery: Float | None = Field(default=None, ge=0.0, le=1.0)
    device_seq: Int | None = Field(default=None, ge=0)


# -- execution (1.5): motion through the plan lifecycle ------------------------------------------
ExecutionState = Literal[
    "previewed", "confirmed", "executing", "done", "stopped", "faulted", "refused", "superseded"
]


CorrectionState = Literal[
    "measuring",
    "correcting",
    "on_target",
    "residual",
    "out_of_bounds",
    "unavailable",
    "failed",
    "stopped",
]


class CorrectionMeasurement(WireModel):
    """One tracker measurement of the instrument against its goal."""

    step: Int = Field(ge=0, description="correction moves made before it (0: the placement's)")
    translation_mm: Float = Field(ge=0.0)
    rotation_deg: Float = Field(ge=0.0)


class CorrectionReport(WireModel):
    """The final tracker-based correction of a placement (1.12)."""

    state: CorrectionState
    steps: Int = Field(default=0, ge=0, description="correction moves made so far")
    max_steps: Int = Field(default=0, ge=0, description="at most this many (config)")
    measurements: list[CorrectionMeasurement] = Field(default_factory=list)
    residual_mm: Float | None = Field(default=None, description="the last measurement's error")
    residual_deg: Float | None = None
    reason: str = Field(default="", description="in words, with the figures")


class ExecutionMessage(TopicSample):
    """A plan's state changed, or progress while it executes (at most 10 Hz)."""

    type: Literal["execution"] = "execution"
    plan_id: str
    state: ExecutionState
    fraction: Float = Field(default=0.0, ge=0.0, le=1.0, description="of the motion's duration")
    time_left_s: Float = Field(default=0.0, ge=0.0)
    code: str = Field(default="", description="why it stopped or was refused (machine code)")
    message: str = Field(default="", description="the same, as a sentence for the operator")
    session_id: str | None = Field(default=None, description="the session that caused it")
    correction: CorrectionReport | None = Field(
        default=None,
        description="1.12: a placement's tracker-based correction after its trajectory (the "
        "state stays 'executing' until it ends)",
    )


def _execution_before_1_12(msg: TopicSample) -> TopicSample:
    """A subscriber older than 1.12 gets no correction report."""
    assert isinstance(msg, ExecutionMessage)
    return msg if msg.correction is None else msg.model_copy(update={"correction": None})


# -- target, instrument_preview (1.7): navigation; the models live with their family ------------
from protocol.navigation import InstrumentPreviewMessage, TargetMessage  # noqa: E402

M = TypeVar("M", bound=BaseModel)


@dataclass(frozen=True)
class Legacy(Generic[M]):
    """A message whose shape changed in ``minor``: ``convert`` gives older peers the shape they
    know. For a topic, the hub encodes each shape once per sample, whatever the subscribers;
    messages to one client are shaped by its session (``protocol.messages.MESSAGE_LEGACY``)."""

    minor: int
    convert: Callable[[M], M]


# -- planning (1.8): placement planning jobs ------------------------------------------------------
PlanningState = Literal["planning", "previewed", "failed", "cancelled"]


class PlanningMessage(TopicSample):
    """A planning job (``plan_request`` or ``edit_waypoint``) started, ended or was cancelled."""

    type: Literal["planning"] = "planning"
    request: Literal["plan_request", "edit_waypoint"]
    request_id: Int = Field(ge=0, description="the request's id in its client's session")
    session_id: str
    client: str
    state: PlanningState
    plan_id: str | None = Field(default=None, description="the preview's plan id once previewed")
    code: str = Field(default="", description="why it failed or was cancelled (machine code)")
    message: str = Field(default="", description="the same, as a sentence for the operator")


# -- calibration (1.9): calibration and registration runs -----------------------------------------
Procedure = Literal["hmd", "pivot", "patient", "robot"]
RunState = Literal["collecting", "moving", "solving", "done", "refused", "cancelled", "failed"]


class Fiducial(WireModel):
    name: Name
    position: Vec3 = Field(description="in the anatomy frame MRI, metres")
    digitised: Bool = False
    error_mm: Float | None = Field(default=None, description="its residual after the fit")


class RunStatus(WireModel):
    """What a run has collected and what the operator should do next."""

    procedure: Procedure
    run: Int = Field(ge=0, description="the run's number, one per start")
    state: RunState
    samples: Int = Field(default=0, ge=0, description="samples kept")
    rejected: Int = Field(default=0, ge=0, description="samples refused (time, staleness)")
    needed: Int = Field(default=0, ge=0, description="samples needed before finishing")
    residual_mm: Float | None = Field(default=None, description="current fit residual, RMS")
    next: str = Field(default="", description="what the operator should do next")
    reason: str = Field(default="", description="why it was refused, failed or rejected")
    fiducials: list[Fiducial] = Field(default_factory=list, description="patient runs")
    guide_points: list[Vec3] = Field(
        default_factory=list,
        description="patient runs (start reply): where to trace, on the anatomy in MRI, metres",
    )
    pose_index: Int | None = Field(default=None, description="robot runs: the pose previewed")
    poses: Int | None = Field(default=None, description="robot runs: how many poses proposed")
    plan_id: str | None = Field(default=None, description="robot runs: the previewed plan")


class Result(WireModel):
    """A stored calibration or registration, with its figures."""

    procedure: Procedure
    run: Int = Field(ge=0)
    record: Int = Field(ge=0, description="its row in the store")
    created: Float = Field(description="when it was stored, Unix seconds")
    samples: Int = Field(ge=0)
    inliers: Int = Field(ge=0)
    transform: Pose = Field(description="parent <- child, the parent is the pose's frame")
    child: FrameName
    figures: dict[str, Float] = Field(
        default_factory=dict,
        description="residuals and errors (names end in _mm, _deg), see docs/calibration.md",
    )
    translation_mm: Float = Field(description="the run's translation error as the paper reports")
    rotation_deg: Float = Field(description="the run's rotation error as the paper reports")


class CalibrationMessage(TopicSample):
    """The ``calibration`` topic (reliable): every state change of a run, and its result."""

    type: Literal["calibration"] = "calibration"
    status: RunStatus
    result: Result | None = None
    session_id: str | None = Field(default=None, description="the session driving the run")


# -- avatar (1.10): the operator's body as collision shapes ----------------------------------------
class AvatarShape(WireModel):
    """A sphere (one point, its centre) or a capsule (two points, its straight part); metres."""

    name: Name = Field(description="head, torso, left_upper_arm, ..., or conservative")
    kind: Literal["sphere", "capsule"]
    source: Literal["measured", "ik", "estimated"] = Field(
        description="what it rests on: measured joints, IK toward a measured wrist, or estimates"
    )
    radius: Float = Field(ge=0.0, description="metres, the safety margin included")
    points: list[Vec3] = Field(min_length=1, max_length=2, description="in W")
    points_base: list[Vec3] | None = Field(
        default=None,
        min_length=1,
        max_length=2,
        description="the same points in robot_base, when the frame graph links W and robot_base",
    )


class AvatarSkeleton(WireModel):
    """The estimated joint centres in W, for display."""

    head: Vec3
    neck: Vec3
    shoulder_centre: Vec3
    hip: Vec3
    left_shoulder: Vec3
    left_elbow: Vec3
    left_wrist: Vec3
    right_shoulder: Vec3
    right_elbow: Vec3
    right_wrist: Vec3


class AvatarMessage(TopicSample):
    """The ``avatar`` topic (latest): the lease holder's body from its newest headset sample.

    ``stamp`` is the headset sample's time on the daemon's clock. When that sample is older than
    the avatar's budget, ``stale`` is true, ``reason`` says why, and ``shapes`` is the one
    conservative volume around the last head position (none before the first sample)."""

    type: Literal["avatar"] = "avatar"
    client: str = Field(default="", description="the headset's client name")
    stale: Bool = False
    reason: str = Field(default="", description="why the avatar is stale, as a sentence")
    age_s: Float = Field(default=0.0, ge=0.0, description="age of the sample at publication")
    shapes: list[AvatarShape] = Field(default_factory=list, max_length=16)
    skeleton: AvatarSkeleton | None = Field(default=None, description="none when stale")
    chest_yaw_source: Literal["hands", "head", ""] = ""
    base_frame: Bool = Field(
        default=False, description="true when every shape also carries points_base"
    )
    height_m: Float = Field(default=0.0, ge=0.0, description="the operator height used")
    margin_m: Float = Field(default=0.0, ge=0.0, description="added to every radius")


# -- workflow (1.11): a procedure's steps -------------------------------------------------------
WorkflowProcedure = Literal["tms", "femoroplasty"]
WorkflowStep = Literal[
    "hmd_calibration",
    "clicker_calibration",
    "patient_registration",
    "robot_registration",
    "target",
    "instrument_preview",
    "plan",
    "trajectory_preview",
    "confirm",
    "execute",
    "done",
    "aborted",
]
WorkflowStepState = Literal["waiting", "ready", "running", "done", "aborted"]


class Actor(WireModel):
    session_id: str = Field(default="", description="empty: the daemon itself")
    client: str = ""


class StepResult(WireModel):
    """What completed a step, or what the current step has so far."""

    step: WorkflowStep
    how: Literal["run", "stored", "accepted", "observed", "restored"]
    record: Int | None = Field(default=None, description="the store's row of a calibration")
    plan_id: str | None = None
    detail: str = ""
    figures: dict[str, Float] = Field(
        default_factory=dict, description="e.g. translation_mm, rotation_deg, fre_mm"
    )
    by: Actor = Field(default_factory=Actor)


class WorkflowStatus(WireModel):
    """A procedure's workflow: where it is, what to do next, what is done."""

    workflow: Int = Field(ge=0, description="the procedure run's number (0: none yet)")
    procedure: WorkflowProcedure | None = None
    step: WorkflowStep | None = Field(default=None, description="null: no workflow was started")
    state: WorkflowStepState | None = None
    next: str = Field(default="", description="what the operator should do next")
    allowed: list[Literal["advance", "back", "abort"]] = Field(
        default_factory=list, description="the operator actions this step has"
    )
    steps: list[WorkflowStep] = Field(default_factory=list, description="all steps, in order")
    completed: list[StepResult] = Field(default_factory=list, description="in step order")
    current: StepResult | None = Field(default=None, description="the current step's result")
    plan_id: str | None = Field(default=None, description="the placement plan followed")
    started_by: Actor | None = None
    last_by: Actor | None = Field(default=None, description="who caused the last change")
    event: str = Field(default="", description="what caused the last change")
    detail: str = Field(default="", description="the last change in words")


class WorkflowMessage(TopicSample):
    """The ``workflow`` topic (reliable): every change of step, and its results."""

    type: Literal["workflow"] = "workflow"
    status: WorkflowStatus


@dataclass(frozen=True)
class Topic:
    name: str
    model: type[TopicSample]
    qos: Literal["latest", "reliable"]
    since_minor: int
    simulated_only: bool = False
    description: str = ""
    legacy: Legacy[TopicSample] | None = None

    def shape_for(self, minor: int) -> bool:
        """True if a subscriber speaking ``minor`` needs the legacy shape."""
        return self.legacy is not None and minor < self.legacy.minor


TOPICS: dict[str, Topic] = {
    t.name: t
    for t in (
        Topic("status", StatusMessage, "latest", 0, description="daemon health, 1 Hz"),
        Topic("frames", FramesMessage, "latest", 0, description="requested transforms"),
        Topic(
            "hmd",
            HmdMessage,
            "latest",
            0,
            description="operator head and hands",
            legacy=Legacy(6, _hmd_before_1_6),
        ),
        Topic("sim", SimMessage, "latest", 0, True, description="simulated ground truth"),
        Topic("tracking", TrackingMessage, "latest", 1, description="NDI tool poses"),
        Topic("robot_state", RobotStateMessage, "latest", 2, description="iiwa state"),
        Topic("clicker", ClickerMessage, "reliable", 3, description="clicker events"),
        Topic(
            "execution",
            ExecutionMessage,
            "reliable",
            5,
            description="plan states, progress",
            legacy=Legacy(12, _execution_before_1_12),
        ),
        Topic("target", TargetMessage, "latest", 7, description="clicker ray hit and target"),
        Topic(
            "instrument_preview",
            InstrumentPreviewMessage,
            "latest",
            7,
            description="instrument pose for the target",
        ),
        Topic("planning", PlanningMessage, "reliable", 8, description="planning jobs"),
        Topic("calibration", CalibrationMessage, "reliable", 9, description="calibration runs"),
        Topic("avatar", AvatarMessage, "latest", 10, description="operator's collision shapes"),
        Topic("workflow", WorkflowMessage, "reliable", 11, description="procedure workflow steps"),
    )
}

TopicName = Literal[
    "status",
    "frames",
    "hmd",
    "sim",
    "tracking",
    "robot_state",
    "clicker",
    "execution",
    "target",
    "instrument_preview",
    "planning",
    "calibration",
    "avatar",
    "workflow",
]

__all__ = [
    "TOPICS",
    "AvatarMessage",
    "AvatarShape",
    "AvatarSkeleton",
    "CalibrationMessage",
    "ClickerMessage",
    "CorrectionMeasurement",
    "CorrectionReport",
    "ExecutionMessage",
    "FramesMessage",
    "HmdMessage",
    "InstrumentPreviewMessage",
    "PlanningMessage",
    "RobotStateMessage",
    "SimMessage",
    "StatusMessage",
    "TargetMessage",
    "Topic",
    "TopicName",
    "TrackingMessage",
    "Vec3",
    "WorkflowMessage",
]
