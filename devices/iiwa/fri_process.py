"""The FRI client in its own process, with a lock-free state hand-off to the daemon.

Why a process: measured in the spec (section "where the loop runs") and again by
``bench/fri_loop_bench.py``: protocol traffic in the daemon's event loop (JSON for 4 HMD
clients at 60 Hz) delays FRI replies past the send period. A thread would still share the GIL
with every callback of the daemon. A process has its own interpreter, its own (uv)loop and its
own core slice; the daemon talks to it through:

- a ``multiprocessing`` pipe, daemon -> FRI: :class:`ExecuteRequest` (a whole trajectory,
  pickled once), :class:`StopRequest`, :class:`CancelRequest`, :class:`Shutdown`; FRI -> daemon:
  :class:`Reply` (to the request with the same id), events (state and quality transitions,
  stalls, follower changes) and log lines, sent by a helper thread so the FRI loop never blocks
  on the pipe;
- a seqlock in shared memory (:mod:`devices.iiwa.shared_state`): the FRI loop publishes the
  robot state after every reply, the daemon reads it whenever it wants; the daemon's heartbeat
  goes the other way, and a silent daemon stops the follower (``stale_after``).

Every request carries an id. An execute carries its deadline too: the child refuses one that
arrives late, and a parent that times out sends :class:`CancelRequest`, which stops the
trajectory if it was started after all; a reply whose id no caller waits for any more is dropped,
so a late reply can never answer a later call.

The child imports numpy, protobuf and this package's FRI modules only (no Pinocchio).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import multiprocessing as mp
import os
import queue
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any, Literal

import numpy as np

from devices.iiwa import shared_state as ss
from devices.iiwa.datagram_tap import TapReader, TapWriter
from devices.iiwa.driver import FriClientDriver
from devices.iiwa.errors import (
    ERROR_KINDS,
    KIND_OF,
    FollowerBusy,
    FriNotCommanding,
    FriTimeout,
    MotionError,
    NoHeartbeat,
    TrajectoryRejected,
)
from devices.iiwa.follower import FollowerState, TrajectoryFollower
from devices.iiwa.limits import JointLimits
from devices.iiwa.messages import (
    DEFAULT_PORT,
    ClientCommandMode,
    FriVersion,
    MonitoringMessage,
    SessionState,
)
from devices.iiwa.session import (
    Clamped,
    Event,
    FriSession,
    SessionConfig,
)
from devices.iiwa.trajectory import JointTrajectory, LimitBreach

__all__ = [
    "ExecuteResult",
    "FollowerBusy",
    "FriClientProcess",
    "FriNotCommanding",
    "FriProcessConfig",
    "FriTimeout",
    "NoHeartbeat",
    "TrajectoryRejected",
]

log = logging.getLogger(__name__)
HEAVY_MODULES = ("pinocchio", "coal", "hppfcl")  # never loaded by the FRI process


@dataclass(frozen=True)
class FriProcessConfig:
    host: str = "0.0.0.0"
    port: int = DEFAULT_PORT
    controller_host: str | None = None  # accept datagrams only from this IP
    controller_port: int | None = None  # ... and this source port
    version: FriVersion = "1.15"
    send_period_ms: int | None = None  # the configured send period (the guard uses the smaller)
    command_modes: frozenset[ClientCommandMode] = frozenset({ClientCommandMode.POSITION})
    position_margin: float = 0.02  # rad inside the joint limits
    velocity_scale: float = 0.9  # of the velocity limits
    acceleration_scale: float = 0.9  # of the acceleration limits
    deviation_tolerance: float = 0.05  # rad, commanded vs measured
    start_tolerance: float = 0.02  # rad, trajectory start vs current command
    path_tolerance: float = 0.05  # rad, command behind the trajectory: sustained clamping
    max_clamped_time: float = 0.5  # s of clamping in a row: sustained clamping
    stale_after: float | None = 0.5  # s without the daemon's heartbeat stops the follower
    monitor_reply: Literal["echo", "header"] | None = None  # None: the version's SDK default
    silence_after: float = 1.0
    state_stall_after: float = 5.0
    realtime_priority: int | None = None  # SCHED_FIFO priority, if the OS allows it
    cpu: int | None = None  # pin the FRI process to this CPU
    log_level: int = logging.INFO


# -- the pipe protocol ------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ExecuteRequest:
    request_id: int
    times: Any  # (N,) s
    positions: Any  # (N, 7) rad
    velocities: Any  # (N, 7) rad/s or None
    deadline: float  # monotonic: refuse to start after this


@dataclass(frozen=True)
class StopRequest:
    request_id: int
    reason: str


@dataclass(frozen=True)
class CancelRequest:
    request_id: int  # of an execute the parent stopped waiting for


@dataclass(frozen=True)
class Shutdown:
    pass


@dataclass(frozen=True)
class Reply:
    request_id: int
    generation: int = -1  # of the trajectory started (execute)
    error: str = ""  # "" | a key of devices.iiwa.errors.ERROR_KINDS
    message: str = ""
    breach: LimitBreach | None = None
    follower: str = ""  # follower state after the request


Request = ExecuteRequest | StopRequest | CancelRequest | Shutdown


@dataclass(frozen=True)
class ExecuteResult:
    """What ``FriClientProcess.execute`` returns: the trajectory is loaded and will be followed."""

    request_id: int
    generation: int
    duration: float  # s


class _PipeLogHandler(logging.Handler):
    def __init__(self, out: queue.SimpleQueue[Any]) -> None:
        super().__init__()
        self.out = out

    def emit(self, record: logging.LogRecord) -> None:
        with contextlib.suppress(Exception):
            self.out.put(("log", record.levelno, record.name, record.getMessage()))


@dataclass(frozen=True)
class FollowerChanged:
    """The follower in the FRI process changed state (``fault`` says why it faulted)."""

    state: str
    fault: str | None


@dataclass(frozen=True)
class ProcessExited:
    explanation: str


ProcessEvent = Event | FollowerChanged | ProcessExited
"""What the FRI process reports to the daemon: the session's frozen events, sent as they are
(picklable), plus the follower's and the process's own."""


def _apply_os_tuning(cfg: FriProcessConfig) -> list[str]:
    notes = []
    if cfg.cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {cfg.cpu})
            notes.append(f"pinned to CPU {cfg.cpu}")
        except OSError as e:
            notes.append(f"could not pin to CPU {cfg.cpu}: {e}")
    if cfg.realtime_priority is not None and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.realtime_priority))
            notes.append(f"SCHED_FIFO priority {cfg.realtime_priority}")
        except OSError as e:
            notes.append(f"no real-time priority ({e}); running as a normal process")
    return notes


def _child_main(
    cfg: FriProcessConfig, conn: Connection, shm_name: str, tap_conn: Connection | None = None
) -> None:
    # Ctrl-C in a terminal reaches the whole process group: the parent decides when we stop.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    out: queue.SimpleQueue[Any] = queue.SimpleQueue()
    root = logging.getLogger()
    root.handlers[:] = [_PipeLogHandler(out)]
    root.setLevel(cfg.log_level)

    def sender() -> None:
        while True:
            item = out.get()
            if item is None:
                return
            try:
                conn.send(item)
            except (OSError, EOFError):
                return

    t = threading.Thread(target=sender, name="fri-events", daemon=True)
    t.start()
    for note in _apply_os_tuning(cfg):
        log.info("FRI process: %s", note)
    try:
        import uvloop

        runner: Callable[..., Any] = uvloop.run
    except ImportError:  # pragma: no cover - uvloop is a dependency on Linux
        runner = asyncio.run
    shm = ss.SharedState.attach(shm_name)
    tap = None if tap_conn is None else TapWriter(os.dup(tap_conn.fileno()))
    try:
        runner(FriChild(cfg, conn, shm, out, tap).run())
    finally:
        out.put(None)
        t.join(2.0)
        shm.close()


class FriChild:
    """The FRI process's side: session + follower + UDP driver, fed by the pipe, publishing the
    state block after every datagram. All methods but :meth:`prepare` run on the FRI loop."""

    def prepare(self, msg: Any) -> Any:
        """In the reader thread, off the FRI loop: build the trajectory and check it against the
        limits at the command period expected now (the loop re-checks only if the period
        changed meanwhile, and checks the start against the robot itself)."""
        if not isinstance(msg, ExecuteRequest):
            return msg
        try:
            traj = JointTrajectory(msg.times, msg.positions, msg.velocities)
        except ValueError as e:
            return _Prepared(msg.request_id, None, msg.deadline, error=TrajectoryRejected(str(e)))
        dt = self.session.expected_command_period()  # a float read: no lock needed
        try:
            self.follower.check(traj, dt)
        except TrajectoryRejected as e:
            return _Prepared(msg.request_id, traj, msg.deadline, error=e)
        return _Prepared(msg.request_id, traj, msg.deadline, checked_at=dt)

    def __init__(
        self,
        cfg: FriProcessConfig,
        conn: Connection,
        shm: ss.SharedState,
        out: queue.SimpleQueue[Any],
        tap: TapWriter | None = None,
    ) -> None:
        self.cfg = cfg
        self.conn = conn
        self.shm = shm
        self.out = out
        hard = JointLimits.iiwa7()
        limits = hard.with_margins(cfg.position_margin, cfg.velocity_scale, cfg.acceleration_scale)
        self.follower = TrajectoryFollower(
            limits,
            deviation_tolerance=cfg.deviation_tolerance,
            start_tolerance=cfg.start_tolerance,
            stale_after=cfg.stale_after,
            hard_limits=hard,
            path_tolerance=cfg.path_tolerance,
            max_clamped_time=cfg.max_clamped_time,
        )
        self.session = FriSession(
            SessionConfig(
                limits=limits,
                version=cfg.version,
                monitor_reply=cfg.monitor_reply,
                send_period_ms=cfg.send_period_ms,
                command_modes=cfg.command_modes,
                silence_after=cfg.silence_after,
                state_stall_after=cfg.state_stall_after,
            ),
            follower=self.follower,
        )
        controller = None
        if cfg.controller_host is not None:
            controller = (cfg.controller_host, cfg.controller_port)
        self.driver = FriClientDriver(
            self.session,
            bind=(cfg.host, cfg.port),
            controller=controller,
            on_event=self.on_event,
            on_cycle=self.on_cycle,
            tap=None if tap is None else tap.write,
        )
        self.clock = time.monotonic
        self._reported = (self.follower.state, self.follower.fault)
        self._cancelled: deque[int] = deque(maxlen=64)
        self._done: asyncio.Future[None] | None = None
        self._block = np.full(ss.N_SLOTS, np.nan)

    def __repr__(self) -> str:
        return f"<FriChild {self.driver!r} {self.follower!r}>"

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        self._done = loop.create_future()
        await self.driver.start()
        start_pipe_reader(
            self.conn, loop, self.on_request, self.on_eof, "fri-commands", self.prepare
        )
        heavy = sorted(m for m in sys.modules if m.split(".")[0] in HEAVY_MODULES)
        self.out.put(("ready", self.driver.address, heavy))
        try:
            await self._done
        finally:
            await self.driver.stop()

    # -- every datagram ----------------------------------------------------------------------
    def on_cycle(self, s: FriSession) -> None:
        f = self.follower
        if self.cfg.stale_after is not None:
            f.heartbeat(self.shm.heartbeat())
        m = s.last
        if m is None:
            return
        self._publish(s, m)
        now = (f.state, f.fault)
        if now != self._reported:
            self._reported = now
            self.out.put(("event", FollowerChanged(f.state.value, f.fault)))

    def _publish(self, s: FriSession, m: MonitoringMessage) -> None:
        b, slot, nan = self._block, ss.SLOT, math.nan
        st, f = s.stats, self.follower
        b[slot["stamp"]] = s.last_rx if s.last_rx is not None else nan
        b[slot["session_state"]] = int(m.session_state)
        b[slot["quality"]] = int(m.quality)
        b[slot["safety_state"]] = nan if m.safety_state_raw is None else m.safety_state_raw
        b[slot["control_mode"]] = nan if m.control_mode is None else int(m.control_mode)
        ccm = m.client_command_mode_raw
        b[slot["client_command_mode"]] = nan if ccm is None else ccm
        b[slot["mode_refused"]] = 1.0 if s.refused_mode else 0.0
        b[slot["period_missing"]] = 1.0 if s.period_missing else 0.0
        b[slot["follower"]] = ss.FOLLOWER_INDEX[f.state]
        b[slot["generation"]] = f.generation
        b[slot["request_id"]] = f.tag if isinstance(f.tag, int) else -1
        b[slot["progress"]] = f.progress
        b[slot["received"]] = st.received
        b[slot["replies"]] = st.replies
        b[slot["dropped"]] = sum(st.dropped.values())
        b[slot["duplicates"]] = st.dropped["duplicate"]
        b[slot["seq_jumps"]] = st.seq_jumps
        b[slot["clamped"]] = sum(st.clamped.values())
        b[slot["send_period_ms"]] = nan if m.send_period_ms is None else m.send_period_ms
        b[slot["command_period"]] = s.command_period
        for name, arr in (
            ("q", m.measured_q),
            ("torque", m.measured_torque),
            ("external_torque", m.external_torque),
            ("commanded_q", s.last_command),
        ):
            i = slot[name]
            b[i : i + 7] = nan if arr is None else arr
        i = slot["commanded_v"]
        active = s.last_command is not None and m.session_state is SessionState.COMMANDING_ACTIVE
        b[i : i + 7] = s.guard.velocity if active else 0.0
        self.shm.scratch()[:] = b
        self.shm.publish()

    def on_event(self, ev: Event) -> None:
        if isinstance(ev, Clamped):
            return  # counted in the state block; too frequent for events
        self.out.put(("event", ev))

    # -- requests ----------------------------------------------------------------------------
    def on_request(self, req: Any) -> None:
        if isinstance(req, _Prepared):
            self._execute(req)
        elif isinstance(req, StopRequest):
            self.follower.request_stop(self.clock(), req.reason)
            self._reply(Reply(req.request_id, follower=self.follower.state.value))
        elif isinstance(req, CancelRequest):
            self._cancelled.append(req.request_id)
            if self.follower.tag == req.request_id and self.follower.active:
                self.follower.request_stop(self.clock(), "the daemon gave up waiting for it")
        elif isinstance(req, Shutdown):
            self._end()

    def _execute(self, req: _Prepared) -> None:
        rid, f, s = req.request_id, self.follower, self.session
        now = self.clock()
        if rid in self._cancelled or now > req.deadline:
            self._reply(
                Reply(rid, error="expired", message="the request arrived after its deadline")
            )
            return
        if self.cfg.stale_after is not None:
            f.heartbeat(self.shm.heartbeat())
        try:
            f.check_heartbeat(now)  # authorisation first: nothing else matters without it
        except NoHeartbeat as e:
            self._reply(Reply(rid, error="not_authorised", message=str(e)))
            return
        why = s.can_command()
        if why:
            self._reply(Reply(rid, error="not_commanding", message=why))
            return
        try:
            if req.error is not None:
                raise req.error
            assert req.trajectory is not None
            dt = s.expected_command_period()
            f.start(req.trajectory, now, dt, s.guard.last, tag=rid, checked_at=req.checked_at)
        except MotionError as e:
            breach = e.breach if isinstance(e, TrajectoryRejected) else None
            self._reply(Reply(rid, error=KIND_OF[type(e)], message=str(e), breach=breach))
            return
        self._reply(Reply(rid, generation=f.generation, follower=f.state.value))

    def _reply(self, reply: Reply) -> None:
        self.out.put(("reply", reply))

    def on_eof(self) -> None:  # the daemon is gone: stop commanding, end
        if self.follower.active:
            self.follower.request_stop(self.clock(), "the daemon went away")
        self._end()

    def _end(self) -> None:
        if self._done is not None and not self._done.done():
            self._done.set_result(None)


@dataclass(frozen=True, eq=False)
class _Prepared:
    """An execute request after the reader thread's work."""

    request_id: int
    trajectory: JointTrajectory | None
    deadline: float
    checked_at: float | None = None  # the command period its limit check passed at
    error: TrajectoryRejected | None = None  # it cannot be built or breaks a limit


