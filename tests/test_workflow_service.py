"""The workflow service over the protocol (1.11), with the simulated tracker, robot and world.

The stub plays whole procedures (``rams-stub procedure``, ``clients/unity_stub/procedure.py``):
the four calibrations with simulated measurements, the target, the plan, the confirm and the
motion, and the daemon's workflow follows each step to ``done``. The final tool pose is compared
with the simulated truth: against the plan (the robot's own accuracy) and against the true
anatomy (the calibrations' errors, measured against the truth, plus the robot's). A restart
mid-procedure resumes at the last completed step; an abort mid-motion stops the robot; hostile
requests get typed errors and change nothing.

Calibrations use fewer samples than the defaults (4 robot poses, 10 pivot poses, 40 surface
points, 3 s of HMD readings), which keeps a whole procedure near a minute on a loaded 2-core
machine; the accuracy bounds follow from the errors those runs have against the truth.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.unity_stub import cli, motion, procedure
from clients.unity_stub.client import StubClient, StubError
from devices.ndi.simulator import SimConfig as NdiSimConfig
from server import transforms as tf
from server.app import Daemon
from server.calibration import pose_error
from server.config import load_config
from server.planning.robot import Kinematics
from tests import robot_rig as rig
from tests.waiting import until

pytestmark = pytest.mark.timeout(300)

FAST: dict[str, Any] = {
    "services.calibration.robot_poses": 4,
    "services.calibration.robot_spread_rad": [0.1, 0.1, 0.1, 0.1, 0.4, 0.3, 0.4],
    "services.calibration.robot_settle_s": 0.1,
    "services.calibration.surface_min_points": 20,
    "services.calibration.pivot_min_samples": 8,
    # no warm-up (robot_rig: it competes with the FRI loop during the robot run), so the first
    # plan starts the planner's worker: on a loaded machine longer than the default 30 s
    "services.planning.job_timeout_s": 120.0,
}
QUICK = ["--seconds", "3", "--poses", "10", "--points", "80"]
# 80 traced points: with 40, the registration's error on the simulated head (0.25 mm tracker
# noise on both markers, levered over the probe) was once 3.4 mm / 2.5 deg at the goal
OPTIONS = procedure.Options(hmd_seconds=3.0, pivot_poses=10, surface_points=80)
NOISE_RMS_M = NdiSimConfig().noise_rms_m


async def expect(c: StubClient, msg: dict[str, Any], code: str, text: str = "") -> str:
    with pytest.raises(StubError) as e:
        await c.request(msg, timeout=30.0)
    assert e.value.code == code, e.value.message
    assert text in e.value.message, e.value.message
    return e.value.message


def placement_errors(d: Daemon, plan_id: str) -> dict[str, float]:
    """The tool's true pose at rest against the planned pose in the tracker's frame, against
    the plan's last joints (the final correction moves it from there), against the true
    anatomy, and the error the daemon's calibrations put into the goal (all from the simulated
    truth)."""
    w = d.world
    assert w is not None
    inst = d.services["navigation"].instrument  # type: ignore[attr-defined]
    T_flange_tcp = np.asarray(inst.T_flange_tcp)
    kin = Kinematics()
    plan = d.services["execution"].lifecycle.plan(plan_id)  # type: ignore[attr-defined]
    planned = kin.fk(plan.trajectory.positions[-1]) @ T_flange_tcp  # robot_base <- tcp, planned
    actual = kin.fk(w.joint_positions()) @ T_flange_tcp  # where the tool truly is
    robot = pose_error(planned, actual)  # the correction's move (0 if none was needed)
    # the planned pose as the tracker holds it (N <- O_head measured, O_head <- MRI registered)
    placed = pose_error(d.frames.get("N", "instrument_target").T, w.T_N_robot_base @ actual)
    # the goal: the instrument pose on the true anatomy, in the true robot base
    T_MRI_goal = d.frames.get("MRI", "instrument_target").T
    true_goal = tf.invert(w.T_N_robot_base) @ w.T_N_MRI() @ T_MRI_goal
    total = pose_error(true_goal, actual)
    chain = pose_error(true_goal, planned)  # what the calibrations put into the goal
    # the chain's parts: the patient registration, and the robot base in the tracker
    G = w.T_N_MRI() @ T_MRI_goal
    est_reg = w.T_N_O_head @ d.frames.get("O_head", "MRI").T @ T_MRI_goal
    patient = pose_error(G, est_reg)
    est_base = d.frames.get("N", "robot_base").T
    base = pose_error(tf.invert(w.T_N_robot_base) @ G, tf.invert(est_base) @ G)
    lever = float(np.linalg.norm(G[:3, 3] - w.T_N_O_head[:3, 3]))
    return {
        "lever_m": lever,
        "patient_mm": patient.translation[0] * 1e3,
        "patient_deg": math.degrees(patient.rotation[0]),
        "base_mm": base.translation[0] * 1e3,
        "base_deg": math.degrees(base.rotation[0]),
        "placed_mm": placed.translation[0] * 1e3,
        "placed_deg": math.degrees(placed.rotation[0]),
        "robot_mm": robot.translation[0] * 1e3,
        "robot_deg": math.degrees(robot.rotation[0]),
        "chain_mm": chain.translation[0] * 1e3,
        "chain_deg": math.degrees(chain.rotation[0]),
        "total_mm": total.translation[0] * 1e3,
        "total_deg": math.degrees(total.rotation[0]),
    }


def check_placement(e: dict[str, float]) -> None:
    print("\nplacement: " + ", ".join(f"{k} {v:.3f}" for k, v in e.items()))
    # against the plan: the instrument the tracker measures within 2 mm / 0.6 deg of the planned
    # pose in the tracker's frame (the bound; the final correction aims at 0.5 / 0.2)
    assert e["placed_mm"] < 2.0 and e["placed_deg"] < 0.6
    # the correction moves the robot from the plan's last joints at most by its bound (5 mm /
    # 2 deg, larger errors are not corrected) and the tolerance it stops within
    assert e["robot_mm"] < 5.5 and e["robot_deg"] < 2.2
    # against the true anatomy: no more than the calibrations put into the goal plus the robot's
    # own error, and the calibrations' error no more than the patient registration's and the
    # robot base's (measured against the truth) plus the noise of the tracked patient marker's
    # reading when the plan was made: the simulated tracker draws 0.25 mm RMS in position and
    # 0.25 mm / 0.1 m = 2.5 mrad RMS in rotation (markers about 100 mm apart); three times the
    # RMS, the rotation levered over the marker-to-goal distance ("lever_m")
    rot_rms = NOISE_RMS_M / 0.1
    assert e["total_mm"] <= e["chain_mm"] + e["robot_mm"] + 1e-6
    assert e["total_deg"] <= e["chain_deg"] + e["robot_deg"] + 1e-6
    marker_mm = 3e3 * (NOISE_RMS_M + e["lever_m"] * rot_rms)
    assert e["chain_mm"] < e["patient_mm"] + e["base_mm"] + marker_mm
    assert e["chain_deg"] < e["patient_deg"] + e["base_deg"] + math.degrees(3 * rot_rms)
    # what these short runs give (4 fiducials with 1 mm FLE and 80 surface points; 4 robot
    # poses): the registration's rotation about the head dominates
    assert e["patient_mm"] < 3.0 and e["patient_deg"] < 3.0
    assert e["base_mm"] < 3.0 and e["base_deg"] < 0.5


# -- a whole TMS procedure, the stub's command line -------------------------------------------


async def test_rams_stub_procedure_tms_ends_done_with_the_coil_where_the_plan_put_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    async with rig.simulated_daemon(tmp_path, **FAST) as d:
        assert d.world is not None
        q_start = d.world.joint_positions()
        args = cli.build_parser().parse_args(
            ["--port", str(d.port), "--name", "hl2", "procedure", "tms", *QUICK]
        )
        assert await cli.cmd_procedure(args) == 0
        out = capsys.readouterr().out
        for step in (
            "hmd_calibration",
            "clicker_calibration",
            "patient_registration",
            "robot_registration",
            "target",
            "instrument_preview",
            "plan",
            "trajectory_preview",
            "execute",
            "done",
        ):
            assert f"[{step}]" in out, out
        assert "the coil is in place" in out and "motion done" in out
        svc = d.services["workflow"]
        wf = svc.workflow  # type: ignore[attr-defined]
        assert wf.step.value == "done"
        plan_id = wf.plan_id
        await rig.at_rest(lambda: np.asarray(d.world.joint_positions()))  # type: ignore[union-attr]
        check_placement(placement_errors(d, plan_id))
        # every step in the audit log, with the session and client that caused it
        assert d.store is not None
        audit = await d.store.audit(limit=10000)
        ours = [a for a in audit if a.what.startswith("workflow 1 tms")]
        steps = [a.result for a in ours]
        assert steps[0] == "hmd_calibration" and steps[-1] == "done"
        for s in ("patient_registration", "target", "trajectory_preview", "execute"):
            assert s in steps
        confirm = next(a for a in ours if a.what.endswith("confirmed"))
        assert confirm.client == "hl2" and confirm.session and confirm.detail["after"] == "execute"
        patient = next(a for a in ours if a.detail["before"] == "patient_registration")
        assert patient.detail["result"]["record"] is not None  # the stored registration's row
        assert any(a.what.startswith("confirm plan") and a.client == "hl2" for a in audit)
        state = await d.store.latest_workflow_state()
        assert state is not None and state.step == "done" and state.workflow == 1

        # a second procedure accepts the stored calibrations (the skip rule) and is aborted
        # while the robot moves: the robot stops before its goal, the workflow is aborted
        async with rig.operator(d.port, name="hl2b") as op:
            await motion.take_lease(op)
            await _hostile(d, op)
            # the coil is on the head: back where the robot began first (a joint move, previewed
            # and confirmed; the tracker sees the tool marker there)
            home = await motion.move_to(op, joints=[float(v) for v in q_start])
            await motion.confirm(op, home)
            assert (await motion.follow(op, home["plan_id"], timeout=60.0))["state"] == "done"
            opts = procedure.Options(use_stored=True, target="DLPFC_5cm")
            said: list[str] = []
            run = asyncio.create_task(
                procedure.run_procedure(op, "tms", options=opts, say=said.append)
            )
            try:

                async def executing(not_plan: str | None = None) -> str:
                    while wf_step(d) != "execute" or svc.workflow.plan_id == not_plan:  # type: ignore[attr-defined]
                        assert not run.done(), f"the second run ended: {said}"
                        await asyncio.sleep(0.05)
                    return str(svc.workflow.plan_id)  # type: ignore[attr-defined]

                # a stop mid-motion (from another client): back to the plan step, the stop
                # audited with who sent it; the stub plans again from where the robot stopped
                first = await asyncio.wait_for(executing(), 120.0)
                await asyncio.sleep(0.5)
                async with rig.operator(d.port, name="nurse") as nurse:
                    await nurse.request({"type": "stop_motion", "reason": "too close"})
                second = await asyncio.wait_for(executing(first), 120.0)
                goal = (
                    d.services["execution"]
                    .lifecycle.plan(second)  # type: ignore[attr-defined]
                    .trajectory.positions[-1]
                )
                await asyncio.sleep(0.5)
                st = await op.request({"type": "workflow_abort", "reason": "test"})
                assert st["step"] == "aborted" and st["state"] == "aborted"
                final = await asyncio.wait_for(run, 30.0)  # the stub saw the stop, and the end
                assert final["step"] == "aborted"
            except BaseException:
                run.cancel()
                raise
            assert sum("motion stopped" in s for s in said) == 2, said
            accepted = [s for s in said if "accepted the stored result" in s]
            assert len(accepted) == 4, said
            q = await rig.at_rest(lambda: np.asarray(d.world.joint_positions()))  # type: ignore[union-attr]
            assert float(np.max(np.abs(q - goal))) > 0.01  # stopped on the way, not at the goal
            ex = d.services["execution"]
            status = ex.lifecycle.status(svc.workflow.plan_id)  # type: ignore[attr-defined]
            assert (status.state.value, status.code) == ("stopped", "stop_requested")
            assert "workflow 3 aborted" in status.reason and "hl2b" in status.reason
        audit = await d.store.audit(limit=10000)
        stop = [a for a in audit if a.what == "workflow 3 tms plan_ended"]
        assert len(stop) == 1 and stop[0].client == "nurse" and stop[0].result == "plan"
        assert "too close" in stop[0].detail["detail"] and stop[0].session
        abort = [a for a in audit if a.what == "workflow 3 tms abort"]
        assert len(abort) == 1 and abort[0].client == "hl2b" and "test" in abort[0].detail["detail"]


def wf_step(d: Daemon) -> str | None:
    wf = d.services["workflow"].workflow  # type: ignore[attr-defined]
    return None if wf is None else str(wf.step.value)


async def _hostile(d: Daemon, op: StubClient) -> None:
    """Typed errors, and nothing changes (the workflow of the last run stays as it was)."""
    before = d.services["workflow"].workflow.snapshot()  # type: ignore[attr-defined]
    await expect(op, {"type": "workflow_advance"}, "wrong_step", "start a new one")
    await expect(op, {"type": "workflow_back"}, "wrong_step", "start a new one")
    await expect(op, {"type": "workflow_start", "procedure": "femoroplasty"}, "refused", "tms")
    await expect(op, {"type": "workflow_start", "procedure": "knee"}, "invalid_message")
    await expect(op, {"type": "workflow_advance", "step": "nowhere"}, "invalid_message")
    await expect(op, {"type": "workflow_abort", "reason": "x" * 600}, "invalid_message")
    async with StubClient(port=d.port, name="viewer") as viewer:
        await expect(viewer, {"type": "workflow_start", "procedure": "tms"}, "forbidden")
        st = await viewer.request({"type": "get_workflow"})
        assert st["step"] == "done" and st["workflow"] == 1
    async with StubClient(port=d.port, name="other", role="operator") as other:
        await expect(other, {"type": "workflow_start", "procedure": "tms"}, "lease_held")
    async with StubClient(port=d.port, name="old", role="operator", version="1.9") as old:
        await expect(old, {"type": "get_workflow"}, "unknown_type")
    assert d.services["workflow"].workflow.snapshot() == before  # type: ignore[attr-defined]
    # a new workflow: its first step refuses what it does not allow
    st = await op.request({"type": "workflow_start", "procedure": "tms"})
    assert st["workflow"] == 2 and st["step"] == "hmd_calibration" and st["state"] == "waiting"
    assert st["allowed"] == ["advance", "abort"]
    await expect(op, {"type": "workflow_back"}, "wrong_step", "first step")
    await expect(op, {"type": "workflow_start", "procedure": "tms"}, "wrong_step", "abort it first")
    await expect(op, {"type": "workflow_advance", "step": "target"}, "wrong_step", "not target")
    await expect(
        op, {"type": "confirm_execute", "plan_id": "0" * 16, "lease_generation": 1}, "refused"
    )
    st = await op.request({"type": "get_workflow"})
    assert st["step"] == "hmd_calibration" and "record" in st["next"]  # the stored one offered
    await op.request({"type": "workflow_abort"})


# -- a restart mid-procedure ------------------------------------------------------------------


async def test_a_restart_mid_procedure_resumes_at_the_last_completed_step(tmp_path: Path) -> None:
    from clients.unity_stub import calibrate as cal

    async with rig.simulated_daemon(tmp_path, **FAST) as d, rig.operator(d.port) as op:
        await motion.take_lease(op)
        await asyncio.sleep(0.5)  # the daemon's first clock probes of this client
        await op.request({"type": "workflow_start", "procedure": "tms"})
        hmd = await cal.calibrate_hmd(op, seconds=2.0)
        pivot = await cal.calibrate_pivot(op, poses=10)
        st = await op.request({"type": "get_workflow"})
        assert st["step"] == "patient_registration"
        assert [r["record"] for r in st["completed"]] == [hmd["record"], pivot["record"]]
        await until(
            lambda: not d.services["workflow"]._writes,  # type: ignore[attr-defined]
            5.0,
            "the workflow's state to be stored",
        )
    async with rig.simulated_daemon(tmp_path, **FAST) as d2:
        svc = d2.services["workflow"]
        assert "resumed after a restart at patient_registration" in svc.status().detail
        async with StubClient(port=d2.port, name="display") as display:
            st = await display.request({"type": "get_workflow"})
        assert st["workflow"] == 1 and st["step"] == "patient_registration"
        done = [(r["step"], r["how"], r["record"]) for r in st["completed"]]
        assert done == [
            ("hmd_calibration", "restored", hmd["record"]),
            ("clicker_calibration", "restored", pivot["record"]),
        ]
        assert st["started_by"]["client"] == "op"


# -- femoroplasty -------------------------------------------------------------------------------


async def test_a_femoroplasty_procedure_ends_done_with_the_drill_where_the_plan_put_it(
    tmp_path: Path,
) -> None:
    overrides = {**FAST, "services.navigation.procedure": "femoroplasty"}
    async with rig.simulated_daemon(tmp_path, **overrides) as d:
        async with rig.operator(d.port, name="hl2") as op:
            await motion.take_lease(op)
            await asyncio.sleep(0.5)
            said: list[str] = []
            st = await procedure.run_procedure(op, "femoroplasty", options=OPTIONS, say=said.append)
        assert st["step"] == "done", said
        assert any("drill" in s and "[execute]" in s for s in said)
        assert any("femur" in s and "[patient_registration]" in s for s in said)
        await rig.at_rest(lambda: np.asarray(d.world.joint_positions()))  # type: ignore[union-attr]
        check_placement(placement_errors(d, st["plan_id"]))


# -- the events the service follows, emitted on the real daemon's bus ---------------------------


async def test_the_service_follows_the_bus_and_stores_a_nudged_target_once_a_second(
    tmp_path: Path,
) -> None:
    from server.events import CalibrationStored, ExecutionEnded, PreviewReady, TargetSet
    from tests.conftest import DEVICES_OFF

    d = Daemon(load_config(None, {"server.port": 0, "data_dir": str(tmp_path), **DEVICES_OFF}))
    await d.start()
    try:
        svc = d.services["workflow"]
        async with rig.operator(d.port) as op:
            await motion.take_lease(op)
            sub = await op.subscribe("workflow")
            await op.request({"type": "workflow_start", "procedure": "tms"})
            now = d.clock()
            for k, proc in enumerate(("hmd", "pivot")):
                # another run's result (not this step's) changes nothing
                d.events.emit(CalibrationStored(now, "robot" if k == 0 else "hmd", 9, 1, "", ""))
                d.events.emit(CalibrationStored(now, proc, k + 1, k + 1, "s", "op"))
            assert wf_step(d) == "patient_registration"
            # a stored registration of another anatomy is never offered; one of the head is
            assert d.store is not None
            T = np.eye(4).tolist()
            await d.store.put_registration("O_head<-MRI", {"T_O_head_MRI": T}, {"anatomy": "femur"})
            await expect(op, {"type": "workflow_advance"}, "wrong_step", "no stored patient")
            rid = await d.store.put_registration(
                "O_head<-MRI", {"T_O_head_MRI": T}, {"anatomy": "head"}
            )
            st = await op.request({"type": "workflow_advance", "step": "patient_registration"})
            assert st["completed"][-1]["how"] == "stored" and st["completed"][-1]["record"] == rid
            d.events.emit(CalibrationStored(now, "robot", 4, 4, "s", "op"))
            assert wf_step(d) == "target"
            completed = svc.workflow.results  # type: ignore[attr-defined]
            assert [completed[s].record for s in list(completed)] == [1, 2, rid, 4]
            d.events.emit(PreviewReady(now, "a" * 16, "joint_move", "s", "op"))  # not ours
            assert wf_step(d) == "target"
            d.events.emit(TargetSet(now, True, (0.01, 0.02, 0.03), "DLPFC_F3", "named"))
            assert wf_step(d) == "instrument_preview"
            await until(lambda: not svc._writes, 5.0, "the writes")  # type: ignore[attr-defined]
            rows_before = (await d.store.latest_workflow_state()).id  # type: ignore[union-attr]
            audit_before = len(await d.store.audit(limit=100000))
            # the joystick: a target step every 50 ms for 1.5 s
            for i in range(30):
                p = (0.01 + 1e-4 * i, 0.02, 0.03)
                d.events.emit(TargetSet(d.clock(), True, p, "", "nudge"))
                await asyncio.sleep(0.05)
            await until(lambda: not svc._writes, 5.0, "the writes")  # type: ignore[attr-defined]
            rows = (await d.store.latest_workflow_state()).id - rows_before  # type: ignore[union-attr]
            audits = len(await d.store.audit(limit=100000)) - audit_before
            assert 1 <= rows <= 3 and 1 <= audits <= 3, (rows, audits)  # 30 nudges, ~1.5 s
            # every one was published (reliable), the last with the nudged target
            seen = []
            while True:
                try:
                    seen.append(await sub.next(timeout=0.5))
                except TimeoutError:
                    break
            assert "0.0129" in seen[-1]["status"]["current"]["detail"]
            # the plan, then its end: stopped sends the workflow back to plan
            d.events.emit(PreviewReady(d.clock(), "b" * 16, "placement", "s", "op"))
            assert wf_step(d) == "trajectory_preview"
            d.events.emit(ExecutionEnded(d.clock(), "c" * 16, "placement", "stopped"))  # not ours
            assert wf_step(d) == "trajectory_preview"
            d.events.emit(ExecutionEnded(d.clock(), "b" * 16, "placement", "refused", "scene"))
            assert wf_step(d) == "plan"
            await op.request({"type": "workflow_abort"})
    finally:
        await d.stop()
