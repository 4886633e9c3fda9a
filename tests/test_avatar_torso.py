"""Torso from the head pose and the wrists: invalid input, chest yaw ground truth, the filter."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from server import transforms as tf
from server.avatar import BodyDimensions, InvalidInput, TorsoState, estimate_torso
from server.avatar.torso import MAX_YAW_OFFSET, YAW_TAU, head_forward, signed_angle

DIMS = BodyDimensions.for_height(1.75)
UP = np.array([0.0, 1.0, 0.0])


def forward_of(yaw: float) -> np.ndarray:
    """W is Y up, -Z forward: yaw about +Y turns the forward (0, 0, -1)."""
    return np.array([-math.sin(yaw), 0.0, -math.cos(yaw)])


def head(yaw: float, pitch: float = 0.0, roll: float = 0.0, p=(0.0, 1.65, 0.0)) -> np.ndarray:
    R = Rotation.from_euler("YXZ", [yaw, pitch, roll]).as_matrix()
    return tf.from_rotation_translation(R, p)


def wrists_facing(T_head: np.ndarray, chest_yaw: float, spread: float, reach: float):
    """Two wrists symmetric about the chest's forward through the point below the neck at
    shoulder height: their unit directions sum to the chest's forward exactly."""
    neck = T_head[:3, 3] + T_head[:3, :3] @ np.array([0.0, -DIMS.neck_down, DIMS.neck_back])
    ref = neck - DIMS.shoulder_drop * UP
    f = forward_of(chest_yaw)
    right = np.cross(f, UP)
    drop = -0.25 * UP
    return ref + reach * f - spread * right + drop, ref + reach * f + spread * right + drop


# ---- invalid input -------------------------------------------------------------------------


def test_invalid_input_is_refused() -> None:
    T = head(0.3)
    with pytest.raises(InvalidInput, match="NaN"):
        estimate_torso(np.full((4, 4), np.nan), None, None, DIMS)
    with pytest.raises(InvalidInput, match=r"\(4, 4\)"):
        estimate_torso(T[:3], None, None, DIMS)
    bad = T.copy()
    bad[:3, :3] *= 1.05
    with pytest.raises(InvalidInput, match="orthonormal"):
        estimate_torso(bad, None, None, DIMS)
    with pytest.raises(InvalidInput, match="left_wrist"):
        estimate_torso(T, [0.0, np.nan, 0.0], [0.0, 1.0, 0.0], DIMS)
    with pytest.raises(InvalidInput, match="right_wrist"):
        estimate_torso(T, [0.0, 1.0, 0.0], [0.0, 1.0], DIMS)
    with pytest.raises(InvalidInput, match="dt"):
        estimate_torso(T, None, None, DIMS, dt=-0.01)
    with pytest.raises(InvalidInput, match="dt"):
        estimate_torso(T, None, None, DIMS, dt=float("nan"))
    with pytest.raises(InvalidInput, match="tau"):
        estimate_torso(T, None, None, DIMS, tau=0.0)
    with pytest.raises(InvalidInput, match="up"):
        estimate_torso(T, None, None, DIMS, up=(0.0, 0.0, 0.0))


def test_body_dimensions_are_validated() -> None:
    with pytest.raises(InvalidInput, match="height"):
        BodyDimensions.for_height(float("nan"))
    with pytest.raises(InvalidInput, match="human height"):
        BodyDimensions.for_height(3.5)
    with pytest.raises(InvalidInput, match="margin"):
        BodyDimensions.for_height(1.7, margin=-0.01)
    with pytest.raises(InvalidInput, match="wrist span"):
        DIMS.with_wrist_span(0.4)


def test_body_dimensions_follow_the_segment_ratios() -> None:
    for h in (1.55, 1.75, 1.95):
        d = BodyDimensions.for_height(h, margin=0.03)
        assert d.margin == 0.03
        np.testing.assert_allclose(
            [d.upper_arm, d.forearm, d.hand, d.shoulder_breadth, d.hip_width],
            np.array([0.186, 0.146, 0.108, 0.259, 0.191]) * h,
            atol=1e-12,
        )
        assert d.shoulder_width < d.shoulder_breadth
    # the spec's figures at 1.75 m: 0.326 / 0.256 / 0.189 / 0.45 m; mid-arm radius 5.4 cm
    np.testing.assert_allclose(
        [DIMS.upper_arm, DIMS.forearm, DIMS.hand], [0.326, 0.256, 0.189], atol=1e-3
    )
    np.testing.assert_allclose(DIMS.shoulder_breadth, 0.45, atol=5e-3)
    np.testing.assert_allclose(DIMS.upper_arm_radius, 0.054, atol=5e-4)
    # a T-pose wrist span replaces the arms, keeping the upper : fore ratio
    d = DIMS.with_wrist_span(1.40)
    np.testing.assert_allclose(d.shoulder_width + 2 * d.arm_length, 1.40, atol=1e-12)
    np.testing.assert_allclose(d.upper_arm / d.forearm, 0.186 / 0.146, atol=1e-12)


# ---- synthetic ground truth ------------------------------------------------------------------


@pytest.mark.parametrize("pitch_deg", [-90.0, -60.0, -20.0, 0.0, 35.0, 80.0, 90.0])
def test_head_yaw_is_defined_at_any_pitch(pitch_deg: float) -> None:
    for yaw in np.linspace(-math.pi, math.pi, 13):
        T = head(float(yaw), math.radians(pitch_deg))
        np.testing.assert_allclose(head_forward(T[:3, :3], UP), forward_of(float(yaw)), atol=1e-12)


