"""The avatar as shapes: invalid input, a known skeleton, containment, frames, the conservative
volume."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from protocol.common import HAND_JOINTS as WIRE_HAND_JOINTS
from server import transforms as tf
from server.avatar import (
    HAND_JOINTS,
    BodyDimensions,
    InvalidInput,
    Shape,
    avatar_from_hmd,
    bounding_capsule,
    conservative_volume,
    transform,
    transform_shape,
)
from server.avatar.torso import signed_angle

DIMS = BodyDimensions.for_height(1.75)
UP = np.array([0.0, 1.0, 0.0])
ID_Q = (0.0, 0.0, 0.0, 1.0)


def forward_of(yaw: float) -> np.ndarray:
    return np.array([-math.sin(yaw), 0.0, -math.cos(yaw)])  # W: Y up, -Z forward


def head(yaw: float, pitch: float = 0.0, roll: float = 0.0, p=(0.0, 1.65, 0.0)) -> np.ndarray:
    R = Rotation.from_euler("YXZ", [yaw, pitch, roll]).as_matrix()
    return tf.from_rotation_translation(R, p)


def point_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points (..., 3) to segment a-b: an independent clamped projection."""
    ab = b - a
    L2 = float(ab @ ab)
    t = np.zeros(p.shape[:-1]) if L2 == 0 else np.clip((p - a) @ ab / L2, 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def inside(points: np.ndarray, s: Shape, radii: np.ndarray | float = 0.0, tol=1e-12) -> bool:
    return bool((point_segment(np.atleast_2d(points), s.a, s.b) + radii <= s.radius + tol).all())


def shape_inside(s: Shape, c: Shape) -> bool:
    """Capsule s inside capsule c: the distance to a segment is convex along a segment, so the
    end points of s's straight part decide."""
    return inside(np.stack([s.a, s.b]), c, s.radius, tol=1e-9)


def synthetic_hand(rng: np.random.Generator, wrist: np.ndarray, along: np.ndarray, up: np.ndarray):
    """26 OpenXR joints of an open hand (0.18 m wrist -> middle tip) along ``along``, fingers
    bent by up to 20 degrees, random unit orientations and 6-20 mm radii."""
    f = along / np.linalg.norm(along)
    side = np.cross(f, up)
    side /= np.linalg.norm(side)
    n = np.cross(side, f)
    joints = {"wrist": wrist, "palm": wrist + 0.07 * f}
    lateral = {"index": -0.025, "middle": 0.0, "ring": 0.02, "little": 0.038}
    for finger, lat in lateral.items():
        scale = 1.0 if finger == "middle" else 0.92
        bend = rng.uniform(0.0, math.radians(20.0))
        for j, d in zip(
            ("metacarpal", "proximal", "intermediate", "distal", "tip"),
            (0.02, 0.095, 0.135, 0.16, 0.18),
            strict=True,
        ):
            axial = d * scale
            curl = max(axial - 0.095, 0.0) * math.sin(bend)
            joints[f"{finger}_{j}"] = wrist + axial * f + lat * side - curl * n
    for j, (d, lat) in zip(
        ("metacarpal", "proximal", "distal", "tip"),
        ((0.03, -0.02), (0.06, -0.045), (0.09, -0.06), (0.115, -0.07)),
        strict=True,
    ):
        joints[f"thumb_{j}"] = wrist + d * f + lat * side
    out = {}
    for name, p in joints.items():
        q = rng.normal(size=4)
        out[name] = (p, tuple(q / np.linalg.norm(q)), float(rng.uniform(0.006, 0.02)))
    return out


# ---- invalid input -------------------------------------------------------------------------


def test_joint_names_are_the_wire_contracts() -> None:
    assert HAND_JOINTS == WIRE_HAND_JOINTS
    assert len(HAND_JOINTS) == 26 and HAND_JOINTS[:2] == ("palm", "wrist")


def test_invalid_hands_and_poses_are_refused() -> None:
    T = head(0.0)
    w = np.array([0.2, 1.2, -0.35])
    good = {"wrist": (w, ID_Q, 0.02)}
    with pytest.raises(InvalidInput, match="not OpenXR joint names"):
        avatar_from_hmd(T, {"Wrist": (w, ID_Q, 0.02)}, None, DIMS)
    with pytest.raises(InvalidInput, match=r"left.wrist.position: expected shape \(3,\)"):
        avatar_from_hmd(T, {"wrist": (w[:2], ID_Q, 0.02)}, None, DIMS)
    with pytest.raises(InvalidInput, match=r"right\.wrist\.position: 1 values are NaN"):
        avatar_from_hmd(T, good, {"wrist": ([0.0, np.nan, 0.0], ID_Q, 0.02)}, DIMS)
    with pytest.raises(InvalidInput, match=r"quaternion norm 1\.1") as e:
        avatar_from_hmd(T, {"wrist": (w, (0.0, 0.0, 0.0, 1.1), 0.02)}, None, DIMS)
    assert e.value.figures["norm"] == pytest.approx(1.1)
    with pytest.raises(InvalidInput, match=r"orientation: expected shape \(4,\)"):
        avatar_from_hmd(T, {"wrist": (w, (0.0, 0.0, 1.0), 0.02)}, None, DIMS)
    with pytest.raises(InvalidInput, match="radius"):
        avatar_from_hmd(T, {"wrist": (w, ID_Q, -0.001)}, None, DIMS)
    with pytest.raises(InvalidInput, match=r"above 0\.2"):
        avatar_from_hmd(T, {"wrist": (w, ID_Q, 0.5)}, None, DIMS)
    with pytest.raises(InvalidInput, match=r"\(position, quaternion, radius\)"):
        avatar_from_hmd(T, {"wrist": (w, ID_Q)}, None, DIMS)  # type: ignore[dict-item]
    with pytest.raises(InvalidInput, match="expected a mapping"):
        avatar_from_hmd(T, [(w, ID_Q, 0.02)], None, DIMS)  # type: ignore[arg-type]
    with pytest.raises(InvalidInput, match="not an array of numbers"):
        avatar_from_hmd(T, {"wrist": (["a", "b", "c"], ID_Q, 0.02)}, None, DIMS)
    with pytest.raises(InvalidInput, match="T_W_head"):
        avatar_from_hmd(np.eye(3), good, None, DIMS)
    prev = avatar_from_hmd(T, good, None, DIMS, frame="W")
    with pytest.raises(InvalidInput, match="frame 'W', not 'robot_base'"):
        avatar_from_hmd(T, good, None, DIMS, prev, 0.016, frame="robot_base")
    with pytest.raises(InvalidInput, match="drift"):
        conservative_volume(T, DIMS, drift=-1.0)
    with pytest.raises(InvalidInput, match="T_target_source"):
        transform(prev, np.diag([1.0, 1.0, -1.0, 1.0]), "robot_base")  # a reflection
    with pytest.raises(InvalidInput, match=r"\(K, 3\) and \(K,\)"):
        bounding_capsule(np.zeros((3, 3)), np.zeros(2))


# ---- synthetic ground truth ------------------------------------------------------------------


def known_operator(rng: np.random.Generator):
    """A head pose and two wrists within reach of the shoulders the recipe puts under that head
    for a chest facing ``yaw_c`` (the wrists symmetric about that forward direction)."""
    yaw_h = rng.uniform(-math.pi, math.pi)
    yaw_c = yaw_h + rng.uniform(-1.0, 1.0)
    T = head(yaw_h, rng.uniform(-0.7, 0.3), rng.uniform(-0.2, 0.2))
    neck = T[:3, 3] + T[:3, :3] @ np.array([0.0, -DIMS.neck_down, DIMS.neck_back])
    ref = neck - DIMS.shoulder_drop * UP
    f = forward_of(yaw_c)
    right = np.cross(f, UP)
    spread, reach, drop = rng.uniform(0.1, 0.3), rng.uniform(0.2, 0.4), rng.uniform(0.0, 0.3)
    wl = ref + reach * f - spread * right - drop * UP
    wr = ref + reach * f + spread * right - drop * UP
    return T, yaw_c, wl, wr


def test_a_known_operator_gives_bone_lengths_the_hint_side_and_the_chest_yaw() -> None:
    rng = np.random.default_rng(1420)
    for _ in range(100):
        T, yaw_c, wl, wr = known_operator(rng)
        left = synthetic_hand(rng, wl, wl - (T[:3, 3] - 0.3 * UP), UP)
        right = synthetic_hand(rng, wr, wr - (T[:3, 3] - 0.3 * UP), UP)
        av = avatar_from_hmd(T, left, right, DIMS)
        sk = av.skeleton
        assert av.chest_yaw_source == "hands"
        np.testing.assert_allclose(av.torso.forward, forward_of(yaw_c), atol=1e-12)
        R_chest = np.column_stack([np.cross(av.torso.forward, UP), UP, -av.torso.forward])
        for side, wrist, pole in (("left", wl, (-0.3, -1, 0.5)), ("right", wr, (0.3, -1, 0.5))):
            S, E, W = (getattr(sk, f"{side}_{j}") for j in ("shoulder", "elbow", "wrist"))
            status = getattr(av, side)
            assert status.tracked and status.reachable and status.joints == 26
            np.testing.assert_array_equal(W, wrist)
            np.testing.assert_allclose(np.linalg.norm(E - S), DIMS.upper_arm, atol=1e-9)
            np.testing.assert_allclose(np.linalg.norm(W - E), DIMS.forearm, atol=1e-9)
            u = (W - S) / np.linalg.norm(W - S)
            p = R_chest @ np.asarray(pole, dtype=float)
            assert (E - S) @ (p - (p @ u) * u) > 0.0  # the elbow on the hint's side
            assert av.shape(f"{side}_upper_arm").source == "ik"
        assert set(av.measured) == {"head", "left_hand", "right_hand"}


def test_the_shapes_contain_the_skeleton_and_the_hand_joints() -> None:
    rng = np.random.default_rng(1421)
    for _ in range(100):
        T, _, wl, wr = known_operator(rng)
        left = synthetic_hand(rng, wl, rng.normal(size=3), UP)
        right = synthetic_hand(rng, wr, rng.normal(size=3), UP) if rng.random() < 0.7 else None
        av = avatar_from_hmd(T, left, right, DIMS)
        for name, p in av.skeleton.points().items():
            assert any(inside(p, s) for s in av.shapes), name
        # every bone runs inside its capsule (both ends inside: capsules are convex)
        sk = av.skeleton
        for side in ("left", "right"):
            ua, fa = av.shape(f"{side}_upper_arm"), av.shape(f"{side}_forearm")
            S, E, W = (getattr(sk, f"{side}_{j}") for j in ("shoulder", "elbow", "wrist"))
            assert inside(np.stack([S, E]), ua) and inside(np.stack([E, W]), fa)
        assert inside(np.stack([sk.hip, sk.shoulder_centre]), av.shape("torso"))
        for s in av.shapes:
            assert s.radius > DIMS.margin
        # every joint sphere inside the hand capsule, with the margin to spare
        for joints, name in ((left, "left_hand"), (right, "right_hand")):
            if joints is None:
                continue
            pos = np.array([row[0] for row in joints.values()])
            rad = np.array([row[2] for row in joints.values()])
            assert inside(pos, av.shape(name), rad + DIMS.margin)


def test_the_hand_capsule_is_tight_at_the_fingertips() -> None:
    """On-axis spheres: the caps end exactly at the outermost spheres (no radius past them)."""
    p = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.18, 0.0, 0.0]])
    a, b, r = bounding_capsule(p, np.array([0.02, 0.01, 0.008]))
    assert r == pytest.approx(0.02)
    ends = sorted([a[0], b[0]])
    assert ends[0] - r == pytest.approx(-0.02, abs=1e-12)
    assert ends[1] + r == pytest.approx(0.188, abs=1e-12)


