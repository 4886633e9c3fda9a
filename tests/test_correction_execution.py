"""The final tracker-based correction and the TMS head-motion re-target, over the protocol.

``ramsd`` with the simulated robot, tracker and world, navigation on the built-in head; the stub
plays the operator (the headset streamed at 60 Hz, the requests sent). The calibrations are the
simulated truth (``O_head <- MRI`` seeded by the calibration service, ``flange <- O_tool`` set
here) except the robot base: ``N <- robot_base`` is the truth moved by 3 mm and 0.3 degrees at
the goal, as a poor robot registration would leave it. Without the correction the coil ends
where that registration puts it; with it, where the tracker sees the goal.

The truth is the simulated world: the coil's true pose is the forward kinematics of the
simulated joints in the true robot base, its true goal the target on the true anatomy.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
import pytest
import pytest_asyncio

from clients.unity_stub import motion, planning
from devices.ndi.simulator import SimConfig as NdiSimConfig
from server import transforms as tf
from server.app import Daemon
from server.calibration import pose_error
from server.planning.robot import Kinematics
from server.simworld import SimWorld
from tests import robot_rig as rig
from tests.waiting import until

pytestmark = [pytest.mark.timeout(300), pytest.mark.asyncio(loop_scope="module")]

CONFIG: dict[str, Any] = {
    "services.planning.warm_up": True,
    "services.planning.job_timeout_s": 120.0,
    # on a loaded 2-core machine the simulated controller trails the commands by up to about
    # 0.05 rad; these tests are about the correction, not about the tracking deviation
    "services.execution.joint_deviation_tolerance": 0.1,
}
NOISE_RMS_M = NdiSimConfig().noise_rms_m  # 3-D RMS per reading, position
ROT_RMS = NOISE_RMS_M / 0.1  # rad, 3-D RMS per reading (the simulator's markers ~100 mm apart)
TARGET = "DLPFC_F3"
OFF_M, OFF_RAD = 3e-3, math.radians(0.3)  # the robot registration's error at the goal


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def daemon(tmp_path_factory: pytest.TempPathFactory) -> AsyncIterator[Daemon]:
    async with rig.simulated_daemon(tmp_path_factory.mktemp("correction"), **CONFIG) as d:
        await until(lambda: d.services["navigation"].instrument is not None, 120.0, "navigation")  # type: ignore[attr-defined]
        assert d.world is not None  # the hand-eye calibration: the simulated truth
        d.frames.set("flange", "O_tool", d.world.T_flange_O_tool, source="test", static=True)
        yield d


def sim_q(d: Daemon) -> np.ndarray:
    assert d.world is not None
    return np.asarray(d.world.joint_positions(), dtype=np.float64)


def T_flange_tcp(d: Daemon) -> np.ndarray:
    return np.asarray(d.services["navigation"].instrument.T_flange_tcp)  # type: ignore[attr-defined]


def true_goal(d: Daemon, T_MRI_goal: np.ndarray) -> np.ndarray:
    """robot_base <- goal on the true anatomy, in the true robot base."""
    w = d.world
    assert w is not None
    return tf.invert(w.T_N_robot_base) @ w.T_N_MRI() @ T_MRI_goal


def true_tcp(d: Daemon, q: np.ndarray) -> np.ndarray:
    return Kinematics().fk(q) @ T_flange_tcp(d)


def errors(T_goal: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    e = pose_error(T_goal, T)
    return float(e.translation[0]), float(e.rotation[0])


def bounds(d: Daemon, T_MRI_goal: np.ndarray, readings: int, residual: tuple[float, float]) -> Any:
    """What the tracker's noise leaves after a correction measured ``residual`` from the goal:
    three times the RMS of the two averaged markers (position, and rotation levered from each
    marker to the point it places: the tool marker to the TCP, the patient marker to the goal)."""
    w = d.world
    assert w is not None
    lever_tool = float(np.linalg.norm((tf.invert(w.T_flange_O_tool) @ T_flange_tcp(d))[:3, 3]))
    lever_head = float(np.linalg.norm((w.T_O_head_MRI @ T_MRI_goal)[:3, 3]))
    k = 3.0 / math.sqrt(readings)
    trans = residual[0] + k * (2 * NOISE_RMS_M + ROT_RMS * (lever_tool + lever_head))
    rot = residual[1] + k * math.sqrt(2.0) * ROT_RMS
    return trans, rot


async def placement(d: Daemon, op: Any) -> dict[str, Any]:
    await until(lambda: rig.avatar_current(d), 10.0, "a fresh avatar")
    return await planning.plan(op, target="navigation")


async def confirm_when_ready(d: Daemon, op: Any, preview: dict[str, Any]) -> None:
    await until(lambda: rig.robot_ready(d), 30.0, "the robot and both markers tracked")
    await until(lambda: rig.avatar_current(d), 10.0, "a fresh avatar")
    await motion.confirm(op, preview)


async def back_off_and_target(d: Daemon, op: Any) -> np.ndarray:
    """The robot back where it began (a previous placement may have left the coil on the head),
    the named target set; its ``MRI <- instrument_target``."""
    start = SimWorld.default().joint_positions()  # where the robot began
    away = await motion.move_to(op, joints=[float(v) for v in start])
    await confirm_when_ready(d, op, away)
    assert (await motion.follow(op, away["plan_id"], timeout=120.0))["state"] == "done"
    await op.request({"type": "set_target", "name": TARGET}, timeout=30.0)
    return np.asarray(d.frames.get("MRI", "instrument_target").T)


async def retarget_announced(
    op: Any, previews: list[dict[str, Any]], plan_id: str, text: str = ""
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The ``patient_moved`` alert (its message holding ``text``) and the new plan's preview it
    names, sent without a request."""

    def alerts() -> list[dict[str, Any]]:
        return [a for a in op.alerts if a.get("code") == "patient_moved" and text in a["message"]]

    await until(lambda: bool(alerts()), 120.0, "the re-target announcement")
    alert = alerts()[0]
    await until(lambda: bool(previews), 10.0, "the new plan's preview")
    new = previews[-1]
    assert new["plan_id"] != plan_id and new["plan_id"] in alert["message"], alert
    assert new.get("reply_to") is None
    return alert, new


