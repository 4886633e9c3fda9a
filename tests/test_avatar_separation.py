"""Capsule separation and the protective separation distance: invalid input, brute-force
sampling, python-fcl as an independent implementation, the spec's worked example."""

from __future__ import annotations

import fcl
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from server.avatar import (
    BodyDimensions,
    CapsuleSet,
    InvalidInput,
    avatar_from_hmd,
    minimum_separation,
    pairwise_distances,
    protective_separation_distance,
    segment_distance,
)
from server.avatar.separation import V_HUMAN


def random_segments(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    """n segment pairs, a quarter of them special: points, parallel, collinear overlapping,
    crossing."""
    p0, p1 = rng.uniform(-0.5, 0.5, (n, 3)), rng.uniform(-0.5, 0.5, (n, 3))
    q0, q1 = rng.uniform(-0.5, 0.5, (n, 3)), rng.uniform(-0.5, 0.5, (n, 3))
    k = n // 8
    p1[:k] = p0[:k]  # p a point
    q1[k : 2 * k] = q0[k : 2 * k]  # q a point
    d = p1[2 * k : 3 * k] - p0[2 * k : 3 * k]  # q parallel to p, offset
    q1[2 * k : 3 * k] = q0[2 * k : 3 * k] + rng.uniform(-1.5, 1.5, (k, 1)) * d
    d = p1[3 * k : 4 * k] - p0[3 * k : 4 * k]  # q on p's line, overlapping or not
    q0[3 * k : 4 * k] = p0[3 * k : 4 * k] + rng.uniform(-0.5, 1.5, (k, 1)) * d
    q1[3 * k : 4 * k] = p0[3 * k : 4 * k] + rng.uniform(-0.5, 1.5, (k, 1)) * d
    return p0, p1, q0, q1


# ---- invalid input -------------------------------------------------------------------------


def test_invalid_capsule_sets_are_refused() -> None:
    a = np.zeros((2, 3))
    with pytest.raises(InvalidInput, match="expected"):
        CapsuleSet.of(a, np.zeros((3, 3)), [0.1, 0.1])
    with pytest.raises(InvalidInput, match="expected"):
        CapsuleSet.of(a, a, [0.1])
    with pytest.raises(InvalidInput, match="NaN"):
        CapsuleSet.of(a, [[0, 0, 0], [0, np.nan, 0]], [0.1, 0.1])
    with pytest.raises(InvalidInput, match="empty"):
        CapsuleSet.of(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    with pytest.raises(InvalidInput, match="negative"):
        CapsuleSet.of(a, a, [0.1, -0.1])
    with pytest.raises(InvalidInput, match="1 names for 2"):
        CapsuleSet.of(a, a, [0.1, 0.1], names=["x"])


def test_invalid_separation_terms_are_refused() -> None:
    with pytest.raises(InvalidInput, match="T_r"):
        protective_separation_distance(v_r=0.5, T_r=-0.1, T_s=0.3, stopping_distance=0.1)
    with pytest.raises(InvalidInput, match="v_h"):
        protective_separation_distance(
            v_r=0.5, T_r=0.1, T_s=0.3, stopping_distance=0.1, v_h=float("nan")
        )
    with pytest.raises(InvalidInput, match="Z_d"):
        protective_separation_distance(v_r=0.5, T_r=0.1, T_s=0.3, stopping_distance=0.1, Z_d=-1)


# ---- synthetic truth: brute-force sampling --------------------------------------------------


def test_segment_distance_matches_brute_force_sampling() -> None:
    """301 x 301 points per pair: the sampled minimum is never below the exact one and exceeds
    it by at most half the two sample spacings (distance is 1-Lipschitz in each point)."""
    rng = np.random.default_rng(1430)
    p0, p1, q0, q1 = random_segments(rng, 64)
    exact, s, t = segment_distance(p0, p1, q0, q1)
    g = np.linspace(0.0, 1.0, 301)
    for i in range(len(p0)):
        P = p0[i] + g[:, None] * (p1[i] - p0[i])
        Q = q0[i] + g[:, None] * (q1[i] - q0[i])
        brute = np.linalg.norm(P[:, None] - Q[None], axis=-1).min()
        h = (np.linalg.norm(p1[i] - p0[i]) + np.linalg.norm(q1[i] - q0[i])) / 300 / 2
        assert exact[i] <= brute + 1e-12
        assert brute - exact[i] <= h + 1e-12, (i, brute, exact[i], h)
        # (s, t) is a witness: the points at s and t are that far apart
        gap = p0[i] + s[i] * (p1[i] - p0[i]) - q0[i] - t[i] * (q1[i] - q0[i])
        assert np.linalg.norm(gap) == pytest.approx(exact[i], abs=1e-12)
        assert 0.0 <= s[i] <= 1.0 and 0.0 <= t[i] <= 1.0


def test_segment_distance_known_cases() -> None:
    x = np.array([1.0, 0.0, 0.0])
    y, z = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    o = np.zeros(3)
    cases = [
        ((o, x, 0.5 * x + z - y, 0.5 * x + z + y), 1.0),  # crossing, 1 m apart
        ((o, x, y, x + y), 1.0),  # parallel
        ((o, x, 2 * x, 3 * x), 1.0),  # collinear, disjoint
        ((o, x, 0.5 * x, 2 * x), 0.0),  # collinear, overlapping
        ((o, o, 3 * z, 3 * z), 3.0),  # two points
        ((o, x, 2 * x + y, 2 * x + y), np.sqrt(2.0)),  # end point to a point
    ]
    for (a, b, c, d), want in cases:
        got = segment_distance(a, b, c, d)[0]
        assert float(got) == pytest.approx(want, abs=1e-12)
        assert float(segment_distance(c, d, a, b)[0]) == pytest.approx(want, abs=1e-12)


def test_minimum_separation_is_the_closest_pair_with_surface_witnesses() -> None:
    rng = np.random.default_rng(1431)
    a, b = rng.uniform(-1, 1, (9, 3)), rng.uniform(-1, 1, (9, 3))
    b[0] = a[0]  # a sphere
    human = CapsuleSet.of(a, b, rng.uniform(0.02, 0.1, 9), [f"h{i}" for i in range(9)])
    c, d = rng.uniform(1.5, 3, (7, 3)), rng.uniform(1.5, 3, (7, 3))
    robot = CapsuleSet.of(c, d, rng.uniform(0.05, 0.12, 7), [f"link_{i}" for i in range(7)])
    sep = minimum_separation(human, robot)
    D = pairwise_distances(human, robot)
    loop = np.array(
        [
            [
                float(segment_distance(a[i], b[i], c[j], d[j])[0])
                - human.radius[i]
                - robot.radius[j]
                for j in range(7)
            ]
            for i in range(9)
        ]
    )
    np.testing.assert_allclose(D, loop, atol=1e-12)
    i, j = np.unravel_index(np.argmin(loop), loop.shape)
    assert (sep.index_first, sep.index_second) == (i, j)
    assert (sep.first, sep.second) == (f"h{i}", f"link_{j}")
    assert sep.distance == pytest.approx(loop.min(), abs=1e-12)
    assert np.linalg.norm(sep.point_second - sep.point_first) == pytest.approx(
        sep.distance, abs=1e-12
    )
    # the witnesses lie on the two surfaces
    for pt, k, S in ((sep.point_first, i, human), (sep.point_second, j, robot)):
        r = segment_distance(pt, pt, S.a[k], S.b[k])[0]
        assert float(r) == pytest.approx(S.radius[k], abs=1e-12)


def test_overlapping_capsules_give_a_negative_distance() -> None:
    x = CapsuleSet.of([[0, 0, 0]], [[1, 0, 0]], [0.1])
    y = CapsuleSet.of([[0.5, 0.15, -1]], [[0.5, 0.15, 1]], [0.1])
    assert minimum_separation(x, y).distance == pytest.approx(-0.05, abs=1e-12)


# ---- cross-check: python-fcl ------------------------------------------------------------------


def fcl_capsule(a: np.ndarray, b: np.ndarray, r: float) -> fcl.CollisionObject:
    """fcl's capsule is centred on its origin along z: rotate z onto b - a."""
    d = b - a
    L = float(np.linalg.norm(d))
    if L == 0.0:
        return fcl.CollisionObject(fcl.Sphere(r), fcl.Transform(np.eye(3), a))
    R = Rotation.align_vectors([d / L], [[0.0, 0.0, 1.0]])[0].as_matrix()
    return fcl.CollisionObject(fcl.Capsule(r, L), fcl.Transform(R, 0.5 * (a + b)))


def test_capsule_distances_match_python_fcl() -> None:
    rng = np.random.default_rng(1432)
    p0, p1, q0, q1 = random_segments(rng, 200)
    p0 = p0 + np.array([0.0, 0.0, 0.8])
    p1 = p1 + np.array([0.0, 0.0, 0.8])  # mostly apart: fcl reports separated pairs only
    ra, rb = rng.uniform(0.01, 0.1, 200), rng.uniform(0.01, 0.1, 200)
    ours = segment_distance(p0, p1, q0, q1)[0] - ra - rb
    compared = 0
    for i in range(200):
        if ours[i] <= 1e-3:
            continue
        res = fcl.DistanceResult()
        theirs = fcl.distance(
            fcl_capsule(p0[i], p1[i], ra[i]),
            fcl_capsule(q0[i], q1[i], rb[i]),
            fcl.DistanceRequest(),
            res,
        )
        assert theirs == pytest.approx(ours[i], abs=1e-6), i
        compared += 1
    assert compared > 100


def test_an_avatar_against_a_robot_link_at_a_known_offset() -> None:
    """A link capsule parallel to the forearm, 0.3 m from its axis on the side away from the
    body: the separation is 0.3 minus both radii, reported on that forearm."""
    dims = BodyDimensions.for_height(1.75)
    T = np.eye(4)
    T[:3, 3] = (0.0, 1.65, 0.0)
    wr = np.array([0.25, 1.2, -0.4])
    av = avatar_from_hmd(T, None, {"wrist": (wr, (0, 0, 0, 1), 0.02)}, dims)
    fa = av.shape("right_forearm")
    axis = (fa.b - fa.a) / fa.length
    out = np.cross(axis, [0.0, 1.0, 0.0])
    out /= np.linalg.norm(out)
    if out[0] < 0:
        out = -out
    link = CapsuleSet.of([fa.a + 0.3 * out], [fa.b + 0.3 * out], [0.06], ["link_6"])
    sep = minimum_separation(CapsuleSet.from_shapes(av.shapes), link)
    assert sep.second == "link_6"
    assert sep.distance <= 0.3 - fa.radius - 0.06 + 1e-12
    assert pairwise_distances(CapsuleSet.from_shapes([fa]), link)[0, 0] == pytest.approx(
        0.3 - fa.radius - 0.06, abs=1e-12
    )


# ---- ISO/TS 15066 protective separation distance ----------------------------------------------


def test_protective_separation_distance_terms_and_the_worked_example() -> None:
    """The spec's illustrative arithmetic (assumed values, not from the standard): v_h 1.6 m/s,
    T_r 0.1 s, T_s 0.3 s, v_r 0.5 m/s, B 0.10 m, C 0, Z_d 0.05 m, Z_r 0.01 m -> 0.85 m."""
    sp = protective_separation_distance(
        v_r=0.5, T_r=0.1, T_s=0.3, stopping_distance=0.10, C=0.0, Z_d=0.05, Z_r=0.01
    )
    assert V_HUMAN == 1.6
    assert sp.S_h == pytest.approx(0.64, abs=1e-12)
    assert sp.S_r == pytest.approx(0.05, abs=1e-12)
    assert sp.S_s == 0.10
    assert sp.total == pytest.approx(0.85, abs=1e-12)
    assert sp.total == pytest.approx(sp.S_h + sp.S_r + sp.S_s + sp.C + sp.Z_d + sp.Z_r)
    # every latency in T_r: 50 ms more reaction costs (v_h + v_r) * 0.05 m
    later = protective_separation_distance(
        v_r=0.5, T_r=0.15, T_s=0.3, stopping_distance=0.10, Z_d=0.05, Z_r=0.01
    )
    assert later.total - sp.total == pytest.approx((1.6 + 0.5) * 0.05, abs=1e-12)
