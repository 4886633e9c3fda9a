"""The calibration service over the protocol (1.9), with the simulated tracker, robot and world.

Each procedure is driven the way the headset app would, by the stub's simulated measurements
(``clients/unity_stub/calibrate.py``), and its result is compared with the simulated truth within
a bound derived from the noise. A stored calibration is reloaded after a restart (same
``data_dir``) and gives the same ``W <- MRI``. Degenerate and hostile input gets typed errors and
changes nothing.
"""

from __future__ import annotations

import asyncio
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.unity_stub import calibrate as cal
from clients.unity_stub import cli
from clients.unity_stub.client import StubClient, StubError
from server import transforms as tf
from server.app import Daemon
from server.calibration import pose_error
from tests import robot_rig as rig
from tests.robot_rig import simulated_daemon
from tests.waiting import until

pytestmark = pytest.mark.timeout(120)

TRACKER_RMS = 0.00025  # the simulated tracker's 3-D RMS position noise per reading, m


def edge(d: Daemon, parent: str, child: str) -> np.ndarray:
    e = d.frames.edge(parent, child)
    assert e is not None, f"no edge {parent} <- {child}"
    return np.asarray(e.T)


async def stream_head(c: StubClient, T_W_H: cal.Rigid, seconds: float) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        s = c.clock()
        await c.send({"type": "hmd_pose", "stamp": s, "head": cal.pose(T_W_H, "W", s)})
        await asyncio.sleep(1 / 60)


async def w_mri_while_streaming(
    d: Daemon, c: StubClient, T_W_H: cal.Rigid
) -> tuple[np.ndarray, float]:
    """The MRI origin in ``W``, averaged over 30 readings while the head holds still, and the
    standard error of that mean (the tracker's noise on the markers, levered to the MRI)."""
    task = asyncio.create_task(stream_head(c, T_W_H, 4.0))
    try:
        await until(lambda: d.frames.try_get("W", "MRI") is not None, 5.0, "W <- MRI")
        out = []
        for _ in range(30):
            await asyncio.sleep(0.035)  # about two tracker frames apart
            t = d.frames.get("W", "MRI")
            assert "calibration:eq2" in t.sources  # through the maintained W <- N (eq. 2)
            out.append(t.T[:3, 3])
        a = np.array(out)
        return a.mean(axis=0), float(np.linalg.norm(a.std(axis=0, ddof=1)) / math.sqrt(len(a)))
    finally:
        task.cancel()


# -- each procedure, within bounds from the noise; stored, reloaded after a restart ---------------


