"""The composition root: frame graph, simulated world, devices, sessions, topics.

``Daemon(config)`` is what ``ramsd`` runs and what tests start in-process on an ephemeral port.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as dist_version
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from protocol.errors import ErrorCode, ProtocolError
from protocol.messages import HmdPose, LeaseState
from protocol.topics import (
    TOPICS,
    ClientInfo,
    DeviceHealth,
    FrameSample,
    SimMessage,
    StatusMessage,
    TruthEdge,
)
from protocol.version import VERSION
from server.config import DaemonConfig
from server.devices import DEVICE_NAMES, adapter
from server.devices.base import DeviceContext, DeviceService, DeviceStatus
from server.frames import FrameError, FrameGraph
from server.hub import Hub
from server.log import RateLimitedLog, kv
from server.session import ClientSession, matrix_of, pose_of
from server.simworld import SimWorld

log = logging.getLogger("ramsd")

HMD_STALE_S = 0.5
SIM_RATE_HZ = 30.0


def _server_version() -> str:
    try:
        return dist_version("ramsd")
    except PackageNotFoundError:
        return "0+unknown"


class Daemon:
    def __init__(self, config: DaemonConfig | None = None) -> None:
        self.config = config or DaemonConfig()
        self.clock = time.monotonic
        self.server_version = _server_version()
        self.frames = FrameGraph(self.clock)
        self.hub = Hub(self.clock)
        self.simulated = self.config.simulated
        self.world: SimWorld | None = self._make_world() if self.simulated else None
        self.sessions: dict[str, ClientSession] = {}
        self.lease_holder: ClientSession | None = None
        self.devices: dict[str, DeviceService] = {}
        self.device_faults: dict[str, str] = {}
        self.stopping = False
        self._server: asyncio.Server | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._conn_tasks: set[asyncio.Task[None]] = set()
        self._started = 0.0
        self._stopped = asyncio.Event()
        self._ratelog = RateLimitedLog(log)
        self.event_handlers: dict[str, list[Callable[[dict[str, Any]], None]]] = {}
        self.port = 0

    def __repr__(self) -> str:
        state = "stopping" if self.stopping else ("running" if self._server else "new")
        return (
            f"<Daemon {self.config.server.host}:{self.port} {state} clients={len(self.sessions)}>"
        )

    @staticmethod
    def _make_world() -> SimWorld:
        """The simulated world, with the iiwa's kinematics placing the instrument marker."""
        from devices.iiwa.model import forward_kinematics

        world = SimWorld.default()
        world.fk = forward_kinematics
        return world

    # -- life cycle ----------------------------------------------------------------------------
    async def start(self) -> None:
        cfg = self.config.server
        self._started = self.clock()
        Path(self.config.data_dir).mkdir(parents=True, exist_ok=True)
        await self._start_devices()
        self._server = await asyncio.start_server(
            self._on_connect, cfg.host, cfg.port, reuse_address=True, limit=cfg.max_frame_bytes
        )
        self.port = self._server.sockets[0].getsockname()[1]
        self._tasks.append(asyncio.create_task(self._status_loop(), name="status"))
        if self.world is not None:
            self._tasks.append(asyncio.create_task(self._sim_loop(), name="sim"))
        log.info(
            "ramsd listening",
            **kv(
                host=cfg.host,
                port=self.port,
                protocol=VERSION,
                simulated=self.simulated,
                devices=",".join(sorted(self.devices)) or "none",
            ),
        )

    async def _start_devices(self) -> None:
        for name in DEVICE_NAMES:
            cfg = getattr(self.config.devices, name)
            if cfg.mode == "off":
                continue
            mod = adapter(name)
            service = mod.make_service(cfg)
            if service is None:
                self.device_faults[name] = "no driver for this device in this build"
                continue
            ctx = DeviceContext(
                frames=self.frames,
                publish=self.publish,
                world=self.world if cfg.mode == "simulated" else None,
                log=logging.getLogger(f"ramsd.{name}"),
                data_dir=self.config.data_dir,
                clock=self.clock,
                on_event=self.on_device_event,
            )
            try:
                await service.start(ctx)
            except Exception as e:
                log.exception("device failed to start", **kv(device=name))
                self.device_faults[name] = f"failed to start: {e}"
                with contextlib.suppress(Exception):
                    await service.stop()
                continue
            self.devices[name] = service

    async def stop(self, reason: str = "daemon shutting down") -> None:
        if self.stopping:
            await self._stopped.wait()
            return
        self.stopping = True
        log.info("shutting down", **kv(reason=reason, clients=len(self.sessions)))
        if self._server is not None:
            self._server.close()
        await asyncio.gather(
            *(s.close(reason) for s in list(self.sessions.values())), return_exceptions=True
        )
        for t in self._tasks:
            t.cancel()
        for name, dev in list(self.devices.items()):
            try:
                await asyncio.wait_for(dev.stop(), 5.0)
            except Exception:
                log.exception("device did not stop cleanly", **kv(device=name))
        if self._conn_tasks:
            await asyncio.wait(list(self._conn_tasks), timeout=2.0)
        for t in list(self._conn_tasks):
            t.cancel()
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
        self._stopped.set()
        log.info("stopped")

    async def wait_stopped(self) -> None:
        await self._stopped.wait()

    async def __aenter__(self) -> Daemon:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # -- connections ---------------------------------------------------------------------------
    async def _on_connect(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._conn_tasks.add(task)
        try:
            if len(self.sessions) >= self.config.server.max_clients:
                writer.close()
                return
            await ClientSession(self, reader, writer).run()
        finally:
            self._conn_tasks.discard(task)

    def register(self, s: ClientSession) -> None:
        self.sessions[s.session_id] = s

    def is_registered(self, s: ClientSession) -> bool:
        return self.sessions.get(s.session_id) is s

    def unregister(self, s: ClientSession) -> None:
        self.sessions.pop(s.session_id, None)
        if self.lease_holder is s:
            self.release_lease(s)

    # -- lease ---------------------------------------------------------------------------------
    def grant_lease(self, s: ClientSession, forced: bool) -> None:
        old = self.lease_holder
        self.lease_holder = s
        if old is not None and old is not s:
            log.warning(
                "control lease taken by force",
                **kv(
                    by=s.client,
                    session=s.session_id,
                    from_client=old.client,
                    from_session=old.session_id,
                ),
            )
            old.send(LeaseState(held=False, holder=s.client))
        else:
            log.info("control lease granted", **kv(client=s.client, session=s.session_id))

    def release_lease(self, s: ClientSession) -> None:
        if self.lease_holder is s:
            self.lease_holder = None
            log.info("control lease released", **kv(client=s.client, session=s.session_id))

    # -- data ----------------------------------------------------------------------------------
    def publish(self, topic: str, data: dict[str, Any]) -> None:
        """What device adapters call. Validates ``data`` against the topic's model."""
        spec = TOPICS.get(topic)
        if spec is None:
            self._ratelog.warning(f"topic:{topic}", "publish to unknown topic", topic=topic)
            return
        body = {k: v for k, v in data.items() if k not in ("type", "seq")}
        body.setdefault("stamp", self.clock())
        try:
            msg = spec.model.model_validate({**body, "seq": self.hub.next_seq(topic)})
        except ValidationError as e:
            self._ratelog.warning(
                f"invalid:{topic}",
                "device published an invalid sample",
                topic=topic,
                error=str(e).splitlines()[0:3],
            )
            return
        self.hub.publish(msg)

    def add_event_handler(self, source: str, handler: Callable[[dict[str, Any]], None]) -> None:
        """Hand a device's events (e.g. clicker ``select_target``) to a pipeline."""
        self.event_handlers.setdefault(source, []).append(handler)

    def on_device_event(self, source: str, event: dict[str, Any]) -> None:
        handlers = self.event_handlers.get(source, [])
        if not handlers:
            log.debug("device event with no pipeline attached", **kv(source=source, **event))
        for handler in handlers:
            try:
                handler(event)
            except Exception:
                log.exception("event handler failed", **kv(source=source))

    def topic_available(self, name: str) -> bool:
        return not TOPICS[name].simulated_only or self.simulated

    def capabilities(self) -> list[str]:
        caps = ["msgpack", "frames", "lease", "keepalive"]
        if self.simulated:
            caps.append("sim")
        return caps

    def frame_sample(self, target: str, source: str) -> FrameSample:
        try:
            t = self.frames.get(target, source)
        except FrameError as e:
            return FrameSample(target=target, source=source, available=False, reason=str(e))
        age = 0.0 if t.stamp == float("inf") else max(0.0, self.clock() - t.stamp)
        stamp = self.clock() if t.stamp == float("inf") else t.stamp
        return FrameSample(
            target=target,
            source=source,
            available=True,
            pose=pose_of(t.T, target, stamp),
            age_s=age,
            sources=list(t.sources),
        )

    def on_hmd_pose(self, s: ClientSession, msg: HmdPose) -> None:
        if msg.head.frame != "W":
            raise ProtocolError(
                ErrorCode.invalid_pose, f"head pose must be in frame 'W', not {msg.head.frame!r}"
            )
        T_W_H = matrix_of(msg.head)
        now = self.clock()
        self.frames.set("W", "H", T_W_H, stamp=now, source=f"hmd:{s.client}")
        if self.world is not None:
            self.world.set_head_pose(T_W_H, now)
        self.hub.publish(s.hmd_message(msg, self.hub.next_seq("hmd")))

    # -- periodic ------------------------------------------------------------------------------
    def device_health(self) -> list[DeviceHealth]:
        out: list[DeviceHealth] = []
        for name in DEVICE_NAMES:
            mode = getattr(self.config.devices, name).mode
            if mode == "off":
                continue
            dev = self.devices.get(name)
            if dev is None:
                st = DeviceStatus(
                    state="unavailable", ok=False, detail=self.device_faults.get(name, "")
                )
            else:
                try:
                    st = dev.status()
                except Exception as e:
                    st = DeviceStatus(state="fault", ok=False, detail=f"status() failed: {e}")
            out.append(
                DeviceHealth(
                    name=name,
                    state=st.state,
                    ok=st.ok,
                    simulated=mode == "simulated",
                    rate_hz=st.rate_hz,
                    detail=st.detail,
                    counters=st.counters,
                )
            )
        return out

    def status_message(self) -> StatusMessage:
        return StatusMessage(
            seq=self.hub.next_seq("status"),
            stamp=self.clock(),
            server_version=self.server_version,
            protocol_version=VERSION,
            uptime_s=self.clock() - self._started,
            simulated=self.simulated,
            devices=self.device_health(),
            clients=[
                ClientInfo(
                    session_id=s.session_id,
                    client=s.client,
                    role=s.role.value,
                    lease=s.has_lease,
                    address=s.address,
                    topics=sorted(s.subs),
                )
                for s in self.sessions.values()
            ],
        )

    async def _status_loop(self) -> None:
        period = 1.0 / self.config.server.status_rate_hz
        tick = min(period, 0.25)
        last = -1e9
        while True:
            for s in list(self.sessions.values()):
                s.check_slow()
            if self.clock() - last >= period:
                last = self.clock()
                if self.hub.has_subscribers("status"):
                    self.hub.publish(self.status_message())
            await asyncio.sleep(tick)

    def sim_message(self) -> SimMessage:
        assert self.world is not None
        now = self.clock()
        return SimMessage(
            seq=self.hub.next_seq("sim"),
            stamp=now,
            edges=[
                TruthEdge(parent=p, child=c, pose=pose_of(T, p, now))
                for p, c, T in self.world.truth_edges()
            ],
            joint_positions=[float(v) for v in self.world.joint_positions()],
            occluded=sorted(self.world.occluded),
        )

    async def _sim_loop(self) -> None:
        while True:
            if self.hub.has_subscribers("sim"):
                self.hub.publish(self.sim_message())
            await asyncio.sleep(1.0 / SIM_RATE_HZ)
