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

import itertools
import math
from typing import Literal

from pydantic import Field, model_validator

from protocol.common import (
    QUAT_NORMALISE_TOL,
    Float,
    Int,
    Name,
    Pose,
    Quaternion,
    RequestId,
    Vec3,
    WireModel,
)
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


Pose7 = tuple[Float, Float, Float, Float, Float, Float, Float]
"""A pose as seven numbers: position x, y, z (metres), then the unit quaternion x, y, z, w."""

LINKS = 9
"""Poses per sample of a ghost robot: link_0 .. link_7 and the flange."""


class PreviewMotion(WireModel):
    """The motion sampled in time, one list per quantity (1.13): sample ``i`` is ``t[i]``,
    ``q[i]``, ``tcp[i]`` and ``links[i]``. The same numbers as the 1.8 ``samples`` in a fraction
    of the objects, so a headset (and the daemon) decode a preview several times faster."""

    t: list[Float] = Field(min_length=2, description="seconds from the start, increasing")
    q: list[Joints7] = Field(description="joint positions, radians")
    tcp: list[Pose7] = Field(description="the instrument's TCP, [x, y, z, qx, qy, qz, qw]")
    links: list[list[Pose7]] = Field(
        description="per sample: link_0 .. link_7 and the flange (a ghost robot), as tcp"
    )

    @model_validator(mode="after")
    def _consistent(self) -> PreviewMotion:
        n = len(self.t)
        if not (len(self.q) == len(self.tcp) == len(self.links) == n):
            raise ValueError(
                f"t, q, tcp and links must have one entry per sample: {n}, {len(self.q)}, "
                f"{len(self.tcp)}, {len(self.links)}"
            )
        if self.t[0] < 0.0 or any(b <= a for a, b in itertools.pairwise(self.t)):
            raise ValueError("t must start at 0 or later and increase")
        for i, row in enumerate(self.links):
            if len(row) != LINKS:
                raise ValueError(f"links[{i}] has {len(row)} poses, not {LINKS}")
        for pose in (*self.tcp, *(p for row in self.links for p in row)):
            n2 = pose[3] * pose[3] + pose[4] * pose[4] + pose[5] * pose[5] + pose[6] * pose[6]
            if abs(math.sqrt(n2) - 1.0) > QUAT_NORMALISE_TOL:
                raise ValueError(f"a pose's quaternion has norm {math.sqrt(n2):.6g}, not 1")
        return self

    def sample(self, i: int) -> PreviewSample:
        """Sample ``i`` in the 1.8 form."""
        return PreviewSample.model_construct(
            t=self.t[i],
            q=self.q[i],
            tcp=_pose_array(self.tcp[i]),
            links=[_pose_array(p) for p in self.links[i]],
        )


def _pose_array(p: Pose7) -> PoseArray:
    return PoseArray.model_construct(p=(p[0], p[1], p[2]), q=(p[3], p[4], p[5], p[6]))


class PreviewSample(WireModel):
    """One instant of the motion (the form before 1.13, see :class:`PreviewMotion`)."""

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
    motion: PreviewMotion | None = Field(
        default=None, description="1.13: the motion in time, first and last exact"
    )
    samples: list[PreviewSample] | None = Field(
        default=None,
        description="before 1.13: the same motion, one object per sample (exactly one of the two)",
    )
    waypoints: list[EditableWaypoint] = Field(description="the transfer's editable waypoints")
    clearances: list[ObstacleClearance] = Field(default_factory=list)
    replanned_segments: list[Int] = Field(
        default_factory=list, description="after an edit: segments k (k -> k+1) planned anew"
    )
    supersedes: str | None = Field(default=None, description="the plan this edit replaces")
    operator_shapes: Int = Field(default=0, ge=0, description="operator shapes planned around")
    times: PlanTimes = Field(default_factory=PlanTimes)

    @model_validator(mode="after")
    def _one_form(self) -> TrajectoryPreview:
        if (self.motion is None) == (self.samples is None):
            raise ValueError("a preview has exactly one of 'motion' (1.13) and 'samples'")
        return self


def preview_before_1_13(msg: TrajectoryPreview) -> TrajectoryPreview:
    """A client older than 1.13 knows only ``samples``, one object per instant."""
    m = msg.motion
    if m is None:
        return msg
    return msg.model_copy(
        update={"motion": None, "samples": [m.sample(i) for i in range(len(m.t))]}
    )


class PlanCancelled(WireModel):
    type: Literal["plan_cancelled"] = "plan_cancelled"
    reply_to: RequestId | None = None
    cancelled: RequestId | None = Field(
        default=None, description="the request whose planning was cancelled, if one was running"
    )
