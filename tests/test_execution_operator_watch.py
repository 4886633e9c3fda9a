"""The operator watch's geometry (``server/execution/operator_watch.py``): the robot's link capsules
now and along the rest of a trajectory against the operator's capsules.

Three parts: invalid inputs; synthetic truth (the iiwa's own capsules through forward kinematics
on a seeded straight joint-space path, an operator sphere put at known places); the padding claim
(every capsule between kept samples lies inside the padded kept ones), checked on dense samples.
"""

from __future__ import annotations

import numpy as np
import pytest

from server.avatar import CapsuleSet, pairwise_distances
from server.execution.operator_watch import InvalidWatch, RobotCapsules, SweptPath, watch
from server.planning.robot import LINK_CAPSULES, Kinematics

KIN = Kinematics()
ROBOT = RobotCapsules.of(
    [(int(c.link.split("_")[1]), c.a, c.b, c.radius, c.link) for c in LINK_CAPSULES]
)
Q0 = np.array([0.0, 0.5, 0.0, -1.2, 0.0, 0.9, 0.0])
Q1 = np.array([0.6, 0.8, -0.2, -1.0, 0.3, 0.6, 0.4])


def path(n: int = 401) -> tuple[np.ndarray, np.ndarray]:
    """A straight joint-space move over 4 s, densely sampled: times (n,), poses (n, 9, 4, 4)."""
    s = np.linspace(0.0, 1.0, n)
    times = 4.0 * s
    poses = np.array([KIN.link_poses(Q0 + k * (Q1 - Q0)) for k in s])
    return times, poses


def sphere(p: np.ndarray, r: float, name: str = "hand") -> CapsuleSet:
    return CapsuleSet.of([p], [p], [r], [name])


# -- invalid inputs ------------------------------------------------------------------------------
def test_bad_inputs_are_refused_with_the_figures() -> None:
    times, poses = path(5)
    with pytest.raises(InvalidWatch, match="no capsules"):
        RobotCapsules.of([])
    with pytest.raises(InvalidWatch, match="finite"):
        RobotCapsules.of([(0, (0, 0, np.nan), (0, 0, 1), 0.1, "x")])
    with pytest.raises(InvalidWatch, match="non-negative"):
        RobotCapsules.of([(0, (0, 0, 0), (0, 0, 1), -0.1, "x")])
    with pytest.raises(InvalidWatch, match="L > 7"):
        ROBOT.ends(poses[:, :5])
    with pytest.raises(InvalidWatch, match="3 times for 5"):
        SweptPath.build(times[:3], poses, ROBOT)
    with pytest.raises(InvalidWatch, match="decrease"):
        SweptPath.build(times[::-1], poses, ROBOT)
    with pytest.raises(InvalidWatch, match="step"):
        SweptPath.build(times, poses, ROBOT, step=0.0)
    bad = poses.copy()
    bad[2, 3, 0, 3] = np.inf
    with pytest.raises(InvalidWatch, match="finite"):
        SweptPath.build(times, bad, ROBOT)
    now = ROBOT.place(poses[0])
    with pytest.raises(InvalidWatch, match="separation"):
        watch(sphere(np.zeros(3), 0.1), now, None, 0.0, -0.1)
    with pytest.raises(InvalidWatch, match="t must be finite"):
        watch(sphere(np.zeros(3), 0.1), now, None, np.nan, 0.1)


