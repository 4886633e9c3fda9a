"""The final tracker-based correction's math (server/execution/correction.py): pure, no daemon.

The world is built with known transforms: a true robot base, a registration of it that is off,
the hand-eye calibration, the patient registration and a goal in MRI. The measured error must
not depend on the robot registration, and moving the robot by it (in its own TCP frame) must
put the instrument on the goal.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from server import transforms as tf
from server.execution.correction import (
    CorrectionConfig,
    CorrectionUnavailable,
    PatientTarget,
    Verdict,
    corrected_goal,
    decide,
    head_motion,
    limited_step,
    measure,
    pose_distance,
    window_mean,
)

RNG = np.random.default_rng(1412)


def random_pose(scale: float = 0.5) -> np.ndarray:
    q = RNG.normal(size=4)
    return tf.from_pos_quat(RNG.uniform(-scale, scale, 3), q / np.linalg.norm(q))


def small(trans: float, rot: float) -> np.ndarray:
    """A pose ``trans`` m and ``rot`` rad away from the identity, in a random direction."""
    d = RNG.normal(size=3)
    a = RNG.normal(size=3)
    T = tf.rot_axis(a / np.linalg.norm(a), rot)
    T[:3, 3] = trans * d / np.linalg.norm(d)
    return T


class World:
    """Known truth: where the robot base, the markers and the goal are in the tracker."""

    def __init__(self) -> None:
        self.N_base = random_pose(1.0)
        self.flange_tool = random_pose(0.1)  # flange <- O_tool
        self.flange_tcp = random_pose(0.2)  # flange <- tcp
        self.N_head = random_pose(1.0)  # N <- O_head
        self.head_MRI = random_pose(0.1)  # O_head <- MRI
        self.MRI_goal = random_pose(0.1)
        self.target = PatientTarget(self.MRI_goal, self.flange_tcp)

    def goal_in_N(self) -> np.ndarray:
        return self.N_head @ self.head_MRI @ self.MRI_goal

    def tool_marker(self, base_flange: np.ndarray) -> np.ndarray:
        """N <- O_tool when the robot's flange is at ``base_flange`` (true base)."""
        return self.N_base @ base_flange @ self.flange_tool

    def measure(self, base_flange: np.ndarray) -> object:
        return measure(
            self.tool_marker(base_flange),
            self.flange_tool,
            self.N_head,
            self.head_MRI,
            self.target,
        )


def test_the_corrected_goal_puts_the_instrument_on_the_goal_whatever_the_robot_registration() -> (
    None
):
    w = World()
    true_goal_base = tf.invert(w.N_base) @ w.goal_in_N()  # robot_base <- tcp at the goal
    for _ in range(20):
        # the open-loop placement: planned through a robot registration that is off
        wrong = w.N_base @ small(RNG.uniform(1e-3, 5e-3), math.radians(RNG.uniform(0.1, 1.0)))
        planned_tcp = tf.invert(wrong) @ w.goal_in_N()
        flange = planned_tcp @ tf.invert(w.flange_tcp)
        m = w.measure(flange)
        before = pose_distance(true_goal_base, planned_tcp)
        assert m.translation == pytest.approx(before[0], abs=1e-9)
        assert m.rotation == pytest.approx(before[1], abs=1e-9)
        # the correction in the robot's own frame: the wrong registration plays no part
        goal = corrected_goal(planned_tcp, m)
        d, a = pose_distance(true_goal_base, goal)
        assert d < 1e-9 and a < 1e-9
        np.testing.assert_allclose(goal[:3, :3] @ goal[:3, :3].T, np.eye(3), atol=1e-12)
        # measured again there: on target
        after = w.measure(goal @ tf.invert(w.flange_tcp))
        assert after.translation < 1e-9 and after.rotation < 1e-9


def test_the_measurement_is_the_goal_seen_from_the_tool() -> None:
    w = World()
    flange = random_pose(0.8)
    m = w.measure(flange)
    tool = w.N_base @ flange @ w.flange_tcp
    np.testing.assert_allclose(m.tool_in_N, tool, atol=1e-12)
    np.testing.assert_allclose(m.goal_in_N, w.goal_in_N(), atol=1e-12)
    np.testing.assert_allclose(m.tool_in_N @ m.error, m.goal_in_N, atol=1e-12)
    assert "mm" in m.describe() and "deg" in m.describe()


