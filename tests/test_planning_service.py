"""The planning service over the protocol, with the simulated iiwa and tracker (protocol 1.8).

Each test drives ``ramsd`` in-process (real TCP, the real FRI process against the simulated
controller, the real NDI driver over a pty, planning in the host's worker processes) the way the
headset does: ``plan_request`` -> ``trajectory_preview`` -> (``edit_waypoint``) ->
``confirm_execute`` -> the ``execution`` topic.

The scene is the built-in TMS scenario with its stand-in primitives (an ellipsoid head at the
scenario's pose in front of the robot, the table), so the workers build it in milliseconds; the
targets come from the scenario's own feasibility search.
"""

from __future__ import annotations

import asyncio
import itertools
import re
import sys
import time
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
import pytest
import pytest_asyncio

from clients.unity_stub import motion, planning
from clients.unity_stub.client import StubClient, StubError
from protocol.version import VERSION
from server import transforms as tf
from server.app import Daemon
from server.planning import scenarios
from server.planning.robot import Kinematics
from tests import robot_rig as rig
from tests.waiting import until

pytestmark = [pytest.mark.timeout(120), pytest.mark.asyncio(loop_scope="module")]

# the planner's own stand-in scene at its scenario's pose (the targets below are made for it),
# whatever registration chain the calibration service seeds: navigation off
STAND_IN = {
    "services.planning.scenario_meshes": "stand_in",
    "services.planning.anatomy_placement": "scenario",
    "services.planning.warm_up": True,
    "services.navigation.enabled": False,
}


@pytest.fixture(scope="module")
def targets() -> list[scenarios.Target]:
    return scenarios.tms_targets(builtin=False, stride=4)


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def daemon(tmp_path_factory: pytest.TempPathFactory) -> AsyncIterator[Daemon]:
    """One daemon for the module (its worker processes start once); each test leaves the robot
    at rest and holds no lease; the test that moves the robot runs last."""
    async with rig.simulated_daemon(tmp_path_factory.mktemp("planning"), **STAND_IN) as d:
        yield d


def sim_q(d: Daemon) -> np.ndarray:
    assert d.world is not None
    return np.asarray(d.world.joint_positions(), dtype=np.float64)


def pose_msg(T: np.ndarray, frame: str = "robot_base") -> dict[str, Any]:
    p, q = tf.to_pos_quat(T)
    return {"position": p, "orientation": q, "frame": frame}


def matrix(pa: dict[str, Any]) -> np.ndarray:
    return tf.from_pos_quat(pa["p"], pa["q"])


async def test_an_edited_waypoint_gives_a_new_preview_that_supersedes_the_old(
    daemon: Daemon, targets: list[scenarios.Target]
) -> None:
    d = daemon
    ex = d.services["execution"]
    async with rig.operator(d.port) as op:
        first = await planning.plan(op, pose=pose_msg(targets[0].T_base_tcp))
        wp = first["waypoints"][1]
        moved = list(np.asarray(wp["q"]) + np.array([0.08, -0.05, 0.0, 0.05, 0.0, 0.0, 0.0]))
        second = await planning.edit(op, first, 1, joints=moved)
        assert second["type"] == "trajectory_preview"
        assert second["plan_id"] != first["plan_id"] and second["supersedes"] == first["plan_id"]
        np.testing.assert_allclose(second["waypoints"][1]["q"], moved, atol=1e-9)
        # the rest of the plan is kept: same start, same final pose
        np.testing.assert_allclose(second["start"], first["start"], atol=1e-12)
        np.testing.assert_allclose(matrix(second["target"]), matrix(first["target"]), atol=1e-12)
        assert ex.plan_state(first["plan_id"]).value == "superseded"  # type: ignore[attr-defined]
        # a Cartesian edit: waypoint 1's TCP 3 cm higher
        T = matrix(second["waypoints"][1]["tcp"]) @ np.eye(4)
        T[2, 3] += 0.03
        third = await planning.edit(op, second, 1, pose=pose_msg(T))
        np.testing.assert_allclose(matrix(third["waypoints"][1]["tcp"]), T, atol=1e-6)
        assert third["supersedes"] == second["plan_id"]
        # the superseded plans can be neither confirmed nor edited
        with pytest.raises(StubError) as e:
            await motion.confirm(op, first)
        assert e.value.code == "refused" and "not_latest" in e.value.message
        with pytest.raises(StubError) as e:
            await planning.edit(op, second, 1, joints=moved)
        assert e.value.code == "refused" and "superseded" in e.value.message
        # edits that cannot apply change nothing
        for msg, code in (
            ({"index": 0, "joints": moved}, "invalid_message"),  # the start is fixed
            ({"index": 99, "joints": moved}, "invalid_message"),
            ({"index": 1}, "invalid_message"),
            ({"index": 1, "joints": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 9.0]}, "refused"),  # limits
        ):
            req = {"type": "edit_waypoint", "plan_id": third["plan_id"], **msg}
            with pytest.raises(StubError) as e:
                await op.request(req, timeout=30.0)
            assert e.value.code == code, msg
        assert ex.lifecycle.latest == third["plan_id"]  # type: ignore[attr-defined]


