"""The operator's avatar as collision shapes, from the headset's head pose and hand joints.

``avatar_from_hmd`` runs the pipeline: torso from the head and wrists (``torso.py``), two-bone IK
per arm toward the tracked wrist (``arm_ik.py``), then one sphere and seven capsules:

| shape | straight part / centre | radius (+ margin) |
| --- | --- | --- |
| head (sphere) | head_back behind the eyes, in the head frame | head_radius |
| torso | hip centre -> shoulder centre | torso_radius (hip breadth / 2) |
| *_upper_arm | shoulder joint -> elbow | upper_arm_radius |
| *_forearm | elbow -> the measured wrist (the IK wrist when not tracked) | forearm_radius |
| *_hand | see below | see below |

A hand with a tracked fingertip is the capsule bounding its joint spheres (``hand.py``);
otherwise it runs from the wrist along the forearm, radius hand_radius, ending a radius short of
the fingertip (hand length from the wrist).
An untracked hand leaves its arm hanging straight down from the shoulder (``source`` "estimated").
A wrist beyond the arm's reach straightens the arm toward it; the forearm capsule still ends at
the measured wrist, so the shapes never leave a gap along a tracked arm.

Frames: every input and output is in the frame of ``T_W_head`` (the headset world ``W`` by
default), gravity-aligned with ``up`` its unit up axis (+Y in ``W``). ``transform`` re-expresses
an avatar in another frame (e.g. ``robot_base``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from server.avatar import _checks as chk
from server.avatar import _vec
from server.avatar._checks import F64
from server.avatar.arm_ik import solve as solve_arms
from server.avatar.body import BodyDimensions
from server.avatar.errors import InvalidInput
from server.avatar.hand import HandJoints, JointRow, bound_spheres, hand_joints
from server.avatar.torso import UP_W, YAW_TAU, Torso, TorsoState, torso_of

Source = Literal["measured", "ik", "estimated"]
Joints = Mapping[str, JointRow] | HandJoints

# elbow poles in the chest frame (x right, y up, z back): down, slightly out and back
_POLE_RIGHT = np.array([0.3, -1.0, 0.5])
_POLE_LEFT = np.array([-0.3, -1.0, 0.5])
_POLE_FALLBACK = np.array([0.0, 0.0, 1.0])  # back: used where the pole is along the arm


@dataclass(frozen=True)
class Shape:
    """A sphere (``a`` == ``b``, the centre) or a capsule (straight part ``a`` -> ``b``), metres,
    in the avatar's frame. ``radius`` includes the margin."""

    name: str
    kind: Literal["sphere", "capsule"]
    a: F64
    b: F64
    radius: float
    source: Source

    @classmethod
    def sphere(cls, name: str, centre: F64, radius: float, source: Source) -> Shape:
        c = np.asarray(centre, dtype=np.float64).copy()
        return cls(name, "sphere", c, c.copy(), float(radius), source)

    @classmethod
    def capsule(cls, name: str, a: F64, b: F64, radius: float, source: Source) -> Shape:
        pa = np.asarray(a, dtype=np.float64).copy()
        pb = np.asarray(b, dtype=np.float64).copy()
        return cls(name, "capsule", pa, pb, float(radius), source)

    @property
    def centre(self) -> F64:
        return 0.5 * (self.a + self.b)

    @property
    def length(self) -> float:
        return _vec.norm(self.b - self.a)


@dataclass(frozen=True)
class Skeleton:
    """The estimated joint centres (3,) each, in the avatar's frame."""

    head: F64
    neck: F64
    shoulder_centre: F64
    hip: F64
    left_shoulder: F64
    left_elbow: F64
    left_wrist: F64
    right_shoulder: F64
    right_elbow: F64
    right_wrist: F64

    def points(self) -> dict[str, F64]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class ArmStatus:
    tracked: bool  # the wrist (or palm) was measured
    joints: int  # how many hand joints were tracked
    reachable: bool  # the IK reached the measured wrist (True when not tracked)
    miss: float  # m between the measured wrist and the IK wrist


@dataclass(frozen=True)
class Avatar:
    frame: str
    shapes: tuple[Shape, ...]
    skeleton: Skeleton
    torso: TorsoState  # the filter state for the next update
    chest_yaw_source: Literal["hands", "head"]
    left: ArmStatus
    right: ArmStatus

    def shape(self, name: str) -> Shape:
        for s in self.shapes:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def measured(self) -> tuple[str, ...]:
        """Names of the shapes taken from measurements (the rest is estimated or IK)."""
        return tuple(s.name for s in self.shapes if s.source == "measured")