def test_an_untracked_hand_leaves_its_arm_hanging() -> None:
    T = head(0.4)
    av = avatar_from_hmd(T, None, {"palm": ([0.1, 1.2, -0.3], ID_Q, 0.02)}, DIMS)
    sk = av.skeleton
    assert not av.left.tracked and av.left.joints == 0
    np.testing.assert_allclose(sk.left_elbow, sk.left_shoulder - DIMS.upper_arm * UP, atol=1e-12)
    np.testing.assert_allclose(sk.left_wrist, sk.left_shoulder - DIMS.arm_length * UP, atol=1e-12)
    assert av.shape("left_forearm").source == "estimated"
    hand = av.shape("left_hand")
    assert hand.source == "estimated"
    np.testing.assert_allclose(
        hand.b[1] - hand.radius + DIMS.margin, sk.left_wrist[1] - DIMS.hand, atol=1e-12
    )  # the fingertip
    # the palm alone stands in for the wrist; without a fingertip the hand is estimated
    assert av.right.tracked and av.right.joints == 1
    assert av.shape("right_hand").source == "estimated"
    assert av.chest_yaw_source == "head"


def test_a_wrist_out_of_reach_straightens_the_arm_and_the_forearm_still_reaches_it() -> None:
    T = head(0.0)
    far = np.array([0.3, 1.45, -1.2])
    av = avatar_from_hmd(T, None, {"wrist": (far, ID_Q, 0.02)}, DIMS)
    assert not av.right.reachable and av.right.miss > 0.2
    sk = av.skeleton
    d = (far - sk.right_shoulder) / np.linalg.norm(far - sk.right_shoulder)
    np.testing.assert_allclose(sk.right_elbow, sk.right_shoulder + DIMS.upper_arm * d, atol=1e-12)
    np.testing.assert_allclose(av.shape("right_forearm").b, far, atol=1e-12)


