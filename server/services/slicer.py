"""The 3D Slicer bridge: OpenIGTLink on TCP port 18944 (opt-in: ``[services.slicer] enabled``).

Slicer's OpenIGTLinkIF module (or PLUS, or any OpenIGTLink peer) connects as a client and gets:

- ``TRANSFORM`` messages at ``rate_hz`` for every configured transform the frame graph can
  answer (tracked tools, the patient registration, the robot's flange and TCP: ``tool_tcp``,
  mounted on the flange by navigation, in the image as ``ToolTcpToImage`` and on the robot as
  ``ToolTcpToRobotBase``; the instrument target), named PLUS-style ``<From>To<To>``
  (``ClickerToTracker`` maps clicker coordinates into tracker coordinates), in millimetres;
- ``POLYDATA`` once per connection, packed in the worker pool: the anatomy (``Anatomy``, in the
  image frame ``MRI``, mm), then the procedure's instrument (``Instrument``: navigation's TMS
  coil or drill, in its TCP frame ``tool_tcp``, mm; put it under ``ToolTcpToImage`` and it sits
  where the robot holds it, beside the anatomy);
- ``STATUS`` once a second for each device (code 1 OK, 13 not ready, 2 fault).

A peer may send a ``POINT`` or a ``TRANSFORM`` in image coordinates (RAS, mm) as a proposed
navigation target. It is validated and recorded (``status``, log) but never used to move anything
by itself: a target from Slicer becomes the plan's target only through the lease holder's own
requests. Bad input gets a ``STATUS`` error back and changes nothing; a bad header or checksum
closes that connection only.

The event loop never waits on a peer: writes go to each connection's transport, and a peer whose
buffer is above ``write_buffer_bytes`` skips transform ticks until it drains (transforms are
latest-only; it gets the newest ones, never a backlog).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import Field, field_validator

from server.frames import FrameError
from server.igtl import (
    STATUS_NOT_READY,
    STATUS_OK,
    STATUS_UNKNOWN_ERROR,
    IgtlDecoder,
    IgtlError,
    Received,
    device_name,
    from_igtl_matrix,
    point_in_metres,
    polydata_message,
    status_message,
    transform_message,
)
from server.services.base import (
    AnatomyChoice,
    PoolOnce,
    Service,
    ServiceConfig,
    ServiceContext,
    ServiceStatus,
    anatomy_for,
    instrument_for,
)

ANATOMY_NAME = "Anatomy"  # POLYDATA device names: Slicer names its model nodes after them
INSTRUMENT_NAME = "Instrument"

DEFAULT_TRANSFORMS: dict[str, tuple[str, str]] = {
    # name: (target frame, source frame); the matrix maps source coordinates into target ones
    "ClickerToTracker": ("N", "O_clicker"),
    "ClickerTipToImage": ("MRI", "clicker_tip"),
    "HeadToTracker": ("N", "O_head"),
    "ImageToHead": ("O_head", "MRI"),
    "ToolToTracker": ("N", "O_tool"),
    "ReferenceToTracker": ("N", "O_ref"),
    "RobotBaseToTracker": ("N", "robot_base"),
    "FlangeToRobotBase": ("robot_base", "flange"),
    "ToolTcpToImage": ("MRI", "tool_tcp"),
    "ToolTcpToRobotBase": ("robot_base", "tool_tcp"),
    "TargetToImage": ("MRI", "instrument_target"),
}


class SlicerConfig(ServiceConfig):
    """``[services.slicer]``: the OpenIGTLink bridge to 3D Slicer. Off unless enabled."""

    enabled: bool = Field(default=False, description="serve OpenIGTLink (3D Slicer, PLUS)")
    host: str = Field(default="127.0.0.1", description="interface to listen on")
    port: int = Field(default=18944, ge=0, le=65535, description="0: any free port")
    rate_hz: float = Field(default=30.0, gt=0.0, le=200.0, description="transform messages")
    transforms: dict[str, list[str]] = Field(
        default_factory=lambda: {k: list(v) for k, v in DEFAULT_TRANSFORMS.items()},
        description="device name -> [target frame, source frame]",
    )
    anatomy: AnatomyChoice = Field(
        default="auto", description="mesh sent (POLYDATA): auto (navigation's), head, femur, none"
    )
    max_clients: int = Field(default=4, ge=1, le=64)
    write_buffer_bytes: int = Field(default=1 << 20, ge=1 << 14, le=1 << 28)

    @field_validator("transforms")
    @classmethod
    def _names(cls, v: dict[str, list[str]]) -> dict[str, list[str]]:
        for name, pair in v.items():
            device_name(name)
            if len(pair) != 2 or not all(isinstance(p, str) and p for p in pair):
                raise ValueError(f"transform {name!r}: give [target frame, source frame]")
        return v


@dataclass(eq=False)
class _Peer:
    address: str
    writer: asyncio.StreamWriter
    decoder: IgtlDecoder = field(default_factory=IgtlDecoder)
    skipped: int = 0


@dataclass(frozen=True)
class Proposal:
    """A target proposed from Slicer, in the image frame ``MRI``, metres."""

    position: tuple[float, float, float]
    device_name: str
    kind: str  # "POINT" or "TRANSFORM"
    stamp: float  # the daemon's clock


class SlicerService(Service):
    name = "slicer"
    Config = SlicerConfig
    requires = ("ndi", "iiwa", "clicker")

    def __init__(self, config: SlicerConfig | None = None) -> None:
        self.config = config or SlicerConfig()
        self._ctx: ServiceContext | None = None
        self._server: asyncio.Server | None = None
        self._peers: set[_Peer] = set()
        self._tasks: list[asyncio.Task[None]] = []
        self._mesh: PoolOnce[bytes] = PoolOnce("the Slicer anatomy mesh")
        self._instrument_mesh: PoolOnce[bytes] = PoolOnce("the Slicer instrument mesh")
        self.port = 0
        self.proposal: Proposal | None = None
        self.counters = {
            "connections": 0,
            "sent": 0,
            "received": 0,
            "refused": 0,
            "skipped": 0,
            "errors": 0,
        }
        self._unix_offset = 0.0

    # -- life cycle ----------------------------------------------------------------------------
    async def start(self, ctx: ServiceContext) -> None:
        self._ctx = ctx
        self._unix_offset = time.time() - ctx.clock()
        cfg = self.config
        self._server = await asyncio.start_server(
            self._on_connect, cfg.host, cfg.port, reuse_address=True
        )
        self.port = self._server.sockets[0].getsockname()[1]
        self._tasks = [
            asyncio.create_task(self._transform_loop(), name="slicer-transforms"),
            asyncio.create_task(self._status_loop(), name="slicer-status"),
        ]
        ctx.log.info("OpenIGTLink bridge listening on %s:%d", cfg.host, self.port)

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        self._tasks = []
        await self._mesh.cancel()
        await self._instrument_mesh.cancel()
        if self._server is not None:
            self._server.close()
        for p in list(self._peers):
            p.writer.close()
        self._peers.clear()
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 1.0)
            self._server = None

    def status(self) -> ServiceStatus:
        detail = f"OpenIGTLink on port {self.port}, {len(self._peers)} peer(s)"
        if self.proposal is not None:
            x, y, z = (1000 * c for c in self.proposal.position)
            detail += (
                f"; target proposed by {self.proposal.device_name} ({x:.1f}, {y:.1f}, {z:.1f}) mm"
            )
        return ServiceStatus("serving", True, detail=detail, counters=dict(self.counters))

    # -- peers ---------------------------------------------------------------------------------
    async def _on_connect(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        ctx = self._ctx
        assert ctx is not None
        peer = _Peer(str(writer.get_extra_info("peername")), writer)
        if len(self._peers) >= self.config.max_clients:
            writer.write(self._status("ramsd", STATUS_NOT_READY, "busy", "too many peers"))
            writer.close()
            return
        self._peers.add(peer)
        self.counters["connections"] += 1
        ctx.log.info("OpenIGTLink peer connected: %s", peer.address)
        try:
            for mesh in (await self._anatomy_mesh(), await self._instrument_polydata()):
                if mesh is not None and not writer.is_closing():
                    writer.write(mesh)
                    self.counters["sent"] += 1
            while True:
                data = await reader.read(65536)
                if not data:
                    return
                try:
                    received = peer.decoder.feed(data)
                except IgtlError as e:  # a bad header or checksum: the stream is lost
                    self.counters["refused"] += 1
                    writer.write(self._status("ramsd", STATUS_UNKNOWN_ERROR, "bad_message", str(e)))
                    ctx.log.warning("OpenIGTLink peer %s: %s; closing", peer.address, e)
                    return
                for r in received:
                    self._on_message(peer, r)
        except (ConnectionError, IgtlError):
            pass
        finally:
            self._peers.discard(peer)
            writer.close()
            ctx.log.info("OpenIGTLink peer disconnected: %s", peer.address)

    def _on_message(self, peer: _Peer, r: Received) -> None:
        ctx = self._ctx
        assert ctx is not None
        self.counters["received"] += 1
        msg: Any = r.message
        try:
            if r.message_type == "POINT" and msg is not None:
                if not msg.positions:
                    raise IgtlError("POINT message with no point")
                p = point_in_metres(msg.positions[0])
            elif r.message_type == "TRANSFORM" and msg is not None:
                p = from_igtl_matrix(np.asarray(msg.matrix))[:3, 3]
            else:
                return  # STRING, STATUS and other types: nothing to do
        except IgtlError as e:
            self.counters["refused"] += 1
            peer.writer.write(
                self._status(r.device_name or "ramsd", STATUS_UNKNOWN_ERROR, "invalid", str(e))
            )
            return
        self.proposal = Proposal(
            (float(p[0]), float(p[1]), float(p[2])), r.device_name, r.message_type, ctx.clock()
        )
        nav = ctx.service("navigation")
        if nav is not None and hasattr(nav, "propose_target"):
            nav.propose_target(p, f"slicer:{r.device_name or r.message_type}")
        ctx.log.info(
            "target proposed from Slicer (%s %r): %s mm in MRI; the operator must confirm it",
            r.message_type,
            r.device_name,
            np.round(p * 1000, 2).tolist(),
        )

    # -- output --------------------------------------------------------------------------------
    def _unix(self, stamp: float) -> float:
        return stamp + self._unix_offset

    def _status(self, name: str, code: int, error: str, text: str) -> bytes:
        ctx = self._ctx
        assert ctx is not None
        return status_message(name[:20], code, error, text, self._unix(ctx.clock()))

    def transform_frames(self) -> list[bytes]:
        """One tick: a TRANSFORM for every configured transform the graph can answer now."""
        ctx = self._ctx
        assert ctx is not None
        out = []
        for name, (target, source) in self.config.transforms.items():
            try:
                t = ctx.frames.get(target, source)
            except FrameError:
                continue
            stamp = t.stamp if math.isfinite(t.stamp) else ctx.clock()  # static edges: now
            out.append(transform_message(name, t.T, self._unix(stamp)))
        return out

    async def _transform_loop(self) -> None:
        await self._every(1.0 / self.config.rate_hz, lambda: b"".join(self.transform_frames()))

    async def _status_loop(self) -> None:
        await self._every(1.0, self.status_frames)

    async def _every(self, period: float, make: Callable[[], bytes]) -> None:
        """Broadcast ``make()`` every ``period`` while peers are connected; a failing tick is
        logged (rate-limited by its period) and the next one runs."""
        ctx = self._ctx
        assert ctx is not None
        while True:
            await asyncio.sleep(period)
            if not self._peers:
                continue
            try:
                self._broadcast(make())
            except Exception:
                self.counters["errors"] += 1
                if self.counters["errors"] <= 3:
                    ctx.log.exception("slicer: a broadcast failed")

    def status_frames(self) -> bytes:
        """A STATUS per device: code 1 OK, 13 not ready, 2 fault."""
        ctx = self._ctx
        assert ctx is not None
        frames = []
        for name, dev in ctx.devices.items():
            st = dev.status()
            code = STATUS_OK if st.ok else STATUS_UNKNOWN_ERROR
            if st.ok and st.state in ("starting", "connecting", "resyncing"):
                code = STATUS_NOT_READY
            frames.append(self._status(name, code, st.state[:20], st.detail))
        return b"".join(frames)

    def _broadcast(self, data: bytes) -> None:
        if not data:
            return
        for p in list(self._peers):
            t = p.writer.transport
            if t.is_closing():
                continue
            if t.get_write_buffer_size() > self.config.write_buffer_bytes:
                self.counters["skipped"] += 1  # latest-only: it gets the next tick's values
                continue
            t.write(data)
            self.counters["sent"] += 1

    async def _anatomy_mesh(self) -> bytes | None:
        """The anatomy as POLYDATA, packed once in the worker pool (None: none to send)."""
        ctx = self._ctx
        assert ctx is not None
        anatomy = anatomy_for(ctx, self.config.anatomy)
        if anatomy is None:
            return None
        stamp = self._unix(ctx.clock())
        key = anatomy if isinstance(anatomy, str) else id(anatomy)
        return await self._mesh.get(ctx, key, anatomy_polydata, anatomy, stamp)

    async def _instrument_polydata(self) -> bytes | None:
        """Navigation's instrument as POLYDATA, packed once in the worker pool (None: none)."""
        ctx = self._ctx
        assert ctx is not None
        inst = instrument_for(ctx)
        if inst is None:
            return None
        stamp = self._unix(ctx.clock())
        return await self._instrument_mesh.get(ctx, id(inst), instrument_polydata, inst, stamp)


def anatomy_polydata(anatomy: Any, unix_time: float) -> bytes:
    """Worker job: an anatomy mesh (a built-in's name, or a loaded ``Mesh``) as one OpenIGTLink
    POLYDATA message (mm, MRI)."""
    from server.navigation.loaders import load_builtin

    mesh = load_builtin(anatomy) if isinstance(anatomy, str) else anatomy
    return polydata_message(ANATOMY_NAME, mesh.vertices, mesh.faces, unix_time)


def instrument_polydata(instrument: Any, unix_time: float) -> bytes:
    """Worker job: the instrument's display mesh (navigation's ``Figure8Coil`` or
    ``DrillInjector``) as one POLYDATA message, in its TCP frame ``tool_tcp`` (mm): under the
    ``ToolTcpToImage`` transform it sits where the robot holds it, in image coordinates."""
    from server.navigation.instruments import instrument_mesh

    mesh = instrument_mesh(instrument)
    return polydata_message(INSTRUMENT_NAME, mesh.vertices, mesh.faces, unix_time)
