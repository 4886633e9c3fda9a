"""Daemon adapter for the NDI tracker: ``[devices.ndi]`` config, the driver, and its simulator.

Modes: ``simulated`` (default: the tracker simulator runs in-process behind a pty, fed with
``SimWorld.marker_pose(role)`` for each configured tool, and our own driver talks to it over the
pty exactly as to hardware), ``serial`` (a Polaris Vicra/Spectra on a serial port), ``tcp`` (a
Vega, default port 8765), ``off``.

Each tracked tool's pose goes into the frame graph as the edge ``N <- O_<...>`` (patient ->
O_head, clicker -> O_clicker, tool -> O_tool, hmd -> O_holo, reference -> O_ref), stamped with
the measurement; a tool that is missing, invalid, stale (or out of the characterised volume) has
its edge removed, never left stale, and so has every tool when the driver leaves tracking
(re-sync, fault, an unplugged tracker, stop). Every frame is published on the ``tracking`` topic.
Every loss and recovery of an edge goes through ``_marker_changed`` (one call per change).
"""

from __future__ import annotations

import contextlib
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictInt, field_validator, model_validator

from devices.ndi import rom as romlib
from devices.ndi.driver import COMM_CODES, DriverOptions, NdiDriver, ToolConfig, TrackingFrame
from devices.ndi.plausibility import VOLUMES, Limits, TrackerModel, Volume
from devices.ndi.sim_server import SimServer
from devices.ndi.simulator import SimConfig, ToolTruth, TrackerCore
from devices.ndi.transport import ByteStream, NdiTransportError, SerialStream, TcpStream
from server.devices.base import DeviceContext, DeviceService, DeviceStatus
from server.events import MarkerFound, MarkerLost
from server.recording import tap

Role = Literal["patient", "clicker", "tool", "hmd", "reference"]
ROLE_FRAME: dict[str, str] = {
    "patient": "O_head",
    "clicker": "O_clicker",
    "tool": "O_tool",
    "hmd": "O_holo",
    "reference": "O_ref",
}
_PRIORITY: dict[str, str] = {"reference": "S"}
#: the tracking topic's status list (protocol 1.1) has no "invalid" or "stale", and a new value
#: would break older strict clients: neither is a pose, so both go out as "missing", with the
#: reason in the tool's optional ``reason`` field (and the marker event, the log, the counters)
_WIRE_STATUS: dict[str, str] = {"invalid": "missing", "stale": "missing"}


