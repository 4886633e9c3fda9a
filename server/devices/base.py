"""The contract between the daemon and each device adapter.

An adapter (``server/devices/ndi.py``, ``iiwa.py``, ``clicker.py``) wraps one driver from
``devices/`` for the daemon: it starts the driver (and, in simulated mode, the device simulator
wired to the :class:`~server.simworld.SimWorld`), writes what the device measures into the frame
graph, publishes topic samples, and reports its health for the ``status`` topic.

Adapters never block the event loop and never raise out of ``start``/``stop`` for a device
fault: a fault is a state on ``status()``, and recovery is the adapter's own job.
"""

from __future__ import annotations

import abc
import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from server.events import EventBus

if TYPE_CHECKING:
    from protocol.topics import TopicSample
    from server.frames import FrameGraph
    from server.simworld import SimWorld

Publish = Callable[[str, "dict[str, Any] | TopicSample"], None]
"""``publish(topic, data)``: a dict is validated against the topic's model in ``protocol.topics``;
a model instance is taken as it is (validated once, when it was built)."""


class RateMeter:
    """Events per second over a fixed trailing window (not since the last time anyone asked).

    ``mark(now, total)`` records a running total (accepted datagrams, frames, ...);
    ``rate(now)`` is the increase over the last ``window_s`` seconds divided by the time it spans.
    """

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._marks: deque[tuple[float, int]] = deque()

    def mark(self, now: float, total: int) -> None:
        if self._marks and self._marks[-1][1] == total and now - self._marks[-1][0] < 0.05:
            return
        self._marks.append((now, total))
        while len(self._marks) > 2 and now - self._marks[1][0] >= self.window_s:
            self._marks.popleft()

    def rate(self, now: float) -> float:
        if not self._marks:
            return 0.0
        t0, n0 = self._marks[0]
        t1, n1 = self._marks[-1]
        span = max(now - t0, t1 - t0)
        if span <= 0.0:
            return 0.0
        return (n1 - n0) / span


@dataclass
class DeviceStatus:
    """One device's health, as the ``status`` topic shows it."""

    state: str  # e.g. "starting", "tracking", "resyncing", "fault", "stopped", "commanding_active"
    ok: bool = True
    rate_hz: float = 0.0  # measured rate of the device's main stream
    detail: str = ""  # a sentence a lab user understands ("no reply for 1.0 s; re-synchronising")
    counters: dict[str, int] = field(default_factory=dict)  # dropped datagrams, resyncs, ...


@dataclass
class DeviceContext:
    """What the daemon lends an adapter."""

    frames: FrameGraph
    publish: Publish
    world: SimWorld | None  # the simulated world, or None when no device is simulated
    log: logging.Logger
    data_dir: str
    clock: Callable[[], float] = time.monotonic
    events: EventBus = field(default_factory=EventBus)
    """Typed device events (``server.events``) for the pipelines: emit, never subscribe here."""
    store: Any = None
    """The daemon's :class:`~server.store.Store` (persisted device state, e.g. clicker seqs)."""
    recorder: Any = None
    """The daemon's :class:`~server.recording.Recorder`, or None: adapters record the raw device
    streams there (``server.recording.tap``)."""


class DeviceService(abc.ABC):
    """One device in the daemon. ``name`` is the key under ``[devices]`` in the config."""

    name: str = "device"

    @abc.abstractmethod
    async def start(self, ctx: DeviceContext) -> None:
        """Start the driver (and its simulator in simulated mode). Return once it runs."""

    @abc.abstractmethod
    async def stop(self) -> None:
        """Stop cleanly (NDI: TSTOP; iiwa: stop the follower, end the session). Idempotent."""

    @abc.abstractmethod
    def status(self) -> DeviceStatus:
        """Current health. Cheap: called about once a second."""
