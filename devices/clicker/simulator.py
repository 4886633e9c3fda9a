"""The clicker simulator: the device side of the wire, as the firmware behaves.

``SimulatedClicker`` (sans-I/O) owns the device id, key and sequence counter and turns a
:class:`~devices.clicker.script.StickState` into authentic datagrams; ``SendPolicy`` is the
firmware's rule (send at 50 Hz, and at once on a change, never faster than ``min_interval_s``).
``run_simulator`` is the asyncio shell that sends a :class:`~devices.clicker.script.Script` to a
host and port over UDP.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from devices.clicker.codec import ClickerSample, check_key, encode
from devices.clicker.script import Script, StickState
from protocol import clicker as wire

_log = logging.getLogger(__name__)


class SimulatedClicker:
    """One clicker: encodes states into datagrams with an increasing sequence number."""

    def __init__(
        self, device_id: int, key: bytes, *, seq_start: int = 1, battery: int = 87
    ) -> None:
        check_key(key)
        self.device_id = device_id
        self._key = bytes(key)
        self.seq = seq_start  # the seq of the next datagram
        self.battery = battery
        self.sent = 0

    def __repr__(self) -> str:
        return f"<SimulatedClicker id={self.device_id} next_seq={self.seq} sent={self.sent}>"

    def sample(self, state: StickState, time_ms: int) -> ClickerSample:
        return ClickerSample(
            self.device_id,
            self.seq,
            time_ms & 0xFFFFFFFF,
            state.buttons,
            state.joy_x,
            state.joy_y,
            self.battery,
        )

    def datagram(self, state: StickState, time_ms: int) -> bytes:
        """The next authentic datagram; advances the sequence number."""
        data = encode(self.sample(state, time_ms), self._key)
        self.seq = (self.seq + 1) & wire.SEQ_MAX
        self.sent += 1
        return data


@dataclass
class SendPolicy:
    """The firmware's send rule: heartbeat every ``period_s``; a change at once (rate-capped)."""

    period_s: float = 0.02  # 50 Hz
    min_interval_s: float = 0.005  # at most 200 Hz on rapid changes
    _last_state: StickState | None = None
    _last_sent: float | None = None

    def should_send(self, state: StickState, now: float) -> bool:
        if self._last_sent is None:
            return True
        since = now - self._last_sent
        if since >= self.period_s:
            return True
        return state != self._last_state and since >= self.min_interval_s

    def sent(self, state: StickState, now: float) -> None:
        self._last_state, self._last_sent = state, now


class _Sender(asyncio.DatagramProtocol):
    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable
        _log.debug("clicker simulator: send error %s", exc)


async def run_simulator(
    host: str,
    port: int,
    *,
    device_id: int,
    key: bytes,
    script: Script,
    seq_start: int = 1,
    battery: int = 87,
    tick_s: float = 0.005,
    stop: asyncio.Event | None = None,
    clock: Callable[[], float] = time.monotonic,
    on_send: Callable[[bytes, StickState], None] | None = None,
) -> SimulatedClicker:
    """Send ``script`` as the firmware would until it ends (or ``stop`` is set; looped scripts
    run until then). Returns the clicker (its ``sent`` and ``seq`` tell what went out)."""
    clicker = SimulatedClicker(device_id, key, seq_start=seq_start, battery=battery)
    policy = SendPolicy()
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(_Sender, remote_addr=(host, port))
    t0 = clock()
    try:
        while stop is None or not stop.is_set():
            now = clock()
            t = now - t0
            if script.done(t):
                break
            state = script.state_at(t)
            if policy.should_send(state, now):
                data = clicker.datagram(state, int(t * 1000.0))
                transport.sendto(data)
                policy.sent(state, now)
                if on_send is not None:
                    on_send(data, state)
            await asyncio.sleep(tick_s)
    finally:
        transport.close()
    return clicker
