"""server/frames.py: set, compose along any path, invert, staleness."""

from __future__ import annotations

import numpy as np
import pytest

from server import transforms as tf
from server.frames import FrameGraph, NoPath, StaleTransform, UnknownFrame
from server.transforms import InvalidTransform


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def random_pose(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return tf.from_pos_quat(rng.uniform(-1, 1, 3), q / np.linalg.norm(q))


def test_invalid_inputs_are_refused() -> None:
    g = FrameGraph()
    with pytest.raises(InvalidTransform):
        g.set("N", "O_head", np.full((4, 4), np.nan))
    with pytest.raises(InvalidTransform):
        g.set("N", "O_head", np.diag([1.0, 1.0, -1.0, 1.0]))  # reflection
    with pytest.raises(UnknownFrame):
        g.set("N", "bad name!", np.eye(4))
    with pytest.raises(UnknownFrame):
        g.get("N", "O_head")
    assert g.frames() == []


def test_compose_along_a_chain_and_invert() -> None:
    rng = np.random.default_rng(7)
    g = FrameGraph()
    T_N_Ohead, T_Ohead_MRI, T_N_W = (random_pose(rng) for _ in range(3))
    g.set("N", "O_head", T_N_Ohead, source="ndi")
    g.set("O_head", "MRI", T_Ohead_MRI, source="registration", static=True)
    g.set("N", "W", T_N_W, source="hmd-calibration", static=True)
    # W <- MRI, the overlay transform, walks N <- W backwards
    got = g.get("W", "MRI")
    want = tf.invert(T_N_W) @ T_N_Ohead @ T_Ohead_MRI
    np.testing.assert_allclose(got.T, want, atol=1e-12)
    assert got.path == ("W", "N", "O_head", "MRI")
    assert set(got.sources) == {"ndi", "registration", "hmd-calibration"}
    np.testing.assert_allclose(g.get("MRI", "W").T, tf.invert(want), atol=1e-12)
    np.testing.assert_allclose(g.get("W", "W").T, np.eye(4))


def test_replacing_an_edge_in_the_other_direction() -> None:
    g = FrameGraph()
    g.set("N", "O_ref", tf.translation(1, 0, 0))
    g.set("O_ref", "N", tf.translation(0, 2, 0))
    assert len(g.edges()) == 1
    np.testing.assert_allclose(g.get("N", "O_ref").T[:3, 3], [0, -2, 0])


def test_no_path_and_removal() -> None:
    g = FrameGraph()
    g.set("N", "O_tool", np.eye(4))
    g.set("robot_base", "flange", np.eye(4))
    with pytest.raises(NoPath):
        g.get("N", "flange")
    assert g.remove("N", "O_tool")
    assert not g.remove("N", "O_tool")
    assert g.try_get("N", "O_tool") is None


def test_staleness_uses_the_oldest_measured_edge() -> None:
    clock = FakeClock()
    g = FrameGraph(clock)
    g.set("N", "O_head", np.eye(4), stamp=clock.t)
    g.set("O_head", "MRI", np.eye(4), static=True)
    clock.t += 0.05
    g.set("N", "O_tool", np.eye(4), stamp=clock.t)
    clock.t += 0.1
    assert g.age("MRI", "O_tool") == pytest.approx(0.15)
    assert g.is_stale("MRI", "O_tool", max_age=0.12)
    assert not g.is_stale("N", "O_tool", max_age=0.12)
    with pytest.raises(StaleTransform) as e:
        g.get("MRI", "O_tool", max_age=0.1)
    assert e.value.edge == "N <- O_head" and e.value.age == pytest.approx(0.15)
    assert g.age("O_head", "MRI") == 0.0  # static only