async def measured_readings(d: Daemon, plan_id: str) -> int:
    assert d.store is not None
    audit = await d.store.audit(limit=10000)
    rows = [a for a in audit if a.what == f"correction measure plan {plan_id}"]
    assert rows, "no correction measurement in the audit log"
    return min(min(int(a.detail["tool_readings"]), int(a.detail["patient_readings"])) for a in rows)


async def test_a_placement_with_a_poor_robot_registration_is_corrected_onto_the_true_goal(
    daemon: Daemon,
) -> None:
    d = daemon
    w = d.world
    assert w is not None
    headset = rig.Headset()
    async with rig.operator(d.port) as op:
        await motion.take_lease(op)
        await op.subscribe("execution")
        stream = asyncio.ensure_future(headset.run(op))
        try:
            await op.request({"type": "set_target", "name": TARGET}, timeout=30.0)
            T_MRI_goal = np.asarray(d.frames.get("MRI", "instrument_target").T)
            # the robot registration, off at the goal: rotated about the true goal, then moved
            G = w.T_N_MRI() @ T_MRI_goal
            axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
            P = tf.translation(*(OFF_M * np.array([0.6, 0.0, -0.8])))
            P = P @ tf.translation(*G[:3, 3]) @ tf.rot_axis(axis, OFF_RAD)
            P = P @ tf.translation(*(-G[:3, 3]))
            d.frames.set("N", "robot_base", P @ w.T_N_robot_base, source="test", static=True)

            preview = await placement(d, op)
            plan_id = preview["plan_id"]
            await confirm_when_ready(d, op, preview)
            samples: list[dict[str, Any]] = []
            final = await motion.follow(op, plan_id, timeout=180.0, on_sample=samples.append)
            q = await rig.at_rest(lambda: sim_q(d))
        finally:
            headset.running = False
            await stream
    assert final["state"] == "done", final
    report = final["correction"]
    print(f"\ncorrection: {final['code']}: {final['message']}\n  {report}")
    assert final["code"] in ("on_target", "correction_residual"), final
    assert report["steps"] >= 1 and len(report["measurements"]) == report["steps"] + 1
    assert any(
        s.get("correction", {}) and s["correction"]["state"] == "correcting" for s in samples
    )
    # the truth: the plan's own goal is where the poor registration put the coil ...
    goal = true_goal(d, T_MRI_goal)
    plan = d.services["execution"].lifecycle.plan(plan_id)  # type: ignore[attr-defined]
    before = errors(goal, true_tcp(d, plan.trajectory.positions[-1]))
    after = errors(goal, true_tcp(d, q))
    first = report["measurements"][0]
    print(
        f"  true error without the correction {before[0] * 1e3:.2f} mm / "
        f"{math.degrees(before[1]):.3f} deg (measured {first['translation_mm']:.2f} mm / "
        f"{first['rotation_deg']:.3f} deg); after {after[0] * 1e3:.2f} mm / "
        f"{math.degrees(after[1]):.3f} deg in {report['steps']} steps"
    )
    assert before[0] > 0.8 * OFF_M  # the registration's error is in the plan
    # ... and after the correction the coil is within what the tracker's noise leaves
    n = await measured_readings(d, plan_id)
    residual = (report["residual_mm"] * 1e-3, math.radians(report["residual_deg"]))
    b_trans, b_rot = bounds(d, T_MRI_goal, n, residual)
    print(f"  bounds {b_trans * 1e3:.2f} mm / {math.degrees(b_rot):.3f} deg ({n} readings)")
    assert after[0] < b_trans and after[1] < b_rot
    assert after[0] < before[0] / 2
    assert after[0] < 1e-3 and after[1] < math.radians(0.3)  # the target
    # one move goes at most one step: the 3 mm took more than one
    cfg = d.services["execution"].config.correction  # type: ignore[attr-defined]
    assert first["translation_mm"] > cfg.max_step_mm and report["steps"] >= 2
    # the audit log: the correction moves, covered by the plan's confirm
    assert d.store is not None
    audit = await d.store.audit(limit=10000)
    ours = [a.what for a in audit if a.what.endswith(f"plan {plan_id}")]
    assert f"settle plan {plan_id}" in ours and f"correct plan {plan_id}" in ours
    assert ours.count(f"correct plan {plan_id}") == report["steps"]


