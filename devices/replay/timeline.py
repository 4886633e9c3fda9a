"""One replay clock for every stream: recorded Unix nanoseconds <-> this host's monotonic time.

The clock starts once (``start(now)``), when the daemon under replay first asks for a tracking
frame (or, with no tracker replayed, when the replay begins): recorded time ``origin_ns`` is
then, and recorded time advances ``speed`` times as fast as ours. Everything recorded before
``origin_ns`` is due at once.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class Timeline:
    def __init__(
        self,
        origin_ns: int,
        speed: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] | None = None,
    ) -> None:
        """``clock`` and ``sleep`` go together: a test's fake clock comes with a ``sleep`` that
        advances it (the default sleep waits on ``stopped``, so a stop wakes it)."""
        if not speed > 0.0:
            raise ValueError(f"speed must be positive, not {speed}")
        self.origin_ns = origin_ns
        self.speed = speed
        self.clock = clock
        self._sleep = sleep
        self.t0: float | None = None
        self.started = threading.Event()
        self.stopped = threading.Event()
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        at = "waiting" if self.t0 is None else f"at {self.position_s():.2f} s"
        return f"<Timeline x{self.speed:g} {at}>"

    def start(self, now: float | None = None) -> None:
        with self._lock:
            if self.t0 is None:
                self.t0 = self.clock() if now is None else now
                self.started.set()

    def due(self, unix_ns: int) -> float:
        """When (our monotonic clock) a message recorded at ``unix_ns`` is due."""
        assert self.t0 is not None, "the timeline has not started"
        return self.t0 + max(0, unix_ns - self.origin_ns) / 1e9 / self.speed

    def recorded_ns(self, now: float | None = None) -> int:
        """The recorded time that corresponds to ``now``."""
        if self.t0 is None:
            return self.origin_ns
        now = self.clock() if now is None else now
        return self.origin_ns + int((now - self.t0) * self.speed * 1e9)

    def position_s(self) -> float:
        return (self.recorded_ns() - self.origin_ns) / 1e9

    def wait_until(self, unix_ns: int) -> bool:
        """Sleep until ``unix_ns`` is due; False if the replay was stopped meanwhile."""
        while not self.stopped.is_set():
            left = self.due(unix_ns) - self.clock()
            if left <= 0:
                return True
            if self._sleep is not None:
                self._sleep(min(left, 0.05))
            else:
                self.stopped.wait(min(left, 0.05))
        return False

    def wait_started(self, timeout: float | None = None) -> bool:
        """Wait for the clock to start (or the replay to stop)."""
        end = None if timeout is None else self.clock() + timeout
        while not self.started.is_set() and not self.stopped.is_set():
            if end is not None and self.clock() >= end:
                return False
            self.started.wait(0.05)
        return self.started.is_set()