def test_the_filter_state_carries_over_between_samples() -> None:
    rng = np.random.default_rng(1422)
    T, _, wl, wr = known_operator(rng)
    j = {"wrist": (wl, ID_Q, 0.02)}, {"wrist": (wr, ID_Q, 0.02)}
    first = avatar_from_hmd(T, None, None, DIMS)  # head yaw
    later = avatar_from_hmd(T, *j, DIMS, first, dt=0.05)
    target = avatar_from_hmd(T, *j, DIMS)
    a0 = signed_angle(first.torso.forward, target.torso.forward, UP)
    a1 = signed_angle(later.torso.forward, target.torso.forward, UP)
    assert abs(a1) == pytest.approx(abs(a0) * math.exp(-0.05 / 0.15), abs=1e-9)


# ---- frames ---------------------------------------------------------------------------------


def random_pose(rng: np.random.Generator) -> np.ndarray:
    return tf.from_rotation_translation(
        Rotation.random(random_state=rng).as_matrix(), rng.uniform(-2, 2, 3)
    )


def test_transform_equals_computing_in_the_target_frame() -> None:
    """transform(avatar in W, T_B_W) == the avatar computed from the data expressed in B with
    B's up axis R_B_W y: the pipeline is frame-equivariant, and transform maps every part."""
    rng = np.random.default_rng(1423)
    for _ in range(20):
        T_B_W = random_pose(rng)
        R, t = T_B_W[:3, :3], T_B_W[:3, 3]
        T, _, wl, wr = known_operator(rng)
        left = synthetic_hand(rng, wl, rng.normal(size=3), UP)
        right = {"wrist": (wr, ID_Q, 0.02)}

        rot = Rotation.from_matrix(R)

        def moved(hand, rot=rot, R=R, t=t):
            return {
                k: (R @ p + t, tuple((rot * Rotation.from_quat(q)).as_quat()), r)
                for k, (p, q, r) in hand.items()
            }

        first_w = avatar_from_hmd(T, None, right, DIMS)
        a_w = avatar_from_hmd(T, left, right, DIMS, first_w, 0.03)
        first_b = avatar_from_hmd(T_B_W @ T, None, moved(right), DIMS, up=R @ UP, frame="B")
        a_b = avatar_from_hmd(
            T_B_W @ T, moved(left), moved(right), DIMS, first_b, 0.03, up=R @ UP, frame="B"
        )
        mapped = transform(a_w, T_B_W, "B")
        assert mapped.frame == "B"
        for s_m, s_b in zip(mapped.shapes, a_b.shapes, strict=True):
            assert (s_m.name, s_m.kind, s_m.source) == (s_b.name, s_b.kind, s_b.source)
            np.testing.assert_allclose(s_m.a, s_b.a, atol=1e-9)
            np.testing.assert_allclose(s_m.b, s_b.b, atol=1e-9)
            assert s_m.radius == pytest.approx(s_b.radius, abs=1e-12)
        for k, p in mapped.skeleton.points().items():
            np.testing.assert_allclose(p, getattr(a_b.skeleton, k), atol=1e-9, err_msg=k)
        np.testing.assert_allclose(mapped.torso.forward, a_b.torso.forward, atol=1e-9)
        back = transform_shape(mapped.shapes[0], tf.invert(T_B_W))
        np.testing.assert_allclose(back.a, a_w.shapes[0].a, atol=1e-12)


