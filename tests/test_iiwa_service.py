"""The daemon's iiwa adapter in simulated mode: FRI process + simulator + frame graph + topic."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest

from clients.unity_stub.client import StubClient
from devices.iiwa.model import forward_kinematics
from devices.iiwa.trajectory import JointTrajectory
from server import transforms as tf
from server.app import Daemon
from server.config import load_config
from server.devices.iiwa import Config, IiwaService, make_service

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
        gen = await svc.execute(JointTrajectory(np.array([0.0, 0.6]), np.vstack([q, target])))
        assert gen >= 1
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
    await svc.execute(JointTrajectory(np.array([0.0, 3.0]), np.vstack([q, target])))
    await asyncio.sleep(0.5)
    svc.stop_motion("operator pressed stop")
    while (st := svc.proc.state()) is not None and st.follower not in ("stopped", "fault"):
        assert time.monotonic() < deadline
        await asyncio.sleep(0.02)
    assert st is not None and st.follower == "stopped", (st, svc.status())
    assert st.progress < 3.0
