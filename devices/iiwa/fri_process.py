"""The FRI client in its own process, with a lock-free state hand-off to the daemon.

Why a process: measured in the spec (section "where the loop runs") and again by
``bench/fri_loop_bench.py``: protocol traffic in the daemon's event loop (JSON for 4 HMD
clients at 60 Hz) delays FRI replies past the send period. A thread would still share the GIL
with every callback of the daemon. A process has its own interpreter, its own (uv)loop and its
own core slice; the daemon talks to it through:

- a ``multiprocessing`` pipe, daemon -> FRI: ``execute`` (a whole trajectory, pickled once),
  ``stop``, ``shutdown``; FRI -> daemon: events (state and quality transitions, stalls, follower
  changes, log lines), sent by a helper thread so the FRI loop never blocks on the pipe;
- a seqlock in shared memory (:mod:`devices.iiwa.shared_state`): the FRI loop publishes the
  robot state after every reply, the daemon reads it whenever it wants; the daemon's heartbeat
  goes the other way, and a silent daemon stops the follower (``stale_after``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any, Literal

import numpy as np

from devices.iiwa import shared_state as ss
from devices.iiwa.driver import FriClientDriver
from devices.iiwa.follower import FollowerState, TrajectoryFollower
from devices.iiwa.limits import JointLimits
from devices.iiwa.messages import DEFAULT_PORT
from devices.iiwa.session import (
    Clamped,
    Dropped,
    Event,
    FriSession,
    QualityChanged,
    SessionConfig,
    Stalled,
    StateChanged,
)
from devices.iiwa.trajectory import JointTrajectory

log = logging.getLogger(__name__)

_FOLLOWER_CODE = {s.value: i for i, s in enumerate(FollowerState)}
_ZEROS = [0.0] * 7
assert tuple(s.value for s in FollowerState) == ss.FOLLOWER_CODES


@dataclass(frozen=True)
class FriProcessConfig:
    host: str = "0.0.0.0"
    port: int = DEFAULT_PORT
    controller_host: str | None = None  # accept datagrams only from this IP
    controller_port: int | None = None  # ... and this source port
    position_margin: float = 0.02  # rad inside the joint limits
    velocity_scale: float = 0.9  # of the velocity limits
    acceleration_scale: float = 0.9  # of the acceleration limits
    deviation_tolerance: float = 0.05  # rad, commanded vs measured
    start_tolerance: float = 0.02  # rad, trajectory start vs current command
    stale_after: float | None = 0.5  # s without the daemon's heartbeat stops the follower
    monitor_reply: Literal["echo", "header"] = "echo"
    framing: bool = False  # FRI 2.7 length + CRC
    silence_after: float = 1.0
    state_stall_after: float = 5.0
    realtime_priority: int | None = None  # SCHED_FIFO priority, if the OS allows it
    cpu: int | None = None  # pin the FRI process to this CPU
    log_level: int = logging.INFO


class _PipeLogHandler(logging.Handler):
    def __init__(self, out: queue.SimpleQueue[Any]) -> None:
        super().__init__()
        self.out = out

    def emit(self, record: logging.LogRecord) -> None:
        with contextlib.suppress(Exception):
            self.out.put(("log", record.levelno, record.name, record.getMessage()))


def _event_dict(ev: Event) -> dict[str, Any]:
    if isinstance(ev, StateChanged):
        return {
            "kind": "state",
            "old": None if ev.old is None else ev.old.name,
            "new": ev.new.name,
            "explanation": ev.explanation,
        }
    if isinstance(ev, QualityChanged):
        return {
            "kind": "quality",
            "old": None if ev.old is None else ev.old.name,
            "new": ev.new.name,
            "explanation": ev.explanation,
        }
    if isinstance(ev, Stalled):
        return {
            "kind": "stalled",
            "what": ev.kind,
            "seconds": ev.seconds,
            "state": None if ev.state is None else ev.state.name,
            "explanation": ev.explanation,
        }
    if isinstance(ev, Dropped):
        return {"kind": "dropped", "reason": ev.reason, "detail": ev.detail}
    assert isinstance(ev, Clamped)
    return {"kind": "clamped", "reason": ev.reason}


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


def _child_main(cfg: FriProcessConfig, conn: Connection, shm_name: str) -> None:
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
    try:
        runner(_child(cfg, conn, shm, out))
    finally:
        out.put(None)
        t.join(2.0)
        shm.close()


async def _child(
    cfg: FriProcessConfig, conn: Connection, shm: ss.SharedState, out: queue.SimpleQueue[Any]
) -> None:
    limits = JointLimits.iiwa7().with_margins(
        cfg.position_margin, cfg.velocity_scale, cfg.acceleration_scale
    )
    follower = TrajectoryFollower(
        limits,
        deviation_tolerance=cfg.deviation_tolerance,
        start_tolerance=cfg.start_tolerance,
        stale_after=cfg.stale_after,
    )
    session = FriSession(
        SessionConfig(
            limits=limits,
            framing=cfg.framing,
            monitor_reply=cfg.monitor_reply,
            silence_after=cfg.silence_after,
            state_stall_after=cfg.state_stall_after,
        ),
        follower=follower,
    )
    last_follower = [follower.state.value, follower.fault]
    clock = time.monotonic

    def on_cycle(s: FriSession) -> None:
        if cfg.stale_after is not None:
            follower.heartbeat(shm.heartbeat())
        m = s.last
        if m is None:
            return
        st = s.stats
        cmd = s.last_command
        vals = [
            clock(),
            int(m.session_state),
            int(m.quality),
            int(m.safety_state) if m.safety_state is not None else 0,
            int(m.control_mode) if m.control_mode is not None else 3,
            int(m.client_command_mode) if m.client_command_mode is not None else 0,
            _FOLLOWER_CODE[follower.state.value],
            follower.generation,
            follower.progress,
            0.0 if cmd is None else 1.0,
            st.received,
            st.replies,
            sum(st.dropped.values()),
            sum(st.clamped.values()),
            m.send_period_ms or 0,
            0.0,  # spare
        ]
        for arr in (m.measured_q, m.measured_torque, m.external_torque, cmd):
            vals.extend(_ZEROS if arr is None else arr.tolist())
        shm.publish_values(vals)
        now_f = [follower.state.value, follower.fault]
        if now_f != last_follower:
            last_follower[:] = now_f
            out.put(("event", {"kind": "follower", "state": now_f[0], "fault": now_f[1]}))

    def on_event(ev: Event) -> None:
        if isinstance(ev, Clamped):
            return  # counted in the state block; too frequent for events
        out.put(("event", _event_dict(ev)))

    controller = None
    if cfg.controller_host is not None:
        controller = (cfg.controller_host, cfg.controller_port)
    driver = FriClientDriver(
        session,
        bind=(cfg.host, cfg.port),
        controller=controller,
        on_event=on_event,
        on_cycle=on_cycle,
    )
    loop = asyncio.get_running_loop()
    done = loop.create_future()

    def prepare(msg: tuple[Any, ...]) -> tuple[Any, ...]:
        """In the reader thread: build the trajectory off the FRI loop."""
        if msg[0] != "execute":
            return msg
        _, times, pos, vel, now = msg
        try:
            return ("execute", JointTrajectory(times, pos, vel), now)
        except ValueError as e:
            return ("execute", e, now)

    def on_cmd(msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "execute":
            _, traj, now = msg
            try:
                if isinstance(traj, Exception):
                    raise traj
                follower.start(traj, now)
                out.put(("reply", "execute", follower.generation, ""))
            except (ValueError, RuntimeError) as e:
                out.put(("reply", "execute", -1, str(e)))
        elif kind == "stop":
            follower.request_stop(clock(), msg[1])
        elif kind == "shutdown" and not done.done():
            done.set_result(None)

    def on_eof() -> None:  # the daemon is gone: stop commanding, end
        if follower.active:
            follower.request_stop(clock(), "the daemon went away")
        if not done.done():
            done.set_result(None)

    await driver.start()
    start_pipe_reader(conn, loop, on_cmd, on_eof, "fri-commands", prepare)
    out.put(("ready", driver.address))
    try:
        await done
    finally:
        await driver.stop()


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
        on_event: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.config = config
        self.on_event = on_event
        self.address: tuple[str, int] | None = None
        self.events_received = 0
        self._proc: Any = None
        self._conn: Connection | None = None
        self._shm: ss.SharedState | None = None
        self._ready: asyncio.Future[tuple[str, int]] | None = None
        self._replies: asyncio.Queue[tuple[int, str]] = asyncio.Queue()
        self._loop: asyncio.AbstractEventLoop | None = None

    def __repr__(self) -> str:
        pid = self._proc.pid if self._proc is not None else None
        return f"<FriClientProcess pid={pid} address={self.address}>"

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
        self._proc = ctx.Process(
            target=_child_main,
            args=(self.config, child, self._shm.name),
            name="ramsd-fri",
            daemon=True,
        )
        self._proc.start()
        child.close()
        start_pipe_reader(parent, loop, self._handle, self._on_eof, "fri-events-reader")
        try:
            self.address = await asyncio.wait_for(self._ready, timeout)
        except BaseException:
            await self.stop()
            raise

    def _on_eof(self) -> None:
        if self._ready is not None and not self._ready.done():
            self._ready.set_exception(RuntimeError("FRI process ended before it was ready"))
        if self.on_event is not None:
            self.on_event({"kind": "process_exit", "explanation": "the FRI process ended"})

    def _handle(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "ready":
            if self._ready is not None and not self._ready.done():
                self._ready.set_result((str(msg[1][0]), int(msg[1][1])))
        elif kind == "log":
            _, level, name, text = msg
            logging.getLogger(name).log(level, "%s", text)
        elif kind == "reply":
            self._replies.put_nowait((int(msg[2]), str(msg[3])))
        elif kind == "event":
            self.events_received += 1
            if self.on_event is not None:
                self.on_event(msg[1])

    def _send(self, msg: tuple[Any, ...]) -> None:
        if self._conn is None:
            raise RuntimeError("FRI process not running")
        self._conn.send(msg)

    async def execute(self, traj: JointTrajectory, timeout: float = 5.0) -> int:
        """Hand a trajectory to the follower; returns its generation number."""
        vel = None if traj.velocities is None else np.asarray(traj.velocities)
        self._send(("execute", traj.times, traj.positions, vel, time.monotonic()))
        gen, err = await asyncio.wait_for(self._replies.get(), timeout)
        if gen < 0:
            raise ValueError(err)
        return gen

    def stop_motion(self, reason: str = "stop requested") -> None:
        self._send(("stop", reason))

    def beat(self, now: float | None = None) -> None:
        if self._shm is not None:
            self._shm.beat(time.monotonic() if now is None else now)

    def state(self) -> ss.StateSnapshot | None:
        return None if self._shm is None else self._shm.read()

    async def stop(self, timeout: float = 5.0) -> None:
        if self._conn is not None:
            with contextlib.suppress(OSError, ValueError):
                self._conn.send(("shutdown",))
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
