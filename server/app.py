"""The composition root: frame graph, simulated world, devices, services, sessions, topics.

``Daemon(config)`` is what ``ramsd`` runs and what tests start in-process on an ephemeral port.
Start order: devices, then services (which may use device handles), then the listener; stop in
reverse. Requests are served through :class:`~server.routing.Router`: the daemon registers the
core ones (lease, frames) and each service its own.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import Awaitable, Callable, Sequence
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as dist_version
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from protocol import codec
from protocol.errors import ErrorCode
from protocol.messages import (
    Encoding,
    Error,
    FrameReply,
    GetFrame,
    LeaseState,
    ReleaseLease,
    TakeLease,
)
from protocol.topics import (
    TOPICS,
    ClientInfo,
    DeviceHealth,
    FrameSample,
    ServiceHealth,
    SimMessage,
    StatusMessage,
    TopicSample,
    TruthEdge,
)
from protocol.version import VERSION
from server.clock import Clock
from server.config import DaemonConfig
from server.devices import DEVICE_NAMES, adapter
from server.devices.base import DeviceContext, DeviceService, DeviceStatus
from server.events import EventBus
from server.frames import FrameError, FrameGraph
from server.hub import Hub
from server.lease import LeaseManager
from server.log import RateLimitedLog, kv
from server.recording import ChannelSpec, Recorder, json_schema_spec
from server.routing import Request, Router, Rule
from server.services import service_classes
from server.services.base import Service, ServiceContext
from server.session import ClientSession, Inbox, start_server
from server.simworld import SimWorld
from server.store import Store
from server.wire import pose_of
from server.workers import WorkerPool

log = logging.getLogger("ramsd")

SIM_RATE_HZ = 30.0
STATIC_EDGES_CHECK_S = 0.5
STATIC_EDGES_EVERY_S = 10.0


def _server_version() -> str:
    try:
        return dist_version("ramsd")
    except PackageNotFoundError:
        return "0+unknown"


def _start_fault(e: BaseException) -> str:
    """The root cause of a start-up failure in one line (``could not bind ...: address in use``)."""
    msg = str(e) or type(e).__name__
    cause = e.__cause__ or e.__context__
    if cause is not None and str(cause) and str(cause) not in msg:
        msg = f"{msg}: {cause}"
    return f"failed to start: {msg}"


class Daemon:
    def __init__(
        self, config: DaemonConfig | None = None, services: Sequence[Service] | None = None
    ) -> None:
        """``services``: the pipeline services to run; default: the built-in ones the config
        enables (tests pass their own)."""
        self.config = config or DaemonConfig()
        self.clock = Clock()  # monotonic seconds with a Unix anchor: every stamp's time base
        self.server_version = _server_version()
        self.frames = FrameGraph(self.clock)
        self.hub = Hub(self.clock)
        self.events = EventBus()
        self.router = Router()
        self.lease = LeaseManager(
            self.clock,
            self.events,
            force_after_s=self.config.server.lease_force_after_s,
            supervisors=self.config.server.supervisors,
            notify=self._lease_notify,
        )
        self.simulated = self.config.simulated
        self.world: SimWorld | None = self._make_world() if self.simulated else None
        self.sessions: dict[str, ClientSession] = {}
        self.devices: dict[str, DeviceService] = {}
        self.device_faults: dict[str, str] = {}
        self.services: dict[str, Service] = {}
        self.service_faults: dict[str, str] = {}
        self._service_list = list(services) if services is not None else self._make_services()
        self.stopping = False
        self._server: asyncio.Server | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._conn_tasks: set[asyncio.Task[None]] = set()
        self._started = 0.0
        self._stopped = asyncio.Event()
        self._ratelog = RateLimitedLog(log)
        self.port = 0
        self.store: Store | None = None
        self.recorder: Recorder | None = None
        self.recording_fault = ""
        self._topic_channels: dict[str, int] = {}
        wcfg = self.config.workers
        self.pool = WorkerPool(size=wcfg.processes, max_queue=wcfg.max_queue, preload=wcfg.preload)
        self._pool_lock = asyncio.Lock()
        self._register_core()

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

    def _make_services(self) -> list[Service]:
        out: list[Service] = []
        for name, cls in service_classes().items():
            cfg = getattr(self.config.services, name)
            if cfg.enabled:
                out.append(cls(cfg))  # type: ignore[call-arg]
        return out

    # -- life cycle ----------------------------------------------------------------------------
    async def start(self) -> None:
        cfg = self.config.server
        self._started = self.clock()
        # the store first: a database it cannot use stops start-up (StoreError names the file)
        self.store = await Store.open(self.config.data_dir, now=self.clock.unix_now)
        self._start_recording()
        await self._start_devices()
        await self._start_services()
        self._server = await start_server(
            self._on_connect, cfg.host, cfg.port, limit=cfg.max_frame_bytes
        )
        self.port = self._server.sockets[0].getsockname()[1]
        self._tasks.append(asyncio.create_task(self._status_loop(), name="status"))
        if self.world is not None:
            self._tasks.append(asyncio.create_task(self._sim_loop(), name="sim"))
        if self.recorder is not None:
            self._tasks.append(asyncio.create_task(self._static_edges_loop(), name="rec-static"))
        log.info(
            "ramsd listening",
            **kv(
                host=cfg.host,
                port=self.port,
                protocol=VERSION,
                simulated=self.simulated,
                devices=",".join(sorted(self.devices)) or "none",
                services=",".join(self.services) or "none",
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
                events=self.events,
                store=self.store,
                recorder=self.recorder,
            )
            fault = await self._start_part("device", name, service.start(ctx), service.stop)
            if fault is None:
                self.devices[name] = service
            else:
                self.device_faults[name] = fault

    async def _start_part(
        self,
        kind: str,
        name: str,
        starting: Awaitable[None],
        stop: Callable[[], Awaitable[None]],
    ) -> str | None:
        """Start one device or service: None, or the root cause of its failure (for ``status``),
        logged in one line (the traceback only at debug) after stopping what it started."""
        try:
            await starting
        except Exception as e:
            fault = _start_fault(e)
            log.error(f"{kind} failed to start", **kv(**{kind: name}, reason=fault))
            log.debug(f"{kind} start failure", exc_info=True)
            with contextlib.suppress(Exception):
                await stop()
            return fault
        return None

    async def _start_services(self) -> None:
        assert self.store is not None, "the store opens before the services start"
        for service in self._service_list:
            name = service.name
            cfg = getattr(self.config.services, name, None) or service.Config()
            ctx = ServiceContext(
                name=name,
                config=cfg,
                frames=self.frames,
                publish=self.publish,
                events=self.events,
                router=self.router,
                lease=self.lease,
                clock=self.clock,
                log=logging.getLogger(f"ramsd.{name}"),
                devices={d: self.devices[d] for d in service.requires if d in self.devices},
                store=self.store,
                pool=self.pool,
                start_pool=self.start_pool,
                world=self.world,
                data_dir=self.config.data_dir,
                services=self.services,
            )
            fault = await self._start_part("service", name, service.start(ctx), service.stop)
            if fault is None:
                self.services[name] = service
            else:
                self.service_faults[name] = fault
                self.router.unregister_owner(name)  # nothing half-registered stays served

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
        for name, svc in reversed(list(self.services.items())):
            try:
                await asyncio.wait_for(svc.stop(), 5.0)
            except Exception as e:
                log.error("service did not stop cleanly", **kv(service=name, reason=repr(e)))
            self.router.unregister_owner(name)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self.pool.close(), 5.0)
        for name, dev in list(self.devices.items()):
            try:
                await asyncio.wait_for(dev.stop(), 5.0)
            except Exception as e:
                log.error("device did not stop cleanly", **kv(device=name, reason=repr(e)))
        if self.store is not None:
            with contextlib.suppress(Exception):
                await self.store.close()
        if self.recorder is not None:
            await asyncio.to_thread(self.recorder.close)
        if self._conn_tasks:
            await asyncio.wait(list(self._conn_tasks), timeout=2.0)
        for t in list(self._conn_tasks):
            t.cancel()
        if self._conn_tasks:
            await asyncio.wait(list(self._conn_tasks), timeout=1.0)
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
    async def _on_connect(self, reader: Inbox, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        try:
            limit = self.config.server.max_clients
            # connections in their handshake count too: a flood of half-open sockets cannot
            # hold more than ``max_clients`` slots
            if len(self._conn_tasks) >= limit:
                await self._refuse_busy(writer, limit)
                return
            self._conn_tasks.add(task)
            await ClientSession(self, reader, writer).run()
        except asyncio.CancelledError:
            with contextlib.suppress(Exception):
                writer.transport.abort()
        finally:
            self._conn_tasks.discard(task)

    async def _refuse_busy(self, writer: asyncio.StreamWriter, limit: int) -> None:
        peer = writer.get_extra_info("peername")
        self._ratelog.warning(
            "server_busy", "refused a client: too many connections", limit=limit, addr=str(peer)
        )
        err = Error(
            code=ErrorCode.server_busy,
            message=f"the daemon serves its maximum of {limit} clients (server.max_clients)",
        )
        with contextlib.suppress(ConnectionError, RuntimeError, TimeoutError):
            writer.write(codec.encode_frame(err, Encoding.json))
            await asyncio.wait_for(writer.drain(), 1.0)
        writer.close()

    def register(self, s: ClientSession) -> None:
        self.sessions[s.session_id] = s

    def is_registered(self, s: ClientSession) -> bool:
        return self.sessions.get(s.session_id) is s

    def unregister(self, s: ClientSession) -> None:
        self.sessions.pop(s.session_id, None)
        self.lease.release(s, "disconnected")

    # -- core requests -------------------------------------------------------------------------
    def _register_core(self) -> None:
        self.router.register(TakeLease, self._on_take_lease, Rule.operator)
        self.router.register(ReleaseLease, self._on_release_lease, Rule.operator)
        self.router.register(GetFrame, self._on_get_frame, Rule.any)

    def _on_take_lease(self, req: Request[TakeLease]) -> LeaseState:
        self.lease.take(req.session, force=req.msg.force)
        return LeaseState(held=True, holder=req.session.client, generation=self.lease.generation)

    def _on_release_lease(self, req: Request[ReleaseLease]) -> LeaseState:
        self.lease.release(req.session)
        holder = self.lease.holder
        return LeaseState(
            held=False,
            holder=holder.client if holder else None,
            generation=self.lease.generation,
        )

    def _on_get_frame(self, req: Request[GetFrame]) -> FrameReply:
        return FrameReply(
            reply_to=req.msg.id, transform=self.frame_sample(req.msg.target, req.msg.source)
        )

    def _lease_notify(
        self, old: ClientSession | None, new: ClientSession | None, reason: str
    ) -> None:
        """Tell the old holder it lost the lease, and every other operator who holds it now."""
        state = LeaseState(
            held=False, holder=new.client if new else None, generation=self.lease.generation
        )
        for s in list(self.sessions.values()):
            if s is new or s.role.value != "operator":
                continue
            s.send(state)

    # -- data ----------------------------------------------------------------------------------
    def publish(self, topic: str, data: dict[str, Any] | TopicSample) -> None:
        """What adapters and services call. A dict is validated against the topic's model; a
        model instance (already valid) only gets its ``seq``; either way it is encoded once per
        encoding, whatever the number of subscribers."""
        spec = TOPICS.get(topic)
        if spec is None:
            self._ratelog.warning(f"topic:{topic}", "publish to unknown topic", topic=topic)
            return
        if isinstance(data, TopicSample):
            if not isinstance(data, spec.model):
                raise TypeError(f"{type(data).__name__} is not a {topic!r} sample")
            self._fan_out(data.model_copy(update={"seq": self.hub.next_seq(topic)}))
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
        self._fan_out(msg)

    def _fan_out(self, msg: TopicSample) -> None:
        self.hub.publish(msg)
        rec = self.recorder
        if rec is not None:
            topic = str(getattr(msg, "type", ""))
            key = self._topic_channels.get(topic)
            if key is None:
                schema = TOPICS[topic].model.model_json_schema()
                spec = json_schema_spec(f"/topic/{topic}", TOPICS[topic].model.__name__, schema)
                key = self._topic_channels[topic] = rec.channel(spec)
            rec.record(key, codec.encode(msg, Encoding.json))

    def _start_recording(self) -> None:
        """Record every session (``[recording]``); a directory it cannot use is reported in
        ``status`` and the daemon runs without recording."""
        rc = self.config.recording
        if not rc.enabled:
            return
        directory = Path(self.config.data_dir) / "recordings"
        rec = Recorder(
            directory,
            max_file_bytes=int(rc.max_file_mb * 1024 * 1024),
            max_file_age_s=rc.max_file_age_s,
            keep_bytes=int(rc.keep_mb * 1024 * 1024),
            flush_s=rc.flush_s,
            queue_limit=rc.queue_limit,
        )
        try:
            rec.start()
        except OSError as e:
            self.recording_fault = f"cannot record in {directory}: {e}"
            log.error("recording off", **kv(reason=self.recording_fault))
            return
        self.recorder = rec

    async def _static_edges_loop(self) -> None:
        """Record the frame graph's static edges (calibrations, registrations: what a replay
        needs to configure and the store does not travel with a recording) on
        ``/frames/static``: when they change, and every ``STATIC_EDGES_EVERY_S`` so that every
        file of a rotation has them."""
        rec = self.recorder
        assert rec is not None
        key = rec.channel(ChannelSpec("/frames/static", "json"))
        last: list[dict[str, Any]] | None = None
        since = 0.0
        while True:
            edges = [
                {
                    "parent": e.parent,
                    "child": e.child,
                    "T": [float(v) for v in e.T.reshape(-1)],
                    "source": e.source,
                }
                for e in self.frames.edges()
                if e.static
            ]
            since += STATIC_EDGES_CHECK_S
            if edges != last or since >= STATIC_EDGES_EVERY_S:
                rec.record(key, json.dumps({"edges": edges}).encode())
                last, since = edges, 0.0
            await asyncio.sleep(STATIC_EDGES_CHECK_S)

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

    # -- periodic ------------------------------------------------------------------------------
    @staticmethod
    def _health(part: DeviceService | Service | None, fault: str) -> DeviceStatus:
        """A device's or service's status; ``unavailable`` with ``fault`` when it did not start."""
        if part is None:
            return DeviceStatus(state="unavailable", ok=False, detail=fault)
        try:
            return part.status()
        except Exception as e:
            return DeviceStatus(state="fault", ok=False, detail=f"status() failed: {e}")

    def device_health(self) -> list[DeviceHealth]:
        out: list[DeviceHealth] = []
        for name in DEVICE_NAMES:
            mode = getattr(self.config.devices, name).mode
            if mode == "off":
                continue
            st = self._health(self.devices.get(name), self.device_faults.get(name, ""))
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

    def service_health(self) -> list[ServiceHealth]:
        """The services, then the host's own parts: the worker pool and the store."""
        out: list[ServiceHealth] = []
        for name in [s.name for s in self._service_list]:
            st = self._health(self.services.get(name), self.service_faults.get(name, ""))
            out.append(
                ServiceHealth(
                    name=name,
                    state=st.state,
                    ok=st.ok,
                    rate_hz=st.rate_hz,
                    detail=st.detail,
                    counters=st.counters,
                )
            )
        pool = self.pool.status()
        starting = pool["starting"] and pool["alive"] < pool["size"]
        out.append(
            ServiceHealth(
                name="workers",
                state=("starting" if starting else "running")
                if self.pool.started
                else "not started",
                ok=pool["alive"] + pool["starting"] == pool["size"] or not self.pool.started,
                detail=f"{pool['alive']}/{pool['size']} processes"
                + (f" ({pool['starting']} starting)" if pool["starting"] else "")
                + f", {pool['busy']} busy, {pool['queued']} queued",
                counters={k: int(v) for k, v in pool.items() if isinstance(v, int)},
            )
        )
        if self.store is not None:
            db = self.store.status()
            out.append(
                ServiceHealth(
                    name="store",
                    state="open" if db["open"] else "closed",
                    ok=bool(db["open"]),
                    detail=f"{db['path']} (schema v{db['schema_version']})",
                    counters={"writes": int(db["writes"])},
                )
            )
        out.append(self._recording_health())
        return out

    def _recording_health(self) -> ServiceHealth:
        rec = self.recorder
        if rec is None:
            off = self.recording_fault or "off ([recording] enabled = false)"
            return ServiceHealth(
                name="recording", state="off", ok=not self.recording_fault, detail=off
            )
        st = rec.stats
        return ServiceHealth(
            name="recording",
            state="recording" if st.errors == 0 else "failing",
            ok=st.errors == 0,
            detail=st.current or str(rec.directory),
            counters={
                "recorded": st.recorded,
                "dropped": st.dropped,
                "files": st.files,
                "errors": st.errors,
            },
        )

    def clock_anchor(self) -> dict[str, float]:
        """The daemon's clock and Unix time at one instant (``welcome`` and ``status``)."""
        now = self.clock()
        return {"server_time": now, "unix_time": self.clock.unix_time_at(now)}

    async def start_pool(self) -> WorkerPool:
        """Start the worker processes once (services that run heavy jobs call this)."""
        async with self._pool_lock:
            if not self.pool.started:
                await self.pool.start()
        return self.pool

    def status_message(self) -> StatusMessage:
        return StatusMessage(
            seq=self.hub.next_seq("status"),
            stamp=self.clock(),
            server_version=self.server_version,
            protocol_version=VERSION,
            uptime_s=self.clock() - self._started,
            simulated=self.simulated,
            devices=self.device_health(),
            services=self.service_health(),
            lease_generation=self.lease.generation,
            **self.clock_anchor(),
            clients=[
                ClientInfo(
                    session_id=s.session_id,
                    client=s.client,
                    role=s.role.value,
                    lease=s.has_lease,
                    address=s.address,
                    topics=sorted(s.subs),
                    **s.clock_info(),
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