# ---- the conservative volume ------------------------------------------------------------------


@pytest.mark.parametrize("height", [1.5, 1.75, 2.0])
def test_the_conservative_volume_contains_every_reach_from_the_last_head(height: float) -> None:
    """Any head orientation at that position, any chest yaw the hands give, wrists anywhere
    within the arms' reach (uniform in the ball around the shoulders at the head's yaw, kept
    when the chest's yaw those hands give leaves them within reach), hands tracked with joints,
    with a wrist only, or not at all."""
    dims = BodyDimensions.for_height(height)
    rng = np.random.default_rng(1424)
    p = np.array([0.3, 1.6, -0.2])
    checked = 0
    while checked < 150:
        T = head(rng.uniform(-math.pi, math.pi), rng.uniform(-1.5, 1.0), rng.uniform(-0.5, 0.5), p)
        vol = conservative_volume(T, dims)
        guess = avatar_from_hmd(T, None, None, dims).skeleton  # shoulders at the head's yaw
        d = rng.normal(size=(2, 3))
        d *= (dims.arm_length * rng.uniform(0.0, 1.0, (2, 1)) ** (1 / 3)) / np.linalg.norm(
            d, axis=1, keepdims=True
        )
        wrists = np.stack([guess.left_shoulder, guess.right_shoulder]) + d
        hands = []
        for w in wrists:
            kind = rng.integers(3)
            d = rng.normal(size=3)
            hands.append(
                None
                if kind == 0
                else synthetic_hand(rng, w, d, UP)
                if kind == 1
                else {"wrist": (w, ID_Q, 0.02)}
            )
        av = avatar_from_hmd(T, hands[0], hands[1], dims)
        if not (av.left.reachable and av.right.reachable):
            continue
        checked += 1
        for s in av.shapes:
            assert shape_inside(s, vol), (s.name, height)
    # and it is not absurdly large: a T-pose's fingertips come within 5 cm of its surface
    T = head(0.0, p=p)
    right = np.array([1.0, 0.0, 0.0])
    tpose = avatar_from_hmd(T, None, None, dims)
    reach = [
        tpose.skeleton.left_shoulder - dims.arm_length * right,
        tpose.skeleton.right_shoulder + dims.arm_length * right,
    ]
    tpose = avatar_from_hmd(
        T, {"wrist": (reach[0], ID_Q, 0.02)}, {"wrist": (reach[1], ID_Q, 0.02)}, dims
    )
    assert tpose.left.reachable and tpose.right.reachable
    hand = tpose.shape("right_hand")
    assert shape_inside(hand, vol)
    slack = vol.radius - (point_segment(hand.b[None], vol.a, vol.b)[0] + hand.radius)
    assert 0.0 <= slack < 0.05


