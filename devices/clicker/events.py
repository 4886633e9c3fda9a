"""Clicker samples -> operator events. Sans-I/O, time as an argument (aioquic style).

``ClickerEvents.on_sample(sample, now)`` takes an *accepted* sample (see ``receiver.py``) and
returns the events it causes; ``handle_timer(now)`` reports devices gone silent; ``get_timer()``
is the next deadline (or None). Per device:

- **select_target**: the button was pressed and released before ``long_press_s`` (a click).
  Deciding at release keeps a long press from also selecting a target.
- **confirm** / **cancel** (``long_press_action``): the button is seen still held at least
  ``long_press_s`` after it went down; fired once per press, on a datagram (evidence that the
  button is still down), never by a timer alone. A release seen after the threshold without an
  earlier firing (datagrams lost during the hold) fires it at release.
- A button already down when a device is found (first heard, or back after lost) is ignored
  until it is released: a press only ever counts from its start.
- **nudge**: the joystick is deflected beyond ``dead_zone`` (radial, fraction of full scale).
  ``velocity_m_s = gain * d / max(1, |d|)`` with ``d`` the deflection in [-1, 1]^2 and the gain
  converted from mm/s to m/s here, once: proportional, and ``gain_mm_s`` is the top speed. One
  nudge per accepted datagram while deflected; one with velocity ``(0, 0)`` when the stick
  returns into the dead zone, so a consumer holding the last velocity stops.
- **lost**: no accepted datagram for ``lost_after_s``. A press in progress is abandoned (no
  select, no long-press action) and the velocity is zero. **found**: the first accepted datagram
  of a device, and the first after it was lost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

from devices.clicker.codec import ClickerSample


class EventKind(StrEnum):
    SELECT_TARGET = "select_target"
    NUDGE = "nudge"
    CONFIRM = "confirm"
    CANCEL = "cancel"
    LOST = "lost"
    FOUND = "found"


@dataclass(frozen=True)
class ClickerEvent:
    kind: EventKind
    device_id: int
    stamp: float  # the ``now`` it was derived at (daemon clock, seconds)
    seq: int | None  # seq of the datagram that caused it; None for lost
    buttons: int
    battery: float | None  # charge in [0, 1], None = unknown
    velocity_m_s: tuple[float, float] | None = None  # nudge only


@dataclass(frozen=True)
class EventConfig:
    dead_zone: float = 0.1  # fraction of full-scale deflection, [0, 1)
    gain_mm_s: float = 5.0  # target speed at full deflection, mm/s
    long_press_s: float = 1.0
    long_press_action: Literal["confirm", "cancel"] = "confirm"
    lost_after_s: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.dead_zone < 1.0:
            raise ValueError(f"dead_zone must be in [0, 1), got {self.dead_zone}")
        if not (self.gain_mm_s >= 0.0 and math.isfinite(self.gain_mm_s)):
            raise ValueError(f"gain_mm_s must be finite and >= 0, got {self.gain_mm_s}")
        if not self.long_press_s > 0.0:
            raise ValueError(f"long_press_s must be > 0, got {self.long_press_s}")
        if not self.lost_after_s > 0.0:
            raise ValueError(f"lost_after_s must be > 0, got {self.lost_after_s}")
        if self.long_press_action not in ("confirm", "cancel"):
            raise ValueError(f"long_press_action must be confirm|cancel: {self.long_press_action}")


@dataclass
class _Device:
    last_at: float
    buttons: int = 0
    battery: float | None = None
    lost: bool = False
    pressed: bool = False
    pressed_at: float = 0.0
    long_fired: bool = False
    nudging: bool = False
    armed: bool = True  # False: the button was already down when found; wait for a release


class ClickerEvents:
    """The event state machine for all clickers (keyed by device id)."""

    def __init__(self, config: EventConfig | None = None) -> None:
        self.config = config or EventConfig()
        self._gain_m_s = self.config.gain_mm_s / 1000.0  # mm/s -> m/s, the one conversion
        self._action = EventKind(self.config.long_press_action)
        self._devices: dict[int, _Device] = {}

    def __repr__(self) -> str:
        lost = sorted(d for d, s in self._devices.items() if s.lost)
        return f"<ClickerEvents devices={sorted(self._devices)} lost={lost}>"

    # -- queries -----------------------------------------------------------------------------
    def devices(self) -> list[int]:
        return sorted(self._devices)

    def is_lost(self, device_id: int) -> bool:
        st = self._devices.get(device_id)
        return st is not None and st.lost

    def silent_for(self, device_id: int, now: float) -> float | None:
        st = self._devices.get(device_id)
        return None if st is None else now - st.last_at

    def get_timer(self) -> float | None:
        """The next lost deadline, or None when no device can be lost."""
        deadlines = [
            st.last_at + self.config.lost_after_s for st in self._devices.values() if not st.lost
        ]
        return min(deadlines) if deadlines else None

    # -- inputs --------------------------------------------------------------------------------
    def handle_timer(self, now: float) -> list[ClickerEvent]:
        out: list[ClickerEvent] = []
        for dev, st in self._devices.items():
            if not st.lost and now >= st.last_at + self.config.lost_after_s:
                st.lost = True
                st.pressed = False
                st.long_fired = False
                st.nudging = False
                out.append(ClickerEvent(EventKind.LOST, dev, now, None, st.buttons, st.battery))
        return out

    def on_sample(self, sample: ClickerSample, now: float) -> list[ClickerEvent]:
        out = self.handle_timer(now)
        dev = sample.device_id
        st = self._devices.get(dev)
        battery = sample.battery_fraction

        def ev(kind: EventKind, velocity: tuple[float, float] | None = None) -> ClickerEvent:
            return ClickerEvent(kind, dev, now, sample.seq, sample.buttons, battery, velocity)

        if st is None or st.lost:
            if st is None:
                st = self._devices[dev] = _Device(last_at=now)
            st.lost = False
            st.armed = not sample.pressed
            out.append(ev(EventKind.FOUND))
        st.last_at = now
        st.buttons = sample.buttons
        st.battery = battery

        cfg = self.config
        if not st.armed:
            st.armed = not sample.pressed
        elif sample.pressed:
            if not st.pressed:
                st.pressed, st.pressed_at, st.long_fired = True, now, False
            elif not st.long_fired and now - st.pressed_at >= cfg.long_press_s:
                st.long_fired = True
                out.append(ev(self._action))
        elif st.pressed:
            st.pressed = False
            if not st.long_fired:
                held = now - st.pressed_at
                out.append(
                    ev(self._action if held >= cfg.long_press_s else EventKind.SELECT_TARGET)
                )

        dx, dy = sample.deflection
        mag = math.hypot(dx, dy)
        if mag > cfg.dead_zone:
            scale = self._gain_m_s / max(1.0, mag)
            st.nudging = True
            out.append(ev(EventKind.NUDGE, (dx * scale, dy * scale)))
        elif st.nudging:
            st.nudging = False
            out.append(ev(EventKind.NUDGE, (0.0, 0.0)))
        return out
