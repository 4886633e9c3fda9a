"""The operator's avatar: every headset sample of the lease holder -> collision shapes.

The shell around the pure ``server.avatar`` core (docs/avatar.md). On every ``hmd_pose`` the
``hmd`` service accepts (its listener hook), the avatar is computed in ``W`` with the previous
one's chest-yaw filter, re-expressed in ``robot_base`` when the frame graph links the two, kept as
:attr:`AvatarService.state`, handed to listeners (the execution service's operator watch) and
published on the ``avatar`` topic (protocol 1.10) at most ``publish_hz`` times a second.

The computation (about 0.5-1.3 ms per sample on the development machine, see
bench/avatar_bench.py) runs in one dedicated thread, never on the event loop, latest-only: while a
sample is being computed, newer ones replace each other and only the newest is computed next.
The worker pool is not used: a planning job there can hold a worker for seconds.

Staleness: when the newest sample is older than ``stale_after_s`` (or there never was one), the
avatar is replaced by the core's conservative volume around the last head position (one vertical
capsule) and published with ``stale`` and the reason. The execution service's supervisor then
stops a plan that watches the avatar (``avatar_lost``: its budget is this ``stale_after_s``).

The avatar is a planning and display aid, not safety-rated sensing (docs/safety.md).
"""

from __future__ import annotations

import asyncio
import binascii
import contextlib
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import Field

from protocol.common import HAND_JOINTS
from protocol.topics import AvatarMessage, AvatarShape, AvatarSkeleton
from server.avatar import (
    Avatar,
    AvatarError,
    BodyDimensions,
    Shape,
    avatar_from_hmd,
    conservative_volume,
    hand_rows,
    transform,
    transform_shape,
)
from server.frames import FrameError
from server.services.base import Service, ServiceConfig, ServiceContext, ServiceStatus
from server.threads import lower_this_thread
from server.wire import matrix_of

if TYPE_CHECKING:
    from server.services.hmd import HmdSample

AVATAR_MINOR = 10  # the protocol family of the avatar topic
PLAN_AROUND_LOST_S = 2.0
"""How long planning keeps planning around the conservative volume of a lost headset; after
that the operator is taken to have left the scene (as before the first sample). Execution is not
affected: a plan that watches the avatar needs a fresh one."""


class AvatarConfig(ServiceConfig):
    """``[services.avatar]``. Metres, seconds."""

    height_m: float = Field(
        default=1.75, ge=1.2, le=2.2, description="the operator's standing height"
    )
    margin_m: float = Field(
        default=0.05,
        ge=0.0,
        le=0.5,
        description="added to every radius: HMD calibration error and sensing tolerance",
    )
    stale_after_s: float = Field(
        default=0.2,
        gt=0.0,
        le=5.0,
        description="a sample older than this is replaced by the conservative volume",
    )
    # S_p of ISO/TS 15066 for a hand reaching in at 0.8 m/s (docs/avatar.md): 0.34 m
    separation_m: float = Field(
        default=0.35,
        ge=0.0,
        le=2.0,
        description="robot links closer than this to the avatar stop a watching plan",
    )
    publish_hz: float = Field(
        default=30.0, gt=0.0, le=120.0, description="the avatar topic's rate limit"
    )


@dataclass(frozen=True)
class AvatarState:
    """The operator's body as the daemon knows it now."""

    stamp: float | None  # the headset sample's daemon-time stamp; None: none received yet
    client: str
    stale: bool
    reason: str  # why stale, as a sentence ("" when fresh)
    shapes: tuple[Shape, ...]  # in W: the avatar's, or the conservative volume (or none)
    shapes_base: tuple[Shape, ...] | None  # the same in robot_base, None without the chain
    avatar: Avatar | None  # the avatar in W (None when stale)
    seq: int  # one per state change

    def age(self, now: float) -> float:
        return math.inf if self.stamp is None else max(0.0, now - self.stamp)


