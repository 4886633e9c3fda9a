"""The headset's stream: ``hmd_pose`` from the lease holder -> ``W <- H`` and the ``hmd`` topic.

The head pose is in the virtual world frame ``W`` (right-handed; the Unity client converts).
``W <- H`` is stamped with the headset's own stamp mapped onto the daemon's clock (the session's
clock estimate from ``time_probe`` round trips; the arrival time until it has one, and never later
than arrival), and expires ``stale_after_s`` after the last sample: when the headset stops
streaming (or disconnects) the overlay chain is reported expired, never available with a growing
age.

Other services hear every accepted sample through :meth:`HmdService.add_listener` (the avatar
service does): a plain callback on the event loop with the sample and its daemon-time stamp.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from pydantic import Field

from protocol.errors import ErrorCode, ProtocolError
from protocol.messages import HmdPose
from protocol.topics import HmdMessage
from server.routing import Request, Rule
from server.services.base import Service, ServiceConfig, ServiceContext, ServiceStatus
from server.wire import matrix_of


class HmdConfig(ServiceConfig):
    stale_after_s: float = Field(
        default=0.5, gt=0.0, le=10.0, description="W <- H expires this long after the last sample"
    )


@dataclass(frozen=True)
class HmdSample:
    """One accepted ``hmd_pose`` of the lease holder, for listeners."""

    msg: HmdPose  # head and hands in W, as received
    stamp: float  # the headset's stamp on the daemon's clock (never later than ``received``)
    received: float  # arrival on the daemon's clock
    client: str  # the headset's client name


HmdListener = Callable[[HmdSample], None]


class HmdService(Service):
    name = "hmd"
    Config = HmdConfig

    def __init__(self, config: HmdConfig | None = None) -> None:
        self.config = config or HmdConfig()
        self._ctx: ServiceContext | None = None
        self.received = 0
        self.mapped = 0  # samples stamped by the client's clock (mapped), not by arrival
        self._last: float | None = None
        self.latest: HmdPose | None = None  # the last sample (head and hands in W), at ``_last``
        self._listeners: list[HmdListener] = []
        self.listener_errors = 0

    async def start(self, ctx: ServiceContext) -> None:
        self._ctx = ctx
        ctx.register(HmdPose, self.on_hmd_pose, Rule.lease_holder)

    def on_hmd_pose(self, req: Request[HmdPose]) -> None:
        ctx = self._ctx
        assert ctx is not None
        msg = req.msg
        if msg.head.frame != "W":
            raise ProtocolError(
                ErrorCode.invalid_pose, f"head pose must be in frame 'W', not {msg.head.frame!r}"
            )
        # the fan-out first: the subscribers' latency is the one that matters here
        ctx.publish(
            "hmd",
            HmdMessage(
                stamp=msg.stamp,
                client=req.session.client,
                head=msg.head,
                left=msg.left,
                right=msg.right,
            ),
        )
        T_W_H = matrix_of(msg.head)
        now = req.stamp
        mapped = req.session.daemon_time(msg.stamp)
        stamp = now if mapped is None else min(now, mapped)
        if mapped is not None:
            self.mapped += 1
        ctx.frames.set(
            "W",
            "H",
            T_W_H,
            stamp=stamp,
            source=f"hmd:{req.session.client}",
            ttl=self.config.stale_after_s,
        )
        if ctx.world is not None:
            ctx.world.set_head_pose(T_W_H, now)
        self.received += 1
        self._last = now
        self.latest = msg
        if self._listeners:
            sample = HmdSample(msg, stamp, now, req.session.client)
            for fn in list(self._listeners):
                try:
                    fn(sample)
                except Exception:  # one listener's bug never refuses the headset's sample
                    self.listener_errors += 1
                    ctx.log.exception("hmd: a sample listener failed")

    def add_listener(self, fn: HmdListener) -> Callable[[], None]:
        """Call ``fn`` with every accepted sample (on the event loop: it must be quick); returns
        the function that removes it."""
        self._listeners.append(fn)

        def remove() -> None:
            if fn in self._listeners:
                self._listeners.remove(fn)

        return remove

    def latest_fresh(self) -> HmdPose | None:
        """The last sample, unless it is older than ``stale_after_s`` (or there is none)."""
        ctx = self._ctx
        last = self._last
        if ctx is None or last is None or ctx.clock() - last > self.config.stale_after_s:
            return None
        return self.latest

    def status(self) -> ServiceStatus:
        ctx = self._ctx
        if ctx is None or self._last is None:
            return ServiceStatus("waiting", True, detail="no headset pose received yet")
        age = ctx.clock() - self._last
        if age > self.config.stale_after_s:
            return ServiceStatus(
                "stale",
                True,
                detail=f"last headset pose {age:.1f} s ago",
                counters=self._counters(),
            )
        return ServiceStatus("receiving", True, counters=self._counters())

    def _counters(self) -> dict[str, int]:
        return {
            "received": self.received,
            "stamped_by_client_clock": self.mapped,
            "listener_errors": self.listener_errors,
        }
