"""Topic fan-out and per-client outgoing queues (QoS).

``latest`` topics keep one slot per client (the newest sample replaces an unsent one), so a slow
client gets the newest pose and never a backlog. ``reliable`` messages (replies, alerts, events)
queue up to a bound; a client that stays over the bound for ``slow_timeout`` seconds is
disconnected by its session. Every sample is encoded once per encoding, not once per client.

The ``bulk`` lane (mesh chunks) is the lowest priority: a bulk frame leaves only when no latest
or reliable frame is waiting and the bytes in flight (the transport's buffer, plus the kernel's
unsent send queue when the session can read it) are below ``BULK_IN_FLIGHT_BYTES`` and the
high-water mark, one frame per write. So a pose sample waits behind at most that much bulk data
plus one frame, however slow the link (a WLAN link's queue builds in the kernel's send buffer).
Its producer keeps the lane short (``bulk_len``, ``wait_bulk_room``): bulk frames are never
dropped.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from protocol.codec import encode
from protocol.framing import frame
from protocol.messages import Encoding
from protocol.topics import TOPICS, Topic, TopicSample

BULK_POLL_S = 0.001
"""With bulk frames waiting and too many bytes in flight, look again this often."""
BULK_IN_FLIGHT_BYTES = 16384
"""Bulk frames wait while this much is buffered for the client (user space + kernel)."""


class Outbox:
    """One client's outgoing frames. Synchronous puts; the session's writer awaits ``get``.

    With a ``transport``, a frame goes straight to it when nothing is queued and the transport's
    buffer is below ``high_water`` (the common case: no task switch per sample); otherwise it
    waits in the queues, where latest-only samples replace each other.
    """

    def __init__(
        self,
        limit: int,
        clock: Callable[[], float] = time.monotonic,
        transport: asyncio.WriteTransport | None = None,
        high_water: int = 0,
        unsent: Callable[[], int] | None = None,
    ) -> None:
        """``unsent``: bytes the kernel still holds for the client (Linux ``SIOCOUTQ``)."""
        self.limit = limit
        self._unsent = unsent
        self._transport = transport
        self._high_water = high_water
        self.hard_limit = 4 * limit
        self._clock = clock
        self._latest: dict[str, bytes] = {}
        self._reliable: deque[bytes] = deque()
        self._bulk: deque[bytes] = deque()
        self._bulk_room = asyncio.Event()
        self._bulk_room.set()
        self.bulk_sent = 0  # bulk frames handed to the transport
        self._event = asyncio.Event()
        self.over_since: float | None = None
        self.overwritten = 0  # latest samples replaced before they were sent
        self.closed = False
        self.bytes_written = 0  # handed to the transport, in total
        self._flushed_mark = 0  # bytes known to have left the transport's buffer
        self._stuck_since: float | None = None

    def write(self, data: bytes) -> None:
        """Hand bytes to the transport (every write to this client goes through here)."""
        assert self._transport is not None
        self.bytes_written += len(data)
        self._transport.write(data)

    def stuck_for(self) -> float:
        """Seconds the transport has held unsent bytes without sending any of them.

        Evaluated on each call (the daemon's tick): a client that reads, however slowly, makes
        progress and is not stuck, whatever it subscribed to.
        """
        t = self._transport
        if t is None:
            return 0.0
        buffered = t.get_write_buffer_size()
        flushed = self.bytes_written - buffered
        now = self._clock()
        if buffered == 0 or flushed > self._flushed_mark:
            self._flushed_mark = flushed
            self._stuck_since = None if buffered == 0 else now
            return 0.0
        if self._stuck_since is None:
            self._stuck_since = now
        return now - self._stuck_since

    def _write_through(self, data: bytes) -> bool:
        t = self._transport
        if (
            t is None
            or self._latest
            or self._reliable
            or t.is_closing()
            or t.get_write_buffer_size() >= self._high_water
        ):
            return False
        self.write(data)
        return True

    def put_latest(self, key: str, data: bytes) -> None:
        if self.closed or self._write_through(data):
            return
        if key in self._latest:
            self.overwritten += 1
        self._latest[key] = data
        self._event.set()

    def put_reliable(self, data: bytes) -> bool:
        """Queue a frame; False if the hard limit is exceeded (the session must close)."""
        if self.closed or self._write_through(data):
            return True
        self._reliable.append(data)
        if len(self._reliable) > self.limit and self.over_since is None:
            self.over_since = self._clock()
        self._event.set()
        return len(self._reliable) <= self.hard_limit

    def put_bulk(self, data: bytes) -> None:
        """Queue a bulk frame: it goes when nothing else waits and the transport has room."""
        if self.closed:
            return
        self._bulk.append(data)
        self._bulk_room.clear()
        self._event.set()

    @property
    def bulk_len(self) -> int:
        return len(self._bulk)

    async def wait_bulk_room(self, below: int) -> None:
        """Return once fewer than ``below`` bulk frames wait (or the outbox is closed)."""
        while not self.closed and len(self._bulk) >= below:
            self._bulk_room.clear()
            await self._bulk_room.wait()

    def in_flight(self) -> int:
        """Bytes handed over for this client and not yet sent (transport buffer + kernel)."""
        t = self._transport
        if t is None:
            return 0
        return t.get_write_buffer_size() + (self._unsent() if self._unsent is not None else 0)

    def _transport_has_room(self) -> bool:
        t = self._transport
        if t is None:
            return True
        return self.in_flight() < min(
            BULK_IN_FLIGHT_BYTES, self._high_water or BULK_IN_FLIGHT_BYTES
        )

    def _pop_bulk(self) -> list[bytes]:
        data = self._bulk.popleft()
        self.bulk_sent += 1
        self._bulk_room.set()
        return [data]

    def over_for(self) -> float:
        """Seconds the reliable queue has been above its bound (0 if not)."""
        return 0.0 if self.over_since is None else self._clock() - self.over_since

    @property
    def reliable_len(self) -> int:
        return len(self._reliable)

    def pop_batch(self, budget: int = 65536) -> list[bytes]:
        """Everything latest, then reliable frames up to ``budget`` bytes (at least one)."""
        out = list(self._latest.values())
        self._latest.clear()
        size = 0
        while self._reliable and (size < budget or not out):
            d = self._reliable.popleft()
            out.append(d)
            size += len(d)
        if len(self._reliable) <= self.limit:
            self.over_since = None
        if not self._reliable and not self._latest:
            self._event.clear()
        return out

    async def get(self, budget: int = 65536) -> list[bytes]:
        """The next frames to write: latest and reliable first; else one bulk frame, once the
        transport's buffer is below its high-water mark."""
        while True:
            if self.closed:
                return []
            if self._latest or self._reliable:
                return self.pop_batch(budget)
            if self._bulk and self._transport_has_room():
                return self._pop_bulk()
            if self._bulk:  # too much in flight: look again soon (no event says it drained)
                await asyncio.sleep(BULK_POLL_S)
            else:
                self._event.clear()
                await self._event.wait()

    def close(self) -> None:
        self.closed = True
        self._bulk.clear()
        self._bulk_room.set()
        self._event.set()


@dataclass(eq=False)
class Subscription:
    topic: str
    outbox: Outbox
    encoding: Encoding
    min_interval: float = 0.0  # 1 / rate_hz
    last_sent: float = -1e18
    sent: int = 0
    key: str = ""  # latest-slot key; distinct subscriptions of a topic need distinct keys
    minor: int = 1_000_000  # the protocol minor of the session (older ones may need a legacy shape)

    def __post_init__(self) -> None:
        if not self.key:
            self.key = self.topic


@dataclass
class Hub:
    clock: Callable[[], float] = time.monotonic
    subs: dict[str, set[Subscription]] = field(default_factory=dict)
    seq: dict[str, int] = field(default_factory=dict)
    published: dict[str, int] = field(default_factory=dict)

    def add(self, sub: Subscription) -> None:
        self.subs.setdefault(sub.topic, set()).add(sub)

    def remove(self, sub: Subscription) -> None:
        self.subs.get(sub.topic, set()).discard(sub)

    def has_subscribers(self, topic: str) -> bool:
        return bool(self.subs.get(topic))

    def next_seq(self, topic: str) -> int:
        n = self.seq.get(topic, 0) + 1
        self.seq[topic] = n
        return n

    def publish(self, msg: TopicSample) -> int:
        """Fan ``msg`` out to the topic's subscribers; return how many got it."""
        topic = msg.type  # type: ignore[attr-defined]
        subs = self.subs.get(topic)
        self.published[topic] = self.published.get(topic, 0) + 1
        if not subs:
            return 0
        spec = TOPICS[topic]
        latest = spec.qos == "latest"
        frames: dict[tuple[Encoding, bool], bytes] = {}
        now = self.clock()
        n = 0
        for sub in list(subs):
            # rate_hz thins latest-only samples; reliable events are never dropped
            if latest and sub.min_interval and now - sub.last_sent < sub.min_interval:
                continue
            key = (sub.encoding, spec.shape_for(sub.minor))
            data = frames.get(key)
            if data is None:
                data = frames[key] = frame(encode(_shaped(spec, msg, key[1]), sub.encoding))
            if latest:
                sub.outbox.put_latest(sub.key, data)
            else:
                sub.outbox.put_reliable(data)
            sub.last_sent = now
            sub.sent += 1
            n += 1
        return n

    def send_to(self, sub: Subscription, msg: TopicSample) -> None:
        """Deliver one sample to one subscription (per-subscription topics such as frames)."""
        spec = TOPICS[sub.topic]
        data = frame(encode(_shaped(spec, msg, spec.shape_for(sub.minor)), sub.encoding))
        if spec.qos == "latest":
            sub.outbox.put_latest(sub.key, data)
        else:
            sub.outbox.put_reliable(data)
        sub.sent += 1


def _shaped(spec: Topic, msg: TopicSample, legacy: bool) -> TopicSample:
    return spec.legacy.convert(msg) if legacy and spec.legacy is not None else msg