AvatarListener = Callable[[AvatarState], None]


@dataclass
class _Counters:
    samples: int = 0  # headset samples heard
    computed: int = 0
    replaced: int = 0  # superseded before they were computed (latest-only)
    rejected: int = 0  # refused by the core (its typed errors)
    stale: int = 0  # transitions to the conservative volume
    published: int = 0
    listener_errors: int = 0


def _hand(hand: Any, side: str) -> Any:
    """The hand for the core: the packed block decoded and validated at once, or the mapping."""
    if hand is None:
        return None
    if hand.packed is not None:
        raw = binascii.a2b_base64(hand.packed)
        rows = np.frombuffer(raw, dtype="<f4").reshape(len(HAND_JOINTS), 8)
        return hand_rows(rows, side)
    return hand.rows()


@dataclass(frozen=True)
class _Job:
    sample: HmdSample
    previous: Avatar | None
    dt: float
    T_base_W: np.ndarray | None


@dataclass(frozen=True)
class _Done:
    job: _Job
    avatar: Avatar
    base: Avatar | None
    cpu_s: float


def compute(job: _Job, dims: BodyDimensions) -> _Done:
    """One sample -> the avatar in W (and robot_base). Runs in the avatar thread."""
    t0 = time.thread_time()
    msg = job.sample.msg
    av = avatar_from_hmd(
        matrix_of(msg.head),
        _hand(msg.left, "left"),
        _hand(msg.right, "right"),
        dims,
        job.previous,
        job.dt,
    )
    base = None if job.T_base_W is None else transform(av, job.T_base_W, "robot_base")
    return _Done(job, av, base, time.thread_time() - t0)