async def test_a_head_moved_mid_approach_stops_the_coil_and_waits_for_the_new_plan(
    daemon: Daemon,
) -> None:
    d = daemon
    w = d.world
    assert w is not None
    ex = d.services["execution"]
    previews: list[dict[str, Any]] = []
    headset = rig.Headset()
    async with rig.operator(d.port) as op:
        op.on("trajectory_preview", previews.append)
        await motion.take_lease(op)
        await op.subscribe("execution")
        stream = asyncio.ensure_future(headset.run(op))
        try:
            T_MRI_goal = await back_off_and_target(d, op)
            preview = await placement(d, op)
            plan_id = preview["plan_id"]
            await confirm_when_ready(d, op, preview)

            def approaching() -> bool:
                p = ex.lifecycle.progress(plan_id, d.clock())  # type: ignore[attr-defined]
                return p.state.value != "executing" or p.elapsed > preview["approach_start_s"] + 0.3

            await until(approaching, 120.0, "the approach")
            assert ex.plan_state(plan_id).value == "executing"  # type: ignore[attr-defined]
            # the head moves 3 mm away from the coil along its axis, 2 mm aside, and turns
            G = w.T_N_MRI() @ T_MRI_goal
            shift = 3e-3 * G[:3, 2] + 2e-3 * G[:3, 0]
            T_head = w.T_N_O_head
            R = tf.rot_axis((0.0, 0.0, 1.0), math.radians(0.5))
            moved = tf.translation(*shift) @ T_head @ R
            w.set_patient_pose(moved)
            await rig.stopped_with(d, plan_id, "patient_moved")
            alert, new = await retarget_announced(op, previews, plan_id)
            assert new["lease_generation"] == preview["lease_generation"]
            assert ex.plan_state(new["plan_id"]).value == "previewed"  # type: ignore[attr-defined]
            # nothing moves until the operator confirms it
            q_stop = await rig.at_rest(lambda: sim_q(d))
            await asyncio.sleep(1.0)
            np.testing.assert_allclose(sim_q(d), q_stop, atol=1e-6)
            assert ex.plan_state(new["plan_id"]).value == "previewed"  # type: ignore[attr-defined]
            # the new goal is the target on the moved head
            goal = true_goal(d, T_MRI_goal)
            planned = tf.from_pos_quat(new["target"]["p"], new["target"]["q"])
            old_goal = tf.from_pos_quat(preview["target"]["p"], preview["target"]["q"])
            assert errors(old_goal, planned)[0] > 2e-3
            await confirm_when_ready(d, op, new)
            final = await motion.follow(op, new["plan_id"], timeout=180.0)
            q = await rig.at_rest(lambda: sim_q(d))
        finally:
            headset.running = False
            await stream
    assert final["state"] == "done", final
    report = final["correction"]
    after = errors(goal, true_tcp(d, q))
    print(
        f"\nre-targeted: {alert['message']}\n  {final['code']}: {final['message']}; true error "
        f"{after[0] * 1e3:.2f} mm / {math.degrees(after[1]):.3f} deg"
    )
    n = await measured_readings(d, new["plan_id"])
    residual = (report["residual_mm"] * 1e-3, math.radians(report["residual_deg"]))
    b_trans, b_rot = bounds(d, T_MRI_goal, n, residual)
    assert after[0] < b_trans and after[1] < b_rot
    assert after[0] < 1e-3 and after[1] < math.radians(0.3)