def avatar_from_hmd(
    T_W_head: ArrayLike,
    left_joints: Joints | None,
    right_joints: Joints | None,
    dims: BodyDimensions,
    previous: Avatar | None = None,
    dt: float = 0.0,
    *,
    up: ArrayLike = UP_W,
    frame: str = "W",
    tau: float = YAW_TAU,
) -> Avatar:
    """The avatar for one headset sample.

    ``T_W_head``: the head pose (OpenXR VIEW: +Y up, -Z forward); ``*_joints``: name -> (position,
    quaternion [x, y, z, w], radius) of the tracked OpenXR joints (or a ``HandJoints`` from
    ``hand_rows``), None when the hand is not tracked; ``previous``: the last avatar (its chest
    yaw is filtered), ``dt`` s since it."""
    T = chk.pose(T_W_head, "T_W_head")
    left = hand_joints(left_joints, "left")
    right = hand_joints(right_joints, "right")
    state = None
    if previous is not None:
        if previous.frame != frame:
            raise InvalidInput(f"previous avatar is in frame {previous.frame!r}, not {frame!r}")
        state = previous.torso
    wl = None if left is None else left.wrist
    wr = None if right is None else right.wrist
    prev = None if state is None else chk.finite(state.forward, "previous.torso.forward", (3,))
    torso = torso_of(
        T,
        wl,
        wr,
        dims,
        prev,
        chk.non_negative(dt, "dt"),
        chk.unit(up, "up"),
        chk.positive(tau, "tau"),
    )
    u = torso.state.up
    m = dims.margin

    shapes = [
        Shape.sphere(
            "head",
            T[:3, 3] + T[:3, :3] @ np.array([0.0, 0.0, dims.head_back]),
            dims.head_radius + m,
            "measured",
        ),
        Shape.capsule(
            "torso", torso.hip, torso.shoulder_centre, dims.torso_radius + m, "estimated"
        ),
    ]
    sides = (
        ("left", left, torso.left_shoulder, _POLE_LEFT),
        ("right", right, torso.right_shoulder, _POLE_RIGHT),
    )
    solved = _solve_arms(sides, torso, dims)
    arms = {}
    for (side, hand, S, _), (E, W, reachable, miss) in zip(sides, solved, strict=True):
        arm_shapes, status = _arm_shapes(side, hand, S, E, W, reachable, miss, u, dims)
        shapes.extend(arm_shapes)
        arms[side] = (E, W, status)

    skeleton = Skeleton(
        head=T[:3, 3].copy(),
        neck=torso.neck,
        shoulder_centre=torso.shoulder_centre,
        hip=torso.hip,
        left_shoulder=torso.left_shoulder,
        left_elbow=arms["left"][0],
        left_wrist=arms["left"][1],
        right_shoulder=torso.right_shoulder,
        right_elbow=arms["right"][0],
        right_wrist=arms["right"][1],
    )
    return Avatar(
        frame=frame,
        shapes=tuple(shapes),
        skeleton=skeleton,
        torso=torso.state,
        chest_yaw_source=torso.yaw_source,
        left=arms["left"][2],
        right=arms["right"][2],
    )


_Side = tuple[str, HandJoints | None, F64, F64]


def _solve_arms(
    sides: tuple[_Side, _Side], torso: Torso, dims: BodyDimensions
) -> list[tuple[F64, F64, bool, float]]:
    """(elbow, wrist, reachable, miss) per side: the tracked arms in one batched IK call; an
    untracked arm hangs straight down; a wrist on the shoulder joint folds the arm downward."""
    u = torso.state.up
    out: list[tuple[F64, F64, bool, float]] = []
    batch: list[tuple[int, F64, F64, F64]] = []  # (side, shoulder, wrist, pole)
    for k, (_, hand, S, pole) in enumerate(sides):
        wrist = None if hand is None else hand.wrist
        if wrist is None:
            out.append((S - dims.upper_arm * u, S - dims.arm_length * u, True, 0.0))
        elif _vec.norm(wrist - S) < 1e-6:
            out.append((S - dims.upper_arm * u, wrist.copy(), False, _vec.norm(wrist - S)))
        else:
            out.append((S, S, True, 0.0))  # placeholder, solved below
            batch.append((k, S, wrist, torso.R_chest @ pole))
    if batch:
        ik = solve_arms(
            np.stack([b[1] for b in batch]),
            np.stack([b[2] for b in batch]),
            dims.upper_arm,
            dims.forearm,
            np.stack([b[3] for b in batch]),
            torso.R_chest @ _POLE_FALLBACK,
        )
        for row, (k, *_) in enumerate(batch):
            out[k] = (ik.elbow[row], ik.wrist[row], bool(ik.reachable[row]), float(ik.miss[row]))
    return out


