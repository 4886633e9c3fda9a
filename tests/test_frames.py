"""server/frames.py: set, compose along any path, invert, staleness, history, path rule, expiry."""

from __future__ import annotations

import itertools
import threading

import numpy as np
import pytest

from server import transforms as tf
from server.frames import (
    EdgeExpired,
    FrameError,
    FrameGraph,
    NoPath,
    OutsideHistory,
    StaleTransform,
    UnknownFrame,
)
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


# -- history, interpolation, path rule, expiry (issue 9 item 7) -----------------------------------


def moving_pose(t: float, axis: np.ndarray, omega: float, v: np.ndarray) -> np.ndarray:
    """Ground truth: constant rotation rate about a fixed axis, constant velocity."""
    T = tf.rot_axis(axis, omega * t)
    T[:3, 3] = v * t
    return T


def quat_slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Independent slerp (Shoemake 1985): q(u) = sin((1-u)θ)/sin θ q0 + sin(uθ)/sin θ q1."""
    if np.dot(q0, q1) < 0:
        q1 = -q1
    theta = np.arccos(np.clip(np.dot(q0, q1), -1.0, 1.0))
    if theta < 1e-12:
        return q0
    return (np.sin((1 - u) * theta) * q0 + np.sin(u * theta) * q1) / np.sin(theta)


def test_history_arguments_are_checked() -> None:
    with pytest.raises(ValueError):
        FrameGraph(history=-1.0)
    g = FrameGraph(FakeClock())
    with pytest.raises(FrameError):
        g.set("N", "O_tool", np.eye(4), ttl=0.0)
    with pytest.raises(FrameError):
        g.set("N", "O_tool", np.eye(4), stamp=float("nan"))
    g.set("N", "O_tool", np.eye(4), stamp=100.0)
    with pytest.raises(FrameError):
        g.get("N", "O_tool", at=float("inf"))


def test_interpolation_matches_a_known_motion() -> None:
    """Samples of an exactly known motion at 60 Hz with jittered stamps; queries in between.

    Rotation about a fixed axis at a constant rate is exactly what slerp produces, and constant
    velocity is exactly linear, so the only error is floating point (atol 1e-9 m / rad)."""
    rng = np.random.default_rng(11)
    clock = FakeClock()
    g = FrameGraph(clock)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    omega, v = 1.3, rng.uniform(-0.2, 0.2, 3)  # rad/s, m/s: 22 mrad and 3 mm per sample
    stamps = 100.0 + np.arange(60) / 60.0 + rng.uniform(-2e-3, 2e-3, 60)
    for s in stamps:
        g.set("N", "O_tool", moving_pose(s - 100.0, axis, omega, v), stamp=s, source="ndi")
    clock.t = stamps[-1] + 0.5
    for at in rng.uniform(stamps[0], stamps[-1], 200):
        got = g.get("N", "O_tool", at=at)
        np.testing.assert_allclose(got.T, moving_pose(at - 100.0, axis, omega, v), atol=1e-9)
        assert got.stamp == at
        inv = g.get("O_tool", "N", at=at).T
        np.testing.assert_allclose(inv, tf.invert(got.T), atol=1e-12)
    # the latest value without `at`, as before
    np.testing.assert_allclose(
        g.get("N", "O_tool").T, moving_pose(stamps[-1] - 100.0, axis, omega, v), atol=1e-12
    )


def test_interpolation_cross_checked_with_quaternion_slerp() -> None:
    rng = np.random.default_rng(12)
    g = FrameGraph(FakeClock())
    a, b = random_pose(rng), random_pose(rng)
    g.set("robot_base", "flange", a, stamp=10.0)
    g.set("robot_base", "flange", b, stamp=10.2)
    qa, qb = tf.matrix_to_quat(a), tf.matrix_to_quat(b)
    for u in rng.uniform(0, 1, 20):
        got = g.get("robot_base", "flange", at=10.0 + 0.2 * u).T
        want = tf.from_pos_quat((1 - u) * a[:3, 3] + u * b[:3, 3], quat_slerp(qa, qb, u))
        np.testing.assert_allclose(got, want, atol=1e-9)


def test_pairing_two_devices_at_one_instant() -> None:
    """A headset sample (50 Hz) and a tracker sample (60 Hz) composed at the same stamp."""
    rng = np.random.default_rng(13)
    clock = FakeClock()
    g = FrameGraph(clock)
    ax1, ax2 = (x / np.linalg.norm(x) for x in rng.normal(size=(2, 3)))
    v1, v2 = rng.uniform(-0.1, 0.1, (2, 3))
    for s in 100.0 + np.arange(50) / 50.0:
        g.set("W", "H", moving_pose(s - 100, ax1, 0.7, v1), stamp=s, source="hmd:a")
    for s in 100.005 + np.arange(60) / 60.0:
        g.set("N", "O_holo", moving_pose(s - 100, ax2, -0.4, v2), stamp=s, source="ndi")
    g.set("O_holo", "H", tf.translation(0.01, 0.02, 0.03), source="hmd-calibration", static=True)
    clock.t = 101.5
    at = 100.5123
    got = g.get("W", "N", at=at)
    want = (
        moving_pose(at - 100, ax1, 0.7, v1)
        @ tf.invert(tf.translation(0.01, 0.02, 0.03))
        @ tf.invert(moving_pose(at - 100, ax2, -0.4, v2))
    )
    np.testing.assert_allclose(got.T, want, atol=1e-9)
    assert got.path == ("W", "H", "O_holo", "N")


def test_outside_history_says_by_how_much_and_history_is_bounded() -> None:
    clock = FakeClock()
    g = FrameGraph(clock)  # default history: 2 s
    for k in range(301):  # 3 s at 100 Hz
        g.set("N", "O_ref", tf.translation(k * 1e-3, 0, 0), stamp=100.0 + k / 100)
    h = g.history("N", "O_ref")
    assert h[-1].stamp == 103.0 and 100.99 <= h[0].stamp <= 101.0 and len(h) <= 202
    with pytest.raises(OutsideHistory) as e:
        g.get("N", "O_ref", at=100.5)
    assert e.value.side == "before" and e.value.by == pytest.approx(0.5)
    assert "500.0 ms before the oldest sample" in str(e.value)
    with pytest.raises(OutsideHistory) as e:
        g.get("N", "O_ref", at=103.025)
    assert e.value.side == "after" and e.value.by == pytest.approx(0.025)
    # within a stated tolerance the nearest sample holds
    got = g.get("N", "O_ref", at=103.025, tolerance=0.03)
    assert got.T[0, 3] == pytest.approx(0.3) and got.stamp == 103.0
    # a query at a sample's own stamp returns that sample
    assert g.get("N", "O_ref", at=102.0).T[0, 3] == pytest.approx(0.2)
    # static edges hold at every time
    g.set("O_ref", "MRI", tf.translation(0, 1, 0), static=True)
    assert g.get("N", "MRI", at=102.005).T[1, 3] == pytest.approx(1.0)


def test_max_age_applies_to_the_query_time() -> None:
    clock = FakeClock()
    g = FrameGraph(clock, history=10.0)
    for s in (100.0, 100.01, 100.02, 100.5):  # a 480 ms gap after 100.02
        g.set("N", "O_head", np.eye(4), stamp=s)
    clock.t = 105.0  # now is long after: only the query time counts
    g.get("N", "O_head", at=100.015, max_age=0.02)
    with pytest.raises(StaleTransform) as e:
        g.get("N", "O_head", at=100.3, max_age=0.1)  # the newest sample before is 280 ms older
    assert e.value.age == pytest.approx(0.28)
    with pytest.raises(StaleTransform):
        g.get("N", "O_head", max_age=0.1)  # without `at`: against now, as before


def test_an_older_sample_goes_into_history_only() -> None:
    g = FrameGraph(FakeClock())
    g.set("N", "O_tool", tf.translation(1, 0, 0), stamp=100.0)
    g.set("N", "O_tool", tf.translation(3, 0, 0), stamp=100.2)
    g.set("N", "O_tool", tf.translation(2, 0, 0), stamp=100.1)  # late
    assert g.get("N", "O_tool").T[0, 3] == 3.0
    assert [e.stamp for e in g.history("N", "O_tool")] == [100.0, 100.1, 100.2]
    assert g.get("N", "O_tool", at=100.15).T[0, 3] == pytest.approx(2.5)


def hand_eye_graph(names: dict[str, str], clock: FakeClock) -> FrameGraph:
    """The cycle hand-eye calibration adds: N - robot_base (static) closes N-O_tool-tcp-flange."""
    rng = np.random.default_rng(21)
    T = {k: random_pose(rng) for k in ("base_flange", "flange_tcp", "otool_tcp", "N_otool")}
    g = FrameGraph(clock)
    n = names
    g.set(n["robot_base"], n["flange"], T["base_flange"], stamp=clock.t, source="iiwa")
    g.set(n["flange"], n["tool_tcp"], T["flange_tcp"], source="tool", static=True)
    g.set(n["O_tool"], n["tool_tcp"], T["otool_tcp"], source="pivot", static=True)
    g.set(n["N"], n["O_tool"], T["N_otool"], stamp=clock.t, source="ndi")
    # hand-eye: consistent with the loop, so every path gives the same answer
    T_N_base = T["N_otool"] @ T["otool_tcp"] @ tf.invert(T["base_flange"] @ T["flange_tcp"])
    g.set(n["N"], n["robot_base"], T_N_base, source="calibration:hand-eye", static=True)
    return g


IDENTITY_NAMES = {k: k for k in ("N", "robot_base", "flange", "tool_tcp", "O_tool")}
# the same graph with names whose alphabetical order is reversed: the rule must not care
RENAMED = {
    "N": "zN",
    "robot_base": "y_base",
    "flange": "b_flange",
    "tool_tcp": "a_tcp",
    "O_tool": "x",
}


@pytest.mark.parametrize("names", [IDENTITY_NAMES, RENAMED])
def test_a_cycle_prefers_static_edges_then_fewer_edges(names: dict[str, str]) -> None:
    clock = FakeClock()
    g = hand_eye_graph(names, clock)
    n = names
    # N <- tool_tcp: via O_tool is 1 dynamic + 1 static; via robot_base/flange 1 dynamic + 2 static
    assert g.get(n["N"], n["tool_tcp"]).path == (n["N"], n["O_tool"], n["tool_tcp"])
    # N <- flange: N-base-flange (1 dynamic, 2 edges) beats N-O_tool-tcp-flange (1 dynamic, 3)
    assert g.get(n["N"], n["flange"]).path == (n["N"], n["robot_base"], n["flange"])
    # O_tool <- robot_base: O_tool-N-base and O_tool-tcp-flange-base both hold one measured edge
    # (N <- O_tool, robot_base <- flange), so the fewest edges decide: via N
    assert g.get(n["O_tool"], n["robot_base"]).path == (n["O_tool"], n["N"], n["robot_base"])
    # every path of a consistent loop gives the same transform
    direct = g.get(n["N"], n["flange"]).T
    around = g.get(n["N"], n["tool_tcp"]).T @ g.get(n["tool_tcp"], n["flange"]).T
    np.testing.assert_allclose(direct, around, atol=1e-9)


def test_static_edges_are_preferred_over_a_shorter_measured_path() -> None:
    clock = FakeClock()
    g = FrameGraph(clock)
    g.set("O_head", "O_ref", tf.translation(9, 9, 9), stamp=clock.t, source="ndi")  # 1 dynamic
    g.set("O_head", "MRI", tf.translation(1, 0, 0), static=True)  # 2 static
    g.set("MRI", "O_ref", tf.translation(0, 1, 0), static=True)
    got = g.get("O_head", "O_ref")
    assert got.path == ("O_head", "MRI", "O_ref") and got.stamp == float("inf")
    np.testing.assert_allclose(got.T[:3, 3], [1, 1, 0], atol=1e-12)
    g.remove("MRI", "O_ref")
    assert g.get("O_head", "O_ref").path == ("O_head", "O_ref")
    g.set("MRI", "O_ref", tf.translation(0, 1, 0), static=True)
    assert g.get("O_head", "O_ref").path == ("O_head", "MRI", "O_ref")
    # the direct edge becomes a calibration: now the shorter all-static path wins
    g.set("O_head", "O_ref", tf.translation(1, 1, 0), static=True)
    assert g.get("O_head", "O_ref").path == ("O_head", "O_ref")


def test_equal_paths_keep_the_earlier_declared_route() -> None:
    """Two equally good routes: the one made of earlier-declared edges wins, whatever the names."""
    for first, second in (("A", "B"), ("B", "A")):
        g = FrameGraph(FakeClock())
        g.set("N", first, tf.translation(1, 0, 0), static=True)
        g.set(first, "MRI", np.eye(4), static=True)
        g.set("N", second, tf.translation(2, 0, 0), static=True)
        g.set(second, "MRI", np.eye(4), static=True)
        assert g.get("N", "MRI").path == ("N", first, "MRI")
        # updating an edge keeps its declaration: the route does not move
        g.set("N", second, tf.translation(3, 0, 0), static=True)
        assert g.get("N", "MRI").path == ("N", first, "MRI")


def test_a_silent_source_expires_instead_of_ageing() -> None:
    clock = FakeClock()
    g = FrameGraph(clock)
    g.set("N", "O_holo", np.eye(4), stamp=clock.t, source="ndi")
    g.set("W", "H", tf.translation(0, 1.6, 0), stamp=clock.t, source="hmd:alice", ttl=0.5)
    g.set("O_holo", "H", np.eye(4), static=True)
    clock.t += 0.4
    assert g.try_get("W", "N") is not None
    clock.t += 0.2  # the headset client went away 600 ms ago
    with pytest.raises(EdgeExpired) as e:
        g.get("W", "N")
    assert e.value.edge == "W <- H" and "hmd:alice" in str(e.value) and "ttl 500 ms" in str(e.value)
    assert g.is_stale("W", "N", max_age=10.0) and g.try_get("W", "N") is None
    assert [s["expired"] for s in g.status() if s["child"] == "H" and s["parent"] == "W"] == [True]
    # a new sample revives it
    g.set("W", "H", tf.translation(0, 1.6, 0), stamp=clock.t, source="hmd:alice", ttl=0.5)
    assert g.try_get("W", "N") is not None
    clock.t += 1.0
    assert [(e.parent, e.child) for e in g.prune_expired()] == [("W", "H")]
    assert g.edge("W", "H") is None and g.edge("N", "O_holo") is not None


def test_an_expired_edge_is_avoided_when_a_cycle_offers_another_path() -> None:
    clock = FakeClock()
    g = FrameGraph(clock)
    g.set("N", "O_ref", tf.translation(1, 0, 0), stamp=clock.t, ttl=0.1)  # short path
    g.set("N", "O_head", tf.translation(0, 1, 0), stamp=clock.t, ttl=10.0)
    g.set("O_head", "O_ref", tf.translation(1, -1, 0), static=True)
    assert g.get("N", "O_ref").path == ("N", "O_ref")
    clock.t += 0.2
    got = g.get("N", "O_ref")
    assert got.path == ("N", "O_head", "O_ref")
    np.testing.assert_allclose(got.T[:3, 3], [1, 0, 0], atol=1e-12)


def test_concurrent_writers_and_readers() -> None:
    g = FrameGraph()
    rng = np.random.default_rng(5)
    poses = [random_pose(rng) for _ in range(50)]
    errors: list[BaseException] = []
    read = threading.Event()  # the reader has read once: the writers' second halves overlap it

    def writer() -> None:
        try:
            for k in range(2000):
                g.set("N", "O_tool", poses[k % 50], source="ndi")
                if k == 1000:  # on a busy machine both writers could end before any read
                    read.wait(timeout=30.0)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=writer) for _ in range(2)]
    for t in threads:
        t.start()
    seen = 0
    while any(t.is_alive() for t in threads):
        if (r := g.try_get("O_tool", "N")) is not None:
            tf.validate(r.T)
            seen += 1
            read.set()
    for t in threads:
        t.join()
    assert not errors and seen > 0
    assert len(g.history("N", "O_tool")) <= 4000


def brute_force_path(
    edges: list[tuple[str, str, bool]], target: str, source: str
) -> tuple[str, ...] | None:
    """Independent oracle of the path rule: enumerate every simple path, take the least key
    (dynamic edges, edges, declaration numbers newest first). ``edges`` in declaration order."""
    decl = {frozenset((a, b)): (k, static) for k, (a, b, static) in enumerate(edges)}
    adj: dict[str, list[str]] = {}
    for a, b, _ in edges:
        adj.setdefault(a, []).append(b)
        adj.setdefault(b, []).append(a)
    best: tuple[tuple[int, int, tuple[int, ...]], tuple[str, ...]] | None = None

    def walk(path: list[str]) -> None:
        nonlocal best
        if path[-1] == source:
            info = [decl[frozenset(p)] for p in itertools.pairwise(path)]
            key = (
                sum(not s for _, s in info),
                len(info),
                tuple(sorted((k for k, _ in info), reverse=True)),
            )
            if best is None or key < best[0]:
                best = (key, tuple(path))
            return
        for n in adj.get(path[-1], []):
            if n not in path:
                walk([*path, n])

    walk([target])
    return None if best is None else best[1]


@pytest.mark.parametrize("seed", range(12))
def test_path_rule_matches_a_brute_force_oracle_on_random_cyclic_graphs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    names = ["N", "O_ref", "O_head", "MRI", "O_tool", "tool_tcp", "flange", "robot_base"]
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    chosen = rng.choice(len(pairs), size=11, replace=False)
    clock = FakeClock()
    g = FrameGraph(clock)
    declared: list[tuple[str, str, bool]] = []
    truth: dict[tuple[str, str], np.ndarray] = {}
    for i in chosen:
        a, b = pairs[i]
        if rng.random() < 0.5:
            a, b = b, a
        static = bool(rng.random() < 0.4)
        T = random_pose(rng)
        g.set(a, b, T, stamp=clock.t, static=static)
        declared.append((a, b, static))
        truth[(a, b)] = T
        truth[(b, a)] = tf.invert(T)
    for target in names:
        for source in names:
            if target == source or target not in g.frames() or source not in g.frames():
                continue
            want = brute_force_path(declared, target, source)
            if want is None:
                with pytest.raises(NoPath):
                    g.get(target, source)
                continue
            got = g.get(target, source)
            assert got.path == want
            composed = np.eye(4)
            for a, b in itertools.pairwise(want):
                composed = composed @ truth[(a, b)]
            np.testing.assert_allclose(got.T, composed, atol=1e-9)
