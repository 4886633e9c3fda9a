"""The contract between the daemon and each pipeline service (``server/services/NAME.py``).

A service is the thin asyncio shell around one pure pipeline (navigation, calibration, planning,
execution, ...). It registers its requests and topics, subscribes to typed device events, runs
heavy work in the worker pool and persists through the store. Services start after the devices and
stop before them. Like device adapters, a service never raises out of ``start``/``stop`` for an
expected fault: it reports it in ``status()``.

Each service has a config section ``[services.NAME]`` validated by its ``Config`` model (unknown
keys refused); ``enabled = false`` leaves it out.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import logging
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Generic, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field

from server.devices.base import DeviceStatus, Publish
from server.events import EventBus
from server.routing import Handler, Router, Rule

if TYPE_CHECKING:
    from server.devices.base import DeviceService
    from server.frames import FrameGraph
    from server.lease import LeaseManager
    from server.simworld import SimWorld
    from server.store import Store
    from server.workers import WorkerPool


class ServiceConfig(BaseModel):
    """Base of every ``[services.NAME]`` section."""

    model_config = ConfigDict(extra="forbid", strict=True)
    enabled: bool = Field(default=True, description="false: the service is not started")


ServiceStatus = DeviceStatus
"""A service's health on the ``status`` topic: the same shape as a device's."""


@dataclass
class ServiceContext:
    """What the daemon lends a service."""

    name: str
    config: ServiceConfig
    frames: FrameGraph
    publish: Publish
    events: EventBus
    router: Router
    lease: LeaseManager
    clock: Callable[[], float]
    log: logging.Logger
    devices: Mapping[str, DeviceService]  # only those the service declared in ``requires``
    store: Store
    pool: WorkerPool  # CPU-heavy jobs; ``await start_pool()`` once before the first job
    world: SimWorld | None  # the simulated world, or None with real devices
    data_dir: str
    start_pool: Callable[[], Awaitable[WorkerPool]] | None = None
    services: Mapping[str, Service] | None = None  # the services started before this one

    def service(self, name: str) -> Service | None:
        """A service started before this one (``SERVICES`` order), or None if it is off."""
        return None if self.services is None else self.services.get(name)

    def register(
        self, model: type[BaseModel], handler: Handler, rule: Rule, *, since_minor: int = 0
    ) -> None:
        """Serve request ``model`` with ``handler``, for clients that meet ``rule`` and speak
        protocol 1.``since_minor`` or later (its family's minor; older sessions: ``unknown_type``,
        as if the request did not exist for them)."""
        self.router.register(model, handler, rule, owner=self.name, since_minor=since_minor)


class Service(abc.ABC):
    """One pipeline in the daemon. ``name`` is the key under ``[services]`` in the config."""

    name: ClassVar[str] = "service"
    Config: ClassVar[type[ServiceConfig]] = ServiceConfig
    requires: ClassVar[tuple[str, ...]] = ()
    """Device names whose handles the service needs (``ctx.devices``); missing ones are absent."""

    @abc.abstractmethod
    async def start(self, ctx: ServiceContext) -> None:
        """Register requests and event handlers, start tasks. Return once it serves."""

    async def stop(self) -> None:  # noqa: B027 - most services have nothing to stop
        """Stop tasks and flush state. Idempotent. Requests are unregistered by the daemon."""

    @abc.abstractmethod
    def status(self) -> ServiceStatus:
        """Current health. Cheap: called about once a second."""


T = TypeVar("T")


AnatomyChoice = Literal["auto", "head", "femur", "none"]
"""The anatomy a viewer bridge sends: ``auto`` is the navigation service's (a user's mesh
included; the head without navigation), else a built-in mesh, or none."""


def anatomy_for(ctx: ServiceContext, choice: AnatomyChoice) -> Any:
    """What ``choice`` means now: a built-in mesh's name, navigation's loaded ``Mesh``, or None
    (``none``, or navigation still loading its anatomy: ask again later)."""
    if choice != "auto":
        return None if choice == "none" else choice
    nav: Any = ctx.service("navigation")
    if nav is None:
        return "head"
    return getattr(nav, "anatomy", None)


def instrument_for(ctx: ServiceContext) -> Any:
    """The procedure's instrument (navigation's ``Figure8Coil`` or ``DrillInjector``, with its
    ``T_flange_tcp``), or None without the navigation service."""
    nav: Any = ctx.service("navigation")
    return None if nav is None else getattr(nav, "instrument", None)


class PoolOnce(Generic[T]):
    """A value computed in the worker pool on first demand (e.g. a mesh packed for a viewer)
    and shared by every awaiter, again only when its ``key`` changes; ``None`` when the job
    failed (logged, as ``what``). ``cancel`` at the service's stop."""

    def __init__(self, what: str, timeout: float = 60.0) -> None:
        self.what = what
        self.timeout = timeout
        self._key: object = None
        self._task: asyncio.Task[T | None] | None = None

    async def get(
        self, ctx: ServiceContext, key: object, fn: Callable[..., T], *args: Any
    ) -> T | None:
        if self._task is None or key != self._key:
            self._key = key
            self._task = asyncio.create_task(self._run(ctx, fn, args), name=self.what)
        return await asyncio.shield(self._task)

    async def _run(
        self, ctx: ServiceContext, fn: Callable[..., T], args: tuple[Any, ...]
    ) -> T | None:
        try:
            pool = await ctx.start_pool() if ctx.start_pool is not None else ctx.pool
            return await pool.run(fn, *args, timeout=self.timeout)
        except Exception:
            ctx.log.exception("could not prepare %s; sending none", self.what)
            return None

    async def cancel(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