def _arm_shapes(
    side: str,
    hand: HandJoints | None,
    S: F64,
    E: F64,
    W: F64,
    reachable: bool,
    miss: float,
    u: F64,
    dims: BodyDimensions,
) -> tuple[list[Shape], ArmStatus]:
    m = dims.margin
    wrist = None if hand is None else hand.wrist
    joints = 0 if hand is None else len(hand.names)
    if wrist is None:
        status = ArmStatus(False, joints, True, 0.0)
        src: Source = "estimated"
        forearm_end = W
    else:
        status = ArmStatus(True, joints, reachable, miss)
        src = "ik"
        forearm_end = wrist  # the measured wrist: no gap when it is out of reach
    shapes = [
        Shape.capsule(f"{side}_upper_arm", S, E, dims.upper_arm_radius + m, src),
        Shape.capsule(f"{side}_forearm", E, forearm_end, dims.forearm_radius + m, src),
    ]
    if hand is not None and any(n.endswith("_tip") for n in hand.names):
        a, b, r = bound_spheres(hand.positions, hand.radii)
        if _vec.norm(b - forearm_end) < _vec.norm(a - forearm_end):
            a, b = b, a  # a at the wrist's end, b toward the fingers
        shapes.append(Shape.capsule(f"{side}_hand", a, b, r + m, "measured"))
    else:
        d = forearm_end - E
        n = _vec.norm(d)
        d = -u if n < 1e-9 else d / n
        tip = forearm_end + max(dims.hand - dims.hand_radius, 0.0) * d
        shapes.append(
            Shape.capsule(f"{side}_hand", forearm_end, tip, dims.hand_radius + m, "estimated")
        )
    return shapes, status


def conservative_volume(
    T_W_head_last: ArrayLike,
    dims: BodyDimensions,
    *,
    up: ArrayLike = UP_W,
    drift: float = 0.0,
) -> Shape:
    """The volume that replaces the avatar when the headset's data is too old: a vertical capsule
    around the last head position, from a body height below it (the floor, for a standing
    operator) to a reach above it, with radius

        R = |neck offset| + |(shoulder_width / 2, shoulder_back)| + reach + margin + drift,

    i.e. half the arm span measured from the head's vertical axis (the shoulders' offsets from the
    head added) plus the margin. It contains every shape ``avatar_from_hmd`` can produce for a
    body of ``dims`` whose head is at that position, in any head orientation and arm pose within
    reach; ``drift`` (m, e.g. the operator's speed times the data's age) widens it for walking."""
    T = chk.pose(T_W_head_last, "T_W_head_last")
    u = chk.unit(up, "up")
    drift = chk.non_negative(drift, "drift")
    neck = float(np.hypot(dims.neck_down, dims.neck_back))
    shoulder = float(np.hypot(0.5 * dims.shoulder_width, dims.shoulder_back))
    p = T[:3, 3]
    # every arm point lies below the top end: shoulders are at most neck - shoulder_drop high
    rise = dims.reach + dims.margin + max(0.0, neck - dims.shoulder_drop)
    radius = neck + shoulder + dims.reach + dims.margin + drift
    return Shape.capsule("conservative", p - dims.height * u, p + rise * u, radius, "estimated")


def transform_shape(shape: Shape, T_target_source: ArrayLike) -> Shape:
    T = chk.pose(T_target_source, "T_target_source")
    return _moved(shape, T)


def _moved(s: Shape, T: F64) -> Shape:
    R, t = T[:3, :3], T[:3, 3]
    return Shape(s.name, s.kind, R @ s.a + t, R @ s.b + t, s.radius, s.source)


def transform(avatar: Avatar, T_target_source: ArrayLike, frame: str) -> Avatar:
    """``avatar`` expressed in ``frame``: ``T_target_source`` maps the avatar's frame to it."""
    T = chk.pose(T_target_source, "T_target_source")
    R, t = T[:3, :3], T[:3, 3]
    n = len(avatar.shapes)
    names = list(avatar.skeleton.__dataclass_fields__)
    sk = avatar.skeleton
    # every point in one product: shape ends, skeleton points; then the two filter vectors
    pts = np.stack(
        [*(s.a for s in avatar.shapes), *(s.b for s in avatar.shapes)]
        + [getattr(sk, k) for k in names]
    )
    moved = pts @ R.T + t
    vec = np.stack([avatar.torso.forward, avatar.torso.up]) @ R.T
    return Avatar(
        frame=frame,
        shapes=tuple(
            Shape(s.name, s.kind, moved[i], moved[n + i], s.radius, s.source)
            for i, s in enumerate(avatar.shapes)
        ),
        skeleton=Skeleton(**{k: moved[2 * n + j] for j, k in enumerate(names)}),
        torso=TorsoState(forward=vec[0], up=vec[1]),
        chest_yaw_source=avatar.chest_yaw_source,
        left=avatar.left,
        right=avatar.right,
    )
