"""Protocol v1 messages: a discriminated union on ``type``, one per direction.

Requests carry ``id`` (chosen by the client, echoed as ``reply_to``). Which requests need the
operator role or the control lease is decided where each is registered with the daemon's router
(``server/routing.py``); a viewer gets ``forbidden``, an operator without the lease ``lease_held``.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, TypeAdapter

from protocol.calibration import (
    CalibrationCancel,
    CalibrationFinish,
    CalibrationResult,
    CalibrationSample,
    CalibrationStart,
    CalibrationState,
    HmdMarker,
)
from protocol.common import Bool, Float, FrameName, Hand, Int, Pose, RequestId, Stamp, WireModel
from protocol.errors import ErrorCode
from protocol.execution import (
    ConfirmExecute,
    ExecutionStarted,
    MoveToJoints,
    PlanPreview,
    StopAck,
    StopMotion,
)
from protocol.navigation import (
    ClearTarget,
    GetMesh,
    MeshChunk,
    MeshInfo,
    SetTarget,
    SimClicker,
    SimClickerAck,
    TargetState,
)
from protocol.planning import (
    CancelPlan,
    EditWaypoint,
    PlanCancelled,
    PlanRequest,
    TrajectoryPreview,
    preview_before_1_13,
)
from protocol.topics import (
    AvatarMessage,
    CalibrationMessage,
    ClickerMessage,
    ExecutionMessage,
    FrameSample,
    FramesMessage,
    HmdMessage,
    InstrumentPreviewMessage,
    Legacy,
    PlanningMessage,
    RobotStateMessage,
    SimMessage,
    StatusMessage,
    TargetMessage,
    TopicName,
    TrackingMessage,
    WorkflowMessage,
)
from protocol.workflow import (
    GetWorkflow,
    WorkflowAbort,
    WorkflowAdvance,
    WorkflowBack,
    WorkflowStart,
    WorkflowState,
)


class Encoding(StrEnum):
    json = "json"
    msgpack = "msgpack"


class Role(StrEnum):
    operator = "operator"
    viewer = "viewer"


# -- handshake (always JSON) ---------------------------------------------------------------------
class Hello(WireModel):
    type: Literal["hello"] = "hello"
    version: str = Field(max_length=16, description="'MAJOR.MINOR' the client speaks")
    encodings: list[Encoding] = Field(
        min_length=1, max_length=4, description="in order of preference"
    )
    client: str = Field(min_length=1, max_length=128)
    role: Role = Role.viewer
    token: str | None = Field(default=None, max_length=256)


class Welcome(WireModel):
    type: Literal["welcome"] = "welcome"
    version: str
    encoding: Encoding
    session_id: str
    server_version: str
    server_name: str = "ramsd"
    role: Role
    lease: Bool = Field(description="whether this client holds the control lease")
    capabilities: list[str] = Field(default_factory=list)
    topics: list[str] = Field(default_factory=list)
    server_time: Float = Field(
        default=0.0, description="the daemon's clock (monotonic seconds) when it sent this"
    )
    unix_time: Float = Field(
        default=0.0,
        description="Unix time at the same instant: unix = stamp + (unix_time - server_time)",
    )


# -- client -> server ----------------------------------------------------------------------------
class FrameQuery(WireModel):
    target: FrameName
    source: FrameName


class Subscribe(WireModel):
    type: Literal["subscribe"] = "subscribe"
    id: RequestId
    topic: TopicName
    rate_hz: Float | None = Field(default=None, gt=0.0, le=1000.0, description="max rate")
    frames: list[FrameQuery] | None = Field(
        default=None, max_length=64, description="for the frames topic: transforms to stream"
    )


class Unsubscribe(WireModel):
    type: Literal["unsubscribe"] = "unsubscribe"
    id: RequestId
    topic: TopicName


class Ping(WireModel):
    type: Literal["ping"] = "ping"
    id: RequestId


class TakeLease(WireModel):
    type: Literal["take_lease"] = "take_lease"
    id: RequestId
    force: Bool = Field(default=False, description="take it from the holder (logged)")


class ReleaseLease(WireModel):
    type: Literal["release_lease"] = "release_lease"
    id: RequestId


class GetFrame(WireModel):
    type: Literal["get_frame"] = "get_frame"
    id: RequestId
    target: FrameName
    source: FrameName


class HmdPose(WireModel):
    """The headset's head pose and hands, in the virtual world frame ``W`` (right-handed)."""

    type: Literal["hmd_pose"] = "hmd_pose"
    stamp: Stamp
    head: Pose
    left: Hand | None = None
    right: Hand | None = None


