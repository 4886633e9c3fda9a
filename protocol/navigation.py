"""Protocol 1.7: navigation. The clicker's ray on the anatomy, the target, the instrument preview,
and meshes for the headset to draw.

Everything is in metres. Points and normals are in the anatomy's image frame ``MRI`` unless a
field says ``_w`` (the headset's virtual world ``W``, right-handed, present only while the
overlay chain ``W <- MRI`` is available; otherwise the message says why not).

- ``target`` topic (latest): the clicker's hover hit (or an explicit no-hit with the reason) and
  the selected target, at the tracking rate.
- ``instrument_preview`` topic (latest): the instrument's TCP pose for the target, in ``MRI`` and
  in ``robot_base`` (when that frame path exists, else the reason).
- ``set_target`` (operator): by name (a named MNI target, or a landmark of the anatomy) or by MRI
  coordinates (snapped to the surface); ``clear_target`` (operator). Both answer ``target_state``.
- ``get_mesh`` (any client): answered by ``mesh_info`` (layout, sizes, checksum), then the bytes
  in ``mesh_chunk`` messages on the bulk lane: chunks leave only when no pose or reliable message
  is waiting, so a large mesh never delays pose streams. ``data`` is msgpack ``bin`` with the
  msgpack encoding and base64url text (RFC 4648 section 5, padded) with JSON.
- ``sim_clicker`` (operator, simulated mode only): aim the simulated clicker's probe at an MRI
  point and let it play a gesture script (press, stick), for tests and demos.
"""

from __future__ import annotations

from typing import Literal

from pydantic import ConfigDict, Field

from protocol.common import (
    Bool,
    Float,
    FrameName,
    Int,
    Name,
    Pose,
    RequestId,
    Stamp,
    Vec3,
    WireModel,
)
from protocol.topics import TopicSample

NAVIGATION_MINOR = 7

MeshName = Name
"""``head``, ``cortex``, ``femur`` (built-in), ``anatomy`` (the loaded one, built-in or the
user's), ``instrument`` (the coil or the drill, in ``tool_tcp``)."""

MESH_LAYOUT = "vertices:float32[N,3] normals:float32[N,3] faces:uint32[M,3] little-endian"


# -- requests ------------------------------------------------------------------------------------
class SetTarget(WireModel):
    """Set the target by ``name``, by ``mri`` coordinates, or by accepting the pending
    ``proposal`` (exactly one of them)."""

    type: Literal["set_target"] = "set_target"
    id: RequestId
    name: Name | None = Field(
        default=None,
        description="a named target (e.g. M1_hand_left, MNI152 2009a) or a landmark of the "
        "anatomy (e.g. greater_trochanter); snapped to the surface",
    )
    mri: Vec3 | None = Field(
        default=None, description="a point in MRI, metres; snapped to the closest surface point"
    )
    proposal: Bool = Field(
        default=False,
        description="accept the target proposed from outside (3D Slicer) shown on the target "
        "topic; only the lease holder may",
    )


class ClearTarget(WireModel):
    type: Literal["clear_target"] = "clear_target"
    id: RequestId


class GetMesh(WireModel):
    type: Literal["get_mesh"] = "get_mesh"
    id: RequestId
    mesh: MeshName = Field(description="head, cortex, femur, anatomy or instrument")


class SimClicker(WireModel):
    """Simulated mode: put the simulated clicker at ``pose``, or point it at ``aim`` (at most one
    of them), then play ``script``."""

    type: Literal["sim_clicker"] = "sim_clicker"
    id: RequestId
    aim: Vec3 | None = Field(
        default=None, description="MRI point (metres) the probe's ray should pass through"
    )
    pose: Pose | None = Field(
        default=None, description="the clicker marker's pose itself (frame must be 'N')"
    )
    standoff_m: Float = Field(
        default=0.05, gt=0.0, le=0.5, description="probe tip to the aimed point, metres"
    )
    script: str = Field(
        default="",
        max_length=512,
        description="clicker gestures after pointing, e.g. 'press:0.15,idle:0.3,stick:0.5:0:0.8'",
    )


# -- replies -------------------------------------------------------------------------------------
class SurfaceSpot(WireModel):
    point: Vec3 = Field(description="MRI, metres")
    normal: Vec3 = Field(description="unit outward surface normal, MRI")
    triangle: Int = Field(ge=0, description="index of the face in the mesh's faces")
    point_w: Vec3 | None = Field(default=None, description="W, metres, when W <- MRI is known")
    normal_w: Vec3 | None = None


TargetSource = Literal["ray", "nudge", "named", "landmark", "mri"]


class TargetInfo(WireModel):
    spot: SurfaceSpot
    surface: str = Field(description="the mesh the target lies on (e.g. head, cortex)")
    source: TargetSource
    name: str | None = None
    requested: Vec3 | None = Field(default=None, description="asked-for point before snapping")
    snap_distance_m: Float = Field(default=0.0, ge=0.0)


