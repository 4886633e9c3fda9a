"""The operator's avatar: headset head pose + hand joints -> upper body -> collision shapes.

Pure numpy (no asyncio, sockets, pydantic or protocol); time is an argument. See README.md.
"""

from server.avatar.arm_ik import ArmIK, two_bone_ik
from server.avatar.body import H_REF, MARGIN, BodyDimensions
from server.avatar.errors import AvatarError, DegenerateInput, InvalidInput
from server.avatar.hand import HAND_JOINTS, HandJoints, bounding_capsule, hand_joints, hand_rows
from server.avatar.separation import (
    V_HUMAN,
    CapsuleSet,
    ProtectiveSeparation,
    Separation,
    minimum_separation,
    pairwise_distances,
    protective_separation_distance,
    segment_distance,
)
from server.avatar.shapes import (
    ArmStatus,
    Avatar,
    Shape,
    Skeleton,
    avatar_from_hmd,
    conservative_volume,
    transform,
    transform_shape,
)
from server.avatar.torso import UP_W, Torso, TorsoState, estimate_torso

__all__ = [
    "HAND_JOINTS",
    "H_REF",
    "MARGIN",
    "UP_W",
    "V_HUMAN",
    "ArmIK",
    "ArmStatus",
    "Avatar",
    "AvatarError",
    "BodyDimensions",
    "CapsuleSet",
    "DegenerateInput",
    "HandJoints",
    "InvalidInput",
    "ProtectiveSeparation",
    "Separation",
    "Shape",
    "Skeleton",
    "Torso",
    "TorsoState",
    "avatar_from_hmd",
    "bounding_capsule",
    "conservative_volume",
    "estimate_torso",
    "hand_joints",
    "hand_rows",
    "minimum_separation",
    "pairwise_distances",
    "protective_separation_distance",
    "segment_distance",
    "transform",
    "transform_shape",
    "two_bone_ik",
]
