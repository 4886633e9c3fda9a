"""The safety core over the protocol, with the simulated iiwa and tracker: DESIGN's invariants.

Each test drives ``ramsd`` (in-process, real TCP, the real FRI process over UDP against the
simulated controller, the real NDI driver over a pty) the way an operator would, and ends with the
simulated robot at rest.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.unity_stub import motion
from clients.unity_stub.client import StubClient, StubError
from server.app import Daemon
from server.config import load_config
from tests import robot_rig as rig
from tests.robot_rig import simulated_daemon
from tests.waiting import until as _until

pytestmark = pytest.mark.timeout(90)

PARK = np.radians([0, 30, 0, -100, 0, 50, 0])


@pytest.fixture
async def daemon(tmp_path: Path) -> AsyncIterator[Daemon]:
    async with simulated_daemon(tmp_path) as d:
        yield d


def operator(d: Daemon, name: str = "op", **kw: Any) -> StubClient:
    return rig.operator(d.port, name, **kw)


def sim_q(d: Daemon) -> np.ndarray:
    assert d.world is not None
    return np.asarray(d.world.joint_positions(), dtype=np.float64)


async def at_rest(d: Daemon, timeout: float = 10.0) -> np.ndarray:
    """Wait until the simulated robot stops moving; its joints."""
    return await rig.at_rest(lambda: sim_q(d), timeout)


# -- the robot moves only along a plan the lease holder confirmed ---------------------------------


async def test_robot_moves_only_along_a_confirmed_plan_of_the_lease_holder(daemon: Daemon) -> None:
    d = daemon
    q0 = sim_q(d)
    async with (
        operator(d, "op") as op,
        operator(d, "op2") as op2,
        StubClient(port=d.port, name="viewer") as viewer,
    ):
        assert op.welcome is not None and op.welcome["lease"] is True
        preview = await motion.move_to(op, named="park")
        assert preview["type"] == "plan_preview" and len(preview["plan_id"]) == 16
        assert preview["waypoints"][0]["t"] == 0.0
        np.testing.assert_allclose(preview["goal"], PARK, atol=1e-9)
        assert len(preview["flange_path"]) == len(preview["waypoints"])
        await asyncio.sleep(0.3)
        np.testing.assert_allclose(sim_q(d), q0, atol=1e-6)  # a preview moves nothing
        for who, code in ((viewer, "forbidden"), (op2, "lease_held")):
            with pytest.raises(StubError) as e:
                await motion.confirm(who, preview)
            assert e.value.code == code
        with pytest.raises(StubError) as e:  # a confirm bound to another lease generation
            await motion.confirm(op, {**preview, "lease_generation": 99})
        assert e.value.code == "refused" and "generation" in e.value.message
        await asyncio.sleep(0.2)
        np.testing.assert_allclose(sim_q(d), q0, atol=1e-6)
        await op.subscribe("execution")
        started = await motion.confirm(op, preview)
        assert started["plan_id"] == preview["plan_id"]
        final = await motion.follow(op, preview["plan_id"], timeout=30.0)
        assert final["state"] == "done" and final["fraction"] == pytest.approx(1.0)
    q = await at_rest(d)
    np.testing.assert_allclose(q, PARK, atol=2e-3)


async def test_only_the_latest_preview_and_a_fresh_start_are_confirmed(daemon: Daemon) -> None:
    d = daemon
    async with operator(d) as op:
        first = await motion.move_to(op, named="park")
        second = await motion.move_to(op, named="home")
        with pytest.raises(StubError) as e:
            await motion.confirm(op, first)
        assert e.value.code == "refused" and "not_latest" in e.value.message
        # the robot moves (park) under another plan: the home preview's start is now stale
        await op.subscribe("execution")
        third = await motion.move_to(op, named="park")
        await motion.confirm(op, third)
        assert (await motion.follow(op, third["plan_id"], timeout=30.0))["state"] == "done"
        assert second["plan_id"] != third["plan_id"]
        again = await motion.move_to(op, named="home")  # previewed from park
        assert again["plan_id"] != second["plan_id"]
    await at_rest(d)


async def test_unreachable_or_malformed_moves_are_refused_and_change_nothing(
    daemon: Daemon,
) -> None:
    d = daemon
    async with operator(d) as op:
        for msg, code in (
            ({"type": "move_to_joints", "named": "nowhere"}, "invalid_message"),
            ({"type": "move_to_joints", "joints": [0, 0, 0, 0, 0, 0, 5.0]}, "refused"),
            ({"type": "move_to_joints"}, "invalid_message"),
            ({"type": "move_to_joints", "joints": [0] * 7, "named": "park"}, "invalid_message"),
            ({"type": "confirm_execute", "plan_id": "00", "lease_generation": 1}, "refused"),
        ):
            with pytest.raises(StubError) as e:
                await op.request(msg)
            assert e.value.code == code, msg
        assert (await op.ping())["type"] == "pong"
    assert d.services["execution"].lifecycle.active is None  # type: ignore[attr-defined]


# -- every fault stops motion ---------------------------------------------------------------------


async def _start_long_move(d: Daemon, op: StubClient) -> dict[str, Any]:
    await op.subscribe("execution")
    preview = await motion.move_to(op, named="park", speed_factor=0.05)
    await motion.confirm(op, preview)
    await _until(lambda: float(np.max(np.abs(sim_q(d)))) > 0.01, 10.0, "the robot to move")
    return preview


_stopped_with = rig.stopped_with


async def test_loss_of_the_operators_client_stops_motion(daemon: Daemon) -> None:
    d = daemon
    op = operator(d, reconnect=False)
    await op.connect()
    preview = await _start_long_move(d, op)
    w = op._writer
    assert w is not None
    w.transport.abort()  # the headset's app dies
    await _stopped_with(d, preview["plan_id"], "operator_disconnected")
    q = await at_rest(d)
    assert float(np.max(np.abs(q - PARK))) > 0.05  # it stopped on the way, not at the goal
    with contextlib.suppress(Exception):
        await op.close()


async def test_a_silent_operator_stops_motion(daemon: Daemon) -> None:
    d = daemon
    async with StubClient(port=d.port, name="op", role="operator", keepalive_s=None) as op:
        op._answer_probe = lambda msg: None  # type: ignore[method-assign]  # no clock replies
        preview = await _start_long_move(d, op)
        await _stopped_with(d, preview["plan_id"], "operator_silent")
    await at_rest(d)


async def test_losing_the_lease_stops_motion(daemon: Daemon) -> None:
    d = daemon
    async with operator(d) as op:
        preview = await _start_long_move(d, op)
        await op.request({"type": "release_lease"})
        await _stopped_with(d, preview["plan_id"], "lease_released")
    await at_rest(d)


async def test_an_occluded_patient_marker_stops_motion(daemon: Daemon) -> None:
    d = daemon
    assert d.world is not None
    async with operator(d) as op:
        preview = await _start_long_move(d, op)
        d.world.set_occluded("patient")
        await _stopped_with(d, preview["plan_id"], "patient_marker_lost")
        d.world.set_occluded("patient", False)
    await at_rest(d)


async def test_stop_motion_from_any_client_stops_the_robot(daemon: Daemon) -> None:
    d = daemon
    async with operator(d) as op, StubClient(port=d.port, name="nurse") as viewer:
        preview = await _start_long_move(d, op)
        ack = await motion.stop(viewer, "someone walked in")
        assert ack["stopped"] == preview["plan_id"]
        await _stopped_with(d, preview["plan_id"], "stop_requested")
    await at_rest(d)


async def test_a_stop_latches_until_a_new_confirm(daemon: Daemon) -> None:
    d = daemon
    async with operator(d) as op:
        preview = await _start_long_move(d, op)
        await motion.stop(op)
        await _stopped_with(d, preview["plan_id"], "stop_requested")
        q = await at_rest(d)
        with pytest.raises(StubError) as e:
            await motion.confirm(op, preview)  # the stopped plan cannot be resumed
        assert e.value.code == "refused"
        await asyncio.sleep(0.3)
        np.testing.assert_allclose(sim_q(d), q, atol=1e-6)
        resumed = await motion.move_to(op, named="park")  # a new preview from where it stopped
        np.testing.assert_allclose(resumed["start"], q, atol=5e-3)
        await motion.confirm(op, resumed)
        assert (await motion.follow(op, resumed["plan_id"], timeout=30.0))["state"] == "done"
    np.testing.assert_allclose(await at_rest(d), PARK, atol=2e-3)


# -- nothing is lost: the audit log ---------------------------------------------------------------


async def test_every_preview_confirm_refusal_and_end_is_audited(daemon: Daemon) -> None:
    d = daemon
    async with operator(d, "alice") as op:
        preview = await motion.move_to(op, named="park")
        with pytest.raises(StubError):
            await motion.confirm(op, {**preview, "lease_generation": 99})
        await op.subscribe("execution")
        await motion.confirm(op, preview)
        await motion.follow(op, preview["plan_id"], timeout=30.0)
        session = op.welcome["session_id"] if op.welcome else ""
    svc = d.services["execution"]
    await asyncio.sleep(0.2)
    assert not svc._writes  # type: ignore[attr-defined]
    assert d.store is not None
    rows = [r for r in await d.store.audit() if preview["plan_id"] in r.what]
    whats = [r.what.split()[0] for r in rows]
    assert whats[:2] == ["preview", "refuse"] and whats[-3:] == ["confirm", "start", "finish"]
    assert all(r.client == "alice" and r.session == session for r in rows)
    assert math.isfinite(rows[0].detail["stamp"])


async def test_a_lease_forced_away_mid_motion_stops_it(tmp_path: Path) -> None:
    async with simulated_daemon(tmp_path, **{"server.supervisors": ["safety-officer"]}) as d:
        async with operator(d) as op, operator(d, "safety-officer") as sup:
            preview = await _start_long_move(d, op)
            await sup.request({"type": "take_lease", "force": True})
            await _stopped_with(d, preview["plan_id"], "lease_forced")
            with pytest.raises(StubError) as e:  # the old holder can no longer confirm
                await motion.confirm(op, preview)
            assert e.value.code == "lease_held"
        await at_rest(d)


# -- by hand, from the README: rams-stub move-to ---------------------------------------------------


async def test_rams_stub_move_to_park_by_hand(daemon: Daemon) -> None:
    import sys

    d = daemon
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "clients.unity_stub.cli",
        "--port",
        str(d.port),
        "--name",
        "by-hand",
        "move-to",
        "--named",
        "park",
        "--yes",
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    out, err = await asyncio.wait_for(proc.communicate(), 60.0)
    text = out.decode() + err.decode()
    assert proc.returncode == 0, text
    assert "plan " in text and "executing" in text and "done" in text
    np.testing.assert_allclose(await at_rest(d), PARK, atol=2e-3)


async def test_the_iiwa_adapter_emits_typed_events(tmp_path: Path) -> None:
    from server.events import FriEvent, FriQualityChanged, FriStateChanged

    cfg = load_config(None, {"server.port": 0, "data_dir": str(tmp_path / "d"), **rig.SIMULATED})
    d = Daemon(cfg)
    seen: list[FriEvent] = []
    d.events.subscribe(FriEvent, seen.append)
    await d.start()
    try:
        await _until(lambda: rig.robot_ready(d), 30.0, "the simulated robot to be commanding")

        def states() -> list[str]:
            return [e.new for e in seen if isinstance(e, FriStateChanged)]

        # the events come through the FRI process's pipe, after the shared state says so
        await _until(lambda: states()[-1:] == ["COMMANDING_ACTIVE"], 10.0, "the state event")
        assert "MONITORING_READY" in states()
        assert any(isinstance(e, FriQualityChanged) for e in seen)
        assert all(e.source == "iiwa" for e in seen)
    finally:
        await d.stop()