async def test_a_head_moved_after_the_coil_reached_its_target_is_previewed_again(
    daemon: Daemon,
) -> None:
    d = daemon
    w = d.world
    assert w is not None
    ex = d.services["execution"]
    previews: list[dict[str, Any]] = []
    headset = rig.Headset()
    async with rig.operator(d.port) as op:
        op.on("trajectory_preview", previews.append)
        await motion.take_lease(op)
        await op.subscribe("execution")
        stream = asyncio.ensure_future(headset.run(op))
        try:
            T_MRI_goal = await back_off_and_target(d, op)
            preview = await placement(d, op)
            plan_id = preview["plan_id"]
            await confirm_when_ready(d, op, preview)
            final = await motion.follow(op, plan_id, timeout=180.0)
            assert final["state"] == "done", final
            q_done = await rig.at_rest(lambda: sim_q(d))
            previews.clear()
            # the coil rests on the head; the head moves 3 mm away along the coil's axis
            G = w.T_N_MRI() @ T_MRI_goal
            w.set_patient_pose(tf.translation(*(3e-3 * G[:3, 2])) @ w.T_N_O_head)
            alert, new = await retarget_announced(op, previews, plan_id, f"after plan {plan_id}")
            # nothing moved, and nothing moves until the operator confirms
            await asyncio.sleep(1.0)
            np.testing.assert_allclose(sim_q(d), q_done, atol=1e-6)
            assert ex.plan_state(new["plan_id"]).value == "previewed"  # type: ignore[attr-defined]
            goal = true_goal(d, T_MRI_goal)
            assert errors(goal, true_tcp(d, q_done))[0] > 2e-3  # the coil is off the new target
            await confirm_when_ready(d, op, new)
            done = await motion.follow(op, new["plan_id"], timeout=180.0)
            q = await rig.at_rest(lambda: sim_q(d))
        finally:
            headset.running = False
            await stream
    assert done["state"] == "done", done
    after = errors(goal, true_tcp(d, q))
    print(f"\n{alert['message']}\n  {done['code']}: {done['message']}")
    assert after[0] < 1e-3 and after[1] < math.radians(0.3)
    # the audit log has the motion at the target
    assert d.store is not None
    audit = await d.store.audit(limit=10000)
    rows = [a for a in audit if a.what == f"patient moved at target plan {plan_id}"]
    assert len(rows) == 1 and rows[0].detail["translation_mm"] > 2.0


