"""Scripted operators: head pose plus both hands' 26 OpenXR joints, as ``hmd_pose`` messages.

Poses are in the headset's world ``W`` (right-handed, Y up, -Z forward: what a Unity app sends
after :mod:`clients.unity_stub.unity`'s conversion). The operator starts at the W origin facing
-Z, where the app started; the patient is in front, about 1 m ahead and 0.7 m below the eyes.

    for msg in scenario("reach-in", rate_hz=60, duration_s=10): await client.send(msg)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from clients.unity_stub.unity import Quat, Vec3, quat_axis_angle, quat_mul, rotate
from protocol.common import HAND_JOINTS, pack_hand

JOINTS = HAND_JOINTS  # the 26 OpenXR joint names, palm first
assert len(JOINTS) == 26

# Hand model in the wrist frame (OpenXR joint convention: +Z backward along the bone, i.e. the
# fingers point along -Z; +Y out of the back of the hand). Metres.
_FINGER_X = {"index": 0.022, "middle": 0.003, "ring": -0.015, "little": -0.030}
_FINGER_BONES = (0.0, 0.07, 0.045, 0.025, 0.022)  # wrist->metacarpal base, then bone lengths
_FINGER_SCALE = {"index": 0.95, "middle": 1.0, "ring": 0.95, "little": 0.8}
_RADIUS = {
    "metacarpal": 0.012,
    "proximal": 0.010,
    "intermediate": 0.009,
    "distal": 0.008,
    "tip": 0.007,
}

DEFAULT_PATIENT_IN_W: Vec3 = (0.0, -0.7, -1.0)


def hand_joints(wrist: Vec3, q: Quat, side: str, curl: float = 0.2) -> dict[str, dict[str, Any]]:
    """All 26 joints of one hand posed at ``wrist`` with orientation ``q`` (in W)."""
    mirror = -1.0 if side == "left" else 1.0
    local: dict[str, tuple[Vec3, Quat, float]] = {}
    ident: Quat = (0.0, 0.0, 0.0, 1.0)
    local["wrist"] = ((0.0, 0.0, 0.0), ident, 0.025)
    local["palm"] = ((0.0, 0.005, -0.045), ident, 0.03)
    for finger, x in _FINGER_X.items():
        pos = (mirror * x, 0.0, -0.005)
        rot = ident
        scale = _FINGER_SCALE[finger]
        bones = ("metacarpal", "proximal", "intermediate", "distal", "tip")
        for i, bone in enumerate(bones):
            if i > 0:
                step = rotate(rot, (0.0, 0.0, -_FINGER_BONES[i] * scale))
                pos = (pos[0] + step[0], pos[1] + step[1], pos[2] + step[2])
                if i >= 2:  # curl about the hand's x axis (fingers bend toward the palm, -Y)
                    rot = quat_mul(rot, quat_axis_angle((1.0, 0.0, 0.0), -curl))
            local[f"{finger}_{bone}"] = (pos, rot, _RADIUS[bone])
    thumb_rot = quat_axis_angle((0.0, 1.0, 0.0), mirror * 0.7)
    pos = (mirror * 0.02, -0.01, -0.01)
    for i, bone in enumerate(("metacarpal", "proximal", "distal", "tip")):
        if i > 0:
            step = rotate(thumb_rot, (0.0, 0.0, -(0.04, 0.035, 0.03)[i - 1]))
            pos = (pos[0] + step[0], pos[1] + step[1], pos[2] + step[2])
        local[f"thumb_{bone}"] = (pos, thumb_rot, 0.01 - 0.001 * i)
    out: dict[str, dict[str, Any]] = {}
    for name in JOINTS:
        p, r, radius = local[name]
        wp = rotate(q, p)
        out[name] = {
            "position": [wrist[0] + wp[0], wrist[1] + wp[1], wrist[2] + wp[2]],
            "orientation": list(quat_mul(q, r)),
            "radius": radius,
        }
    return out


@dataclass(frozen=True)
class OperatorPose:
    head: Vec3
    head_yaw: float  # radians about +Y (0 = facing -Z)
    head_pitch: float  # radians, negative = looking down
    left_wrist: Vec3
    right_wrist: Vec3
    curl: float = 0.2


def _lerp(a: Vec3, b: Vec3, s: float) -> Vec3:
    return (a[0] + (b[0] - a[0]) * s, a[1] + (b[1] - a[1]) * s, a[2] + (b[2] - a[2]) * s)


def _standing(t: float, patient: Vec3) -> OperatorPose:
    sway = 0.01 * math.sin(2 * math.pi * 0.25 * t)
    look = math.atan2(patient[1], -patient[2] if patient[2] else -1.0)
    return OperatorPose(
        head=(sway, 0.005 * math.sin(2 * math.pi * 0.5 * t), 0.0),
        head_yaw=0.05 * math.sin(2 * math.pi * 0.1 * t),
        head_pitch=max(-1.2, min(0.2, look)),
        left_wrist=(-0.22, -0.75, -0.05),
        right_wrist=(0.22, -0.75, -0.05),
    )


def _reach_in(t: float, patient: Vec3) -> OperatorPose:
    """Standing beside the patient; the right hand reaches in toward the patient and back (4 s)."""
    base = _standing(t, patient)
    s = 0.5 - 0.5 * math.cos(2 * math.pi * t / 4.0)  # 0 -> 1 -> 0
    target = (patient[0] + 0.05, patient[1] + 0.12, patient[2] + 0.15)
    return OperatorPose(
        head=base.head,
        head_yaw=base.head_yaw,
        head_pitch=base.head_pitch,
        left_wrist=_lerp(base.left_wrist, (-0.25, -0.45, -0.35), s * 0.5),
        right_wrist=_lerp(base.right_wrist, target, s),
        curl=0.2 + 0.6 * s,
    )


def _wave(t: float, patient: Vec3) -> OperatorPose:
    base = _standing(t, patient)
    a = math.sin(2 * math.pi * 1.5 * t)
    return OperatorPose(
        head=base.head,
        head_yaw=base.head_yaw,
        head_pitch=0.0,
        left_wrist=base.left_wrist,
        right_wrist=(0.3 + 0.12 * a, 0.05, -0.25),
    )


SCENARIOS: dict[str, Callable[[float, Vec3], OperatorPose]] = {
    "standing": _standing,
    "reach-in": _reach_in,
    "wave": _wave,
}


def _hand(joints: dict[str, dict[str, Any]], packed: bool) -> dict[str, Any]:
    if not packed:
        return {"joints": joints}
    rows = {
        n: (tuple(j["position"]), tuple(j["orientation"]), j["radius"]) for n, j in joints.items()
    }
    return {"packed": pack_hand(rows)}


def hmd_pose_message(pose: OperatorPose, stamp: float, packed: bool = False) -> dict[str, Any]:
    """One ``hmd_pose``; ``packed``: hands in the 1.6 packed form (what a headset should send)."""
    q_head = quat_mul(
        quat_axis_angle((0.0, 1.0, 0.0), pose.head_yaw),
        quat_axis_angle((1.0, 0.0, 0.0), pose.head_pitch),
    )
    # wrists: palms facing down and in, fingers forward (-Z)
    q_left = quat_axis_angle((0.0, 0.0, 1.0), -0.4)
    q_right = quat_axis_angle((0.0, 0.0, 1.0), 0.4)
    return {
        "type": "hmd_pose",
        "stamp": stamp,
        "head": {
            "position": list(pose.head),
            "orientation": list(q_head),
            "frame": "W",
            "stamp": stamp,
        },
        "left": _hand(hand_joints(pose.left_wrist, q_left, "left", pose.curl), packed),
        "right": _hand(hand_joints(pose.right_wrist, q_right, "right", pose.curl), packed),
    }


def scenario(
    name: str,
    rate_hz: float = 60.0,
    duration_s: float | None = None,
    t0: float = 0.0,
    patient_in_w: Vec3 = DEFAULT_PATIENT_IN_W,
    packed: bool = False,
) -> Iterator[dict[str, Any]]:
    """``hmd_pose`` messages at ``rate_hz``; stamps start at ``t0`` (seconds); ``packed`` hands
    (protocol 1.6) or the ``joints`` form."""
    try:
        fn = SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; one of {sorted(SCENARIOS)}") from None
    i = 0
    while duration_s is None or i / rate_hz <= duration_s:
        t = i / rate_hz
        yield hmd_pose_message(fn(t, patient_in_w), t0 + t, packed)
        i += 1