def test_invalid_transforms_are_refused() -> None:
    w = World()
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="flange <- O_tool"):
        measure(np.eye(4), bad, w.N_head, w.head_MRI, w.target)
    nan = np.eye(4)
    nan[0, 3] = math.nan
    with pytest.raises(ValueError, match="N <- O_head"):
        measure(np.eye(4), w.flange_tool, nan, w.head_MRI, w.target)


CFG = CorrectionConfig()


def _m(trans: float, rot: float) -> object:
    w = World()
    flange = random_pose(0.8)
    tool = w.tool_marker(flange)
    # a goal placed ``trans``/``rot`` from the tool's TCP: the head marker moved accordingly
    tcp = w.N_base @ flange @ w.flange_tcp
    goal = tcp @ small(trans, rot)
    N_head = goal @ tf.invert(w.head_MRI @ w.MRI_goal)
    return measure(tool, w.flange_tool, N_head, w.head_MRI, w.target)


@pytest.mark.parametrize(
    ("trans_mm", "rot_deg", "steps", "verdict"),
    [
        (0.1, 0.05, 0, Verdict.ON_TARGET),
        (0.4, 0.15, 2, Verdict.ON_TARGET),
        (1.0, 0.05, 0, Verdict.CORRECT),
        (0.1, 0.5, 2, Verdict.CORRECT),
        (1.0, 0.05, 3, Verdict.EXHAUSTED),
        (6.0, 0.05, 0, Verdict.OUT_OF_BOUNDS),
        (0.1, 3.0, 1, Verdict.OUT_OF_BOUNDS),
    ],
)
def test_decisions(trans_mm: float, rot_deg: float, steps: int, verdict: Verdict) -> None:
    m = _m(trans_mm * 1e-3, math.radians(rot_deg))
    d = decide(m, steps, CFG)  # type: ignore[arg-type]
    assert d.verdict is verdict
    assert f"{trans_mm:.2f} mm" in d.message
    assert (
        d.code
        == {
            Verdict.ON_TARGET: "on_target",
            Verdict.CORRECT: "correcting",
            Verdict.EXHAUSTED: "correction_residual",
            Verdict.OUT_OF_BOUNDS: "correction_out_of_bounds",
        }[verdict]
    )


