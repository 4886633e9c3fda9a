"""The simulator's connection-quality model. OUR ASSUMPTION, not KUKA's algorithm.

KUKA publishes no quality thresholds or timeouts (spec section 6). We follow the spec's proposal:

- each command period (``receiveMultiplier`` x ``sendPeriod``) the controller expects one reply
  whose ``reflectedSequenceCounter`` names a recent monitoring message, arriving within
  ``on_time_fraction`` x ``sendPeriod`` of that message's send time, i.e. before the next send
  ("on time");
- over a sliding window of the last ``window`` expected replies (missing history counts as
  missed, so quality starts POOR and needs ``window`` periods to rise):
  EXCELLENT if >= 99 % on time and the latency jitter (standard deviation) < 0.25 T,
  GOOD if >= 95 %, FAIR if >= 80 %, POOR otherwise.

Every threshold is a field of :class:`QualityConfig`. Pure and clock-free.
"""

from __future__ import annotations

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
    def __init__(self, config: QualityConfig | None = None) -> None:
        self.config = config or QualityConfig()
        self._ok: deque[bool] = deque(maxlen=self.config.window)
        self._lat: deque[float] = deque(maxlen=self.config.window)
        self._pending_ok = False

    def reset(self) -> None:
        self._ok.clear()
        self._lat.clear()
        self._pending_ok = False

    def reply(self, latency: float, send_period: float) -> None:
        """A valid reply arrived ``latency`` s after the monitoring message it reflects."""
        if latency <= self.config.on_time_fraction * send_period:
            self._pending_ok = True
            self._lat.append(latency)

    def period_end(self) -> None:
        """Close one command period: did it get an on-time reply?"""
        self._ok.append(self._pending_ok)
        self._pending_ok = False

    @property
    def on_time_ratio(self) -> float:
        return sum(self._ok) / self.config.window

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
