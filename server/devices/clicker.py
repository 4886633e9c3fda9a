"""Daemon adapter for the clicker: UDP listener -> ``clicker`` topic and typed bus events.

``[devices.clicker]`` in the config file::

    mode = "real"                 # simulated | real | off
    port = 7301                   # UDP; 0 = ephemeral (tests)
    host = "0.0.0.0"              # bind address; default 127.0.0.1 simulated, 0.0.0.0 real
    dead_zone = 0.1               # joystick, fraction of full scale
    gain_mm_s = 5.0               # nudge speed at full deflection
    long_press_s = 1.0
    long_press_action = "confirm" # or "cancel"
    lost_after_s = 1.0
    [[devices.clicker.devices]]
    id = 1
    key_hex = "00112233445566778899aabbccddeeff"   # 16..64 bytes, the firmware's secrets.h

Keys come from this file only, never from a datagram. In simulated mode the adapter also runs
the clicker simulator over loopback as device ``sim_device_id`` with a key generated at start
(configured devices are accepted too, so ``rams-sim clicker`` can talk to a simulated daemon).
Each event is published on ``clicker`` and emitted on the event bus as a typed event
(``server.events.ClickerSelect``, ``ClickerNudge``, ...).

Replays across restarts: the last accepted sequence number of every configured device is written
to the store at most once per ``PERSIST_PERIOD_S`` as ``last + seq_gap`` (a reservation: at most
``max_rate_hz`` datagrams are accepted in a period, and ``seq_gap`` must cover them), and exactly
at a clean shutdown. At start the receiver continues from what is stored, so a recording of an
earlier run replays as ``reorder``, whether the daemon stopped cleanly or was killed. (After a
kill, the real clicker is ignored until its sequence passes the reservation: at most
``seq_gap / 50`` s at its 50 Hz.) The simulated clicker has a fresh key each run and is not
persisted.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import secrets
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from devices.clicker.codec import DropReason
from devices.clicker.events import ClickerEvent, ClickerEvents, EventConfig, EventKind
from devices.clicker.listener import ClickerListener
from devices.clicker.receiver import ClickerReceiver
from devices.clicker.script import Script, ScriptError
from devices.clicker.simulator import run_simulator
from protocol import clicker as wire
from server import events
from server.devices.base import DeviceContext, DeviceService, DeviceStatus, RateMeter
from server.recording import tap

TOPIC = "clicker"
PERSIST_PERIOD_S = 1.0
"""The last accepted sequence numbers go to the store at most this often (and at shutdown)."""


class DeviceKey(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    id: int = Field(ge=wire.DEVICE_ID_MIN, le=wire.DEVICE_ID_MAX)
    key_hex: str = Field(repr=False, description="the device key as hex, 16..64 bytes")

    @field_validator("key_hex")
    @classmethod
    def _hex(cls, v: str) -> str:
        try:
            key = bytes.fromhex(v)
        except ValueError:
            raise ValueError("key_hex must be hexadecimal") from None
        if not wire.KEY_MIN_BYTES <= len(key) <= wire.KEY_MAX_BYTES:
            raise ValueError(
                f"key must be {wire.KEY_MIN_BYTES}..{wire.KEY_MAX_BYTES} bytes, got {len(key)}"
            )
        return v

    def key(self) -> bytes:
        return bytes.fromhex(self.key_hex)


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    mode: Literal["simulated", "real", "off"] = "simulated"
    port: int = Field(default=wire.DEFAULT_PORT, ge=0, le=65535)
    host: str | None = Field(default=None, description="bind address (default by mode)")
    devices: list[DeviceKey] = Field(default_factory=list)
    dead_zone: float = Field(default=0.1, ge=0.0, lt=1.0)
    gain_mm_s: float = Field(default=5.0, ge=0.0, le=1000.0)
    long_press_s: float = Field(default=1.0, gt=0.0, le=30.0)
    long_press_action: Literal["confirm", "cancel"] = "confirm"
    lost_after_s: float = Field(default=1.0, gt=0.0, le=60.0)
    max_rate_hz: float = Field(default=250.0, gt=0.0, le=10_000.0)
    max_delay_s: float = Field(
        default=1.0, gt=0.0, le=60.0, description="a datagram later than this by its time_ms: stale"
    )
    seq_gap: int = Field(
        default=512,
        ge=1,
        le=1 << 20,
        description="reserved above the persisted sequence number: at least max_rate_hz x 1 s",
    )
    sim_device_id: int = Field(default=1, ge=wire.DEVICE_ID_MIN, le=wire.DEVICE_ID_MAX)
    sim_script: str = Field(
        default="idle:1,loop", description="simulated mode: the simulator's gesture script"
    )

    @field_validator("sim_script")
    @classmethod
    def _script(cls, v: str) -> str:
        try:
            Script.parse(v)
        except ScriptError as e:
            raise ValueError(str(e)) from None
        return v

    @model_validator(mode="after")
    def _devices(self) -> Config:
        ids = [d.id for d in self.devices]
        if len(set(ids)) != len(ids):
            raise ValueError(f"devices: duplicate id in {ids}")
        if self.mode == "real" and not self.devices:
            raise ValueError("mode 'real' needs at least one [[devices.clicker.devices]] entry")
        if self.mode == "simulated" and self.sim_device_id in ids:
            raise ValueError(f"sim_device_id {self.sim_device_id} is also a configured device")
        if self.seq_gap < self.max_rate_hz * PERSIST_PERIOD_S:
            raise ValueError(
                f"seq_gap {self.seq_gap} must cover a persist period at max_rate_hz: at least "
                f"{math.ceil(self.max_rate_hz * PERSIST_PERIOD_S)}"
            )
        return self

    def bind_host(self) -> str:
        if self.host is not None:
            return self.host
        return "127.0.0.1" if self.mode == "simulated" else "0.0.0.0"

    def event_config(self) -> EventConfig:
        return EventConfig(
            dead_zone=self.dead_zone,
            gain_mm_s=self.gain_mm_s,
            long_press_s=self.long_press_s,
            long_press_action=self.long_press_action,
            lost_after_s=self.lost_after_s,
        )


def event_payload(ev: ClickerEvent) -> dict[str, Any]:
    """A ``clicker`` topic sample (``protocol.topics.ClickerMessage``) for one event."""
    return {
        "stamp": ev.stamp,
        "device_id": ev.device_id,
        "event": ev.kind.value,
        "velocity_m_s": list(ev.velocity_m_s) if ev.velocity_m_s is not None else None,
        "buttons": ev.buttons,
        "battery": ev.battery,
        "device_seq": ev.seq,
    }


_TYPED: dict[EventKind, type[events.ClickerEventBase]] = {
    EventKind.SELECT_TARGET: events.ClickerSelect,
    EventKind.NUDGE: events.ClickerNudge,
    EventKind.CONFIRM: events.ClickerConfirm,
    EventKind.CANCEL: events.ClickerCancel,
    EventKind.LOST: events.ClickerLost,
    EventKind.FOUND: events.ClickerFound,
}


def typed_event(ev: ClickerEvent) -> events.ClickerEventBase:
    """The bus event for one clicker event (``server.events``)."""
    if ev.kind == EventKind.NUDGE:
        return events.ClickerNudge(
            ev.stamp, ev.device_id, ev.buttons, ev.battery, ev.seq, ev.velocity_m_s or (0.0, 0.0)
        )
    return _TYPED[ev.kind](ev.stamp, ev.device_id, ev.buttons, ev.battery, ev.seq)


class ClickerService(DeviceService):
    name = "clicker"

    def __init__(self, config: Config) -> None:
        self.config = config
        self._ctx: DeviceContext | None = None
        self._listener: ClickerListener | None = None
        self._sim_task: asyncio.Task[Any] | None = None
        self._sim_stop = asyncio.Event()
        self._sim_target: tuple[str, int, bytes] | None = None  # host, port, key
        self._state = "new"
        self._fault = ""
        self.events_sent = 0
        self._rate = RateMeter(window_s=2.0)
        self._meter_task: asyncio.Task[None] | None = None
        self._persist_task: asyncio.Task[None] | None = None
        self._persisted: dict[int, int] = {}  # device -> the value last written
        self._accepted_at_write: dict[int, int] = {}  # device -> its last seq at that write
        self.persist_errors = 0

    def __repr__(self) -> str:
        return f"<ClickerService {self.config.mode} {self._state} {self._listener!r}>"

    @property
    def listener(self) -> ClickerListener | None:
        return self._listener

    async def start(self, ctx: DeviceContext) -> None:
        self._ctx = ctx
        cfg = self.config
        keys = {d.id: d.key() for d in cfg.devices}
        sim_key = secrets.token_bytes(32) if cfg.mode == "simulated" else None
        if sim_key is not None:
            keys[cfg.sim_device_id] = sim_key
        receiver = ClickerReceiver(
            keys, max_rate_hz=cfg.max_rate_hz, log=ctx.log, max_delay_s=cfg.max_delay_s
        )
        await self._restore(receiver, [d.id for d in cfg.devices])
        events = ClickerEvents(cfg.event_config())
        meta = {"sim_key_hex": sim_key.hex()} if sim_key is not None else {}  # replays need it
        listener = ClickerListener(
            receiver,
            events,
            self._on_event,
            clock=ctx.clock,
            log=ctx.log,
            tap=tap(ctx.recorder, "/device/clicker/rx", **meta),
        )
        host = cfg.bind_host()
        try:
            addr = await self._bind(listener, host, ctx.log)
        except OSError as e:
            self._state = "fault"
            self._fault = f"cannot listen on udp {host}:{cfg.port}: {e}"
            ctx.log.error("clicker: %s", self._fault)
            return
        self._listener = listener
        self._state = "listening"
        self._meter_task = asyncio.create_task(self._meter(listener), name="clicker-rate")
        if cfg.devices and ctx.store is not None:
            self._persist_task = asyncio.create_task(self._persist_loop(), name="clicker-seq")
        ctx.log.info("clicker listening on udp %s:%d (%s)", addr[0], addr[1], cfg.mode)
        if sim_key is not None:
            target = "127.0.0.1" if addr[0] in ("0.0.0.0", "") else addr[0]
            target = "::1" if target == "::" else target
            self._sim_target = (target, addr[1], sim_key)
            self._sim_task = asyncio.create_task(
                self._run_sim(target, addr[1], sim_key), name="clicker-sim"
            )

    async def _bind(
        self, listener: ClickerListener, host: str, log: logging.Logger
    ) -> tuple[str, int]:
        cfg = self.config
        try:
            return await listener.start(host, cfg.port)
        except OSError as e:
            # A simulated clicker talks over loopback only: when the default port is taken (a
            # second simulated daemon, a test run), any free port will do. Real mode: a fault.
            if cfg.mode != "simulated" or "port" in cfg.model_fields_set:
                raise
            log.warning(
                "clicker: udp %s:%d busy (%s); simulating on a free port", host, cfg.port, e
            )
            return await listener.start(host, 0)

    # -- sequence numbers across restarts -------------------------------------------------------
    async def _restore(self, receiver: ClickerReceiver, devices: list[int]) -> None:
        ctx = self._ctx
        if ctx is None or ctx.store is None or not devices:
            return
        stored = {}
        for dev in devices:
            seq = await ctx.store.clicker_seq(str(dev))
            if seq is not None:
                stored[dev] = int(seq)
        receiver.restore(stored, seq_gap=0)  # what is stored already holds the reservation
        self._persisted = dict(stored)
        if stored:
            ctx.log.info("clicker: continuing from stored sequence numbers %s", stored)

    async def _persist(self, exact: bool) -> None:
        """Write each configured device's ``last + seq_gap`` (running) or ``last`` (clean stop)."""
        ctx, lst = self._ctx, self._listener
        if ctx is None or ctx.store is None or lst is None:
            return
        configured = {d.id for d in self.config.devices}
        for dev, seq in lst.receiver.last_seqs().items():
            if dev not in configured:
                continue  # the simulated clicker: a fresh key every run
            if not exact and self._accepted_at_write.get(dev) == seq:
                continue  # nothing accepted since the last write: its reservation holds
            value = seq if exact else seq + self.config.seq_gap
            if self._persisted.get(dev) == value:
                continue
            try:
                await ctx.store.set_clicker_seq(str(dev), value)
            except Exception as e:
                self.persist_errors += 1
                ctx.log.error("clicker: could not persist the sequence number: %s", e)
                continue
            self._persisted[dev] = value
            self._accepted_at_write[dev] = seq

    async def _persist_loop(self) -> None:
        while True:
            await asyncio.sleep(PERSIST_PERIOD_S)
            await self._persist(exact=False)

    async def _meter(self, listener: ClickerListener) -> None:
        """Sample the accepted count 4 times a second: ``rate_hz`` is over a fixed window."""
        assert self._ctx is not None
        while True:
            self._rate.mark(self._ctx.clock(), listener.receiver.stats.accepted)
            await asyncio.sleep(0.25)

    async def play_script(self, script: Script) -> None:
        """Simulated mode: the simulated clicker reboots and plays ``script`` (then idles).

        A reboot, as the firmware does it: the next sequence block, ``time_ms`` from 0, so the
        receiver re-learns the device's clock (tests and ``rams-stub`` script gestures this way).
        """
        if self._sim_target is None or self._listener is None:
            raise RuntimeError("the clicker is not simulated here")
        if self._sim_task is not None:
            self._sim_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._sim_task
        last = self._listener.receiver.last_seqs().get(self.config.sim_device_id)
        block = 0 if last is None else ((last & 0xFFFF_FFFF) >> 16) + 1
        host, port, key = self._sim_target
        self._sim_task = asyncio.create_task(
            self._run_sim(host, port, key, script, seq_start=(block & 0xFFFF) << 16),
            name="clicker-sim",
        )

    async def _run_sim(
        self, host: str, port: int, key: bytes, script: Script | None = None, seq_start: int = 1
    ) -> None:
        try:
            sim = await run_simulator(
                host,
                port,
                device_id=self.config.sim_device_id,
                key=key,
                script=script or Script.parse(self.config.sim_script),
                seq_start=max(1, seq_start),
                stop=self._sim_stop,
            )
            if script is not None and not self._sim_stop.is_set():  # played: idle on (a reboot)
                await run_simulator(
                    host,
                    port,
                    device_id=self.config.sim_device_id,
                    key=key,
                    script=Script.parse("idle:1,loop"),
                    seq_start=(((sim.seq >> 16) + 1) & 0xFFFF) << 16 or 1,
                    stop=self._sim_stop,
                )
        except asyncio.CancelledError:
            raise
        except Exception:
            assert self._ctx is not None
            self._ctx.log.exception("clicker simulator stopped on an error")

    def _on_event(self, ev: ClickerEvent) -> None:
        ctx = self._ctx
        if ctx is None:
            return
        self.events_sent += 1
        ctx.publish(TOPIC, event_payload(ev))
        ctx.events.emit(typed_event(ev))

    async def stop(self) -> None:
        self._sim_stop.set()
        if self._persist_task is not None:
            self._persist_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._persist_task
            self._persist_task = None
            await self._persist(exact=True)
        if self._meter_task is not None:
            self._meter_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._meter_task
            self._meter_task = None
        if self._sim_task is not None:
            self._sim_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._sim_task
            self._sim_task = None
        if self._listener is not None:
            await self._listener.stop()
        if self._state != "fault":
            self._state = "stopped"

    def status(self) -> DeviceStatus:
        lst = self._listener
        if lst is None or self._state in ("stopped", "new", "fault"):
            detail = self._fault if self._state == "fault" else ""
            return DeviceStatus(self._state, ok=self._state != "fault", detail=detail)
        now = self._ctx.clock() if self._ctx is not None else 0.0
        stats = lst.receiver.stats
        rate_hz = self._rate.rate(now)
        counters: dict[str, int] = {"accepted": stats.accepted, "events": self.events_sent}
        counters.update({f"dropped_{r.value}": stats.dropped[r.value] for r in DropReason})
        counters["socket_errors"] = lst.socket_errors
        counters["handler_errors"] = lst.callback_errors
        where = f"udp {lst.address[0]}:{lst.address[1]}" if lst.address else "udp"
        ev = lst.events
        known = ev.devices()
        lost = [d for d in known if ev.is_lost(d)]
        if lost:
            silent = ", ".join(
                f"clicker {d} silent for {ev.silent_for(d, now) or 0.0:.1f} s" for d in lost
            )
            return DeviceStatus("lost", False, rate_hz, f"{silent}; {where}", counters)
        if not known:
            return DeviceStatus(
                "waiting", True, rate_hz, f"no clicker heard yet on {where}", counters
            )
        return DeviceStatus("receiving", True, rate_hz, f"clickers {known} on {where}", counters)


def make_service(config: Config) -> DeviceService | None:
    if config.mode == "off":
        return None
    return ClickerService(config)