def test_without_hands_the_chest_follows_the_head() -> None:
    T = head(0.7, pitch=-0.3)
    t = estimate_torso(T, None, None, DIMS)
    assert t.yaw_source == "head"
    np.testing.assert_allclose(t.forward, forward_of(0.7), atol=1e-12)
    np.testing.assert_allclose(
        np.linalg.norm(t.right_shoulder - t.left_shoulder), DIMS.shoulder_width, atol=1e-12
    )
    # the recipe's offsets: neck in the head frame, shoulder centre in the chest frame
    neck = T[:3, 3] + T[:3, :3] @ [0.0, -DIMS.neck_down, DIMS.neck_back]
    np.testing.assert_allclose(t.neck, neck, atol=1e-12)
    centre = neck - DIMS.shoulder_drop * UP - DIMS.shoulder_back * forward_of(0.7)
    np.testing.assert_allclose(t.shoulder_centre, centre, atol=1e-12)
    np.testing.assert_allclose(t.hip, centre - DIMS.torso_length * UP, atol=1e-12)
    # left is on the chest's left: (left - right) . right axis < 0
    assert (t.left_shoulder - t.right_shoulder) @ np.cross(t.forward, UP) < 0


def test_chest_yaw_follows_the_hands() -> None:
    """Chest yaw within +-75 degrees of the head's; wrists symmetric about the chest's forward
    with 5 mm noise per axis; the error bound is the first-order effect of the noise on the
    sum of the two unit vectors, doubled."""
    rng = np.random.default_rng(1410)
    sigma = 0.005
    for _ in range(300):
        yaw_h = rng.uniform(-math.pi, math.pi)
        yaw_c = yaw_h + rng.uniform(-1.3, 1.3)
        T = head(yaw_h, rng.uniform(-0.6, 0.4), rng.uniform(-0.2, 0.2))
        wl, wr = wrists_facing(T, yaw_c, rng.uniform(0.05, 0.4), rng.uniform(0.2, 0.5))
        exact = estimate_torso(T, wl, wr, DIMS)
        assert exact.yaw_source == "hands" and not exact.clamped
        np.testing.assert_allclose(exact.forward, forward_of(yaw_c), atol=1e-12)
        nl, nr = rng.normal(0.0, sigma, 3), rng.normal(0.0, sigma, 3)
        noisy = estimate_torso(T, wl + nl, wr + nr, DIMS)
        ref = exact.neck - DIMS.shoulder_drop * UP
        hl, hr = wl - ref, wr - ref
        s = hl / np.linalg.norm(hl) + hr / np.linalg.norm(hr)
        s_h = np.linalg.norm(s - (s @ UP) * UP)
        bound = (
            2.0
            * (np.linalg.norm(nl) / np.linalg.norm(hl) + np.linalg.norm(nr) / np.linalg.norm(hr))
            / s_h
        )
        err = abs(signed_angle(forward_of(yaw_c), noisy.forward, UP))
        assert err <= bound, (err, bound)


def test_chest_yaw_is_clamped_around_the_head_and_hands_behind_are_mirrored() -> None:
    T = head(0.2)
    wl, wr = wrists_facing(T, 0.2 + math.radians(87.0), 0.2, 0.3)
    t = estimate_torso(T, wl, wr, DIMS)
    assert t.clamped and not t.hands_behind
    np.testing.assert_allclose(
        signed_angle(forward_of(0.2), t.forward, UP), MAX_YAW_OFFSET, atol=1e-12
    )
    # both hands behind the back, symmetric: the chest faces where the head does
    wl, wr = wrists_facing(T, 0.2 + math.pi, 0.2, 0.15)
    t = estimate_torso(T, wl, wr, DIMS)
    assert t.hands_behind and not t.clamped
    np.testing.assert_allclose(t.forward, forward_of(0.2), atol=1e-12)
    # behind and to the side (120 degrees): mirrored across the lateral plane to 60 degrees
    wl, wr = wrists_facing(T, 0.2 + math.radians(120.0), 0.2, 0.3)
    t = estimate_torso(T, wl, wr, DIMS)
    assert t.hands_behind and not t.clamped
    np.testing.assert_allclose(
        signed_angle(forward_of(0.2), t.forward, UP), math.radians(60.0), atol=1e-12
    )


# ---- the filter: time as an argument ----------------------------------------------------------


def test_the_chest_yaw_filter_is_a_first_order_low_pass() -> None:
    start = TorsoState(forward=forward_of(0.0), up=UP)
    T = head(math.radians(60.0))  # no hands: the target is the head's yaw
    target = math.radians(60.0)

    def yaw_after(dt: float, state: TorsoState = start) -> float:
        t = estimate_torso(T, None, None, DIMS, state, dt)
        return signed_angle(forward_of(0.0), t.forward, UP)

    assert yaw_after(0.0) == pytest.approx(0.0, abs=1e-12)
    assert yaw_after(YAW_TAU) == pytest.approx(target * (1 - math.exp(-1.0)), abs=1e-12)
    assert yaw_after(100 * YAW_TAU) == pytest.approx(target, abs=1e-12)
    # two half steps equal one full step (the exact discretisation, constant target)
    half = estimate_torso(T, None, None, DIMS, start, 0.04).state
    assert yaw_after(0.04, half) == pytest.approx(yaw_after(0.08), abs=1e-12)


def test_a_fast_head_turn_drags_the_chest_within_the_clamp() -> None:
    start = TorsoState(forward=forward_of(0.0), up=UP)
    t = estimate_torso(head(math.radians(120.0)), None, None, DIMS, start, 0.011)
    assert t.clamped
    np.testing.assert_allclose(
        signed_angle(forward_of(0.0), t.forward, UP), math.radians(40.0), atol=1e-12
    )