async def test_a_1_12_client_gets_the_preview_one_object_per_sample_a_1_13_one_list_per_quantity(
    daemon: Daemon, targets: list[scenarios.Target]
) -> None:
    d = daemon
    target = targets[1].T_base_tcp
    for version, form in (("1.12", "samples"), (VERSION, "motion")):
        async with rig.operator(d.port, f"op-{version}", version=version) as op:
            preview = await planning.plan(op, pose=pose_msg(target))
            assert form in preview and len(set(preview) & {"samples", "motion"}) == 1, version
            # the same motion whichever the form: from the start to the target, nine links
            samples = planning.samples(preview)
            assert samples[0]["t"] == 0.0
            assert samples[-1]["t"] == pytest.approx(preview["duration_s"])
            assert all(b["t"] > a["t"] for a, b in itertools.pairwise(samples))
            np.testing.assert_allclose(matrix(samples[-1]["tcp"]), target, atol=1e-6)
            assert {len(s["links"]) for s in samples} == {9}
            for s in samples[:: max(1, len(samples) // 5)]:
                np.testing.assert_allclose(
                    matrix(s["links"][-1]), Kinematics().fk(s["q"]), atol=1e-6
                )
    # what the daemon keeps (and draws in Foxglove) is the compact form
    latest = d.services["planning"].latest_preview  # type: ignore[attr-defined]
    assert latest.motion is not None and latest.samples is None


async def test_hostile_or_unreachable_requests_are_refused_and_change_nothing(
    daemon: Daemon, targets: list[scenarios.Target]
) -> None:
    d = daemon
    ex = d.services["execution"]
    latest = ex.lifecycle.latest  # type: ignore[attr-defined]
    failed = d.services["planning"].counters.failed  # type: ignore[attr-defined]
    good = pose_msg(targets[0].T_base_tcp)
    far = pose_msg(tf.translation(2.0, 0.0, 0.5))
    async with rig.operator(d.port) as op:
        for msg, code, words in (
            ({"pose": {**good, "orientation": [0, 0, 0, 2.0]}}, "invalid_pose", ""),
            ({"pose": {**good, "position": [0.5, 0.0]}}, "invalid_message", ""),
            ({"pose": good, "target": "navigation"}, "invalid_message", "exactly one"),
            ({}, "invalid_message", "exactly one"),
            ({"target": "elsewhere"}, "invalid_message", ""),
            ({"pose": good, "speed_factor": 0.0}, "invalid_message", ""),
            ({"pose": {**good, "frame": "nowhere"}}, "unknown_frame", "nowhere"),
            ({"pose": far}, "refused", "out_of_reach"),
            ({"target": "navigation"}, "refused", "navigation"),
        ):
            with pytest.raises(StubError) as e:
                await op.request({"type": "plan_request", **msg}, timeout=30.0)
            assert e.value.code == code, msg
            assert words in e.value.message, (msg, e.value.message)
        assert (await op.ping())["type"] == "pong"
    assert ex.lifecycle.latest == latest  # type: ignore[attr-defined]
    assert d.services["planning"].counters.failed == failed + 1  # type: ignore[attr-defined]


async def test_only_the_lease_holder_plans_and_old_clients_never_see_the_family(
    daemon: Daemon, targets: list[scenarios.Target]
) -> None:
    d = daemon
    latest = d.services["execution"].lifecycle.latest  # type: ignore[attr-defined]
    good = pose_msg(targets[0].T_base_tcp)
    async with (
        rig.operator(d.port, "op") as op,
        rig.operator(d.port, "op2") as op2,
        StubClient(port=d.port, name="viewer") as viewer,
        StubClient(port=d.port, name="old", role="viewer", version="1.5") as old,
    ):
        for who, code in ((viewer, "forbidden"), (op2, "lease_held")):
            for req in (
                {"type": "plan_request", "pose": good},
                {"type": "cancel_plan"},
                {"type": "edit_waypoint", "plan_id": "ab", "index": 1, "joints": [0.0] * 7},
            ):
                with pytest.raises(StubError) as e:
                    await who.request(req)
                assert e.value.code == code, (who.name, req)
        assert old.welcome is not None and "planning" not in old.welcome["topics"]
        assert "planning" in (op.welcome or {})["topics"]
        with pytest.raises(StubError) as e:
            await old.subscribe("planning")
        assert e.value.code == "unknown_topic"
        # an operator speaking 1.5 holding the lease: the request type is not in its version
        await op.request({"type": "release_lease"})
        async with rig.operator(d.port, "old-op", version="1.5") as old_op:
            await motion.take_lease(old_op)
            with pytest.raises(StubError) as e:
                await old_op.request({"type": "plan_request", "pose": good})
            assert e.value.code == "unknown_type" and "1.8" in e.value.message
    assert d.services["execution"].lifecycle.latest == latest  # type: ignore[attr-defined]


async def test_a_newer_request_or_cancel_plan_cancels_the_running_one(
    daemon: Daemon, targets: list[scenarios.Target]
) -> None:
    d = daemon
    a, b = (pose_msg(t.T_base_tcp) for t in targets[:2])
    async with rig.operator(d.port) as op:
        jobs = await op.subscribe("planning")
        first, second = await asyncio.gather(
            planning.plan(op, pose=a), planning.plan(op, pose=b), return_exceptions=True
        )
        assert isinstance(first, StubError), first
        assert first.code == "refused" and first.message.startswith("cancelled")
        assert "newer plan_request" in first.message
        assert isinstance(second, dict) and second["type"] == "trajectory_preview"
        states = []
        while len(states) < 4:
            m = await jobs.next(timeout=10.0)
            states.append((m["request_id"], m["state"]))
        ids = sorted({i for i, _ in states})
        assert states.count((ids[0], "cancelled")) == 1
        assert (ids[1], "previewed") in states
        # cancel_plan with nothing running says so; while a job runs it cancels it
        assert (await planning.cancel(op)).get("cancelled") is None
        running = asyncio.ensure_future(planning.plan(op, pose=a))
        await until(lambda: d.services["planning"]._job is not None, 10.0, "the job to start")  # type: ignore[attr-defined]
        ack = await planning.cancel(op)
        assert ack.get("cancelled") is not None
        with pytest.raises(StubError) as e:
            await running
        assert e.value.code == "refused" and "cancel_plan" in e.value.message
        assert d.services["execution"].lifecycle.latest == second["plan_id"]  # type: ignore[attr-defined]


def calibrate_from_truth(d: Daemon, *, patient: bool = False) -> None:
    """The calibration service's results, exact: hand-eye, the headset's world, the patient."""
    w = d.world
    assert w is not None
    truth = "test: simulated truth"
    d.frames.set("N", "robot_base", w.T_N_robot_base, static=True, source=truth)
    d.frames.set("N", "W", w.T_N_W, static=True, source=truth)
    if patient:
        d.frames.set("O_head", "MRI", w.T_O_head_MRI, static=True, source=truth)


def hand_at(p_W: np.ndarray) -> dict[str, Any]:
    """A right hand (OpenXR joints, W) with its palm at ``p_W`` and the index finger beside it."""
    ident = [0.0, 0.0, 0.0, 1.0]

    def joint(p: np.ndarray) -> dict[str, Any]:
        return {"position": [float(v) for v in p], "orientation": ident, "radius": 0.01}

    return {
        "joints": {
            "wrist": joint(p_W - np.array([0.0, 0.0, 0.04])),
            "middle_proximal": joint(p_W + np.array([0.0, 0.0, 0.04])),
            "index_proximal": joint(p_W + np.array([0.02, 0.0, 0.04])),
            "index_tip": joint(p_W + np.array([0.02, 0.0, 0.10])),
        }
    }


async def test_a_hand_moved_into_the_path_after_the_preview_refuses_the_confirm(
    daemon: Daemon, targets: list[scenarios.Target]
) -> None:
    d = daemon
    target = targets[0].T_base_tcp
    stats = d.services["planning"].counters  # type: ignore[attr-defined]
    before = (stats.revalidations, stats.revalidation_refusals)
    calibrate_from_truth(d)
    q0 = sim_q(d)
    T_base_W = d.frames.get("robot_base", "W").T
    async with rig.operator(d.port) as op:
        await op.subscribe("execution")
        preview = await planning.plan(op, pose=pose_msg(target))
        assert preview["operator_shapes"] == 0  # no headset streaming yet
        # the operator reaches in: the palm where the flange passes a third of the way
        s = planning.samples(preview)[len(planning.samples(preview)) // 3]
        p_base = matrix(s["links"][-1])[:3, 3]
        p_W = (tf.invert(T_base_W) @ np.append(p_base, 1.0))[:3]
        head = {"position": [0.0, 0.0, 0.0], "orientation": [0.0, 0.0, 0.0, 1.0], "frame": "W"}
        await op.send(
            {"type": "hmd_pose", "stamp": time.time(), "head": head, "right": hand_at(p_W)}
        )
        await until(
            lambda: d.services["hmd"].latest_fresh() is not None,  # type: ignore[attr-defined]
            5.0,
            "the headset sample",
        )
        with pytest.raises(StubError) as e:
            await motion.confirm(op, preview)
        assert e.value.code == "refused"
        # the planning scene's re-check, or (the avatar service on) the execution service's
        # operator watch at confirm: the hand's arm is in the path
        assert e.value.message.startswith(
            ("scene: the motion now collides", "inputs_unhealthy: the operator's")
        ), e.value.message
        assert "operator" in e.value.message
        by_scene = e.value.message.startswith("scene:")
        sub = op.subscription("execution")
        assert sub is not None
        m = await sub.next(timeout=5.0)
        while m["plan_id"] != preview["plan_id"] or m["state"] == "previewed":
            m = await sub.next(timeout=5.0)
        assert m["state"] == "refused" and m["code"] in ("scene", "inputs_unhealthy"), m
        await asyncio.sleep(0.2)
        np.testing.assert_allclose(sim_q(d), q0, atol=1e-6)  # nothing moved
        # planned again with the hand there: the plan goes around it (or says why not)
        await op.send(
            {"type": "hmd_pose", "stamp": time.time(), "head": head, "right": hand_at(p_W)}
        )
        try:
            again = await planning.plan(op, pose=pose_msg(target))
        except StubError as err:
            assert err.code == "refused" and ":" in err.message
        else:
            assert again["operator_shapes"] >= 3  # head sphere, palm, index finger
            operator = next(c for c in again["clearances"] if c["obstacle"] == "operator")
            assert operator["distance_m"] > 0.0
        # the hand leaves: the next samples carry none
        await op.send({"type": "hmd_pose", "stamp": time.time(), "head": head})
    # the headset falls silent: planning plans around the lost operator's conservative volume
    # for two seconds, then takes them to have left the scene
    avatar = d.services["avatar"]
    await until(lambda: avatar.state.stale, 5.0, "the avatar to turn stale")  # type: ignore[attr-defined]
    assert [s.name for s in avatar.planning_shapes()] == ["conservative"]  # type: ignore[attr-defined]
    await until(lambda: avatar.planning_shapes() == (), 5.0, "the operator out of the scene")  # type: ignore[attr-defined]
    # the planning scene's re-check ran; the reply names the scene when only it refused (the
    # lifecycle reports the operator watch's unhealthy inputs first when both refuse)
    assert stats.revalidations == before[0] + 1
    assert stats.revalidation_refusals - before[1] in ((1,) if by_scene else (0, 1))


async def rams_stub(port: int, *args: str) -> tuple[int, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "clients.unity_stub.cli",
        "--port",
        str(port),
        "--name",
        "by-hand",
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    out, err = await asyncio.wait_for(proc.communicate(), 60.0)
    assert proc.returncode is not None
    return proc.returncode, out.decode() + err.decode()


async def test_rams_stub_plan_and_edit_by_hand(
    daemon: Daemon, targets: list[scenarios.Target]
) -> None:
    d = daemon
    p, q = tf.to_pos_quat(targets[0].T_base_tcp)
    code, text = await rams_stub(d.port, "plan", "--pose", *map(str, p + q), "--no-confirm")
    assert code == 0, text
    m = re.search(r"plan ([0-9a-f]{16}): tms placement", text)
    assert m is not None, text
    assert "editable waypoints" in text and "clearance to table" in text
    plan_id = m.group(1)
    wp = d.services["planning"]._owned[plan_id].plan.waypoints[1]  # type: ignore[attr-defined]
    moved = [f"{v:.6f}" for v in wp + np.array([0.05, 0, 0, 0, 0, 0, 0])]
    code, text = await rams_stub(
        d.port, "edit", plan_id, "1", "--joints", *moved, "--rad", "--no-confirm"
    )
    assert code == 0, text
    assert f"replaces {plan_id}" in text
    code, text = await rams_stub(d.port, "plan", "--pose", "3", "0", "0.5", "0", "0", "0", "1")
    assert code == 1 and "refused: refused: out_of_reach" in text, text


async def test_plan_preview_confirm_places_the_coil_and_the_tracker_follows(
    daemon: Daemon, targets: list[scenarios.Target]
) -> None:
    d = daemon
    target = targets[0].T_base_tcp
    q0 = sim_q(d)
    headset = rig.Headset()  # placements watch the operator's avatar: the headset streams
    async with rig.operator(d.port) as op:
        await op.subscribe("execution")
        stream = asyncio.ensure_future(headset.run(op))
        await until(lambda: rig.avatar_current(d), 10.0, "a fresh avatar")
        preview = await planning.plan(op, pose=pose_msg(target))
        assert preview["operator_shapes"] == 8  # the avatar's sphere and seven capsules
        assert preview["type"] == "trajectory_preview" and len(preview["plan_id"]) == 16
        # the preview: times from 0, the final TCP at the target, the approach split
        samples = planning.samples(preview)
        assert samples[0]["t"] == 0.0
        assert samples[-1]["t"] == pytest.approx(preview["duration_s"])
        np.testing.assert_allclose(samples[0]["q"], q0, atol=2e-3)
        np.testing.assert_allclose(matrix(samples[-1]["tcp"]), target, atol=1e-6)
        np.testing.assert_allclose(matrix(preview["target"]), target, atol=1e-9)
        pre = matrix(preview["pre_placement"])
        np.testing.assert_allclose(
            pre[:3, 3], target[:3, 3] - 0.05 * target[:3, 2], atol=1e-9
        )  # 5 cm back along the tool axis
        assert 0.0 < preview["approach_start_s"] < preview["duration_s"]
        split = min(samples, key=lambda s: abs(s["t"] - preview["approach_start_s"]))
        assert np.linalg.norm(matrix(split["tcp"])[:3, 3] - pre[:3, 3]) < 0.01
        # link poses: the flange (last) of every sample is the FK of its joints
        kin = Kinematics()
        for s in samples[:: max(1, len(samples) // 10)]:
            assert len(s["links"]) == 9
            np.testing.assert_allclose(matrix(s["links"][-1]), kin.fk(s["q"]), atol=1e-6)
        assert {c["obstacle"] for c in preview["clearances"]} >= {"anatomy", "table"}
        table = next(c for c in preview["clearances"] if c["obstacle"] == "table")
        assert table["distance_m"] > 0.01  # the world margin held everywhere
        assert preview["waypoints"][0]["index"] == 0 and len(preview["waypoints"]) >= 3
        await asyncio.sleep(0.2)
        np.testing.assert_allclose(sim_q(d), q0, atol=1e-6)  # a preview moves nothing
        # confirm through the execution service's lifecycle
        await until(lambda: rig.avatar_current(d), 10.0, "a fresh avatar")
        started = await motion.confirm(op, preview)
        assert started["plan_id"] == preview["plan_id"]
        final = await motion.follow(op, preview["plan_id"], timeout=60.0)
        headset.running = False
        await stream
        assert final["state"] == "done", final
        assert d.services["execution"].watch_checks > 10  # type: ignore[attr-defined]
    q = await rig.at_rest(lambda: sim_q(d))
    np.testing.assert_allclose(q, preview["goal"], atol=2e-3)
    # the tracker sees the tool marker where the flange now is
    assert d.world is not None
    T_N_flange = d.world.T_N_robot_base @ kin.fk(q)
    expected = T_N_flange @ d.world.T_flange_O_tool
    await until(
        lambda: (
            (e := d.frames.edge("N", "O_tool")) is not None
            and np.linalg.norm(e.T[:3, 3] - expected[:3, 3]) < 1e-3
        ),
        5.0,
        "the tracked tool marker at the flange's new pose",
    )
