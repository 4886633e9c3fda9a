"""The daemon with the simulated robot and tracker, as the motion tests drive it."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from clients.unity_stub.client import StubClient
from clients.unity_stub.scenarios import DEFAULT_PATIENT_IN_W, SCENARIOS, hmd_pose_message
from devices.iiwa.messages import SessionState
from server.app import Daemon
from server.config import load_config
from server.devices.iiwa import IiwaService
from tests.waiting import until

SIMULATED: dict[str, Any] = {
    "devices.iiwa.mode": "simulated",
    "devices.ndi.mode": "simulated",
    "devices.clicker.mode": "off",
    # the simulated controller counts a reply on time within 20 periods: these tests are about
    # the safety core, not about reply timing on a loaded 2-core machine
    "devices.iiwa.sim_on_time_periods": 20.0,
    # the planning service's warm-up (worker processes importing the planning stack, building the
    # scalp's hull) competes for the CPU with the FRI loop; the planning tests turn it back on
    "services.planning.warm_up": False,
}


def robot_ready(d: Daemon) -> bool:
    """The simulated robot is commanding, and the tracker sees the patient and tool markers."""
    iiwa = d.devices.get("iiwa")
    st = iiwa.latest() if isinstance(iiwa, IiwaService) else None
    return (
        st is not None
        and st.snapshot.session_state == SessionState.COMMANDING_ACTIVE
        and d.frames.edge("N", "O_head") is not None
        and d.frames.edge("N", "O_tool") is not None
    )


def avatar_current(d: Daemon) -> bool:
    """The operator's avatar is fresh and placed in robot_base (the planner and the operator watch
    see it): a test waits for this just before the request that depends on it, since on a loaded
    machine a sample computed a moment ago may already have aged past the 0.2 s budget."""
    s = d.services["avatar"].fresh_state()  # type: ignore[attr-defined]
    return not s.stale and s.shapes_base is not None


@contextlib.asynccontextmanager
async def simulated_daemon(tmp_path: Path, **overrides: Any) -> AsyncIterator[Daemon]:
    """``ramsd`` in-process on an ephemeral port, robot ready to be commanded."""
    cfg = {"server.port": 0, "data_dir": str(tmp_path / "data"), **SIMULATED, **overrides}
    d = Daemon(load_config(None, cfg))
    await d.start()
    try:
        await until(lambda: robot_ready(d), 30.0, "the simulated robot to be commanding")
        yield d
    finally:
        await d.stop()


def operator(port: int, name: str = "op", **kw: Any) -> StubClient:
    """An operator client that keeps talking (the supervisor stops a silent lease holder)."""
    return StubClient(port=port, name=name, role="operator", keepalive_s=0.2, **kw)


async def stopped_with(d: Daemon, plan_id: str, code: str) -> None:
    """Wait until ``plan_id`` ended; it must have stopped, with ``code`` as the reason."""
    svc = d.services["execution"]

    def ended() -> bool:
        state = svc.lifecycle.status(plan_id).state.value  # type: ignore[attr-defined]
        return state in ("stopped", "faulted")

    await until(ended, 5.0, f"plan {plan_id} to stop ({code})")
    status = svc.lifecycle.status(plan_id)  # type: ignore[attr-defined]
    assert (status.state.value, status.code) == ("stopped", code), status


async def at_rest(q: Callable[[], np.ndarray], timeout: float = 15.0) -> np.ndarray:
    """Wait until the joints ``q()`` stop changing (10 readings 20 ms apart); return them."""
    loop = asyncio.get_running_loop()
    last, still = q(), 0
    end = loop.time() + timeout
    while still < 10:
        await asyncio.sleep(0.02)
        now = q()
        still = still + 1 if np.max(np.abs(now - last)) < 1e-7 else 0
        last = now
        assert loop.time() < end, "the robot did not come to rest"
    return last


@dataclass
class Headset:
    """Streams the standing operator; ``right`` (W) overrides the right wrist when set."""

    right: tuple[float, float, float] | None = None
    sent: list[dict[str, Any]] = field(default_factory=list)
    running: bool = True

    def message(self, t: float) -> dict[str, Any]:
        pose = SCENARIOS["standing"](t, DEFAULT_PATIENT_IN_W)
        if self.right is not None:
            pose = replace(pose, right_wrist=self.right, curl=0.6)
        now = time.time()
        msg = hmd_pose_message(pose, now, packed=True)
        msg["head"]["stamp"] = now
        return msg

    async def run(self, op: Any, rate: float = 60.0) -> None:
        t0 = time.monotonic()
        while self.running:
            msg = self.message(time.monotonic() - t0)
            await op.send(msg)
            self.sent.append(msg)
            del self.sent[:-4]
            await asyncio.sleep(1.0 / rate)