def start_pipe_reader(
    conn: Connection,
    loop: asyncio.AbstractEventLoop,
    on_msg: Callable[[Any], None],
    on_eof: Callable[[], None],
    name: str,
    prepare: Callable[[Any], Any] | None = None,
) -> threading.Thread:
    """Read ``conn`` in a thread (blocking) and hand each message to ``loop``.

    Not ``loop.add_reader``: uvloop makes a watched fd non-blocking, and a pickled trajectory
    larger than the pipe buffer then fails half-read. The thread sleeps in ``recv`` (GIL free).
    """

    def run() -> None:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                with contextlib.suppress(RuntimeError):  # the loop may be closed already
                    loop.call_soon_threadsafe(on_eof)
                return
            if prepare is not None:
                msg = prepare(msg)
            try:
                loop.call_soon_threadsafe(on_msg, msg)
            except RuntimeError:
                return

    t = threading.Thread(target=run, name=name, daemon=True)
    t.start()
    return t


class FriClientProcess:
    """Parent-side handle. Call from the daemon's event loop."""

    def __init__(
        self,
        config: FriProcessConfig,
        on_event: Callable[[ProcessEvent], None] | None = None,
        record: bool = False,
    ) -> None:
        self.config = config
        self.on_event = on_event
        self.record = record  # hand every datagram to ``recorded()`` (see datagram_tap)
        self._tap: TapReader | None = None
        self.address: tuple[str, int] | None = None
        self.events_received = 0
        self.late_replies = 0  # replies nobody waited for any more (dropped)
        self.child_heavy_modules: list[str] = []  # Pinocchio & co. loaded in the child: none
        self._proc: Any = None
        self._conn: Connection | None = None
        self._shm: ss.SharedState | None = None
        self._ready: asyncio.Future[tuple[str, int]] | None = None
        self._pending: dict[int, asyncio.Future[Reply]] = {}
        self._next_id = 1
        self._unawaited: set[int] = set()  # ids of fire-and-forget requests (stop_motion)
        self._loop: asyncio.AbstractEventLoop | None = None

    def __repr__(self) -> str:
        pid = self._proc.pid if self._proc is not None else None
        return f"<FriClientProcess pid={pid} address={self.address} pending={len(self._pending)}>"

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    async def start(self, timeout: float = 30.0) -> None:
        ctx = mp.get_context("spawn")  # never fork a process that runs an event loop
        parent, child = ctx.Pipe()
        self._shm = ss.SharedState.create()
        self._conn = parent
        self._loop = loop = asyncio.get_running_loop()
        self._ready = loop.create_future()
        tap_child = None
        if self.record:
            tap_parent, tap_child = ctx.Pipe(duplex=False)
            self._tap = TapReader(os.dup(tap_parent.fileno()))
            tap_parent.close()
        self._proc = ctx.Process(
            target=_child_main,
            args=(self.config, child, self._shm.name, tap_child),
            name="ramsd-fri",
            daemon=True,
        )
        self._proc.start()
        child.close()
        if tap_child is not None:
            tap_child.close()
        start_pipe_reader(parent, loop, self._handle, self._on_eof, "fri-events-reader")
        try:
            self.address = await asyncio.wait_for(self._ready, timeout)
        except BaseException:
            await self.stop()
            raise

    def _on_eof(self) -> None:
        if self._ready is not None and not self._ready.done():
            self._ready.set_exception(RuntimeError("FRI process ended before it was ready"))
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(FriNotCommanding("the FRI process ended"))
        self._pending.clear()
        if self.on_event is not None:
            self.on_event(ProcessExited("the FRI process ended"))

    def _handle(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "ready":
            self.child_heavy_modules = list(msg[2])
            if self.child_heavy_modules:
                log.warning("the FRI process loaded %s", ", ".join(self.child_heavy_modules))
            if self._ready is not None and not self._ready.done():
                self._ready.set_result((str(msg[1][0]), int(msg[1][1])))
        elif kind == "log":
            _, level, name, text = msg
            logging.getLogger(name).log(level, "%s", text)
        elif kind == "reply":
            reply: Reply = msg[1]
            fut = self._pending.pop(reply.request_id, None)
            if reply.request_id in self._unawaited:
                self._unawaited.discard(reply.request_id)  # a stop nobody waits on: expected
            elif fut is None or fut.done():
                self.late_replies += 1
                log.info("late FRI reply to request %d dropped", reply.request_id)
            else:
                fut.set_result(reply)
        elif kind == "event":
            self.events_received += 1
            if self.on_event is not None:
                self.on_event(msg[1])

    def _send(self, msg: Request) -> None:
        if self._conn is None:
            raise FriNotCommanding("the FRI process is not running")
        self._conn.send(msg)

    def _new_id(self) -> int:
        rid, self._next_id = self._next_id, self._next_id + 1
        return rid

    async def _request(self, req: ExecuteRequest | StopRequest, timeout: float) -> Reply:
        assert self._loop is not None
        fut: asyncio.Future[Reply] = self._loop.create_future()
        self._pending[req.request_id] = fut
        try:
            self._send(req)
            return await asyncio.wait_for(fut, timeout)
        except TimeoutError:
            if isinstance(req, ExecuteRequest):
                with contextlib.suppress(OSError, ValueError, FriNotCommanding):
                    self._send(CancelRequest(req.request_id))
            raise FriTimeout(
                f"the FRI process did not answer request {req.request_id} within {timeout} s"
                + ("; it was cancelled" if isinstance(req, ExecuteRequest) else "")
            ) from None
        finally:
            self._pending.pop(req.request_id, None)

    async def execute(self, traj: JointTrajectory, timeout: float = 5.0) -> ExecuteResult:
        """Hand a trajectory to the follower. Raises :class:`TrajectoryRejected` (with the
        joint and the figure), :class:`FriNotCommanding`, :class:`NoHeartbeat`,
        :class:`FollowerBusy` or :class:`FriTimeout` (the request is then cancelled)."""
        vel = None if traj.velocities is None else np.asarray(traj.velocities)
        rid = self._new_id()
        req = ExecuteRequest(rid, traj.times, traj.positions, vel, time.monotonic() + timeout)
        reply = await self._request(req, timeout)
        if reply.error:
            cls = ERROR_KINDS.get(reply.error, FriNotCommanding)
            if cls is TrajectoryRejected:
                raise TrajectoryRejected(reply.message, reply.breach)
            raise cls(reply.message)
        return ExecuteResult(rid, reply.generation, traj.duration)

    def stop_motion(self, reason: str = "stop requested") -> int:
        """Ask the follower to stop along its path (fire and forget); returns the request id."""
        rid = self._new_id()
        if len(self._unawaited) > 1000:  # replies lost with a dead process: do not grow
            self._unawaited.clear()
        self._unawaited.add(rid)
        self._send(StopRequest(rid, reason))
        return rid

    async def stop_and_wait(self, reason: str, timeout: float = 2.0) -> ss.StateSnapshot | None:
        """Stop the follower and wait (at most ``timeout`` s) until the command is at rest, and
        has been for 3 command periods (so the controller has received the resting commands)."""
        rid = self._new_id()
        deadline = time.monotonic() + timeout
        with contextlib.suppress(FriTimeout):
            await self._request(StopRequest(rid, reason), timeout)
        st = self.state()
        rest_since: float | None = None
        while time.monotonic() < deadline and self.alive:
            st = self.state()
            at_rest = st is None or (
                st.follower not in (FollowerState.PENDING, FollowerState.FOLLOWING)
                and st.follower is not FollowerState.STOPPING
                and float(np.max(np.abs(st.commanded_v))) < 1e-9
            )
            now = time.monotonic()
            if not at_rest:
                rest_since = None
            elif rest_since is None:
                rest_since = now
            elif st is None or now - rest_since >= 3 * max(st.command_period, 0.001):
                return st
            await asyncio.sleep(0.002)
        return st

    def beat(self, now: float | None = None) -> None:
        if self._shm is not None:
            self._shm.beat(time.monotonic() if now is None else now)

    def state(self) -> ss.StateSnapshot | None:
        return None if self._shm is None else self._shm.read()

    def recorded(self) -> list[tuple[int, int, bytes]]:
        """The datagrams the FRI process handed over since the last call: (0 received / 1 sent,
        Unix ns, bytes). Never waits; empty unless started with ``record``."""
        return [] if self._tap is None else list(self._tap.read())

    async def stop(self, timeout: float = 5.0) -> None:
        if self._conn is not None:
            with contextlib.suppress(OSError, ValueError):
                self._conn.send(Shutdown())
        if self._proc is not None:
            proc = self._proc
            await asyncio.to_thread(proc.join, timeout)
            if proc.is_alive():
                proc.terminate()
                await asyncio.to_thread(proc.join, 2.0)
            self._proc = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._shm is not None:
            self._shm.close()
            self._shm = None
        if self._tap is not None:
            self._tap.close()
            self._tap = None
