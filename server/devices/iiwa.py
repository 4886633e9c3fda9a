"""Daemon adapter for the KUKA LBR iiwa over FRI.

The FRI client runs in its own process (:class:`devices.iiwa.fri_process.FriClientProcess`):
the daemon's event loop serves protocol traffic and must not delay FRI replies. This adapter
reads the robot state from the shared-memory seqlock at ``publish_hz``, writes
``robot_base <- flange`` (forward kinematics of the measured joints) into the frame graph,
publishes ``robot_state`` and relays the FRI process's events to the log and ``status()``.

Time: edges and ``robot_state`` carry the state's *measurement* stamp (when its monitoring
datagram arrived, mapped onto the daemon clock), never the time the adapter read it; a state
older than ``state_budget`` makes ``status().ok`` False and says so.

The heartbeat that keeps the follower moving is beaten only while ``motion_authorised(now)``
returns True: the safety supervisor owns that callable (the default refuses everything). Without
beats the follower stops by itself within ``stale_after`` (braking along its path, within the
limits); ``execute`` refuses to start without authorisation. ``stop()`` brakes to rest (bounded by
``shutdown_brake_timeout``) before it ends the FRI process.

In simulated mode it also runs the robot controller (:mod:`devices.iiwa.simulator`) in a thread
of the daemon, sending to the FRI process over loopback; its robot application opens the FRI
session and starts the overlay motion (``sim_auto_start``), and its joints drive the
:class:`~server.simworld.SimWorld` (``world.fk = forward_kinematics``).

Pipelines move the robot with :meth:`IiwaService.execute` (an :class:`ExecuteResult`, or
:class:`TrajectoryRejected` with the joint and the figure, :class:`FriNotCommanding`,
:class:`NoHeartbeat`, :class:`FollowerBusy`, :class:`FriTimeout`) and stop it with
:meth:`IiwaService.stop_motion`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from devices.iiwa.errors import (
    FollowerBusy,
    FriNotCommanding,
    FriTimeout,
    MotionError,
    NoHeartbeat,
    TrajectoryRejected,
)
from devices.iiwa.fri_process import (
    ExecuteResult,
    FollowerChanged,
    FriClientProcess,
    FriProcessConfig,
    ProcessEvent,
    ProcessExited,
)
from devices.iiwa.messages import (
    DEFAULT_PORT,
    ClientCommandMode,
    ControlMode,
    Quality,
    SafetyState,
    SessionState,
    mode_name,
)
from devices.iiwa.session import (
    Clamped,
    ModeRefused,
    PeriodMissing,
    QualityChanged,
    Stalled,
    StateChanged,
)
from devices.iiwa.shared_state import StateSnapshot
from devices.iiwa.trajectory import JointTrajectory
from server import events
from server import transforms as tf
from server.devices.base import DeviceContext, DeviceService, DeviceStatus
from server.recording import Tap, tap

__all__ = [
    "Config",
    "ExecuteResult",
    "FollowerBusy",
    "FriNotCommanding",
    "FriTimeout",
    "IiwaService",
    "IiwaState",
    "MotionError",
    "NoHeartbeat",
    "TrajectoryRejected",
    "make_service",
]

_MODES = {
    "position": ClientCommandMode.POSITION,
    "torque": ClientCommandMode.TORQUE,
    "wrench": ClientCommandMode.WRENCH,
}


CommandModeName = Literal["position", "torque", "wrench"]


def _position_only() -> list[CommandModeName]:
    return ["position"]


class Config(BaseModel):
    """``[devices.iiwa]``. Angles in radians, times in seconds."""

    model_config = ConfigDict(extra="forbid", strict=True)
    mode: Literal["simulated", "real", "off"] = "simulated"
    host: str = Field(default="0.0.0.0", description="address the FRI client binds (real mode)")
    port: int | None = Field(
        default=None,
        ge=0,
        le=65535,
        description="FRI client port; default 30200 (real) or ephemeral (simulated)",
    )
    controller_host: str | None = Field(
        default=None, description="accept FRI datagrams only from this robot controller IP"
    )
    controller_port: int | None = Field(default=None, ge=1, le=65535)
    fri_version: Literal["1.15", "2.5", "2.7"] = Field(
        default="1.15",
        description="FRI version of the robot controller: 1.15 (Sunrise 1.x; 1.14 and 1.16 are "
        "the same bytes), 2.5 or 2.7 (Sunrise 2.x, Med; 2.7 adds length + CRC framing)",
    )
    monitor_reply: Literal["echo", "header"] | None = Field(
        default=None, description="MONITORING_* replies; default: the version's SDK default"
    )
    command_modes: list[CommandModeName] = Field(
        default_factory=_position_only,
        description="client command modes the driver moves the robot in (position always); in "
        "any other mode it mirrors the robot and status is not ok",
    )
    state_budget: float = Field(
        default=0.1, gt=0.0, le=5.0, description="s: an older robot state counts as lost"
    )
    shutdown_brake_timeout: float = Field(
        default=2.0, gt=0.0, le=10.0, description="s to brake to rest on shutdown"
    )
    position_margin: float = Field(default=0.02, ge=0.0, le=0.2, description="rad")
    velocity_scale: float = Field(default=0.9, gt=0.0, le=1.0)
    acceleration_scale: float = Field(default=0.9, gt=0.0, le=1.0)
    deviation_tolerance: float = Field(default=0.05, gt=0.0, le=0.5, description="rad")
    start_tolerance: float = Field(default=0.02, gt=0.0, le=0.5, description="rad")
    stale_after: float = Field(default=0.5, gt=0.0, le=10.0, description="s of daemon silence")
    publish_hz: float = Field(default=50.0, gt=0.0, le=500.0)
    realtime_priority: int = Field(
        default=80,
        ge=0,
        le=99,
        description="SCHED_FIFO priority of the FRI process (as lbr_fri_ros2_stack's rt_prio); "
        "needs root or an rtprio limit, else it runs as a normal process and says so; "
        "0 = normal priority",
    )
    cpu: int | None = Field(default=None, ge=0)
    send_period_ms: int = Field(
        default=5,
        ge=1,
        le=10,
        description="the robot application's send period; the guard uses the smaller of it "
        "and the controller's, so set it to the application's value (simulated: the period)",
    )
    # simulated controller only (a real controller's robot application sets these)
    receive_multiplier: int = Field(default=1, ge=1, le=10)
    sim_auto_start: bool = True
    sim_packet_loss: float = Field(default=0.0, ge=0.0, le=1.0)
    sim_on_time_periods: float = Field(
        default=1.0,
        ge=1.0,
        le=20.0,
        description="the simulated controller counts a reply on time within this many periods",
    )


@dataclass(frozen=True, eq=False)
class IiwaState:
    """The FRI process's latest state with its measurement stamp on the daemon clock (what the
    safety supervisor judges freshness by)."""

    snapshot: StateSnapshot
    stamp: float  # daemon clock: when the monitoring datagram of this state arrived
    age: float  # s, at the time of the call


def make_service(config: Config) -> DeviceService | None:
    if config.mode == "off":
        return None
    return IiwaService(config)


_STATE_NAMES = {int(s): s.name for s in SessionState}
_QUALITY_NAMES = {int(q): q.name for q in Quality}
_SAFETY_NAMES = {int(s): s.name for s in SafetyState}
_CONTROL_NAMES = {int(c): c.name for c in ControlMode}


def _never(now: float) -> bool:
    """The default motion authorisation: none (the safety supervisor replaces it)."""
    return False


def _explain_silence() -> str:
    from devices.iiwa.session import EXPLAIN_SILENCE

    return EXPLAIN_SILENCE


def _restart_overlay(sim: Any) -> None:
    """The simulated robot application with reconnect on (the Sunrise app's
    ``ramsd_reconnect``): after a quality abort it starts the overlay motion again."""
    if sim.session_open and not sim.overlay_requested and sim.safety_state == 0:
        sim.start_overlay(0.0)


class IiwaService(DeviceService):
    name = "iiwa"

    def __init__(self, config: Config) -> None:
        self.config = config
        self.proc: FriClientProcess | None = None
        self.sim_server: Any = None  # devices.iiwa.sim_server.SimulatorServer in simulated mode
        self._ctx: DeviceContext | None = None
        self._taps: tuple[Tap | None, Tap | None] = (None, None)
        self._task: asyncio.Task[None] | None = None
        self._stopping = False
        self._fk: Any = None
        self._detail = "starting"
        self._state = "starting"
        self._ok = False
        self._rate = 0.0
        self._last_rx: tuple[float, int] | None = None
        self._counters: dict[str, int] = {}
        self._log = logging.getLogger("ramsd.iiwa")
        self._last_stamp: float | None = None
        self.motion_authorised: Callable[[float], bool] = _never
        """Set by the safety supervisor: ``motion_authorised(now)`` (daemon clock) decides, on
        every publish cycle, whether the FRI process gets its heartbeat."""

    def __repr__(self) -> str:
        return f"<IiwaService {self.config.mode} {self._state} rate={self._rate:.0f}Hz>"

    # -- life cycle ------------------------------------------------------------------------
    async def start(self, ctx: DeviceContext) -> None:
        from devices.iiwa.model import IiwaModel

        self._ctx = ctx
        self._log = ctx.log
        c = self.config
        simulated = c.mode == "simulated"
        model = IiwaModel()
        self._fk = model.fk
        port = c.port if c.port is not None else (0 if simulated else DEFAULT_PORT)
        pcfg = FriProcessConfig(
            host="127.0.0.1" if simulated else c.host,
            port=port,
            controller_host=c.controller_host,
            controller_port=c.controller_port,
            version=c.fri_version,
            send_period_ms=c.send_period_ms,
            command_modes=frozenset(_MODES[m] for m in ["position", *c.command_modes]),
            position_margin=c.position_margin,
            velocity_scale=c.velocity_scale,
            acceleration_scale=c.acceleration_scale,
            deviation_tolerance=c.deviation_tolerance,
            start_tolerance=c.start_tolerance,
            stale_after=c.stale_after,
            monitor_reply=c.monitor_reply,
            realtime_priority=c.realtime_priority or None,
            cpu=c.cpu,
        )
        self._taps = (tap(ctx.recorder, "/device/iiwa/rx"), tap(ctx.recorder, "/device/iiwa/tx"))
        self.proc = FriClientProcess(pcfg, on_event=self._on_event, record=ctx.recorder is not None)
        await self.proc.start()
        assert self.proc.address is not None
        if simulated:
            self._start_simulator(ctx, model)
        self._state = "waiting"
        self._detail = "waiting for the robot controller's FRI packets"
        self._task = asyncio.create_task(self._loop(), name="iiwa-state")

    def _start_simulator(self, ctx: DeviceContext, model: Any) -> None:
        from devices.iiwa.model import forward_kinematics
        from devices.iiwa.quality import QualityConfig
        from devices.iiwa.sim_server import SimulatorServer
        from devices.iiwa.simulator import ControllerSim, SimConfig

        c = self.config
        assert self.proc is not None and self.proc.address is not None
        world = ctx.world
        q0 = world.joint_positions() if world is not None else None
        if world is not None:
            world.fk = forward_kinematics
        sim = ControllerSim(
            SimConfig(
                send_period_ms=c.send_period_ms,
                receive_multiplier=c.receive_multiplier,
                version=c.fri_version,
                quality=QualityConfig(on_time_fraction=c.sim_on_time_periods),
            ),
            q0=q0,
            gravity=model.gravity,
            fk=model.fk,
        )
        sim.stats.keep_latencies = False
        last = [0.0]

        def on_cycle(s: ControllerSim) -> None:
            now = time.monotonic()
            if world is not None and now - last[0] >= 0.005:
                last[0] = now
                world.set_joint_positions(s.q)

        self.sim_server = SimulatorServer(
            sim, ("127.0.0.1", self.proc.address[1]), loss_in=c.sim_packet_loss, on_cycle=on_cycle
        )
        self.sim_server.start()
        if c.sim_auto_start:
            self.sim_server.call(lambda s: (s.open_session(0.0), s.start_overlay(0.0)))

    async def stop(self) -> None:
        self._stopping = True
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self.proc is not None and self.proc.alive:
            # brake to rest within the limits before the FRI process ends: a robot left to the
            # controller's own abort stops hard, off the planned path
            try:
                st = await self.proc.stop_and_wait(
                    "the daemon is stopping", self.config.shutdown_brake_timeout
                )
                if st is not None and float(np.max(np.abs(st.commanded_v))) > 1e-6:
                    self._log.warning(
                        "iiwa still moving after %.1f s of braking; ending the FRI process",
                        self.config.shutdown_brake_timeout,
                    )
            except Exception:
                self._log.exception("iiwa: braking on shutdown failed")
        # the FRI process ends first: in simulated mode the controller then closes its session,
        # which the (already ended) client does not report as an unexpected IDLE
        if self.proc is not None:
            await self.proc.stop()
            self.proc = None
        if self.sim_server is not None:
            with contextlib.suppress(Exception):
                self.sim_server.call(lambda s: s.close_session(0.0))
            self.sim_server.stop()
            self.sim_server = None
        self._state, self._ok = "stopped", False

    # -- motion ----------------------------------------------------------------------------
    async def execute(self, traj: JointTrajectory) -> ExecuteResult:
        """Follow ``traj`` (starting at the robot's current position), if the supervisor
        authorises motion now. Raises :class:`NoHeartbeat` (not authorised),
        :class:`TrajectoryRejected` (joint and figure), :class:`FriNotCommanding`,
        :class:`FollowerBusy`, :class:`FriTimeout`."""
        if self.proc is None or not self.proc.alive:
            raise FriNotCommanding("the iiwa FRI process is not running")
        now = self._now()
        if not self.motion_authorised(now):
            raise NoHeartbeat("motion is not authorised (the safety supervisor says no)")
        self.proc.beat()
        return await self.proc.execute(traj)

    def stop_motion(self, reason: str = "stop requested") -> None:
        if self.proc is not None and self.proc.alive:
            self.proc.stop_motion(reason)

    def latest(self) -> IiwaState | None:
        """The latest robot state (None before the first datagram or when not running)."""
        if self.proc is None:
            return None
        st = self.proc.state()
        if st is None:
            return None
        age = time.monotonic() - st.stamp
        return IiwaState(st, self._now() - age, age)

    def _now(self) -> float:
        return self._ctx.clock() if self._ctx is not None else time.monotonic()

    # -- state -----------------------------------------------------------------------------
    def _record_datagrams(self, proc: FriClientProcess) -> None:
        """The FRI datagrams the process handed over (``/device/iiwa/rx`` and ``tx``)."""
        rx, tx = self._taps
        ctx = self._ctx
        if rx is None or tx is None or ctx is None:
            return
        for direction, unix_ns, data in proc.recorded():
            (rx if direction == 0 else tx)(data, unix_ns)

    async def _loop(self) -> None:
        period = 1.0 / self.config.publish_hz
        while True:
            try:
                self._publish_once()
            except Exception:  # never kill the adapter on one bad sample
                self._log.exception("iiwa state publish failed")
            await asyncio.sleep(period)

    def _publish_once(self) -> None:
        ctx, proc = self._ctx, self.proc
        if ctx is None or proc is None:
            return
        now = ctx.clock()
        if self.motion_authorised(now):
            proc.beat()
        if proc.record:
            self._record_datagrams(proc)
        if not proc.alive:
            self._state, self._ok = "fault", False
            self._detail = "the FRI process ended; restart the daemon"
            return
        if self.sim_server is not None and self.config.sim_auto_start:
            self.sim_server.call(_restart_overlay)
        st = proc.state()
        if st is None:
            return
        if self._last_rx is not None and now > self._last_rx[0]:
            dt = now - self._last_rx[0]
            if dt >= 0.5:
                self._rate = (st.received - self._last_rx[1]) / dt
                self._last_rx = (now, st.received)
        else:
            self._last_rx = (now, st.received)
        session = _STATE_NAMES.get(st.session_state, "IDLE")
        quality = _QUALITY_NAMES.get(st.quality, "POOR")
        age = time.monotonic() - st.stamp
        stamp = now - age  # the measurement stamp on the daemon clock
        c = self.config
        mode = mode_name(st.client_command_mode, c.fri_version)
        self._state = session.lower()
        self._ok = st.session_state >= SessionState.MONITORING_READY and st.quality >= Quality.GOOD
        if age > c.state_budget:
            self._ok = False
            self._state = "stale"
            self._detail = (
                f"the last robot state is {age:.2f} s old (budget {c.state_budget} s): "
                + _explain_silence()
            )
        elif st.mode_refused:
            self._ok = False
            self._detail = (
                f"the robot application asks for client command mode {mode}, which the driver "
                "does not command in (configured: "
                + ", ".join(sorted({"position", *c.command_modes}))
                + "): it mirrors the robot and moves nothing"
            )
        elif st.period_missing:
            self._ok = False
            self._detail = "the controller's datagrams carry no sendPeriod: the robot is held"
        self._counters = {
            "received": st.received,
            "replies": st.replies,
            "dropped": st.dropped,
            "duplicates": st.duplicates,
            "seq_jumps": st.seq_jumps,
            "clamped": st.clamped,
        }
        if self.sim_server is not None:
            self._counters["sim_safety_stops"] = self.sim_server.sim.stats.safety_stops
        if self._last_stamp is not None and st.stamp == self._last_stamp:
            return  # nothing new: the edge keeps its (ageing) measurement stamp
        self._last_stamp = st.stamp
        T = np.asarray(self._fk(st.q), dtype=np.float64)
        ctx.frames.set("robot_base", "flange", T, stamp=stamp, source="iiwa")
        pos, quat = tf.to_pos_quat(T)
        ctx.publish(
            "robot_state",
            {
                "session_state": session,
                "quality": quality,
                "safety_state": _SAFETY_NAMES.get(
                    -1 if st.safety_state is None else st.safety_state, "UNKNOWN"
                ),
                "control_mode": _CONTROL_NAMES.get(
                    -1 if st.control_mode is None else st.control_mode, ""
                ),
                "client_command_mode": mode,
                "q": [float(v) for v in st.q],
                "torque": [float(v) for v in st.torque],
                "external_torque": [float(v) for v in st.external_torque],
                "commanded_q": None
                if st.commanded_q is None
                else [float(v) for v in st.commanded_q],
                "flange": {
                    "position": pos,
                    "orientation": quat,
                    "frame": "robot_base",
                    "stamp": stamp,
                },
                "follower": st.follower.value,
            },
        )

    def _on_event(self, ev: ProcessEvent) -> None:
        """An event of the FRI process: the status detail, a log line, and a typed bus event."""
        log = self._log
        now = self._now()
        typed: events.FriEvent | None = None
        # state, quality and stall transitions are logged once, by the driver in the FRI process
        if isinstance(ev, StateChanged):
            self._detail = ev.explanation
            old = None if ev.old is None else ev.old.name
            typed = events.FriStateChanged(now, old, ev.new.name, ev.explanation)
        elif isinstance(ev, QualityChanged):
            if ev.new.name in ("POOR", "FAIR"):
                self._detail = ev.explanation
            old = None if ev.old is None else ev.old.name
            typed = events.FriQualityChanged(now, old, ev.new.name, ev.explanation)
        elif isinstance(ev, Stalled):
            self._detail = ev.explanation
            typed = events.FriStalled(now, ev.kind, ev.seconds, ev.explanation)
        elif isinstance(ev, ModeRefused | PeriodMissing):
            self._detail = ev.explanation
        elif isinstance(ev, Clamped):
            typed = events.FriCommandClamped(now, ev.reason)
        elif isinstance(ev, FollowerChanged):
            if ev.fault:
                log.warning("iiwa follower %s: %s", ev.state, ev.fault)
            else:
                log.info("iiwa follower %s", ev.state)
            typed = events.FollowerChanged(now, ev.state, ev.fault)
        elif isinstance(ev, ProcessExited):
            if self._stopping:
                log.info("the FRI process ended")
            else:
                log.error("the FRI process ended unexpectedly")
            self._detail = ev.explanation
            typed = events.FriProcessExited(now, ev.explanation)
        if self._ctx is not None and typed is not None:
            self._ctx.events.emit(typed)

    def status(self) -> DeviceStatus:
        return DeviceStatus(
            state=self._state,
            ok=self._ok,
            rate_hz=self._rate,
            detail=self._detail,
            counters=dict(self._counters),
        )
