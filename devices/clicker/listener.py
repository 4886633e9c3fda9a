"""The asyncio UDP listener: datagrams -> receiver -> event machine -> callback. A thin shell.

Everything that decides lives below (``receiver.py``, ``events.py``); this file feeds them the
socket's datagrams and the clock, hands events to ``on_event``, and keeps one timer armed at the
event machine's next deadline (for ``lost``).
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from collections.abc import Callable

from devices.clicker.codec import Drop
from devices.clicker.events import ClickerEvent, ClickerEvents
from devices.clicker.receiver import ClickerReceiver
from protocol import clicker as wire

_log = logging.getLogger(__name__)

RCVBUF_BYTES = 1 << 20


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, owner: ClickerListener) -> None:
        self._owner = owner

    def datagram_received(self, data: bytes, addr: tuple[str | int, ...]) -> None:
        self._owner.feed(data, addr)

    def error_received(self, exc: Exception) -> None:
        self._owner.socket_errors += 1
        _log.debug("clicker listener: socket error %s", exc)


class ClickerListener:
    """Listens on ``host:port`` (port 0: ephemeral; see ``address`` once started)."""

    def __init__(
        self,
        receiver: ClickerReceiver,
        events: ClickerEvents,
        on_event: Callable[[ClickerEvent], None],
        *,
        clock: Callable[[], float] = time.monotonic,
        log: logging.Logger | None = None,
        tap: Callable[[bytes], None] | None = None,
    ) -> None:
        self.receiver = receiver
        self.tap = tap  # sees every datagram as it arrived, before validation (recording)
        self.events = events
        self._on_event = on_event
        self._clock = clock
        self._log = log or _log
        self._transport: asyncio.DatagramTransport | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._timer_at: float | None = None
        self.address: tuple[str, int] | None = None
        self.socket_errors = 0
        self.callback_errors = 0

    def __repr__(self) -> str:
        where = "closed"
        if self.address is not None and self._transport is not None:
            where = f"{self.address[0]}:{self.address[1]}"
        st = self.receiver.stats
        return (
            f"<ClickerListener {where} accepted={st.accepted} dropped={st.dropped_total} "
            f"devices={self.events.devices()}>"
        )

    async def start(self, host: str = "0.0.0.0", port: int = wire.DEFAULT_PORT) -> tuple[str, int]:
        loop = asyncio.get_running_loop()
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
            sock.bind((host, port))
            sock.setblocking(False)
            transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self), sock=sock)
        except BaseException:
            sock.close()
            raise
        self._transport = transport
        name = transport.get_extra_info("sockname")
        self.address = (str(name[0]), int(name[1]))
        self._rearm()
        return self.address

    async def stop(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = self._timer_at = None
        if self._transport is not None:
            self._transport.close()
            self._transport = None
            await asyncio.sleep(0)  # let the transport's close callback run

    def feed(self, data: bytes, addr: object = None) -> None:
        """One datagram from the socket (also callable directly, e.g. by a test)."""
        now = self._clock()
        if self.tap is not None:
            self.tap(data)
        result = self.receiver.receive(data, now, addr)
        if isinstance(result, Drop):
            return
        self._dispatch(self.events.on_sample(result, now))
        self._rearm()

    def _dispatch(self, events: list[ClickerEvent]) -> None:
        for ev in events:
            try:
                self._on_event(ev)
            except Exception:
                self.callback_errors += 1
                self._log.exception("clicker event handler failed on %s", ev.kind.value)

    def _on_timer(self) -> None:
        self._timer = self._timer_at = None
        self._dispatch(self.events.handle_timer(self._clock()))
        self._rearm()

    def _rearm(self) -> None:
        deadline = self.events.get_timer()
        if deadline is None or self._transport is None:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = self._timer_at = None
            return
        # Deadlines only move later as samples arrive: an armed earlier timer just re-arms.
        if self._timer is not None and self._timer_at is not None and self._timer_at <= deadline:
            return
        if self._timer is not None:
            self._timer.cancel()
        loop = asyncio.get_running_loop()
        delay = max(0.0, deadline - self._clock())
        self._timer = loop.call_later(delay + 1e-3, self._on_timer)
        self._timer_at = deadline
