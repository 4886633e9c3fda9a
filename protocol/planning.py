"""Protocol 1.8: instrument placement planning (plan_request -> trajectory_preview -> edit).

``plan_request`` (lease holder) asks for a collision-free motion that places the instrument at a
TCP pose (``pose``, in any frame the daemon can relate to ``robot_base``) or at the navigation
target (``target: "navigation"``). The daemon plans in a worker process and answers with a
``trajectory_preview``: the plan id to confirm with ``confirm_execute`` (1.5), the motion sampled
in time (joints, TCP, every link's pose for a ghost robot), the editable waypoints, the smallest
clearance to each obstacle and where it occurs, and the split between the transfer to the
pre-placement pose and the straight approach along the tool axis.

``edit_waypoint`` (lease holder) moves one transfer waypoint of the latest preview to a joint
configuration or a TCP pose and answers with a new ``trajectory_preview`` (a new plan id; the old
one is superseded). ``cancel_plan`` (lease holder) stops the planning job that is running; a newer
``plan_request`` or ``edit_waypoint`` cancels it as well. A failed or cancelled request gets an
``error`` (``refused`` with the reason, ``unavailable`` when the robot or the scene is missing).
The ``planning`` topic reports each job's state for every client.

Poses in ``robot_base`` unless a ``frame`` says otherwise; metres, radians, seconds.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from protocol.common import Float, Int, Name, Pose, Quaternion, RequestId, Vec3, WireModel
from protocol.topics import Joints7

PLAN_ID = r"^[0-9a-f]+$"


class PlanRequest(WireModel):
    """Plan the instrument to ``pose`` (its TCP: z along the tool axis, into the anatomy) or to
    the navigation target. Exactly one of the two."""

    type: Literal["plan_request"] = "plan_request"
    id: RequestId
    pose: Pose | None = Field(
        default=None, description="TCP pose; any frame that resolves to robot_base"
    )
    target: Literal["navigation"] | None = Field(
        default=None, description="'navigation': the current target (MRI <- instrument_target)"
    )
    speed_factor: Float | None = Field(
        default=None, gt=0.0, le=1.0, description="fraction of the robot's limits; default 0.2"
    )


class EditWaypoint(WireModel):
    """Move transfer waypoint ``index`` of plan ``plan_id`` to ``joints`` or to the TCP ``pose``
    (exactly one). Index 0 is the start and cannot move; the last is the pre-placement pose."""

    type: Literal["edit_waypoint"] = "edit_waypoint"
    id: RequestId
    plan_id: str = Field(min_length=1, max_length=64, pattern=PLAN_ID)
    index: Int = Field(ge=1, le=1000)
    joints: Joints7 | None = Field(default=None, description="radians, joints 1..7")
    pose: Pose | None = Field(default=None, description="TCP pose of that waypoint")


class CancelPlan(WireModel):
    """Cancel the planning job that is running (if any)."""

    type: Literal["cancel_plan"] = "cancel_plan"
    id: RequestId


class PoseArray(WireModel):
    """A pose in the preview's frame, compact: position and quaternion [x, y, z, w]."""

    p: Vec3 = Field(description="metres")
    q: Quaternion


class PreviewSample(WireModel):
    t: Float = Field(ge=0.0, description="seconds from the start of the motion")
    q: Joints7 = Field(description="joint positions, radians")
    tcp: PoseArray = Field(description="the instrument's TCP")
    links: list[PoseArray] = Field(
        max_length=9, description="link_0 .. link_7 and the flange (a ghost robot)"
    )


class EditableWaypoint(WireModel):
    index: Int = Field(ge=0, description="edit_waypoint index (0 = start, fixed)")
    t: Float = Field(ge=0.0, description="when the motion passes it, seconds")
    q: Joints7
    tcp: PoseArray


class ObstacleClearance(WireModel):
    """The smallest distance between the robot (arm or instrument) and one obstacle over the
    whole motion: ``operator`` (all the operator's shapes), ``anatomy``, ``table``, boxes."""

    obstacle: Name
    distance_m: Float = Field(description="negative when penetrating (contact at the goal)")
    t: Float = Field(ge=0.0, description="when it occurs, seconds")
    robot_part: str = Field(max_length=64, description="the link or instrument part")
    point_robot: Vec3
    point_obstacle: Vec3


class PlanTimes(WireModel):
    ik_ms: Float = 0.0
    plan_ms: Float = 0.0
    approach_ms: Float = 0.0
    timing_ms: Float = 0.0
    check_ms: Float = 0.0
    total_ms: Float = Field(default=0.0, description="the whole job in the worker")


class TrajectoryPreview(WireModel):
    """A planned placement, for the headset to draw; confirm it with ``confirm_execute``."""

    type: Literal["trajectory_preview"] = "trajectory_preview"
    reply_to: RequestId | None = None
    plan_id: str
    kind: Literal["placement"] = "placement"
    lease_generation: Int = Field(ge=0, description="confirm under this lease generation")
    frame: Name = "robot_base"
    procedure: Literal["tms", "femoroplasty"]
    planner: str = Field(description="the planner that found the transfer ('direct' if straight)")
    duration_s: Float = Field(ge=0.0)
    speed_factor: Float
    start: Joints7
    goal: Joints7
    target: PoseArray = Field(description="the final TCP pose")
    pre_placement: PoseArray = Field(description="the TCP pose the approach starts from")
    approach_offset_m: Float = Field(ge=0.0)
    approach_start_s: Float = Field(
        ge=0.0, description="the transfer ends (at rest) and the straight approach starts"
    )
    samples: list[PreviewSample] = Field(description="the motion in time, first and last exact")
    waypoints: list[EditableWaypoint] = Field(description="the transfer's editable waypoints")
    clearances: list[ObstacleClearance] = Field(default_factory=list)
    replanned_segments: list[Int] = Field(
        default_factory=list, description="after an edit: segments k (k -> k+1) planned anew"
    )
    supersedes: str | None = Field(default=None, description="the plan this edit replaces")
    operator_shapes: Int = Field(default=0, ge=0, description="operator shapes planned around")
    times: PlanTimes = Field(default_factory=PlanTimes)


class PlanCancelled(WireModel):
    type: Literal["plan_cancelled"] = "plan_cancelled"
    reply_to: RequestId | None = None
    cancelled: RequestId | None = Field(
        default=None, description="the request whose planning was cancelled, if one was running"
    )