async def test_pivot_patient_hmd_results_within_noise_and_reloaded_after_restart(
    tmp_path: Path,
) -> None:
    overrides: dict[str, Any] = {"services.calibration.surface_min_points": 30}
    async with simulated_daemon(tmp_path, **overrides) as d:
        assert d.world is not None
        world = d.world
        async with (
            rig.operator(d.port) as op,
            StubClient(port=d.port, name="display") as display,
        ):
            watcher = await display.subscribe("calibration")  # a second display follows along
            pivot = await cal.calibrate_pivot(op, poses=15)
            assert pivot["type"] == "calibration_result" and pivot["samples"] == 15
            tip = edge(d, "O_clicker", "clicker_tip")[:3, 3]
            # tracker noise 0.25 mm RMS per reading, levered by the 0.16 m tip over 15 poses
            # tilted 10-30 deg: the AOS tip error is about 0.25 mm x 2 / sqrt(15) per axis,
            # the bound is 4x that in 3-D
            bound = 4 * TRACKER_RMS * 2 / math.sqrt(15) * math.sqrt(3)
            assert np.linalg.norm(tip - world.T_O_clicker_tip[:3, 3]) < bound
            assert pivot["figures"]["rms_mm"] < 1.0
            # the patient: fiducials with 1 mm FLE, 40 surface points with 0.3 mm noise, each
            # recorded by the daemon as the tracker sees the tip arrive (auto)
            reg = await cal.register_patient(op, points=40, auto=True)
            assert reg["samples"] == 4 + 40
            assert reg["procedure"] == "patient" and reg["child"] == "MRI"
            fig = reg["figures"]
            assert fig["fre_mm"] < 3.0 and fig["icp_rms_mm"] < 1.0
            T = edge(d, "O_head", "MRI")
            assert d.frames.edge("O_head", "MRI").source == "registration"  # type: ignore[union-attr]
            # at the predicted-TRE target (M1): within 4x the predicted TRE (FLE 1 mm, 4
            # fiducials) plus the tip's error (ICP on the head sphere leaves the fiducial
            # rotation nearly as is)
            target = np.array([-0.037, -0.021, 0.058, 1.0])
            err = np.linalg.norm((T @ target - world.T_O_head_MRI @ target)[:3])
            assert err < 4 * fig["predicted_tre_mm"] * 1e-3 + bound
            # the HMD: eq. 1 averaged; bound 4 standard errors of the per-sample eq. 3 spread
            hmd = await cal.calibrate_hmd(op, seconds=3.0)
            assert hmd["samples"] >= 60 and hmd["inliers"] >= 50  # 180 sent (fewer under load)
            truth = tf.invert(world.T_H_O_holo)
            e = pose_error(truth, tf.invert(edge(d, "H", "O_holo")))
            n = hmd["inliers"]
            assert e.translation[0] < 4 * hmd["figures"]["translation_rms_mm"] * 1e-3 / math.sqrt(n)
            rot_bound = 4 * math.radians(hmd["figures"]["rotation_rms_deg"]) / math.sqrt(n)
            assert e.rotation[0] < rot_bound
            # the topic saw every run end with its result
            results = []
            while len(results) < 3:
                m = await watcher.next(timeout=5.0)
                if m.get("result"):
                    results.append(m["result"]["procedure"])
            assert results == ["pivot", "patient", "hmd"]
            rigid = cal.Rigid.from_matrix
            head = cal.head_path(rigid(world.T_N_W), rigid(world.T_N_O_ref), 0.0)  # held still
            before, se_before = await w_mri_while_streaming(d, op, head)
        stored = {k: edge(d, *k) for k in (("O_clicker", "clicker_tip"), ("O_head", "MRI"))}
        stored_h = edge(d, "H", "O_holo")
    # a restart on the same data_dir: the same calibration, hence the same W <- MRI
    async with simulated_daemon(tmp_path, **overrides) as d2:
        for k, T in stored.items():
            np.testing.assert_allclose(edge(d2, *k), T, atol=1e-12)
        np.testing.assert_allclose(edge(d2, "H", "O_holo"), stored_h, atol=1e-12)
        status = d2.services["calibration"].status()
        assert "stored" in status.detail
        async with rig.operator(d2.port) as op:
            after, se_after = await w_mri_while_streaming(d2, op, head)
    # the same calibration: the two means differ only by the live readings' noise (4 standard
    # errors of the difference; a wrong reload would be off by centimetres)
    assert np.linalg.norm(after - before) < 4 * math.hypot(se_before, se_after)
    assert se_before < 0.002 and se_after < 0.002


async def test_robot_registration_moves_only_through_confirmed_plans(tmp_path: Path) -> None:
    overrides = {
        "services.calibration.robot_poses": 4,
        "services.calibration.robot_spread_rad": [0.1, 0.1, 0.1, 0.1, 0.4, 0.3, 0.4],
        "services.calibration.robot_settle_s": 0.1,
    }
    async with simulated_daemon(tmp_path, **overrides) as d:
        assert d.world is not None
        async with rig.operator(d.port) as op:
            state = await op.request({"type": "calibration_start", "procedure": "robot"})
            assert state["poses"] == 4 and state["pose_index"] == 0
            q0 = d.world.joint_positions()
            preview = await op.request({"type": "calibration_sample", "procedure": "robot"})
            assert preview["type"] == "plan_preview"
            await asyncio.sleep(0.3)
            np.testing.assert_allclose(d.world.joint_positions(), q0, atol=1e-6)  # not confirmed
            await op.request({"type": "calibration_cancel", "procedure": "robot"})
            result = await cal.register_robot(op)
        assert result["procedure"] == "robot" and result["samples"] == 4
        assert d.frames.edge("N", "robot_base").source == "calibration:robot"  # type: ignore[union-attr]
        # at rest, averaged tracker readings (0.25 mm noise) and exact FK: a few tenths of a mm
        e = pose_error(d.world.T_N_robot_base, edge(d, "N", "robot_base"))
        assert e.translation[0] < 0.002 and e.rotation[0] < math.radians(0.3)
        e = pose_error(d.world.T_flange_O_tool, edge(d, "flange", "O_tool"))
        assert e.translation[0] < 0.002 and e.rotation[0] < math.radians(0.3)
        assert result["translation_mm"] < 1.0
        audit = await d.store.audit()  # type: ignore[union-attr]
        assert any(a.what.startswith("confirm") for a in audit)  # the operator confirmed each
        assert any(a.what.startswith("calibration robot") and a.result == "ok" for a in audit)


