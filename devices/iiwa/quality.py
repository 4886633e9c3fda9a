"""The simulator's connection-quality model. OUR ASSUMPTION, not KUKA's algorithm.

KUKA publishes no quality thresholds or timeouts (spec section 6). We follow the spec's proposal:

- the controller expects one reply per ``receiveMultiplier`` (N) monitoring messages; a reply
  is "on time" if it arrives within ``on_time_fraction`` x ``sendPeriod`` of the send time of
  the monitoring message it reflects (1.0: before the next send);
- over a sliding window of the last ``window`` expected replies, i.e. the last ``window`` x N
  monitoring messages (the newest ones, still within their on-time budget, are left out; history
  before the session counts as missed, so quality starts POOR and needs ``window`` command
  periods to rise): EXCELLENT if >= 99 % arrived on time and the latency jitter (standard
  deviation) is < 0.25 T, GOOD if >= 95 %, FAIR if >= 80 %, POOR otherwise.

Every threshold is a field of :class:`QualityConfig`. Pure and clock-free.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass

from devices.iiwa.messages import Quality


@dataclass(frozen=True)
class QualityConfig:
    window: int = 100
    excellent: float = 0.99
    good: float = 0.95
    fair: float = 0.80
    jitter_fraction: float = 0.25  # of the send period, for EXCELLENT
    on_time_fraction: float = 1.0  # of the send period


class QualityModel:
    def __init__(self, config: QualityConfig | None = None, multiplier: int = 1) -> None:
        self.config = config or QualityConfig()
        self.multiplier = max(1, multiplier)
        self._grace = max(1, math.ceil(self.config.on_time_fraction))
        self._span = self.config.window * self.multiplier + self._grace
        self._order: deque[int] = deque()  # sent seqs, oldest first
        self._flags: dict[int, bool] = {}  # seq -> answered on time
        self._answered = 0  # on-time answers among the judged (all but the newest) messages
        self._lat: deque[float] = deque(maxlen=self.config.window)

    def reset(self) -> None:
        self._order.clear()
        self._flags.clear()
        self._answered = 0
        self._lat.clear()

    def sent(self, seq: int) -> None:
        """A monitoring message went out (call before any reply to it can arrive)."""
        self._order.append(seq)
        self._flags[seq] = False
        if len(self._order) > self._span and self._flags.pop(self._order.popleft()):
            self._answered -= 1  # the oldest (judged) message leaves the window
        if len(self._order) > self._grace:  # this one just left the grace period: judge it
            self._answered += self._flags[self._order[-self._grace - 1]]

    def reply(self, seq: int, latency: float, send_period: float) -> None:
        """A valid reply to monitoring message ``seq`` arrived ``latency`` s after it was sent."""
        if self._flags.get(seq) is not False:
            return
        if latency <= self.config.on_time_fraction * send_period:
            self._flags[seq] = True
            self._lat.append(latency)
            if seq not in itertools.islice(reversed(self._order), self._grace):
                self._answered += 1  # already judged: count it now

    @property
    def on_time_ratio(self) -> float:
        return min(1.0, self._answered / self.config.window)

    @property
    def jitter(self) -> float:
        n = len(self._lat)
        if n < 2:
            return math.inf
        mean = sum(self._lat) / n
        return math.sqrt(sum((x - mean) ** 2 for x in self._lat) / (n - 1))

    def quality(self, send_period: float) -> Quality:
        c = self.config
        r = self.on_time_ratio
        if r >= c.excellent and self.jitter < c.jitter_fraction * send_period:
            return Quality.EXCELLENT
        if r >= c.good:
            return Quality.GOOD
        if r >= c.fair:
            return Quality.FAIR
        return Quality.POOR
