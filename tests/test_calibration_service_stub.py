"""The stub's simulated calibration measurements (``clients/unity_stub/calibrate.py``): its
pure-Python pose math against numpy/scipy, and its noise models against their stated figures."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from clients.unity_stub import calibrate as cal


def random_pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.normal(0.0, 0.5, 3)
    return T


def test_rigid_matches_numpy_matrices() -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        A, B = random_pose(rng), random_pose(rng)
        a, b = cal.Rigid.from_matrix(A), cal.Rigid.from_matrix(B)
        np.testing.assert_allclose(np.array(a.matrix()), A, atol=1e-12)
        np.testing.assert_allclose(np.array((a @ b).matrix()), A @ B, atol=1e-12)
        np.testing.assert_allclose(np.array(a.inv().matrix()), np.linalg.inv(A), atol=1e-12)
        p = rng.normal(size=3)
        np.testing.assert_allclose(a.apply(tuple(p)), A[:3, :3] @ p + A[:3, 3], atol=1e-12)
        # the wire's quaternion order is scipy's: [x, y, z, w]
        q = Rotation.from_matrix(A[:3, :3]).as_quat()
        assert abs(abs(float(np.dot(q, a.q))) - 1.0) < 1e-12


def test_look_at_points_minus_z_at_the_target() -> None:
    T = cal.look_at((1.0, 2.0, 3.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    M = np.array(T.matrix())
    np.testing.assert_allclose(-M[:3, 2], -np.array([1.0, 2.0, 3.0]) / math.sqrt(14), atol=1e-12)
    assert abs(float(np.linalg.det(M[:3, :3])) - 1.0) < 1e-12 and M[2, 0] == pytest.approx(0.0)


def test_hmd_reading_noise_has_the_stated_figures() -> None:
    # 4000 readings of a marker 0.5 m ahead: the spread along the line of sight, across it and
    # of the angle match the sigmas within 5 % (4000 samples: sd of a sd estimate ~1.1 %)
    noise = cal.HmdNoise()
    rng = random.Random(11)
    T = cal.Rigid((0.0, 0.0, 0.0, 1.0), (0.0, 0.0, -0.5))
    out = [cal.hmd_reading(rng, T, noise) for _ in range(4000)]
    pos = np.array([r.p for r in out])
    ang = np.array([2 * math.acos(min(1.0, abs(r.q[3]))) for r in out])
    assert np.std(pos[:, 2]) == pytest.approx(noise.depth, rel=0.05)
    assert np.std(pos[:, 0]) == pytest.approx(noise.lateral, rel=0.05)
    # the angle of a 3-D Gaussian rotation vector: RMS = sigma sqrt(3)
    assert np.sqrt(np.mean(ang**2)) == pytest.approx(noise.angle * math.sqrt(3), rel=0.05)
    # the spec's mean absolute errors come back as the means of |error|
    assert np.mean(np.abs(pos[:, 2] + 0.5)) == pytest.approx(0.00042, rel=0.05)


def test_pivot_poses_keep_the_tip_on_the_pivot_and_tilt_10_to_30_deg() -> None:
    T0 = cal.Rigid.from_matrix(random_pose(np.random.default_rng(3)))
    tip = (0.0, 0.0, 0.16)
    poses = cal.pivot_poses(T0, tip, 50, random.Random(5))
    for T in poses:
        np.testing.assert_allclose(T.apply(tip), T0.apply(tip), atol=1e-12)
        rel = T0.inv() @ T
        angle = math.degrees(2 * math.acos(min(1.0, abs(rel.q[3]))))
        assert 10.0 - 1e-9 <= angle <= 30.0 + 1e-9