async def test_a_robot_pose_that_cannot_be_sampled_is_reported_and_tried_again(
    tmp_path: Path,
) -> None:
    """A failure while sampling a pose at rest (here an unexpected error, once) reaches the
    operator as the run's reason, and the same pose is proposed again: the run never waits for
    a sample without a word."""
    overrides = {
        "services.calibration.robot_poses": 3,
        "services.calibration.robot_spread_rad": [0.1, 0.1, 0.1, 0.1, 0.4, 0.3, 0.4],
        "services.calibration.robot_settle_s": 0.1,
    }
    async with simulated_daemon(tmp_path, **overrides) as d:
        svc: Any = d.services["calibration"]
        real = svc._robot_sample
        calls = [0]

        async def flaky() -> Any:
            calls[0] += 1
            if calls[0] == 1:
                raise RuntimeError("the marker went away mid-read")
            return await real()

        svc._robot_sample = flaky
        async with (
            rig.operator(d.port) as op,
            StubClient(port=d.port, name="viewer") as viewer,
        ):
            sub = await viewer.subscribe("calibration")
            result = await cal.register_robot(op)
            assert result["procedure"] == "robot" and result["samples"] == 3
            assert calls[0] >= 4  # the failed pose, then three recorded (and any retried)
            reasons = []
            while not any("RuntimeError" in r for r in reasons):
                m = await sub.next(timeout=5.0)
                reasons.append(m["status"]["reason"])
            assert any("pose 1 was not recorded" in r for r in reasons), reasons


# -- degenerate and hostile input: typed errors, nothing changes ----------------------------------


async def expect(c: StubClient, msg: dict[str, Any], code: str, text: str = "") -> str:
    with pytest.raises(StubError) as e:
        await c.request(msg, timeout=30.0)
    assert e.value.code == code, e.value.message
    assert text in e.value.message
    return e.value.message


