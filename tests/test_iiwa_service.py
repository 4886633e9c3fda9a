"""The daemon's iiwa adapter in simulated mode: FRI process + simulator + frame graph + topic."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.unity_stub.client import StubClient
from devices.iiwa.model import forward_kinematics
from devices.iiwa.trajectory import JointTrajectory
from server import transforms as tf
from server.app import Daemon
from server.config import load_config
from server.devices.iiwa import Config, FriNotCommanding, IiwaService, NoHeartbeat, make_service

pytestmark = pytest.mark.timeout(60)


def test_config_defaults_and_validation() -> None:
    c = Config()
    assert c.mode == "simulated" and c.port is None and c.send_period_ms == 5
    assert make_service(Config(mode="off")) is None
    assert isinstance(make_service(Config(mode="real", port=30201)), IiwaService)
    with pytest.raises(ValueError):
        Config(send_period_ms=0)
    with pytest.raises(ValueError):
        Config(unknown_key=1)  # type: ignore[call-arg]


@pytest.fixture
async def daemon(tmp_path: Path) -> AsyncIterator[Daemon]:
    cfg = load_config(
        None,
        {
            "server.port": 0,
            "data_dir": str(tmp_path),
            "devices.ndi.mode": "off",
            "devices.clicker.mode": "off",
            "devices.iiwa.mode": "simulated",
            "devices.iiwa.send_period_ms": 2,
            "devices.iiwa.publish_hz": 100,
            # wiring, not timing: a loaded CI machine must not end the simulated overlay
            "devices.iiwa.sim_on_time_periods": 20.0,
        },
    )
    d = Daemon(cfg)
    await d.start()
    try:
        yield d
    finally:
        await d.stop()


async def test_simulated_robot_state_frames_and_motion(daemon: Daemon) -> None:
    svc = daemon.devices["iiwa"]
    assert isinstance(svc, IiwaService)
    assert daemon.world is not None and daemon.world.fk is forward_kinematics
    assert svc.proc is not None and svc.proc.child_heavy_modules == []
    async with StubClient("127.0.0.1", daemon.port, name="test", role="viewer") as c:
        sub = await c.subscribe("robot_state")
        deadline = time.monotonic() + 20
        msg = await sub.next(timeout=10)
        while msg["session_state"] != "COMMANDING_ACTIVE":
            assert time.monotonic() < deadline, msg
            msg = await sub.next(timeout=10)
        q = np.array(msg["q"])
        assert msg["quality"] in ("GOOD", "EXCELLENT")
        assert msg["follower"] == "idle" and msg["commanded_q"] is not None
        assert np.max(np.abs(np.array(msg["torque"]))) > 1.0  # gravity via the model
        T = forward_kinematics(q)
        np.testing.assert_allclose(msg["flange"]["position"], T[:3, 3], atol=1e-6)
        assert msg["flange"]["frame"] == "robot_base"
        np.testing.assert_allclose(
            tf.from_pos_quat(msg["flange"]["position"], msg["flange"]["orientation"]), T, atol=1e-6
        )
        edge = daemon.frames.get("robot_base", "flange")
        np.testing.assert_allclose(edge.T[:3, 3], T[:3, 3], atol=1e-3)
        np.testing.assert_allclose(daemon.world.joint_positions(), q, atol=1e-4)

        # move: the simulated world's joints follow the FRI commands
        target = q + np.array([0.1, 0.05, 0.0, -0.05, 0.0, 0.1, 0.2])
        traj = JointTrajectory.min_jerk(msg["commanded_q"], target, 0.6)
        with pytest.raises(NoHeartbeat):  # the default: the supervisor authorises nothing
            await svc.execute(traj)
        svc.motion_authorised = lambda now: True
        res = await svc.execute(traj)
        assert res.generation >= 1 and res.duration == pytest.approx(0.6)
        while msg["follower"] != "done":
            assert time.monotonic() < deadline + 20, (
                msg,
                svc.status(),
                svc.sim_server.sim.events[-6:],
            )
            msg = await sub.next(timeout=10)
        await asyncio.sleep(0.2)
        np.testing.assert_allclose(daemon.world.joint_positions(), target, atol=2e-3)
        st = svc.status()
        assert st.ok and st.state == "commanding_active" and st.counters["received"] > 100
        assert st.counters["sim_safety_stops"] == 0


async def test_stop_motion_mid_trajectory(daemon: Daemon) -> None:
    svc = daemon.devices["iiwa"]
    assert isinstance(svc, IiwaService) and svc.proc is not None
    deadline = time.monotonic() + 20
    while (st := svc.proc.state()) is None or st.session_state != 4:
        assert time.monotonic() < deadline
        await asyncio.sleep(0.02)
    q = st.commanded_q if st.commanded_q is not None else st.q
    target = q + 0.5
    svc.motion_authorised = lambda now: True
    await svc.execute(JointTrajectory.min_jerk(q, target, 3.0))
    await asyncio.sleep(0.5)
    svc.stop_motion("operator pressed stop")
    while (st := svc.proc.state()) is not None and st.follower not in ("stopped", "fault"):
        assert time.monotonic() < deadline
        await asyncio.sleep(0.02)
    assert st is not None and st.follower == "stopped", (st, svc.status())
    assert st.progress < 3.0
    assert svc.proc.late_replies == 0  # the stop's reply was expected, not a stray


@pytest.fixture
async def calm(tmp_path: Path) -> AsyncIterator[Daemon]:
    """The daemon at 5 ms, its simulated controller never aborting on quality: these tests are
    about braking, not about timing on a loaded machine."""
    from devices.iiwa.messages import Quality

    d = Daemon(_config(tmp_path, 5))
    await d.start()
    svc = d.devices["iiwa"]
    assert isinstance(svc, IiwaService)
    svc.sim_server.call(lambda s: setattr(s.config, "abort_below", Quality.POOR))
    try:
        yield d
    finally:
        await d.stop()


def _config(tmp_path: Path, period_ms: int) -> Any:
    return load_config(
        None,
        {
            "server.port": 0,
            "data_dir": str(tmp_path),
            "devices.ndi.mode": "off",
            "devices.clicker.mode": "off",
            "devices.iiwa.mode": "simulated",
            "devices.iiwa.send_period_ms": period_ms,
            "devices.iiwa.publish_hz": 100,
            "devices.iiwa.sim_on_time_periods": 20.0,
        },
    )


async def _active(svc: IiwaService) -> np.ndarray:
    assert svc.proc is not None
    deadline = time.monotonic() + 20
    while (st := svc.proc.state()) is None or st.session_state != 4 or st.commanded_q is None:
        assert time.monotonic() < deadline
        await asyncio.sleep(0.02)
    return st.commanded_q


def _record_commands(sim: Any) -> None:
    """From now on, every accepted command and its cycle count (both lists reset at once, under
    the simulator's lock, so they stay aligned)."""
    sim.command_cycles = []
    sim.command_log = []


def _assert_within_limits(
    log: list[tuple[float, np.ndarray]], dt: float, cycles: list[int] | None = None
) -> None:
    """Velocities and accelerations of the accepted commands within the margined limits; with
    ``cycles`` (the controller's count of monitoring cycles between two accepted commands), a
    step across a lost reply spans its real time, as the robot sees it, not one period."""
    from devices.iiwa.limits import JointLimits

    lim = JointLimits.iiwa7().with_margins(0.02, 0.9, 0.9)
    q = np.array([c for _, c in log])
    steps = np.full(len(q) - 1, dt) if cycles is None else dt * np.asarray(cycles[1 : len(q)])
    v = np.diff(q, axis=0) / steps[:, None]
    assert np.all(np.abs(v) <= lim.qd_max * (1 + 1e-6)), np.max(np.abs(v) / lim.qd_max)
    a = np.diff(v, axis=0) / (0.5 * (steps[1:] + steps[:-1]))[:, None]
    assert np.all(np.abs(a) <= lim.qdd_max * (1 + 1e-4) + 1e-6), np.max(np.abs(a) / lim.qdd_max)


async def test_no_beats_without_authorisation_the_follower_brakes_within_limits(
    calm: Daemon,
) -> None:
    svc = calm.devices["iiwa"]
    assert isinstance(svc, IiwaService) and svc.proc is not None
    q = await _active(svc)
    allowed = [True]
    svc.motion_authorised = lambda now: allowed[0]
    sim = svc.sim_server.sim
    await svc.execute(JointTrajectory.min_jerk(q, q + 0.6, 3.0))
    await asyncio.sleep(0.6)  # moving
    svc.sim_server.call(_record_commands)
    allowed[0] = False  # the supervisor withdraws: no more beats
    deadline = time.monotonic() + 10
    while (st := svc.proc.state()) is not None and st.follower.value != "fault":
        assert time.monotonic() < deadline
        await asyncio.sleep(0.02)
    assert st is not None and st.progress < 3.0
    await asyncio.sleep(0.3)
    log, cycles = list(sim.command_log), list(sim.command_cycles)
    assert len(log) > 50 and len(cycles) == len(log)
    _assert_within_limits(log, 0.005, cycles)
    np.testing.assert_allclose(log[-1][1], log[-2][1], atol=1e-9)  # at rest
    assert sim.stats.safety_stops == 0


async def test_controller_silence_makes_edge_and_status_stale_within_100_ms(
    daemon: Daemon,
) -> None:
    svc = daemon.devices["iiwa"]
    assert isinstance(svc, IiwaService)
    await _active(svc)
    await asyncio.sleep(0.1)
    assert svc.status().ok
    assert not daemon.frames.is_stale("robot_base", "flange", 0.05)

    def silence(s: object) -> None:
        s.session_open = False  # type: ignore[attr-defined]
        s._idle_left = 0  # type: ignore[attr-defined]

    svc.sim_server.call(silence)
    t0 = time.monotonic()
    while svc.status().ok:
        assert time.monotonic() - t0 < 0.1 + 0.05, "status still ok"  # budget + 5 publish cycles
        await asyncio.sleep(0.005)
    st = svc.status()
    assert st.state == "stale" and "old" in st.detail and "budget" in st.detail
    latest = svc.latest()
    assert latest is not None and latest.age > 0.1
    assert latest.stamp == pytest.approx(daemon.frames.get("robot_base", "flange").stamp, abs=1e-3)
    assert daemon.frames.is_stale("robot_base", "flange", 0.1)


async def test_shutdown_brakes_to_rest_before_the_fri_process_ends(tmp_path: Path) -> None:
    from devices.iiwa.messages import Quality

    d = Daemon(_config(tmp_path, 5))
    await d.start()
    try:
        svc = d.devices["iiwa"]
        assert isinstance(svc, IiwaService)
        svc.sim_server.call(lambda s: setattr(s.config, "abort_below", Quality.POOR))
        q = await _active(svc)
        svc.motion_authorised = lambda now: True
        sim = svc.sim_server.sim
        await svc.execute(JointTrajectory.min_jerk(q, q + 0.8, 3.0))
        await asyncio.sleep(1.0)  # mid-motion, near peak speed
        svc.sim_server.call(_record_commands)
    finally:
        await d.stop()
    log, cycles = list(sim.command_log), list(sim.command_cycles)
    assert len(cycles) == len(log)
    q_log = np.array([c for _, c in log])
    v = np.diff(q_log, axis=0) / (0.005 * np.asarray(cycles[1:]))[:, None]
    assert np.max(np.abs(v[:5])) > 0.1  # it was moving when the daemon stopped
    _assert_within_limits(log, 0.005, cycles)
    # at rest before the FRI process ended: the last command repeats the one before, and the
    # brake's tail is slow (one acceleration step of the guard is under 0.07 rad/s at 5 ms)
    assert np.max(np.abs(v[-1])) < 1e-9 and np.max(np.abs(v[-3:])) < 0.07
    assert sim.stats.safety_stops == 0


async def test_status_names_a_command_mode_the_driver_does_not_command_in(daemon: Daemon) -> None:
    from devices.iiwa.messages import ClientCommandMode

    svc = daemon.devices["iiwa"]
    assert isinstance(svc, IiwaService)
    await _active(svc)
    await asyncio.sleep(0.05)
    assert svc.status().ok

    def torque(s: object) -> None:
        s.config.client_command_mode = ClientCommandMode.TORQUE  # type: ignore[attr-defined]

    svc.sim_server.call(torque)  # the robot application switches to a torque overlay
    deadline = time.monotonic() + 5
    while svc.status().ok:
        assert time.monotonic() < deadline
        await asyncio.sleep(0.01)
    st = svc.status()
    assert "TORQUE" in st.detail and "moves nothing" in st.detail
    svc.motion_authorised = lambda now: True
    with pytest.raises(FriNotCommanding, match="TORQUE"):
        await svc.execute(JointTrajectory.min_jerk(np.zeros(7), np.zeros(7), 0.5))