def test_the_conservative_volume_spans_floor_to_above_the_head() -> None:
    T = head(0.3, p=(0.0, 1.62, 0.0))
    vol = conservative_volume(T, DIMS, drift=0.2)
    assert vol.kind == "capsule"
    assert vol.a[1] <= 1.62 - DIMS.height  # at or below the floor of a standing operator
    assert vol.b[1] >= 1.62 + DIMS.reach - DIMS.shoulder_drop
    base = conservative_volume(T, DIMS)
    assert vol.radius == pytest.approx(base.radius + 0.2)
    assert base.radius >= DIMS.arm_span / 2 + DIMS.margin


# ---- the packed-row form of a hand ------------------------------------------------------------


def test_hand_rows_match_the_mapping_form_and_are_validated() -> None:
    from protocol.common import pack_hand, unpack_hand
    from server.avatar import hand_joints, hand_rows

    rng = np.random.default_rng(1425)
    joints = synthetic_hand(rng, np.array([0.2, 1.2, -0.35]), np.array([0.0, -0.2, -1.0]), UP)
    del joints["ring_tip"]  # one joint not tracked
    # through the wire's own packing (float32), as the service would receive it
    wire = unpack_hand(pack_hand({k: (tuple(p), q, r) for k, (p, q, r) in joints.items()}))
    rows = np.full((26, 8), np.nan)
    for i, name in enumerate(HAND_JOINTS):
        if name in wire:
            p, q, r = wire[name]
            rows[i] = [*p, *q, r]
    a, b = hand_rows(rows, "left"), hand_joints(wire, "left")
    assert a is not None and b is not None
    assert a.names == b.names and "ring_tip" not in a.names
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.radii, b.radii)
    T = head(0.0)
    from_rows = avatar_from_hmd(T, a, None, DIMS)
    from_map = avatar_from_hmd(T, wire, None, DIMS)
    for s, t in zip(from_rows.shapes, from_map.shapes, strict=True):
        np.testing.assert_array_equal(s.a, t.a)
        np.testing.assert_array_equal(s.b, t.b)
    assert hand_rows(np.full((26, 8), np.nan), "left") is None
    with pytest.raises(InvalidInput, match=r"\(26, 8\)"):
        hand_rows(rows[:25], "left")
    bad = rows.copy()
    bad[3, 7] = np.nan  # thumb_proximal: position finite, radius NaN
    with pytest.raises(InvalidInput, match=r"left\.thumb_proximal: a row must be all finite"):
        hand_rows(bad, "left")
    bad = rows.copy()
    bad[1, 3:7] = (0.0, 0.0, 0.0, 2.0)
    with pytest.raises(InvalidInput, match=r"left\.wrist\.orientation: quaternion norm 2"):
        hand_rows(bad, "left")
    bad = rows.copy()
    bad[0, 7] = 0.3
    with pytest.raises(InvalidInput, match=r"left\.palm\.radius 0\.3 m is above"):
        hand_rows(bad, "left")