async def test_degenerate_and_hostile_input_gets_typed_errors_and_changes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    overrides = {
        "services.calibration.surface_min_points": 20,
        "services.calibration.clicker_tip_m": [0.0, 0.0, 0.16],
        "services.calibration.pivot_min_samples": 3,
        "services.calibration.max_fre_mm": 0.05,
    }
    async with simulated_daemon(tmp_path, **overrides) as d:
        edges = {k: edge(d, *k) for k in (("O_head", "MRI"), ("H", "O_holo"))}
        tip = edge(d, "O_clicker", "clicker_tip")
        async with (
            rig.operator(d.port) as op,
            StubClient(port=d.port, name="viewer") as viewer,
            StubClient(port=d.port, name="old", role="operator", version="1.8") as old,
        ):
            # hostile requests
            start = {"type": "calibration_start", "procedure": "pivot"}
            await expect(viewer, start, "forbidden")
            await expect(op, {"type": "calibration_start", "procedure": "x"}, "invalid_message")
            await expect(
                op, {"type": "calibration_sample", "procedure": "pivot"}, "invalid_message"
            )
            await expect(op, {"type": "calibration_finish", "procedure": "hmd"}, "invalid_message")
            await expect(
                op, {"type": "calibration_cancel", "procedure": "robot"}, "invalid_message"
            )
            bad_pose = {"position": [0, 0, 0], "orientation": [0, 0, 0, 1], "frame": "W"}
            await expect(op, {"type": "sim_clicker", "pose": bad_pose}, "invalid_pose")
            await expect(
                op,
                {
                    "type": "sim_clicker",
                    "pose": {**bad_pose, "frame": "N", "orientation": [0, 0, 0, 2]},
                },
                "invalid_pose",
            )
            # a client of protocol 1.8 knows nothing of 1.9
            assert "calibration" not in (old.welcome or {}).get("topics", [])
            await op.request({"type": "release_lease"})
            await old.request({"type": "take_lease"})
            await expect(old, start, "unknown_type")
            await old.request({"type": "release_lease"})
            await op.request({"type": "take_lease"})
            await expect(old, {"type": "subscribe", "topic": "calibration"}, "unknown_topic")
            # pivot: too few samples, then samples without rotation
            await op.request(start)
            await op.request({"type": "calibration_sample", "procedure": "pivot"})
            await op.request({"type": "calibration_sample", "procedure": "pivot", "fiducial": None})
            await expect(
                op, {"type": "calibration_finish", "procedure": "pivot"}, "degenerate_input", "2"
            )
            await op.request({"type": "calibration_sample", "procedure": "pivot"})
            msg = await expect(
                op, {"type": "calibration_finish", "procedure": "pivot"}, "degenerate_input"
            )
            assert "deg" in msg  # the rotation spread that made it fail
            np.testing.assert_allclose(edge(d, "O_clicker", "clicker_tip"), tip, atol=0)
            await expect(
                op,
                {"type": "calibration_sample", "procedure": "pivot", "fiducial": "nasion"},
                "invalid_message",
            )
            # hmd: readings stamped 5 s before their time are outside the tracker history
            await asyncio.sleep(0.5)  # the daemon's clock estimate of this client
            await cal.calibrate_hmd(op, seconds=0.8, stamp_offset_s=-5.0, finish=False)
            await expect(
                op,
                {
                    "type": "hmd_marker",
                    "stamp": 1.0,
                    "pose": {**bad_pose, "frame": "H", "orientation": [0, 0, 0, 2]},
                },
                "invalid_pose",
            )
            fin = {"type": "calibration_finish", "procedure": "hmd"}
            await expect(op, fin, "degenerate_input", "0 paired HMD samples")
            rejected = d.services["calibration"].runs["hmd"].rejected  # type: ignore[attr-defined]
            assert rejected > 30
            # patient: an unknown fiducial; then fiducials digitised on one line (a wrong touch)
            await op.request({"type": "calibration_start", "procedure": "patient"}, timeout=30.0)
            await expect(
                op,
                {"type": "calibration_sample", "procedure": "patient", "fiducial": "chin"},
                "invalid_message",
                "unknown fiducial",
            )

            def on_a_line(name: str, p: cal.Vec3) -> cal.Vec3:
                k = {"nasion": 0.0, "lpa": 1.0, "rpa": 2.0, "cz": 3.0}[name]
                return (-0.06 + 0.04 * k, 0.0, 0.09)

            await cal.register_patient(op, points=0, fle_m=0.0, fiducial_at=on_a_line, finish=False)
            await expect(
                op,
                {"type": "calibration_finish", "procedure": "patient"},
                "degenerate_input",
                "collinear",
            )
            await op.request({"type": "calibration_cancel", "procedure": "patient"})
            # a registration over the configured bound (FRE 0.05 mm) is refused with the reason
            await cal.register_patient(op, points=20, finish=False)
            msg = await expect(
                op, {"type": "calibration_finish", "procedure": "patient"}, "refused"
            )
            assert "FRE" in msg and "0.05 mm" in msg
            for k, T in edges.items():
                np.testing.assert_allclose(edge(d, *k), T, atol=0)
        assert d.frames.edge("O_head", "MRI").source == "simulated_truth"  # type: ignore[union-attr]
        assert d.store is not None
        assert await d.store.latest_registration("O_head<-MRI") is None
        assert await d.store.latest_calibration("pivot:clicker") is None
        # the command line's run, once the operator above has gone (and with it the lease)
        args = cli.build_parser().parse_args(
            ["--port", str(d.port), "calibrate", "pivot", "--poses", "8", "--auto"]
        )
        assert await cli.cmd_calibrate(args) == 0
        out = capsys.readouterr().out
        assert "pivot run" in out and "O_clicker <- clicker_tip" in out
        # auto: one sample per new pose (and the pose at the start, if the tracker saw it fresh)
        assert re.search(r"\b(8|9) samples", out), out
        assert await d.store.latest_calibration("pivot:clicker") is not None