async def test_an_error_beyond_the_bound_is_not_corrected_and_stops_the_plan(
    daemon: Daemon,
) -> None:
    """A robot registration 8 mm off (the bound is 5 mm): the tracker sees it, nothing moves."""
    d = daemon
    w = d.world
    assert w is not None
    headset = rig.Headset()
    async with rig.operator(d.port) as op:
        await motion.take_lease(op)
        await op.subscribe("execution")
        stream = asyncio.ensure_future(headset.run(op))
        try:
            T_MRI_goal = await back_off_and_target(d, op)
            # the registration puts the coil 8 mm short of the goal, out along its axis
            G = w.T_N_MRI() @ T_MRI_goal
            P = tf.translation(*(8e-3 * G[:3, 2]))
            d.frames.set("N", "robot_base", P @ w.T_N_robot_base, source="test", static=True)
            preview = await placement(d, op)
            plan_id = preview["plan_id"]
            await confirm_when_ready(d, op, preview)
            final = await motion.follow(op, plan_id, timeout=180.0)
            q = await rig.at_rest(lambda: sim_q(d))
        finally:
            headset.running = False
            await stream
            d.frames.set("N", "robot_base", w.T_N_robot_base, source="test", static=True)
    assert final["state"] == "stopped", final
    assert final["code"] == "correction_out_of_bounds", final
    report = final["correction"]
    assert report["state"] == "out_of_bounds" and report["steps"] == 0
    assert report["residual_mm"] == pytest.approx(8.0, abs=1.0)
    assert any(a.get("code") == "correction_out_of_bounds" for a in op.alerts)
    # the robot stayed where the trajectory ended: no correction move
    plan = d.services["execution"].lifecycle.plan(plan_id)  # type: ignore[attr-defined]
    np.testing.assert_allclose(q, plan.trajectory.positions[-1], atol=2e-3)
    assert d.store is not None
    audit = await d.store.audit(limit=10000)
    assert not [a for a in audit if a.what == f"correct plan {plan_id}"]


async def test_a_marker_lost_during_the_correction_stops_it(daemon: Daemon) -> None:
    """The supervisor watches the correction like any motion: the tool marker occluded while
    the plan is correcting stops the plan, and the report says it was stopped."""
    d = daemon
    w = d.world
    assert w is not None
    ex = d.services["execution"]
    headset = rig.Headset()
    async with rig.operator(d.port) as op:
        await motion.take_lease(op)
        await op.subscribe("execution")
        stream = asyncio.ensure_future(headset.run(op))
        try:
            T_MRI_goal = await back_off_and_target(d, op)
            G = w.T_N_MRI() @ T_MRI_goal
            P = tf.translation(*(3e-3 * G[:3, 0]))  # 3 mm aside: corrections to make
            d.frames.set("N", "robot_base", P @ w.T_N_robot_base, source="test", static=True)
            preview = await placement(d, op)
            plan_id = preview["plan_id"]
            await confirm_when_ready(d, op, preview)
            await until(
                lambda: ex.plan_state(plan_id).value != "executing",  # type: ignore[attr-defined]
                180.0,
                "the end of the trajectory",
            )
            assert ex.plan_state(plan_id).value == "correcting"  # type: ignore[attr-defined]
            w.set_occluded("tool")
            await rig.stopped_with(d, plan_id, "tool_marker_lost")
            final = await motion.follow(op, plan_id, timeout=60.0)
        finally:
            w.set_occluded("tool", False)
            headset.running = False
            await stream
            d.frames.set("N", "robot_base", w.T_N_robot_base, source="test", static=True)
    assert final["state"] == "stopped" and final["code"] == "tool_marker_lost", final
    report = final["correction"]
    assert report["state"] == "stopped" and "tool" in report["reason"], report