class AvatarService(Service):
    name = "avatar"
    Config = AvatarConfig

    def __init__(self, config: AvatarConfig | None = None) -> None:
        self.config = config or AvatarConfig()
        self.dims = BodyDimensions.for_height(self.config.height_m, self.config.margin_m)
        self._ctx: ServiceContext | None = None
        self._thread: ThreadPoolExecutor | None = None
        self._busy = False
        self._pending: HmdSample | None = None
        self._previous: Avatar | None = None
        self._previous_stamp: float | None = None
        self._head_W: np.ndarray | None = None  # the last head pose, for the conservative volume
        self._client = ""
        self._listeners: list[AvatarListener] = []
        self._unsubscribe: Callable[[], None] | None = None
        self._task: asyncio.Task[None] | None = None
        self._last_publish = -math.inf
        self._seq = 0
        self.counters = _Counters()
        self.cpu_us: list[float] = []  # the last 256 per-sample CPU times (for status, bench)
        self.state = AvatarState(
            None, "", True, "no headset sample received yet", (), None, None, 0
        )

    def __repr__(self) -> str:
        s = self.state
        what = "STALE" if s.stale else "FRESH"
        return f"<AvatarService {what} computed={self.counters.computed} seq={s.seq}>"

    # -- life cycle ----------------------------------------------------------------------------
    async def start(self, ctx: ServiceContext) -> None:
        self._ctx = ctx
        hmd = ctx.service("hmd")
        add = getattr(hmd, "add_listener", None)
        if not callable(add):
            ctx.log.warning("avatar: the hmd service is off: no operator avatar")
            return
        # below the loop's priority: a sample's computation never delays the loop's next one
        self._thread = ThreadPoolExecutor(
            1, thread_name_prefix="avatar", initializer=lower_this_thread
        )
        self._unsubscribe = add(self._on_sample)
        self._task = asyncio.create_task(self._watch_staleness(), name="avatar-staleness")

    async def stop(self) -> None:
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self._thread is not None:
            self._thread.shutdown(wait=False, cancel_futures=True)
            self._thread = None

    def status(self) -> ServiceStatus:
        c = self.counters
        counters = {
            "samples": c.samples,
            "computed": c.computed,
            "replaced": c.replaced,
            "rejected": c.rejected,
            "stale": c.stale,
            "published": c.published,
            "listener_errors": c.listener_errors,
        }
        if self._thread is None:
            return ServiceStatus("unavailable", False, detail="the hmd service is off")
        if self.state.stale:
            return ServiceStatus("stale", True, detail=self.state.reason, counters=counters)
        cost = f"median {np.median(self.cpu_us):.0f} us per sample" if self.cpu_us else ""
        return ServiceStatus("tracking", True, detail=cost, counters=counters)

    # -- the API of other services -------------------------------------------------------------
    def add_listener(self, fn: AvatarListener) -> Callable[[], None]:
        """Call ``fn`` with every new state (a computed avatar, or the turn to stale); on the
        event loop, so it must be quick. Returns the function that removes it."""
        self._listeners.append(fn)

        def remove() -> None:
            if fn in self._listeners:
                self._listeners.remove(fn)

        return remove

    def planning_shapes(self) -> tuple[Shape, ...]:
        """The shapes in robot_base for the planning scene: the avatar's, or the conservative
        volume for ``PLAN_AROUND_LOST_S`` after the headset went silent; else none."""
        s = self.fresh_state()
        if s.shapes_base is None:
            return ()
        if s.stale and (
            self._ctx is None
            or s.age(self._ctx.clock()) > self.config.stale_after_s + PLAN_AROUND_LOST_S
        ):
            return ()
        return s.shapes_base

    def fresh_state(self) -> AvatarState:
        """:attr:`state`, turned stale first if its sample has aged past the budget."""
        self._check_stale()
        return self.state

    # -- samples -------------------------------------------------------------------------------
    def _on_sample(self, sample: HmdSample) -> None:
        self.counters.samples += 1
        if self._pending is not None:
            self.counters.replaced += 1
        self._pending = sample
        if not self._busy:
            self._submit()

    def _submit(self) -> None:
        ctx, sample = self._ctx, self._pending
        if ctx is None or sample is None or self._thread is None:
            return
        self._pending = None
        prev, dt = self._previous, 0.0
        if prev is not None and self._previous_stamp is not None:
            dt = sample.stamp - self._previous_stamp
            if dt < 0.0 or dt > self.config.stale_after_s:
                prev, dt = None, 0.0  # out of order, or after a gap: the filter starts again
        try:
            T_base_W: np.ndarray | None = np.asarray(ctx.frames.get("robot_base", "W").T)
        except FrameError:
            T_base_W = None
        job = _Job(sample, prev, dt, T_base_W)
        self._busy = True
        fut = asyncio.get_running_loop().run_in_executor(self._thread, compute, job, self.dims)
        fut.add_done_callback(self._on_done)

    def _on_done(self, fut: asyncio.Future[_Done]) -> None:
        self._busy = False
        ctx = self._ctx
        if ctx is None or fut.cancelled():
            return
        try:
            done = fut.result()
        except AvatarError as e:
            self.counters.rejected += 1
            if self.counters.rejected <= 10 or self.counters.rejected % 100 == 0:
                ctx.log.warning("avatar: sample refused (%d so far): %s", self.counters.rejected, e)
        except Exception:
            self.counters.rejected += 1
            ctx.log.exception("avatar: computing the avatar failed")
        else:
            self._accept(done)
        if self._pending is not None:
            self._submit()

    def _accept(self, done: _Done) -> None:
        sample = done.job.sample
        self.counters.computed += 1
        self.cpu_us.append(done.cpu_s * 1e6)
        del self.cpu_us[:-256]
        self._previous, self._previous_stamp = done.avatar, sample.stamp
        self._head_W = matrix_of(sample.msg.head)
        self._client = sample.client
        base = None if done.base is None else done.base.shapes
        self._set(
            AvatarState(
                sample.stamp, sample.client, False, "", done.avatar.shapes, base, done.avatar, 0
            )
        )

    # -- staleness -----------------------------------------------------------------------------
    async def _watch_staleness(self) -> None:
        period = min(0.05, self.config.stale_after_s / 4.0)
        while True:
            await asyncio.sleep(period)
            self._check_stale()
            if self.state.stale and self._ctx is not None:
                self._publish(self._ctx.clock(), force=False)

    def _check_stale(self) -> None:
        ctx, s = self._ctx, self.state
        if ctx is None or s.stale or s.stamp is None:
            return
        age = ctx.clock() - s.stamp
        if age <= self.config.stale_after_s:
            return
        self.counters.stale += 1
        reason = (
            f"the newest headset sample is {age:.2f} s old (budget "
            f"{self.config.stale_after_s:.2f} s): the operator is a conservative volume"
        )
        ctx.log.warning("avatar: %s", reason)
        shapes: tuple[Shape, ...] = ()
        base: tuple[Shape, ...] | None = None
        if self._head_W is not None:
            vol = conservative_volume(self._head_W, self.dims)
            shapes = (vol,)
            try:
                T = np.asarray(ctx.frames.get("robot_base", "W").T)
            except FrameError:
                base = None
            else:
                base = (transform_shape(vol, T),)
        self._previous = None  # the chest filter starts again with the next sample
        self._set(AvatarState(s.stamp, s.client, True, reason, shapes, base, None, 0))

    # -- output --------------------------------------------------------------------------------
    def _set(self, state: AvatarState) -> None:
        ctx = self._ctx
        assert ctx is not None
        self._seq += 1
        was_stale = self.state.stale
        self.state = AvatarState(
            state.stamp,
            state.client,
            state.stale,
            state.reason,
            state.shapes,
            state.shapes_base,
            state.avatar,
            self._seq,
        )
        for fn in list(self._listeners):
            try:
                fn(self.state)
            except Exception:
                self.counters.listener_errors += 1
                ctx.log.exception("avatar: a listener failed")
        self._publish(ctx.clock(), force=state.stale != was_stale)

    def _publish(self, now: float, *, force: bool) -> None:
        ctx = self._ctx
        assert ctx is not None
        limit = 1.0 if self.state.stale else 1.0 / self.config.publish_hz
        if not force and now - self._last_publish < limit:
            return
        self._last_publish = now
        self.counters.published += 1
        ctx.publish("avatar", self.message(now))

    def message(self, now: float) -> AvatarMessage:
        """The ``avatar`` topic's sample for the current state."""
        s = self.state
        base = s.shapes_base
        shapes = [
            _wire_shape(sh, None if base is None else base[i]) for i, sh in enumerate(s.shapes)
        ]
        skeleton = None
        if s.avatar is not None:
            pts = s.avatar.skeleton.points()
            skeleton = AvatarSkeleton(**{k: _v3(p) for k, p in pts.items()})
        return AvatarMessage(
            stamp=0.0 if s.stamp is None else max(0.0, s.stamp),
            client=s.client,
            stale=s.stale,
            reason=s.reason,
            age_s=0.0 if s.stamp is None else s.age(now),
            shapes=shapes,
            skeleton=skeleton,
            chest_yaw_source="" if s.avatar is None else s.avatar.chest_yaw_source,
            base_frame=base is not None and bool(shapes),
            height_m=self.dims.height,
            margin_m=self.dims.margin,
        )


def _v3(p: Any) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))


def _points(sh: Shape) -> list[tuple[float, float, float]]:
    return [_v3(sh.a)] if sh.kind == "sphere" else [_v3(sh.a), _v3(sh.b)]


def _wire_shape(sh: Shape, base: Shape | None) -> AvatarShape:
    return AvatarShape(
        name=sh.name,
        kind=sh.kind,
        source=sh.source,
        radius=float(sh.radius),
        points=_points(sh),
        points_base=None if base is None else _points(base),
    )
