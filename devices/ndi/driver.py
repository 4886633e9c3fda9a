"""The asyncio driver: bring-up, the polling loop, re-sync. Decisions live in the codec below it.

    driver = NdiDriver(lambda: SerialStream("/dev/ttyUSB0"), tools, on_frame=handle)
    await driver.start()        # returns at once; bring-up and polling run in a task
    ...
    await driver.stop()         # TSTOP, close

Bring-up (spec ndi.md §2.2): break -> RESET -> INIT -> COMM (host switches after the OKAY and a
pause) -> free stale handles (PHSR 00, PHF) -> per tool PHRQ + PVWR chunks -> PHSR 02 + PINIT ->
PHSR 03 + PENA -> TSTART -> BX (or TX) at the configured rate. Any timeout, bad CRC, garbage or
unexpected reply re-synchronises (break, RESET, INIT, tools reloaded) without giving up; a device
that does not answer is retried with a back-off and shown as ``fault``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from devices.ndi.commands import Command
from devices.ndi.connection import NEED_DATA, NdiConnection
from devices.ndi.errors import (
    NdiDeviceError,
    NdiError,
    NdiLocalError,
    NdiProtocolError,
    NdiRemoteError,
    NdiTimeout,
)
from devices.ndi.events import (
    DeviceErrorReply,
    Event,
    HandleList,
    HandleReply,
    PortStatus,
    Reset,
    TextReply,
    TrackingReply,
    WarningReply,
)
from devices.ndi.rom import pvwr_commands
from devices.ndi.transport import ByteStream, NdiTransportError

log = logging.getLogger(__name__)

COMM_CODES: dict[int, str] = {
    9600: "0",
    14400: "1",
    19200: "2",
    38400: "3",
    57600: "4",
    115200: "5",
    921600: "6",
    1228739: "7",
    230400: "A",
}

ToolStatus = Literal["ok", "missing", "partially_out_of_volume", "out_of_volume", "disabled"]
DriverState = Literal["stopped", "connecting", "initializing", "tracking", "resyncing", "fault"]


@dataclass(frozen=True)
class ToolConfig:
    name: str
    rom: bytes
    priority: str = "D"  # S static (reference), D dynamic, B button box


@dataclass(frozen=True)
class ToolPose:
    name: str
    handle: int | None
    status: ToolStatus
    T: np.ndarray | None  # T_N_marker, metres; None unless status is ok/partially/out_of_volume
    quaternion_xyzw: tuple[float, float, float, float] | None
    position_m: tuple[float, float, float] | None
    rms_error_m: float | None
    port_status: PortStatus | None
    frame_number: int | None

    @property
    def visible(self) -> bool:
        return self.T is not None


@dataclass(frozen=True)
class TrackingFrame:
    stamp: float  # host clock when the reply was complete
    frame_number: int | None  # the device's frame counter (use it to order measurements)
    tools: tuple[ToolPose, ...]
    system_status: tuple[str, ...]


@dataclass
class DriverOptions:
    rate_hz: float = 60.0  # polling rate; 0 = as fast as the device answers
    use_bx: bool = True
    reply_options: int = 0x0801
    baud: int = 115200
    handshake: bool = False  # RTS/CTS after COMM (NDI recommends it at 921600 and above)
    comm_wait: float = 0.15  # after COMM's OKAY, before the host switches (>= 100 ms)
    settle_before_break: float = 0.05
    pad_rom_to_1024: bool = False
    retry_delay: float = 0.5
    max_retry_delay: float = 3.0
    timeout: float = 1.0
    reset_timeout: float = 5.0


@dataclass
class _Loaded:
    tool: ToolConfig
    handle: int | None = None
    enabled: bool = False
    error: str = ""


def _tool_status(port: PortStatus) -> ToolStatus:
    if port.out_of_volume:
        return "out_of_volume"
    if port.partially_out_of_volume:
        return "partially_out_of_volume"
    return "ok"


class NdiDriver:
    """See the module docstring."""

    def __init__(
        self,
        open_transport: Callable[[], Awaitable[ByteStream]],
        tools: list[ToolConfig],
        on_frame: Callable[[TrackingFrame], None],
        options: DriverOptions | None = None,
        *,
        label: str = "ndi",
        clock: Callable[[], float] = time.monotonic,
        break_hook: Callable[[], None] | None = None,
        on_state: Callable[[str, str], None] | None = None,
    ) -> None:
        names = [t.name for t in tools]
        if len(set(names)) != len(names):
            raise NdiLocalError(f"tool names must be unique: {names}")
        self.opts = options or DriverOptions()
        if self.opts.baud not in COMM_CODES:
            raise NdiLocalError(f"baud {self.opts.baud} is not one COMM can set")
        self.label = label
        self.tools = [_Loaded(t) for t in tools]
        self.on_frame = on_frame
        self.on_state = on_state
        self.clock = clock
        self.break_hook = break_hook
        self._open = open_transport
        self._stream: ByteStream | None = None
        self.conn = NdiConnection(timeout=self.opts.timeout, reset_timeout=self.opts.reset_timeout)
        self.state: DriverState = "stopped"
        self.detail = ""
        self.apirev = ""
        self.frames = 0
        self.rate_hz = 0.0
        self.counters: dict[str, int] = {
            "resyncs": 0,
            "timeouts": 0,
            "bad_crc": 0,
            "garbage": 0,
            "unexpected": 0,
            "truncated": 0,
            "oversized": 0,
            "device_errors": 0,
            "transport_errors": 0,
            "frames": 0,
            "repeated_frames": 0,
            "internal_errors": 0,
        }
        self._task: asyncio.Task[None] | None = None
        self._stopping = False
        self._last_frame_t: float | None = None
        self._last_frame_number: int | None = None

    def __repr__(self) -> str:
        return f"<NdiDriver {self.label} {self.state.upper()} frames={self.frames}>"

    # -- public ------------------------------------------------------------------------------
    async def start(self) -> None:
        if self._task is None:
            self._stopping = False
            self._task = asyncio.create_task(self._run(), name=f"ndi-driver-{self.label}")

    async def stop(self) -> None:
        """TSTOP if tracking (the loop ends after its current request), then close. Not
        tracking (bring-up, re-sync, fault): nothing to stop on the device, cancel at once."""
        self._stopping = True
        if self._task is not None and self.state != "tracking":
            self._task.cancel()
        if self._task is not None:
            try:
                await asyncio.wait_for(asyncio.shield(self._task), 3.0)
            except (TimeoutError, asyncio.CancelledError):
                self._task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await self._task
            self._task = None
        await self._close()
        self._set_state("stopped", "")

    def handle_of(self, name: str) -> int | None:
        return next((t.handle for t in self.tools if t.tool.name == name), None)

    # -- state ---------------------------------------------------------------------------------
    def _set_state(self, state: DriverState, detail: str) -> None:
        changed = state != self.state or detail != self.detail
        self.state, self.detail = state, detail
        if changed:
            log.info("%r: %s", self, detail or state)
            if self.on_state is not None:
                self.on_state(state, detail)

    async def _close(self) -> None:
        if self._stream is not None:
            with contextlib.suppress(Exception):
                await self._stream.aclose()
            self._stream = None

    # -- the loop ------------------------------------------------------------------------------
    async def _run(self) -> None:
        delay = self.opts.retry_delay
        first = True
        while not self._stopping:
            tracked = False
            try:
                self._set_state("connecting" if first else "resyncing", self.detail)
                await self._bring_up()
                delay = self.opts.retry_delay
                tracked = True
                self._set_state("tracking", f"tracking {sum(t.enabled for t in self.tools)} tools")
                await self._poll()
            except (NdiRemoteError, NdiLocalError) as e:
                if self._stopping:
                    break
                self._count(e)
                self.counters["resyncs"] += 1
                first = False
                if isinstance(e, NdiTransportError):
                    await self._close()  # reopen the port (or socket) next time
                failing = not tracked  # bring-up itself failed: back off before the next try
                self._set_state(
                    "fault" if failing else "resyncing",
                    f"{type(e).__name__}: {e}; re-synchronising",
                )
                if failing:
                    await asyncio.sleep(delay)
                    delay = min(delay * 2, self.opts.max_retry_delay)
            except asyncio.CancelledError:
                raise
            except Exception as e:  # a bug of ours must not end tracking for good
                log.exception("%r: internal error", self)
                self.counters["internal_errors"] += 1
                self.counters["resyncs"] += 1
                first = False
                self._set_state("fault", f"internal error {type(e).__name__}: {e}")
                await asyncio.sleep(delay)
                delay = min(delay * 2, self.opts.max_retry_delay)
        if self.conn.mode.value == "tracking" and self._stream is not None:
            with contextlib.suppress(NdiError, OSError):
                await self._request(Command("TSTOP"))

    def _count(self, e: Exception) -> None:
        if isinstance(e, NdiTimeout):
            self.counters["timeouts"] += 1
        elif isinstance(e, NdiProtocolError) and e.kind != "closed":
            key = e.kind if e.kind in self.counters else "garbage"
            self.counters[key] += 1
        elif isinstance(e, NdiDeviceError):
            self.counters["device_errors"] += 1
        else:
            self.counters["transport_errors"] += 1

    async def _request(self, cmd: Command) -> Event:
        assert self._stream is not None
        wire = self.conn.send(cmd, self.clock())
        await self._stream.write(wire)
        ev = await self._next()
        if isinstance(ev, DeviceErrorReply):
            raise ev.exception()
        if isinstance(ev, Reset):
            raise NdiProtocolError(f"the device reset itself (reply to {cmd.name})", "unexpected")
        return ev

    async def _next(self) -> Event:
        assert self._stream is not None
        while True:
            ev = self.conn.next_event()
            if ev is not NEED_DATA:
                assert isinstance(ev, Event)
                return ev
            deadline = self.conn.get_timer()
            wait = None if deadline is None else max(0.0, deadline - self.clock())
            try:
                data = await self._stream.read(4096, wait)
            except TimeoutError:
                t = self.conn.handle_timer(self.clock())
                if t is None:
                    continue
                raise NdiTimeout(f"no reply to {t.command} within {t.waited_s:.1f} s") from None
            self.conn.receive_data(data)

    async def _reset_line(self) -> None:
        """Break -> RESET (serial), or reconnect (TCP)."""
        if self._stream is not None and not self._stream.supports_break:
            await self._close()
        if self._stream is None:
            self._stream = await self._open()
            self.conn.forget()
            if not self._stream.supports_break:
                return  # TCP: INIT is allowed in any mode
        assert self._stream is not None
        self.conn.start_break(self.clock())
        # let a command still in flight reach the device at the rate it was sent with, so
        # it is not mistaken for one at 9600 after we switch (the flush cannot recall it)
        await asyncio.sleep(self.opts.settle_before_break)
        if self.break_hook is not None:
            await self._stream.set_baud(9600)
            await self._stream.flush_input()
            self.break_hook()
        else:
            await self._stream.send_break()
        ev = await self._next()
        if not isinstance(ev, Reset):
            raise NdiProtocolError(f"expected RESET after the break, got {ev}", "unexpected")

    async def _bring_up(self) -> None:
        self._last_frame_number = None
        for t in self.tools:
            t.handle, t.enabled, t.error = None, False, ""
        self._set_state(self.state, "break, waiting for RESET")
        await self._reset_line()
        self._set_state("initializing", "INIT")
        ev = await self._request(Command("INIT"))
        if isinstance(ev, WarningReply):
            log.warning("%r: INIT warned %02X (%s)", self, ev.code, ev.meaning)
        needs_comm = self.opts.baud != 9600 or self.opts.handshake
        if self._stream is not None and self._stream.supports_break and needs_comm:
            hs = "1" if self.opts.handshake else "0"
            await self._request(Command("COMM", f"{COMM_CODES[self.opts.baud]}000{hs}"))
            await asyncio.sleep(self.opts.comm_wait)  # OKAY came at the old rate
            await self._stream.set_baud(self.opts.baud, self.opts.handshake)
        ev = await self._request(Command("APIREV"))
        self.apirev = ev.text if isinstance(ev, TextReply) else ""
        stale = await self._request(Command("PHSR", "00"))
        if isinstance(stale, HandleList):
            for h, _ in stale.handles:
                await self._request(Command("PHF", f"{h:02X}"))
        for t in self.tools:  # validate ROMs one by one: one bad tool does not stop the rest
            try:
                ev = await self._request(Command("PHRQ", "*********1****"))
                if not isinstance(ev, HandleReply):
                    raise NdiProtocolError(f"PHRQ gave {ev}", "unexpected")
                t.handle = ev.handle
                for c in pvwr_commands(ev.handle, t.tool.rom, self.opts.pad_rom_to_1024):
                    await self._request(c)
            except NdiDeviceError as e:
                t.error = str(e)
                log.error("%r: tool %s not loaded: %s", self, t.tool.name, e)
        by_handle = {t.handle: t for t in self.tools if t.handle is not None}
        await self._attend("02", "PINIT", by_handle)
        await self._attend("03", "PENA", by_handle)
        await self._request(Command("TSTART"))

    async def _attend(self, option: str, verb: str, by_handle: dict[int, _Loaded]) -> None:
        """PHSR <option> lists handles needing <verb>; do it to each of ours."""
        ev = await self._request(Command("PHSR", option))
        if not isinstance(ev, HandleList):
            raise NdiProtocolError(f"PHSR gave {ev}", "unexpected")
        for h, _ in ev.handles:
            t = by_handle.get(h)
            if t is None:
                continue
            params = f"{h:02X}" + (t.tool.priority if verb == "PENA" else "")
            try:
                r = await self._request(Command(verb, params))
            except NdiDeviceError as e:
                t.error = str(e)
                log.error("%r: %s of tool %s failed: %s", self, verb, t.tool.name, e)
                continue
            if isinstance(r, WarningReply):
                log.warning("%r: %s %s warned: %s", self, verb, t.tool.name, r.meaning)
            if verb == "PENA":
                t.enabled = True

    async def _poll(self) -> None:
        cmd = Command("BX" if self.opts.use_bx else "TX", f"{self.opts.reply_options:04X}")
        period = 1.0 / self.opts.rate_hz if self.opts.rate_hz > 0 else 0.0
        next_t = self.clock()
        while not self._stopping:
            ev = await self._request(cmd)
            if not isinstance(ev, TrackingReply):
                raise NdiProtocolError(f"{cmd.name} gave {ev}", "unexpected")
            self._publish(ev, self.clock())
            next_t += period
            wait = next_t - self.clock()
            if wait > 0:
                await asyncio.sleep(wait)
            else:
                next_t = self.clock()
                await asyncio.sleep(0)

    def _publish(self, reply: TrackingReply, stamp: float) -> None:
        fn = reply.frame_number
        if fn is not None and fn == self._last_frame_number:
            # polled faster than the camera measures: nothing new, and re-stamping the same
            # measurement with a later host time would make it look fresher than it is
            self.counters["repeated_frames"] += 1
            return
        self._last_frame_number = fn
        poses = []
        for t in self.tools:
            rec = reply.tool(t.handle) if t.handle is not None and t.enabled else None
            if rec is None or rec.state in ("disabled", "unoccupied"):
                poses.append(ToolPose(t.tool.name, t.handle, "disabled", *(None,) * 6))
                continue
            T = rec.matrix()
            if T is None:
                poses.append(
                    ToolPose(t.tool.name, t.handle, "missing", None, None, None, None,
                             rec.port_status, rec.frame_number)
                )  # fmt: skip
                continue
            poses.append(
                ToolPose(t.tool.name, t.handle, _tool_status(rec.port_status), T,
                         rec.quaternion_xyzw, rec.position_m, rec.error_m, rec.port_status,
                         rec.frame_number)
            )  # fmt: skip
        frame = TrackingFrame(stamp, reply.frame_number, tuple(poses), reply.system_status.flags())
        self.frames += 1
        self.counters["frames"] += 1
        if self._last_frame_t is not None:
            dt = stamp - self._last_frame_t
            if dt > 0:
                inst = 1.0 / dt
                self.rate_hz = inst if self.rate_hz == 0 else 0.9 * self.rate_hz + 0.1 * inst
        self._last_frame_t = stamp
        try:
            self.on_frame(frame)
        except Exception:  # a consumer bug must not stop tracking
            log.exception("%r: on_frame failed", self)


__all__ = ["DriverOptions", "NdiDriver", "ToolConfig", "ToolPose", "TrackingFrame"]