def test_no_steps_means_measure_only() -> None:
    cfg = CorrectionConfig(max_steps=0)
    assert decide(_m(1e-3, 0.0), 0, cfg).verdict is Verdict.EXHAUSTED  # type: ignore[arg-type]
    assert decide(_m(1e-4, 0.0), 0, cfg).verdict is Verdict.ON_TARGET  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "kw",
    [
        {"tolerance_m": 0.0},
        {"tolerance_rad": math.nan},
        {"bound_m": 0.4e-3},  # not above the tolerance
        {"bound_rad": math.radians(0.1)},
        {"max_steps": -1},
        {"max_steps": 11},
        {"step_m": 0.0},
        {"step_rad": -1.0},
    ],
)
def test_invalid_configs_are_refused(kw: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        CorrectionConfig(**kw)  # type: ignore[arg-type]


def test_window_mean_averages_the_readings_of_the_window_only() -> None:
    base = random_pose()
    samples = []
    for k in range(40):
        T = base @ small(1e-4, 1e-4)
        samples.append((k * 0.01, T))
    samples.append((0.5, base @ tf.translation(0.1, 0.0, 0.0)))  # outside the window
    mean = window_mean(samples, 0.0, 0.395, 10, "tool marker")
    assert mean.count == 40
    d, a = pose_distance(base, mean.T)
    assert d < 1e-4 and a < 1e-4
    with pytest.raises(CorrectionUnavailable, match=r"tool marker was seen in 5 readings"):
        window_mean(samples, 0.0, 0.045, 10, "tool marker")
    with pytest.raises(ValueError, match="not an interval"):
        window_mean(samples, 1.0, 0.0, 10, "tool marker")
    with pytest.raises(ValueError, match="min_count"):
        window_mean(samples, 0.0, 1.0, 2, "tool marker")


def test_one_move_goes_at_most_one_step_and_the_steps_converge() -> None:
    cfg = CorrectionConfig(step_m=2e-3, step_rad=math.radians(1.0), bound_m=8e-3)
    w = World()
    true_goal_base = tf.invert(w.N_base) @ w.goal_in_N()
    tcp = true_goal_base @ tf.invert(small(4.8e-3, math.radians(0.4)))  # 4.8 mm off the goal
    moves = []
    for _ in range(cfg.max_steps + 1):
        m = w.measure(tcp @ tf.invert(w.flange_tcp))
        d = decide(m, len(moves), cfg)
        if d.verdict is not Verdict.CORRECT:
            break
        goal = corrected_goal(tcp, m, cfg)
        moves.append(pose_distance(tcp, goal))
        # the move is along the error: the remaining error shrinks by what it made
        left = pose_distance(true_goal_base, goal)
        assert left[0] == pytest.approx(max(0.0, m.translation - moves[-1][0]), abs=1e-9)
        tcp = goal
    assert d.verdict is Verdict.ON_TARGET, d.message
    assert len(moves) == 3  # 4.8 mm in steps of 2 mm
    assert all(t <= cfg.step_m + 1e-12 and a <= cfg.step_rad + 1e-12 for t, a in moves)
    assert moves[0][0] == pytest.approx(cfg.step_m)


def test_the_step_limit_scales_translation_and_rotation_together() -> None:
    cfg = CorrectionConfig(step_m=1e-3, step_rad=math.radians(0.5))
    E = tf.rot_axis((0.0, 0.0, 1.0), math.radians(2.0))
    E[:3, 3] = (1e-3, 0.0, 0.0)
    move, s = limited_step(E, cfg)
    assert s == pytest.approx(0.25)  # the rotation limits it
    t, a = pose_distance(np.eye(4), move)
    assert t == pytest.approx(0.25e-3) and a == pytest.approx(math.radians(0.5))
    np.testing.assert_allclose(move[:3, 2], (0.0, 0.0, 1.0), atol=1e-12)  # about the same axis
    small_error = tf.translation(0.5e-3, 0.0, 0.0)
    same, s = limited_step(small_error, cfg)
    assert s == 1.0
    np.testing.assert_array_equal(same, small_error)
    assert "this move makes" in decide(_m(3e-3, 0.0), 0, CorrectionConfig()).message  # type: ignore[arg-type]


def test_the_service_config_is_validated_and_converted_to_si() -> None:
    from pydantic import ValidationError

    from server.services.execution import CorrectionServiceConfig

    core = CorrectionServiceConfig(max_step_mm=1.5, max_step_deg=0.5).core()
    assert core.step_m == pytest.approx(1.5e-3)
    assert core.step_rad == pytest.approx(math.radians(0.5))
    assert core.tolerance_m == pytest.approx(0.5e-3) and core.max_steps == 3
    for bad in ({"bound_mm": 0.4}, {"bound_deg": 0.1}, {"max_step_mm": 0.0}, {"max_steps": 11}):
        with pytest.raises(ValidationError):
            CorrectionServiceConfig(**bad)  # type: ignore[arg-type]


def test_subscribers_before_1_12_get_no_correction_report() -> None:
    from protocol.topics import TOPICS, CorrectionReport, ExecutionMessage

    topic = TOPICS["execution"]
    msg = ExecutionMessage(
        stamp=1.0,
        plan_id="abcdef0123456789",
        state="executing",
        fraction=1.0,
        time_left_s=0.0,
        correction=CorrectionReport(state="measuring", max_steps=3),
    )
    assert topic.shape_for(11) and not topic.shape_for(12)
    assert topic.legacy is not None
    old = topic.legacy.convert(msg)
    assert isinstance(old, ExecutionMessage) and old.correction is None
    assert old.model_copy(update={"correction": msg.correction}) == msg
    plain = msg.model_copy(update={"correction": None})
    assert topic.legacy.convert(plain) is plain


def test_the_head_motion_is_measured_where_the_goal_is() -> None:
    ref = random_pose()
    goal = np.array([0.02, -0.05, 0.12])  # in the marker's frame, 13 cm away
    turned = ref @ tf.rot_axis((1.0, 0.0, 0.0), math.radians(1.0))  # about the marker
    d, a = head_motion(ref, turned)
    assert d < 1e-12 and a == pytest.approx(math.radians(1.0))
    d, a = head_motion(ref, turned, goal)
    lever = math.hypot(goal[1], goal[2])  # the goal's distance from the axis
    assert d == pytest.approx(2 * lever * math.sin(math.radians(0.5)))
    shifted = tf.translation(0.003, 0.0, 0.0) @ ref
    assert head_motion(ref, shifted, goal)[0] == pytest.approx(0.003)
    assert head_motion(ref, shifted)[0] == pytest.approx(0.003)