class TimeReply(WireModel):
    """The answer to a ``time_probe``: the client's clock when it read the probe (1.4)."""

    type: Literal["time_reply"] = "time_reply"
    probe: Int = Field(ge=0, description="the probe's number")
    client_time: Float = Field(description="seconds on the client's clock (the one of its stamps)")


class Bye(WireModel):
    type: Literal["bye"] = "bye"
    reason: str = Field(default="", max_length=512)


# -- server -> client ----------------------------------------------------------------------------
class Error(WireModel):
    type: Literal["error"] = "error"
    code: ErrorCode
    message: str
    reply_to: RequestId | None = None
    supported: list[str] | None = None
    ref: str | None = Field(
        default=None, description="correlation id of an internal error, also in the daemon log"
    )


class Pong(WireModel):
    type: Literal["pong"] = "pong"
    reply_to: RequestId
    server_time: Float


class Subscribed(WireModel):
    type: Literal["subscribed"] = "subscribed"
    reply_to: RequestId
    topic: TopicName


class Unsubscribed(WireModel):
    type: Literal["unsubscribed"] = "unsubscribed"
    reply_to: RequestId
    topic: TopicName


class LeaseState(WireModel):
    """Reply to lease requests, and pushed unprompted when this client loses the lease."""

    type: Literal["lease"] = "lease"
    reply_to: RequestId | None = None
    held: Bool
    holder: str | None = None
    generation: Int = Field(
        default=0, ge=0, description="increments on every grant; a confirm is bound to it"
    )


class FrameReply(WireModel):
    type: Literal["frame"] = "frame"
    reply_to: RequestId
    transform: FrameSample


class TimeProbe(WireModel):
    """Sent by the server every few seconds (1.4); answer at once with a ``time_reply``.

    The daemon maps the client's stamps (``hmd_pose.stamp``) onto its own clock with the offset
    it estimates from these round trips (NTP-style, the fastest round trips count).
    """

    type: Literal["time_probe"] = "time_probe"
    probe: Int = Field(ge=0)
    server_time: Float


class Alert(WireModel):
    type: Literal["alert"] = "alert"
    level: Literal["info", "warning", "error"]
    code: str
    message: str
    stamp: Stamp = 0.0


ClientMessage = Annotated[
    Hello
    | Subscribe
    | Unsubscribe
    | Ping
    | TakeLease
    | ReleaseLease
    | GetFrame
    | HmdPose
    | TimeReply
    | MoveToJoints
    | ConfirmExecute
    | StopMotion
    | SetTarget
    | ClearTarget
    | GetMesh
    | SimClicker
    | PlanRequest
    | EditWaypoint
    | CancelPlan
    | CalibrationStart
    | CalibrationSample
    | CalibrationFinish
    | CalibrationCancel
    | HmdMarker
    | WorkflowStart
    | WorkflowAdvance
    | WorkflowBack
    | WorkflowAbort
    | GetWorkflow
    | Bye,
    Field(discriminator="type"),
]
ServerMessage = Annotated[
    Welcome
    | Error
    | Pong
    | Subscribed
    | Unsubscribed
    | LeaseState
    | FrameReply
    | Alert
    | TimeProbe
    | PlanPreview
    | ExecutionStarted
    | StopAck
    | TargetState
    | MeshInfo
    | MeshChunk
    | SimClickerAck
    | TrajectoryPreview
    | PlanCancelled
    | CalibrationState
    | CalibrationResult
    | WorkflowState
    | Bye
    | StatusMessage
    | FramesMessage
    | HmdMessage
    | SimMessage
    | TrackingMessage
    | RobotStateMessage
    | ClickerMessage
    | ExecutionMessage
    | TargetMessage
    | InstrumentPreviewMessage
    | PlanningMessage
    | CalibrationMessage
    | AvatarMessage
    | WorkflowMessage,
    Field(discriminator="type"),
]

MESSAGE_LEGACY: dict[str, Legacy[Any]] = {
    "trajectory_preview": Legacy(13, preview_before_1_13),
}
"""Messages to one client (replies, unsolicited previews) whose shape changed in a minor: a
session speaking an older minor gets the shape it knows. Topics keep theirs in ``TOPICS``."""


def shaped_for(msg: BaseModel, minor: int) -> BaseModel:
    """``msg`` as a peer speaking protocol 1.``minor`` knows it."""
    legacy = MESSAGE_LEGACY.get(str(getattr(msg, "type", "")))
    if legacy is None or minor >= legacy.minor:
        return msg
    converted: BaseModel = legacy.convert(msg)
    return converted


CLIENT_ADAPTER: TypeAdapter[ClientMessage] = TypeAdapter(ClientMessage)
SERVER_ADAPTER: TypeAdapter[ServerMessage] = TypeAdapter(ServerMessage)