# -- synthetic truth -----------------------------------------------------------------------------
def test_the_robot_capsules_are_the_link_capsules_through_forward_kinematics() -> None:
    P = KIN.link_poses(Q1)
    now = ROBOT.place(P)
    for k, c in enumerate(LINK_CAPSULES):
        T = P[int(c.link.split("_")[1])]
        np.testing.assert_allclose(now.a[k], T[:3, :3] @ np.asarray(c.a) + T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(now.b[k], T[:3, :3] @ np.asarray(c.b) + T[:3, 3], atol=1e-12)
    assert now.names == tuple(c.link for c in LINK_CAPSULES)


def test_an_operator_on_the_path_ahead_is_an_intrusion_at_its_time_and_not_behind() -> None:
    times, poses = path()
    swept = SweptPath.build(times, poses, ROBOT, step=0.02)
    assert 2 < len(swept) < len(times)  # thinned
    assert 0.0 < swept.pad < 0.03
    # a 2 cm sphere on the flange's position at t = 3 s
    k = int(np.argmin(np.abs(times - 3.0)))
    p = poses[k, 8, :3, 3]
    hand = sphere(p, 0.02)
    now = ROBOT.place(poses[0])
    ahead = watch(hand, now, swept, 0.0, 0.1)
    assert ahead.intrusion and ahead.intrusion_pair is not None
    assert ahead.intrusion_pair[0] == "hand"
    # the earliest dense sample whose unpadded capsules touch the sphere (by brute force): the
    # padded, thinned path finds the intrusion no later, and less than a few steps earlier
    touch = [
        times[i]
        for i in range(len(times))
        if pairwise_distances(hand, ROBOT.place(poses[i])).min() <= 0.0
    ]
    assert touch and touch[0] <= 3.0
    assert ahead.intrusion_at is not None
    assert touch[0] - 0.5 < ahead.intrusion_at <= touch[0]
    assert not ahead.separation_violated  # far from the robot now
    assert "inside the robot's path" in ahead.swept_message()
    assert ahead.separation_message(0.1) == ""
    # once the robot has passed a place, the rest of the path no longer reaches it: the flange's
    # position at t = 0.5 s is last touched at 2.61 s on this path (brute force, above's way)
    k = int(np.argmin(np.abs(times - 0.5)))
    early = sphere(poses[k, 8, :3, 3], 0.02)
    last = max(
        times[i]
        for i in range(len(times))
        if pairwise_distances(early, ROBOT.place(poses[i])).min() <= 0.0
    )
    assert last < 3.0
    behind = watch(early, ROBOT.place(poses[-1]), swept, last + 0.8, 0.0)  # kept steps
    assert not behind.intrusion and behind.path_clearance > 0.0
    assert watch(early, ROBOT.place(poses[0]), swept, 0.0, 0.0).intrusion


def test_the_separation_is_the_distance_to_the_links_now() -> None:
    _, poses = path(41)
    now = ROBOT.place(poses[0])
    p = poses[0, 8, :3, 3] + np.array([0.0, 0.0, 0.5])  # half a metre above the flange
    far = watch(sphere(p, 0.05), now, None, 0.0, 0.1)
    d = float(pairwise_distances(sphere(p, 0.05), now).min())
    assert far.separation == pytest.approx(d, abs=1e-12)
    assert not far.separation_violated and not far.intrusion
    assert far.path_clearance == np.inf  # no path given: not checked
    close = watch(sphere(p, 0.05), now, None, 0.0, d + 0.01)
    assert close.separation_violated
    assert f"{d * 1000:.0f} mm from" in close.separation_message(d + 0.01)


# -- the padding claim ---------------------------------------------------------------------------
@pytest.mark.parametrize("step", [0.01, 0.02, 0.05])
def test_every_dense_sample_lies_inside_the_padded_kept_samples(step: float) -> None:
    """A point on any dense sample's capsule axis is within (its radius + pad) of the same
    capsule's axis at some kept sample: the kept, padded capsules cover the motion between."""
    times, poses = path()
    swept = SweptPath.build(times, poses, ROBOT, step=step)
    a, b = ROBOT.ends(poses)
    K = len(ROBOT.names)
    rest = swept.remaining(0.0)
    rng = np.random.default_rng(7)
    for i in rng.choice(len(times), 40, replace=False):
        s = rng.uniform(0.0, 1.0, K)
        pts = a[i] + s[:, None] * (b[i] - a[i])  # one point per capsule's axis
        probe = CapsuleSet.of(pts, pts, ROBOT.radius, ROBOT.names)
        d = pairwise_distances(probe, rest)  # (K, M * K): surface gaps (negative: overlap)
        for k in range(K):
            same = d[k, k::K]  # the same link at every kept sample
            # gap = delta - r - (r + pad), delta the probe centre's distance to the kept axis:
            # delta <= pad, i.e. the link (radius r) there is inside the padded capsule, iff
            # gap <= -2 r
            assert same.min() <= -2.0 * ROBOT.radius[k] + 1e-9, (i, k, same.min())
