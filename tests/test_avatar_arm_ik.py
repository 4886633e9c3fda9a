"""Analytic two-bone arm IK: invalid input, forward-kinematics ground truth, a numerical peer."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from server.avatar import DegenerateInput, InvalidInput, two_bone_ik

A, B = 0.3255, 0.2555  # upper arm and forearm of the 1.75 m default body, m


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def forward_arms(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    """n random arms built forward: shoulder S, upper-arm direction e1, elbow bend phi in a
    random plane; returns S, E, W and the exterior bend angle phi (interior = pi - phi)."""
    S = rng.uniform(-1.0, 1.0, (n, 3))
    e1 = unit(rng.normal(size=(n, 3)))
    w = unit(np.cross(e1, rng.normal(size=(n, 3))))  # perpendicular to e1
    phi = rng.uniform(0.05, np.pi - 0.3, n)
    e2 = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * w
    E = S + A * e1
    W = E + B * e2
    return S, E, W, phi


# ---- invalid input -------------------------------------------------------------------------


def test_invalid_input_is_refused_with_a_typed_error() -> None:
    S, W, p = np.zeros(3), np.array([0.3, -0.2, 0.1]), np.array([0.0, -1.0, 0.0])
    with pytest.raises(InvalidInput, match="NaN"):
        two_bone_ik([np.nan, 0, 0], W, A, B, p)
    with pytest.raises(InvalidInput, match=r"\(3,\) or \(N, 3\)"):
        two_bone_ik(S, np.zeros((4, 2)), A, B, p)
    with pytest.raises(InvalidInput, match="do not broadcast"):
        two_bone_ik(np.zeros((4, 3)), np.ones((5, 3)), A, B, p)
    with pytest.raises(InvalidInput, match="upper"):
        two_bone_ik(S, W, 0.0, B, p)
    with pytest.raises(InvalidInput, match="forearm"):
        two_bone_ik(S, W, A, float("inf"), p)
    with pytest.raises(InvalidInput, match="zero vector"):
        two_bone_ik(S, W, A, B, np.zeros(3))


def test_degenerate_geometry_is_refused_with_its_figures() -> None:
    S = np.array([0.1, 1.4, 0.0])
    with pytest.raises(DegenerateInput, match="on the shoulder") as e:
        two_bone_ik(S, S, A, B, [0.0, -1.0, 0.0])
    assert e.value.figures["distance"] == 0.0
    W = S + np.array([0.0, -0.4, 0.0])  # straight down, pole straight down too
    with pytest.raises(DegenerateInput, match="along the arm") as e:
        two_bone_ik(S, W, A, B, [0.0, -2.0, 0.0])
    assert e.value.figures["sine"] < 1e-6
    with pytest.raises(DegenerateInput, match="both along the arm"):
        two_bone_ik(S, W, A, B, [0.0, -1.0, 0.0], fallback_pole=[0.0, 1.0, 0.0])
    # a usable fallback fixes the elbow's plane
    ik = two_bone_ik(S, W, A, B, [0.0, -1.0, 0.0], fallback_pole=[0.0, 0.0, 1.0])
    assert (ik.elbow - S)[2] > 0.0
    np.testing.assert_allclose(np.linalg.norm(ik.elbow - S), A, atol=1e-12)


# ---- synthetic ground truth (exact: no noise) -----------------------------------------------


def test_forward_built_arms_are_recovered_exactly() -> None:
    """10^4 arms built forward; the pole is the true elbow's offset from the line S-W plus an
    arbitrary component along that line (which the projection must remove)."""
    rng = np.random.default_rng(1401)
    S, E, W, phi = forward_arms(rng, 10_000)
    u = unit(W - S)
    off = (E - S) - np.einsum("ij,ij->i", E - S, u)[:, None] * u
    pole = rng.uniform(0.1, 3.0, (len(S), 1)) * off + rng.normal(size=(len(S), 1)) * u
    ik = two_bone_ik(S, W, A, B, pole)
    assert ik.reachable.all()
    np.testing.assert_allclose(ik.elbow, E, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(ik.elbow - S, axis=1), A, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(ik.wrist - ik.elbow, axis=1), B, atol=1e-9)
    np.testing.assert_array_equal(ik.wrist, W)
    np.testing.assert_allclose(ik.elbow_angle, np.pi - phi, atol=1e-7)
    assert (ik.miss == 0.0).all()


def test_any_pole_puts_the_elbow_in_its_plane_on_its_side() -> None:
    rng = np.random.default_rng(1402)
    S, _, W, _ = forward_arms(rng, 5_000)
    pole = rng.normal(size=S.shape)
    ik = two_bone_ik(S, W, A, B, pole)
    u = unit(W - S)
    normal = unit(np.cross(u, pole))
    arm = ik.elbow - S
    np.testing.assert_allclose(np.einsum("ij,ij->i", arm, normal), 0.0, atol=1e-9)
    side = pole - np.einsum("ij,ij->i", pole, u)[:, None] * u
    assert (np.einsum("ij,ij->i", arm, side) > 0.0).all()
    np.testing.assert_allclose(np.linalg.norm(ik.wrist - ik.elbow, axis=1), B, atol=1e-9)


def test_unreachable_wrists_give_a_straight_arm_toward_them() -> None:
    rng = np.random.default_rng(1403)
    S = rng.uniform(-1, 1, (200, 3))
    d = unit(rng.normal(size=(200, 3)))
    far = rng.uniform(1.001, 2.0, (200, 1)) * (A + B)
    ik = two_bone_ik(S, S + far * d, A, B, rng.normal(size=(200, 3)))
    assert not ik.reachable.any()
    np.testing.assert_allclose(ik.elbow, S + A * d, atol=1e-12)
    np.testing.assert_allclose(ik.wrist, S + (A + B) * d, atol=1e-12)
    np.testing.assert_allclose(ik.miss, far[:, 0] - (A + B), atol=1e-12)
    np.testing.assert_allclose(ik.elbow_angle, np.pi, atol=1e-6)
    # closer than |A - B|: folded along the line, flagged, bones still of their lengths
    near = two_bone_ik(S, S + 0.5 * (A - B) * d, A, B, rng.normal(size=(200, 3)))
    assert not near.reachable.any()
    np.testing.assert_allclose(np.linalg.norm(near.elbow - S, axis=1), A, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(near.wrist - near.elbow, axis=1), B, atol=1e-12)
    # exactly at full stretch is still reachable
    full = two_bone_ik(S[0], S[0] + (A + B) * d[0], A, B, [0.0, 0.0, 1.0])
    assert bool(full.reachable) and float(full.miss) == 0.0


def test_single_and_batched_calls_agree() -> None:
    rng = np.random.default_rng(1404)
    S, _, W, _ = forward_arms(rng, 20)
    p = np.array([0.3, -1.0, 0.5])
    batch = two_bone_ik(S, W, A, B, p)
    for i in range(len(S)):
        one = two_bone_ik(S[i], W[i], A, B, p)
        assert one.elbow.shape == (3,)
        np.testing.assert_array_equal(one.elbow, batch.elbow[i])


# ---- cross-check: a constrained optimiser as an independent solver ---------------------------


def test_matches_a_constrained_optimiser() -> None:
    """The elbow is the point of the circle |E - S| = a, |E - W| = b farthest along the pole:
    SLSQP maximises pole . E on those two spheres from a perturbed start."""
    rng = np.random.default_rng(1405)
    S, _, W, _ = forward_arms(rng, 25)
    pole = rng.normal(size=S.shape)
    ik = two_bone_ik(S, W, A, B, pole)
    for i in range(len(S)):
        cons = (
            {"type": "eq", "fun": lambda x, i=i: np.sum((x - S[i]) ** 2) - A * A},
            {"type": "eq", "fun": lambda x, i=i: np.sum((x - W[i]) ** 2) - B * B},
        )
        x0 = ik.elbow[i] + rng.normal(0.0, 0.03, 3)
        res = minimize(
            lambda x, i=i: -pole[i] @ x,
            x0,
            constraints=cons,
            method="SLSQP",
            options={"ftol": 1e-12, "maxiter": 500},
        )
        assert res.success, res.message
        np.testing.assert_allclose(res.x, ik.elbow[i], atol=1e-6)