class TargetState(WireModel):
    """Reply to ``set_target`` and ``clear_target``: the target now (null: none)."""

    type: Literal["target_state"] = "target_state"
    reply_to: RequestId | None = None
    target: TargetInfo | None = None


class MeshInfo(WireModel):
    """Reply to ``get_mesh``; ``chunks`` ``mesh_chunk`` messages with this ``transfer`` follow."""

    type: Literal["mesh_info"] = "mesh_info"
    reply_to: RequestId | None = None
    transfer: Int = Field(ge=0, description="identifies the chunks of this reply")
    mesh: str = Field(description="the name asked for")
    source: str = Field(description="what it is: a built-in name or the user's file")
    frame: FrameName = Field(description="vertices and normals are in this frame")
    units: Literal["m"] = "m"
    vertex_count: Int = Field(ge=0)
    face_count: Int = Field(ge=0)
    layout: str = Field(default=MESH_LAYOUT, description="the blob: three arrays back to back")
    total_bytes: Int = Field(ge=0)
    chunk_bytes: Int = Field(ge=1)
    chunks: Int = Field(ge=0)
    sha256: str = Field(description="hex digest of the whole blob")
    winding: Literal["ccw_outside"] = Field(
        default="ccw_outside", description="faces counter-clockwise seen from outside (RH)"
    )


class MeshChunk(WireModel):
    """``data`` is bytes ``offset .. offset + len(data)`` of the transfer's blob."""

    model_config = ConfigDict(ser_json_bytes="base64", val_json_bytes="base64")
    type: Literal["mesh_chunk"] = "mesh_chunk"
    transfer: Int = Field(ge=0)
    index: Int = Field(ge=0)
    count: Int = Field(ge=1)
    offset: Int = Field(ge=0)
    data: bytes = Field(description="msgpack: bin; JSON: base64url text, padded")


class SimClickerAck(WireModel):
    type: Literal["sim_clicker_ack"] = "sim_clicker_ack"
    reply_to: RequestId | None = None
    clicker: Pose = Field(description="the simulated clicker marker's true pose, frame N")
    true_hit: Vec3 | None = Field(
        default=None, description="where the true probe ray meets the true surface, MRI"
    )
    script: str = ""


# -- topics --------------------------------------------------------------------------------------
class HoverHit(WireModel):
    hit: Bool
    reason: str = Field(default="", description="why nothing is hit (ray misses, not tracked...)")
    distance_m: Float | None = Field(default=None, ge=0.0, description="probe tip to the hit")
    spot: SurfaceSpot | None = None


class TargetProposal(WireModel):
    """A target proposed from outside the headset (3D Slicer), waiting for the lease holder."""

    point: Vec3 = Field(description="MRI, metres, as proposed (snapped when accepted)")
    source: str = Field(description="who proposed it, e.g. 'slicer:Fiducial'")
    stamp: Stamp = Field(description="when it was proposed, daemon clock")


class TargetMessage(TopicSample):
    type: Literal["target"] = "target"
    anatomy: str = Field(description="the surface the clicker's ray is cast against")
    hover: HoverHit
    target: TargetInfo | None = None
    w_available: Bool = Field(default=False, description="W <- MRI is known: the _w fields exist")
    w_reason: str = Field(default="", description="why W <- MRI is not available")
    registration: str = Field(
        default="", description="source of the O_head <- MRI edge ('simulated_truth' when seeded)"
    )
    proposal: TargetProposal | None = Field(
        default=None, description="a proposed target waiting for set_target with proposal"
    )


class InstrumentPreviewMessage(TopicSample):
    type: Literal["instrument_preview"] = "instrument_preview"
    procedure: Literal["tms", "femoroplasty"]
    instrument: str
    available: Bool = Field(description="a target is set and the pose could be computed")
    reason: str = ""
    tool_mri: Pose | None = Field(default=None, description="the TCP for the target, frame MRI")
    tool_base: Pose | None = Field(
        default=None, description="robot_base <- tool_tcp for the target, frame robot_base"
    )
    base_reason: str = Field(default="", description="why tool_base is missing")
    entry: Vec3 | None = Field(default=None, description="scalp or bone entry point, MRI")
    depth_m: Float | None = Field(default=None, description="entry to target (or injection)")
    offset_m: Float | None = Field(default=None, description="TCP to entry along the axis")


__all__ = [
    "NAVIGATION_MINOR",
    "ClearTarget",
    "GetMesh",
    "HoverHit",
    "InstrumentPreviewMessage",
    "MeshChunk",
    "MeshInfo",
    "SetTarget",
    "SimClicker",
    "SimClickerAck",
    "SurfaceSpot",
    "TargetInfo",
    "TargetMessage",
    "TargetProposal",
    "TargetState",
]
