"""Human-aware execution over the protocol: the operator reaches into a confirmed placement's path.

``ramsd`` with the simulated robot and tracker and the planner's stand-in TMS scene; the stub
client plays the headset (a standing operator streamed at 60 Hz, hands packed) and the operator's
requests. The truth is the simulated world: the operator's true shapes are the avatar of the
streamed sample without margin, placed by the true ``robot_base <- W``; the robot's are its link
capsules at the simulated joints.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import pytest_asyncio

from clients.unity_stub import motion, planning
from clients.unity_stub.client import StubError
from clients.unity_stub.scenarios import DEFAULT_PATIENT_IN_W, SCENARIOS
from protocol.messages import HmdPose
from server import transforms as tf
from server.app import Daemon
from server.avatar import BodyDimensions, CapsuleSet, avatar_from_hmd, minimum_separation, transform
from server.planning import scenarios
from server.planning.robot import LINK_CAPSULES, Kinematics
from server.services.avatar import _hand
from server.wire import matrix_of
from tests import robot_rig as rig
from tests.waiting import until

pytestmark = [pytest.mark.timeout(180), pytest.mark.asyncio(loop_scope="module")]

STAND_IN = {
    "services.planning.scenario_meshes": "stand_in",
    "services.planning.warm_up": True,
    "services.navigation.enabled": False,
    # on a loaded 2-core machine the simulated controller trails the commands by up to about
    # 0.05 rad; these tests are about the operator watch, not about the tracking deviation
    "services.execution.joint_deviation_tolerance": 0.1,
}
TRUE_DIMS = BodyDimensions.for_height(1.75, 0.0)  # the operator's body, no margin


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def daemon(tmp_path_factory: pytest.TempPathFactory) -> AsyncIterator[Daemon]:
    async with rig.simulated_daemon(tmp_path_factory.mktemp("avatar_exec"), **STAND_IN) as d:
        yield d


def true_operator(msg: dict[str, Any], T_base_W: np.ndarray) -> CapsuleSet:
    m = HmdPose.model_validate(msg)
    av = avatar_from_hmd(
        matrix_of(m.head), _hand(m.left, "left"), _hand(m.right, "right"), TRUE_DIMS
    )
    return CapsuleSet.from_shapes(transform(av, T_base_W, "robot_base").shapes)


def robot_links(kin: Kinematics, q: np.ndarray) -> CapsuleSet:
    P = kin.link_poses(q)
    a, b, r = [], [], []
    for c in LINK_CAPSULES:
        T = P[int(c.link.split("_")[1])]
        a.append(T[:3, :3] @ np.asarray(c.a) + T[:3, 3])
        b.append(T[:3, :3] @ np.asarray(c.b) + T[:3, 3])
        r.append(c.radius)
    return CapsuleSet.of(a, b, r, [c.link for c in LINK_CAPSULES])


def sim_q(d: Daemon) -> np.ndarray:
    assert d.world is not None
    return np.asarray(d.world.joint_positions(), dtype=np.float64)


def pose_msg(T: np.ndarray) -> dict[str, Any]:
    p, q = tf.to_pos_quat(T)
    return {"position": p, "orientation": q, "frame": "robot_base"}


async def test_an_operator_reaching_into_the_path_stops_the_placement_before_contact(
    daemon: Daemon,
) -> None:
    d = daemon
    assert d.world is not None
    target = scenarios.tms_targets(builtin=False, stride=4)[0].T_base_tcp
    T_base_W_true = tf.invert(d.world.T_N_robot_base) @ d.world.T_N_W
    kin = Kinematics()
    headset = rig.Headset()
    async with rig.operator(d.port) as op:
        await op.subscribe("execution")
        stream = asyncio.ensure_future(headset.run(op))
        try:
            await until(lambda: rig.avatar_current(d), 10.0, "a fresh avatar")
            preview = await planning.plan(op, pose=pose_msg(target))
            assert preview["operator_shapes"] == 8  # the avatar's sphere and seven capsules
            operator = next(c for c in preview["clearances"] if c["obstacle"] == "operator")
            assert operator["distance_m"] > 0.0
            # the point the flange passes two thirds of the way, in W (the true chain)
            s = planning.samples(preview)[2 * len(planning.samples(preview)) // 3]
            p_base = tf.from_pos_quat(s["links"][-1]["p"], s["links"][-1]["q"])[:3, 3]
            p_W = (tf.invert(T_base_W_true) @ np.append(p_base, 1.0))[:3]
            rest = np.array(SCENARIOS["standing"](0.0, DEFAULT_PATIENT_IN_W).right_wrist)
            q0 = sim_q(d)
            await until(lambda: rig.robot_ready(d), 30.0, "the robot and both markers tracked")
            await until(lambda: rig.avatar_current(d), 10.0, "a fresh avatar")
            await motion.confirm(op, preview)
            await until(lambda: np.max(np.abs(sim_q(d) - q0)) > 0.01, 10.0, "the robot moving")
            # the right hand reaches toward that point at 0.8 m/s and goes on until it is there
            # (the operator does not know the robot stopped); every 5 ms the sent pose and the
            # simulated joints are recorded, the true distance computed afterwards (computing it
            # here would hold the daemon's event loop, which runs in this process). Contact
            # counts while the robot moves, up to when it is at rest: a hand pushed on into the
            # resting robot afterwards is not the robot's doing
            reach = float(np.linalg.norm(p_W - rest))
            t_reach = time.monotonic()
            record: list[tuple[float, dict[str, Any], np.ndarray]] = []
            ex = d.services["execution"]
            plan_id = preview["plan_id"]
            t_stop = None
            moving = True

            async def hand_and_record() -> None:
                while moving:
                    k = min(1.0, 0.8 * (time.monotonic() - t_reach) / reach)
                    headset.right = tuple(rest + k * (p_W - rest))  # type: ignore[assignment]
                    if headset.sent:
                        record.append((time.monotonic() - t_reach, headset.sent[-1], sim_q(d)))
                    await asyncio.sleep(0.005)

            recorder = asyncio.ensure_future(hand_and_record())
            try:
                while ex.plan_state(plan_id).value == "executing":  # type: ignore[attr-defined]
                    await asyncio.sleep(0.005)
                    assert time.monotonic() - t_reach < 30.0, "the plan neither stopped nor ended"
                t_stop = time.monotonic() - t_reach
                q_rest = await rig.at_rest(lambda: sim_q(d))
                await asyncio.sleep(max(0.0, reach / 0.8 - (time.monotonic() - t_reach)) + 0.1)
            finally:
                moving = False
                await recorder
            state = ex.lifecycle.status(plan_id)  # type: ignore[attr-defined]
            assert state.state.value == "stopped", state
            assert state.code in ("swept_volume", "separation"), state
            sub = op.subscription("execution")
            assert sub is not None
            m = await sub.next(timeout=5.0)
            while m["plan_id"] != plan_id or m["state"] != "stopped":
                m = await sub.next(timeout=5.0)
            assert m["code"] == state.code and "operator" in m["message"], m
            dists = [
                (t, minimum_separation(true_operator(msg, T_base_W_true), robot_links(kin, q)))
                for t, msg, q in record
            ]
            # when the robot came to rest, from the records: the last change of the joints
            qs = np.array([q for _, _, q in record])
            changed = np.nonzero(np.max(np.abs(np.diff(qs, axis=0)), axis=1) > 1e-7)[0]
            t_rest = record[int(changed[-1]) + 1][0] if changed.size else t_stop
            moving_part = [x for x in dists if x[0] <= t_rest]
            closest_t, closest_sep = min(moving_part, key=lambda x: x[1].distance)
            closest = closest_sep.distance
            at_stop = min((x for x in dists if x[0] <= t_stop), key=lambda x: abs(x[0] - t_stop))[
                1
            ].distance
            if os.environ.get("AVATAR_TRACE"):
                with open(os.environ["AVATAR_TRACE"], "w") as f:
                    for t, sep in dists:
                        f.write(f"{t:.3f} {sep.distance:.4f} {sep.first} {sep.second}\n")
                    f.write(f"stop {t_stop:.3f} rest {t_rest:.3f} {state.code} {state.reason}\n")
            print(
                f"\nminimum true distance operator-robot while it moved: {closest * 1000:.1f} mm "
                f"({closest_sep.first} - {closest_sep.second}, {closest_t - t_stop:+.2f} s from "
                f"the stop, at rest {t_rest - t_stop:.2f} s after it); at the stop "
                f"{at_stop * 1000:.1f} mm; {m['code']}: {m['message']}"
            )
            assert closest > 0.0, f"contact: {closest * 1000:.1f} mm"
            assert np.max(np.abs(q_rest - np.asarray(preview["goal"]))) > 0.01  # not at goal
            # the hand withdraws: nothing moves without a new confirm
            headset.right = None
            await asyncio.sleep(0.5)
            np.testing.assert_allclose(sim_q(d), q_rest, atol=1e-6)
            with contextlib.suppress(StubError):
                await motion.confirm(op, preview)  # the stopped plan cannot be confirmed again
            await asyncio.sleep(0.3)
            np.testing.assert_allclose(sim_q(d), q_rest, atol=1e-6)
        finally:
            headset.running = False
            await stream


async def test_a_headset_gone_silent_mid_motion_stops_it_and_refuses_the_next_confirm(
    daemon: Daemon,
) -> None:
    d = daemon
    target = scenarios.tms_targets(builtin=False, stride=4)[1].T_base_tcp
    headset = rig.Headset()
    async with rig.operator(d.port) as op:
        await op.subscribe("execution")
        # back to the simulated robot's start (a joint move: it does not watch the avatar)
        back = await motion.move_to(op, joints=[0.0, 0.5, 0.0, -1.2, 0.0, 0.9, 0.0])
        await motion.confirm(op, back)
        assert (await motion.follow(op, back["plan_id"], timeout=60.0))["state"] == "done"
        stream = asyncio.ensure_future(headset.run(op))
        try:
            await until(lambda: rig.avatar_current(d), 10.0, "a fresh avatar")
            preview = await planning.plan(op, pose=pose_msg(target))
            q0 = sim_q(d)
            await until(lambda: rig.robot_ready(d), 30.0, "the robot and both markers tracked")
            await until(lambda: rig.avatar_current(d), 10.0, "a fresh avatar")
            await motion.confirm(op, preview)
            await until(lambda: np.max(np.abs(sim_q(d) - q0)) > 0.01, 10.0, "the robot moving")
            headset.running = False  # the headset stops streaming; the client stays connected
            await stream
            await rig.stopped_with(d, preview["plan_id"], "avatar_lost")
            q_rest = await rig.at_rest(lambda: sim_q(d))
            assert np.max(np.abs(q_rest - np.asarray(preview["goal"]))) > 0.01
            # a new plan, previewed while the headset is silent, cannot be confirmed (planned
            # once planning no longer plans around the lost operator's volume)
            avatar = d.services["avatar"]
            await until(
                lambda: avatar.planning_shapes() == (), 5.0, "the operator out of the scene"
            )  # type: ignore[attr-defined]
            again = await planning.plan(op, pose=pose_msg(target))
            with pytest.raises(StubError) as e:
                await motion.confirm(op, again)
            assert e.value.code == "refused" and "head/hand tracking" in e.value.message
            await asyncio.sleep(0.3)
            np.testing.assert_allclose(sim_q(d), q_rest, atol=1e-6)
        finally:
            headset.running = False
            await stream


async def test_without_the_avatar_service_placements_plan_and_run_as_before(
    tmp_path: Path,
) -> None:
    overrides = {**STAND_IN, "services.avatar.enabled": False}
    target = scenarios.tms_targets(builtin=False, stride=4)[0].T_base_tcp
    async with rig.simulated_daemon(tmp_path, **overrides) as d, rig.operator(d.port) as op:
        assert "avatar" not in d.services
        await op.subscribe("execution")
        preview = await planning.plan(op, pose=pose_msg(target))
        assert preview["operator_shapes"] == 0  # no headset: no hand capsules either
        await until(lambda: rig.robot_ready(d), 30.0, "the robot and both markers tracked")
        await motion.confirm(op, preview)  # no headset streams: the plan does not watch it
        final = await motion.follow(op, preview["plan_id"], timeout=60.0)
        assert final["state"] == "done", (final.get("code"), final.get("message"))
