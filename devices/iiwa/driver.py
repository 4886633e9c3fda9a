"""The FRI client's asyncio shell: a UDP endpoint around :class:`FriSession`.

Paced only by the controller's datagrams: each one is fed to the session and the reply (if due)
is sent at once from the callback, before anything else runs. One timer, re-armed from
``session.get_timer()``, reports silences. It binds ``0.0.0.0:30200`` by default; with a
``controller`` address it accepts datagrams only from that IP (and port, if given) and replies
there, like the SDK's ``connect()``; otherwise it replies to the source of the last datagram.

This shell must own its event loop: protocol traffic in the same loop delays replies past the
send period (spec "where the loop runs"). The daemon runs it in its own process
(:mod:`devices.iiwa.fri_process`).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable

from devices.iiwa.messages import DEFAULT_PORT, SessionState
from devices.iiwa.session import (
    Clamped,
    Dropped,
    Event,
    FriSession,
    QualityChanged,
    Stalled,
    StateChanged,
)

log = logging.getLogger(__name__)


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, driver: FriClientDriver) -> None:
        self.driver = driver

    def datagram_received(self, data: bytes, addr: tuple[str | object, int]) -> None:
        self.driver._on_datagram(data, (str(addr[0]), int(addr[1])))

    def error_received(self, exc: Exception) -> None:
        log.debug("FRI socket error: %s", exc)


class FriClientDriver:
    def __init__(
        self,
        session: FriSession,
        *,
        bind: tuple[str, int] = ("0.0.0.0", DEFAULT_PORT),
        controller: tuple[str, int | None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_event: Callable[[Event], None] | None = None,
        on_cycle: Callable[[FriSession], None] | None = None,
        tap: Callable[[int, bytes], None] | None = None,
    ) -> None:
        self.session = session
        self.tap = tap  # (0 received / 1 sent, datagram), called after the reply went out
        self.bind = bind
        self.controller = controller
        self.clock = clock
        self.on_event = on_event
        self.on_cycle = on_cycle
        self.peer: tuple[str, int] | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._timer_at: float | None = None

    def __repr__(self) -> str:
        addr = f"{self.address[0]}:{self.address[1]}" if self._transport else "closed"
        return f"<FriClientDriver {addr} peer={self.peer} {self.session!r}>"

    @property
    def address(self) -> tuple[str, int]:
        if self._transport is None:
            return self.bind
        host, port = self._transport.get_extra_info("sockname")[:2]
        return str(host), int(port)

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _Protocol(self), local_addr=self.bind
        )
        self._transport = transport
        log.info("FRI client listening on %s:%d", *self.address)

    async def stop(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    # -- datagrams ---------------------------------------------------------------------------
    def _on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        now = self.clock()
        s = self.session
        if self.controller is not None:
            host, port = self.controller
            if addr[0] != host or (port is not None and addr[1] != port):
                s.drop("wrong_peer", f"datagram from {addr[0]}:{addr[1]}, not the controller")
                self._dispatch()
                return
        try:
            if s.receive_datagram(data, now) is not None:
                self.peer = addr
        except Exception as e:  # a bug of ours must not end the session: count, log, go on
            log.exception("FRI session failed on a datagram")
            s.drop("internal_error", f"{type(e).__name__}: {e}")
        out = s.datagrams_to_send()
        if out and self._transport is not None:
            dest = self.peer if self.controller is None else (self.controller[0], addr[1])
            for payload in out:
                self._transport.sendto(payload, dest)
        if self.tap is not None:  # after the reply: recording never delays it
            self.tap(0, data)
            for payload in out:
                self.tap(1, payload)
        if self.on_cycle is not None:
            self.on_cycle(s)
        self._dispatch()
        self._arm()

    def _arm(self) -> None:
        t = self.session.get_timer()
        if t is None or (self._timer_at is not None and self._timer_at <= t):
            return  # an earlier timer is armed; it re-arms itself when it fires
        if self._timer is not None:
            self._timer.cancel()
        loop = asyncio.get_running_loop()
        self._timer_at = t
        self._timer = loop.call_at(loop.time() + max(0.0, t - self.clock()), self._on_timer)

    def _on_timer(self) -> None:
        self._timer = None
        self._timer_at = None
        self.session.handle_timer(self.clock())
        self._dispatch()
        self._arm()

    def _dispatch(self) -> None:
        for ev in self.session.events():
            _log_event(ev)
            if self.on_event is not None:
                self.on_event(ev)


_DROP_LOGGED: dict[str, int] = {}


def _log_event(ev: Event) -> None:
    if isinstance(ev, StateChanged):
        old = ev.old.name if ev.old is not None else "no data"
        lvl = logging.WARNING if ev.new is SessionState.IDLE else logging.INFO
        log.log(lvl, "FRI state %s -> %s: %s", old, ev.new.name, ev.explanation)
    elif isinstance(ev, QualityChanged):
        old = ev.old.name if ev.old is not None else "no data"
        log.info("FRI quality %s -> %s: %s", old, ev.new.name, ev.explanation)
    elif isinstance(ev, Stalled):
        log.warning("FRI stalled %.1f s: %s", ev.seconds, ev.explanation)
    elif isinstance(ev, Dropped):
        n = _DROP_LOGGED.get(ev.reason, 0) + 1
        _DROP_LOGGED[ev.reason] = n
        if n & (n - 1) == 0:  # 1st, 2nd, 4th, 8th, ... of each reason: counted, not a flood
            log.info("FRI datagram dropped (%s, #%d): %s", ev.reason, n, ev.detail)
    elif isinstance(ev, Clamped):
        log.debug("FRI command clamped (%s)", ev.reason)