def test_a_wrist_on_the_shoulder_folds_the_arm() -> None:
    T = head(0.0)
    S = avatar_from_hmd(T, None, None, DIMS).skeleton.right_shoulder
    av = avatar_from_hmd(T, None, {"wrist": (S, ID_Q, 0.02)}, DIMS)
    assert av.right.tracked and not av.right.reachable
    np.testing.assert_allclose(av.skeleton.right_elbow, S - DIMS.upper_arm * UP, atol=1e-12)
    np.testing.assert_array_equal(av.shape("right_forearm").b, S)


def test_the_conservative_volume_is_frame_equivariant_and_errors_pickle() -> None:
    import pickle

    rng = np.random.default_rng(1426)
    T_B_W = random_pose(rng)
    T = head(0.4, -0.2, 0.1)
    in_w = transform_shape(conservative_volume(T, DIMS, drift=0.1), T_B_W)
    in_b = conservative_volume(T_B_W @ T, DIMS, up=T_B_W[:3, :3] @ UP, drift=0.1)
    np.testing.assert_allclose(in_w.a, in_b.a, atol=1e-12)
    np.testing.assert_allclose(in_w.b, in_b.b, atol=1e-12)
    assert in_w.radius == in_b.radius
    # typed errors keep their figures across a process boundary (worker pools pickle them)
    with pytest.raises(InvalidInput) as e:
        avatar_from_hmd(T, {"wrist": ([0.0, 1.0, 0.0], (0.0, 0.0, 0.0, 1.5), 0.02)}, None, DIMS)
    back = pickle.loads(pickle.dumps(e.value))
    assert type(back) is InvalidInput and str(back) == str(e.value)
    assert back.figures == e.value.figures and back.figures["norm"] == pytest.approx(1.5)
