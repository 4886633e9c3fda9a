"""server/simworld.py: the ground truth is consistent with itself."""

from __future__ import annotations

import numpy as np
import pytest

from server import transforms as tf
from server.simworld import MARKER_ROLES, SimWorld


def test_default_scene_puts_markers_in_front_of_the_tracker() -> None:
    w = SimWorld.default()
    for role in ("patient", "reference", "clicker", "hmd"):
        T = w.marker_pose(role)
        assert T is not None, role
        tf.validate(T)
        # Polaris measures along its -z axis, roughly 1 to 3 m away
        assert -3.0 < T[2, 3] < -0.9, (role, T[:3, 3])
    assert w.marker_pose("tool") is None  # no robot model plugged in


def test_hmd_marker_follows_the_head_pose() -> None:
    w = SimWorld.default()
    head = tf.translation(0.1, -0.05, 0.2) @ tf.rot_axis((0, 1, 0), 0.3)
    w.set_head_pose(head, stamp=5.0)
    T = w.marker_pose("hmd")
    assert T is not None
    np.testing.assert_allclose(T, w.T_N_W @ head @ w.T_H_O_holo, atol=1e-12)


def test_tool_marker_follows_the_joints_through_fk() -> None:
    w = SimWorld.default()
    w.fk = lambda q: tf.translation(0, 0, 1.0) @ tf.rot_axis((0, 0, 1), float(q[0]))
    w.set_joint_positions(np.array([0.5, 0, 0, 0, 0, 0, 0]))
    T = w.marker_pose("tool")
    assert T is not None
    want = w.T_N_robot_base @ w.fk(w.q) @ w.T_flange_O_tool
    np.testing.assert_allclose(T, want, atol=1e-12)
    with pytest.raises(ValueError):
        w.set_joint_positions(np.full(7, np.nan))


def test_occlusion_hides_a_marker_but_not_the_truth() -> None:
    w = SimWorld.default()
    w.set_occluded("patient")
    assert w.marker_pose("patient") is None
    assert w.true_marker_pose("patient") is not None
    w.set_occluded("patient", False)
    assert w.marker_pose("patient") is not None
    with pytest.raises(ValueError):
        w.set_occluded("elbow")
    assert set(w.visible_markers()) == set(MARKER_ROLES)


def test_truth_edges_are_rigid_and_named() -> None:
    w = SimWorld.default()
    names = {(p, c) for p, c, _ in w.truth_edges()}
    assert ("H", "O_holo") in names and ("O_head", "MRI") in names and ("N", "W") in names
    for _, _, T in w.truth_edges():
        tf.validate(T)