class ToolEntry(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    name: str = Field(pattern=r"^[A-Za-z][A-Za-z0-9_\-]{0,63}$")
    role: Role
    rom: str | None = Field(
        default=None, description="path of the .rom file; default: the synthetic one of the role"
    )
    priority: Literal["S", "D", "B"] | None = None

    def rom_path(self) -> Path:
        return Path(self.rom) if self.rom else romlib.synthetic_rom_path(self.role)


def _default_tools() -> list[ToolEntry]:
    return [ToolEntry(name=r, role=r) for r in ("patient", "clicker", "tool", "hmd", "reference")]


def _priority(t: ToolEntry) -> str:
    return t.priority or _PRIORITY.get(t.role, "D")


class SimSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    noise_mm: float = Field(default=0.25, ge=0.0, le=10.0, description="3-D RMS position noise")
    frame_rate_hz: float = Field(default=60.0, gt=0.0, le=1000.0)
    measurement_rate_hz: float = Field(default=60.0, gt=0.0, le=1000.0)
    apirev: str = "G.001.005"
    seed: int | None = None
    break_silence_s: float = Field(default=0.3, gt=0.0, le=5.0)
    wire_delay: bool = Field(
        default=False, strict=True, description="pace replies at the wire rate (10 bits/byte)"
    )


class VolumeBox(BaseModel):
    """The measurement volume as a box in N (the camera looks along -z), metres."""

    model_config = ConfigDict(extra="forbid", strict=True)
    near_m: float = Field(ge=0.0, le=10.0)
    far_m: float = Field(gt=0.0, le=20.0)
    half_width_m: float = Field(gt=0.0, le=10.0)
    half_height_m: float = Field(gt=0.0, le=10.0)

    @model_validator(mode="after")
    def _order(self) -> VolumeBox:
        if self.near_m >= self.far_m:
            raise ValueError(f"volume: near_m {self.near_m} must be less than far_m {self.far_m}")
        return self


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    mode: Literal["simulated", "serial", "tcp", "off"] = "simulated"
    port: str = Field(default="/dev/ttyUSB0", description="serial port (mode serial)")
    port_by_id: str = Field(
        default="",
        strict=True,
        description="tried when port cannot be opened, e.g. /dev/serial/by-id/usb-NDI_...: "
        "the stable name of a USB adapter that comes back as another ttyUSBn",
    )
    baud: StrictInt | Literal["auto"] = Field(
        default="auto",
        description="rate negotiated with COMM after INIT; auto = the highest both ends support",
    )
    max_baud: int = Field(default=921600, strict=True, description="the ceiling of baud = auto")
    handshake: bool = Field(default=False, description="RTS/CTS after COMM")
    host: str = Field(default="", description="Vega address (mode tcp)")
    tcp_port: int = Field(default=8765, ge=1, le=65535)
    rate_hz: float = Field(default=60.0, ge=0.0, le=400.0, description="0 = as fast as possible")
    use_bx: bool = True
    reply_options: str = Field(default="0801", pattern=r"^[0-9A-Fa-f]{4}$")
    timeout_s: float = Field(default=1.0, gt=0.0, le=10.0, description="reply timeout")
    reset_timeout_s: float = Field(default=5.0, gt=0.0, le=30.0, description="RESET after break")
    tracker_model: TrackerModel = Field(
        default="spectra", description="sets the default measurement volume (and the sim's VER)"
    )
    volume: VolumeBox | None = Field(default=None, description="overrides the model's volume")
    volume_margin_m: float = Field(default=0.2, ge=0.0, le=2.0, strict=True)
    max_fit_error_mm: float = Field(default=2.0, gt=0.0, le=100.0, strict=True)
    quaternion_tolerance: float = Field(default=1e-3, gt=0.0, le=0.5, strict=True)
    frame_stall_s: float = Field(
        default=0.25,
        gt=0.0,
        le=10.0,
        strict=True,
        description="frame number frozen this long: stale",
    )
    tool_retry_s: float = Field(default=0.5, gt=0.0, le=60.0, strict=True)
    tool_max_retry_s: float = Field(default=30.0, gt=0.0, le=600.0, strict=True)
    tools: list[ToolEntry] = Field(default_factory=_default_tools)
    sim: SimSettings = Field(default_factory=SimSettings)

    @field_validator("baud", "max_baud")
    @classmethod
    def _baud(cls, v: int | str) -> int | str:
        if v != "auto" and v not in COMM_CODES:
            raise ValueError(f"baud must be auto or one of {sorted(COMM_CODES)}")
        return v

    def limits(self) -> Limits:
        v = self.volume
        return Limits(
            volume=VOLUMES[self.tracker_model]
            if v is None
            else Volume(v.near_m, v.far_m, v.half_width_m, v.half_height_m),
            margin_m=self.volume_margin_m,
            max_fit_error_m=self.max_fit_error_mm * 1e-3,
            quaternion_tolerance=self.quaternion_tolerance,
        )

    @field_validator("reply_options")
    @classmethod
    def _options(cls, v: str) -> str:
        if int(v, 16) & ~0x1801 or not int(v, 16) & 0x0001:
            raise ValueError("reply_options: 0001 with optional 0800 and 1000 (e.g. 0801)")
        return v.upper()

    @model_validator(mode="after")
    def _check(self) -> Config:
        names = [t.name for t in self.tools]
        if len(set(names)) != len(names):
            raise ValueError(f"tool names must be unique: {names}")
        roles = [t.role for t in self.tools]
        if len(set(roles)) != len(roles):
            raise ValueError(f"each role is tracked by one tool: {roles}")
        if self.mode == "tcp" and not self.host:
            raise ValueError("mode tcp needs host")
        return self


def make_service(config: Config) -> DeviceService | None:
    if config.mode == "off":
        return None
    return NdiService(config)


class NdiService(DeviceService):
    name = "ndi"

    def __init__(self, config: Config) -> None:
        self.config = config
        self.driver: NdiDriver | None = None
        self.sim: SimServer | None = None
        self.ctx: DeviceContext | None = None
        self._roles: dict[str, str] = {t.name: t.role for t in config.tools}
        self.published = 0
        self._last_frame_number = 0
        self._visible: dict[str, bool] = {t.name: False for t in config.tools}
        self.marker_events = 0

    def __repr__(self) -> str:
        return f"<NdiService {self.config.mode} {self.driver!r}>"

    async def start(self, ctx: DeviceContext) -> None:
        self.ctx = ctx
        cfg = self.config
        tools = [ToolConfig(t.name, romlib.load_rom(t.rom_path()), _priority(t)) for t in cfg.tools]
        opener = _recorded(self._opener(ctx, tools), ctx.recorder)
        opts = DriverOptions(
            rate_hz=cfg.rate_hz,
            use_bx=cfg.use_bx,
            reply_options=int(cfg.reply_options, 16),
            baud=None if cfg.baud == "auto" else cfg.baud,
            max_baud=cfg.max_baud,
            handshake=cfg.handshake,
            timeout=cfg.timeout_s,
            reset_timeout=cfg.reset_timeout_s,
            tool_retry_delay=cfg.tool_retry_s,
            tool_max_retry_delay=cfg.tool_max_retry_s,
            frame_stall_s=cfg.frame_stall_s,
            limits=cfg.limits(),
        )
        self.driver = NdiDriver(
            opener,
            tools,
            self._on_frame,
            opts,
            label=cfg.mode,
            clock=ctx.clock,
            on_state=self._on_state,
        )
        await self.driver.start()

    def _opener(self, ctx: DeviceContext, tools: list[ToolConfig]) -> Any:
        cfg = self.config
        if cfg.mode == "tcp":

            async def open_tcp() -> ByteStream:
                return await TcpStream.connect(cfg.host, cfg.tcp_port)

            return open_tcp
        port = cfg.port
        if cfg.mode == "simulated":
            world = ctx.world
            by_part: dict[str, str] = {}
            for t, entry in zip(tools, cfg.tools, strict=True):
                pn = romlib.part_number(t.rom)
                if pn:
                    by_part[pn] = entry.role

            def poses(tool_id: str, _t: float) -> ToolTruth | None:
                role = by_part.get(tool_id)
                if world is None or role is None:
                    return None
                T = world.marker_pose(role)
                return None if T is None else ToolTruth(T)

            s = cfg.sim
            sim_cfg = SimConfig(
                noise_rms_m=s.noise_mm * 1e-3,
                frame_rate_hz=s.frame_rate_hz,
                measurement_rate_hz=s.measurement_rate_hz,
                apirev=s.apirev,
                model=cfg.tracker_model,
                seed=s.seed,
            )
            self.sim = SimServer(
                TrackerCore(poses, sim_cfg),
                break_silence=s.break_silence_s,
                wire_delay=s.wire_delay,
                clock=ctx.clock,
            ).start()
            port = self.sim.slave_path
        paths = [port] + ([cfg.port_by_id] if cfg.port_by_id else [])

        async def open_serial() -> ByteStream:
            """The configured port, else its by-id name (the same adapter, replugged)."""
            errors = []
            for path in paths:
                try:
                    return SerialStream(path)
                except NdiTransportError as e:
                    errors.append(str(e))
            raise NdiTransportError("; ".join(errors))

        return open_serial

    def _marker_changed(
        self, tool_name: str, role: str, visible: bool, reason: str, stamp: float
    ) -> None:
        """Every marker loss and recovery goes through here, once per change."""
        self.marker_events += 1
        ctx = self.ctx
        if ctx is None:
            return
        frame = ROLE_FRAME[role]
        if visible:
            ctx.events.emit(MarkerFound(stamp=stamp, tool=tool_name, role=role, frame=frame))
        else:
            ctx.events.emit(
                MarkerLost(stamp=stamp, tool=tool_name, role=role, frame=frame, reason=reason)
            )

    def _set_visible(self, name: str, visible: bool, reason: str, stamp: float) -> None:
        if self._visible.get(name, False) != visible:
            self._visible[name] = visible
            self._marker_changed(name, self._roles[name], visible, reason, stamp)

    def _on_frame(self, frame: TrackingFrame) -> None:
        ctx = self.ctx
        assert ctx is not None
        tools = []
        for p in frame.tools:
            role = self._roles[p.name]
            child = ROLE_FRAME[role]
            in_graph = p.T is not None and p.status in ("ok", "partially_out_of_volume")
            if in_graph:
                assert p.T is not None
                ctx.frames.set("N", child, p.T, stamp=frame.stamp, source="ndi")
            else:
                ctx.frames.remove("N", child)
            reason = p.status if not p.reason or p.reason == p.status else f"{p.status}: {p.reason}"
            self._set_visible(p.name, in_graph, "visible" if in_graph else reason, frame.stamp)
            pose = None
            if p.T is not None and p.position_m is not None and p.quaternion_xyzw is not None:
                pose = {
                    "position": list(p.position_m),
                    "orientation": list(p.quaternion_xyzw),
                    "frame": "N",
                    "stamp": frame.stamp,
                }
            tools.append(
                {
                    "name": p.name,
                    "role": role,
                    "frame": "N",
                    "child_frame": child,
                    "visible": pose is not None,
                    "pose": pose,
                    "rms_error_m": p.rms_error_m,
                    "status": _WIRE_STATUS.get(p.status, p.status),
                    "reason": "" if in_graph and p.status == "ok" else reason,
                }
            )
        self._last_frame_number = frame.frame_number or 0
        ctx.publish(
            "tracking",
            {
                "stamp": frame.stamp,
                "frame_number": self._last_frame_number,
                "tools": tools,
                "system_status": list(frame.system_status),
            },
        )
        self.published += 1

    def _on_state(self, state: str, detail: str) -> None:
        """Leaving tracking (re-sync, fault, stop): no pose of ours may stay in the graph."""
        if state == "tracking" or self.ctx is None:
            return
        ctx = self.ctx
        had = [r for r in self._roles.values() if ctx.frames.edge("N", ROLE_FRAME[r]) is not None]
        for role in self._roles.values():
            ctx.frames.remove("N", ROLE_FRAME[role])
        why = "tracker disconnected" if "disconnected" in detail else f"tracker {state}"
        now = ctx.clock()
        for name in self._roles:
            self._set_visible(name, False, why, now)
        if had:
            ctx.publish(
                "tracking",
                {
                    "stamp": ctx.clock(),
                    "frame_number": self._last_frame_number,
                    "tools": [
                        {
                            "name": name,
                            "role": role,
                            "frame": "N",
                            "child_frame": ROLE_FRAME[role],
                            "visible": False,
                            "pose": None,
                            "rms_error_m": None,
                            "status": "missing",
                        }
                        for name, role in self._roles.items()
                    ],
                    "system_status": [f"tracker_{state}"],
                },
            )

    async def stop(self) -> None:
        if self.driver is not None:
            await self.driver.stop()
        if self.sim is not None:
            with contextlib.suppress(Exception):
                self.sim.stop()
            self.sim = None
        if self.ctx is not None:
            for role in self._roles.values():
                self.ctx.frames.remove("N", ROLE_FRAME[role])
            now = self.ctx.clock()
            for name in self._roles:
                self._set_visible(name, False, "tracker stopped", now)

    def status(self) -> DeviceStatus:
        d = self.driver
        if d is None:
            return DeviceStatus(state="stopped", ok=False, detail="not started")
        counters = dict(d.counters)
        if self.sim is not None:
            counters.update({f"sim_{k}": v for k, v in self.sim.counters.items()})
        detail = d.detail
        if d.state == "tracking":
            missing = sum(1 for t in d.tools if not t.enabled)  # tools that failed to load
            detail = (
                f"tracking {len(d.tools) - missing}/{len(d.tools)} tools at {d.baud} baud, "
                f"api {d.apirev}"
            )
            if missing:
                errs = "; ".join(f"{t.tool.name}: {t.error}" for t in d.tools if t.error)
                detail += f"; not enabled (retrying): {errs}"
            if d.stalled:
                detail = f"{d.detail}; tools stale"
        return DeviceStatus(
            state=d.state,
            ok=d.state == "tracking" and not d.stalled,
            rate_hz=round(d.rate_hz, 2),
            detail=detail,
            counters=counters,
        )


class _TappedStream:
    """A byte stream whose reads, writes and breaks are also recorded (``/device/ndi/...``)."""

    def __init__(self, inner: ByteStream, taps: tuple[Callable[[bytes], None], ...]) -> None:
        self._inner = inner
        self._rx, self._tx, self._break = taps
        self.supports_break = inner.supports_break
        self.host_bauds = inner.host_bauds

    def __repr__(self) -> str:
        return repr(self._inner)

    async def read(self, max_bytes: int, timeout: float | None = None) -> bytes:
        data = await self._inner.read(max_bytes, timeout)
        if data:
            self._rx(data)
        return data

    async def write(self, data: bytes) -> None:
        self._tx(data)
        await self._inner.write(data)

    async def send_break(self) -> None:
        self._break(b"")  # ``/device/ndi/break``: a serial break (the tracker resets)
        await self._inner.send_break()

    async def flush_input(self) -> None:
        await self._inner.flush_input()

    async def set_baud(self, baud: int, rtscts: bool = False) -> None:
        await self._inner.set_baud(baud, rtscts)

    async def aclose(self) -> None:
        await self._inner.aclose()


def _recorded(
    opener: Callable[[], Awaitable[ByteStream]], recorder: Any
) -> Callable[[], Awaitable[ByteStream]]:
    """``opener`` whose streams are recorded, when the daemon records."""
    taps = tuple(tap(recorder, f"/device/ndi/{way}") for way in ("rx", "tx", "break"))
    if recorder is None:
        return opener

    async def open_recorded() -> ByteStream:
        return _TappedStream(await opener(), taps)  # type: ignore[arg-type]

    return open_recorded
