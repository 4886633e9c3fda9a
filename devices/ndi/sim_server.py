"""Hosting the simulated tracker: a POSIX pseudo-terminal (and optionally a TCP port, Vega mode).

One thread runs a ``select`` loop over the pty master and the TCP sockets, feeding each
:class:`~devices.ndi.simulator.TrackerCore` and writing every reply with one ``write()``.

pty details (spec ndi.md §6.3): the slave is raw and kept open by us; the master is in packet
mode (``TIOCPKT``), so we see the client's ``tcflush`` calls. A break does not cross a pty, so a
``TCIOFLUSH`` followed by ``break_silence`` seconds without command bytes counts as a break (what
ndicapi and our driver do before ``tcsendbreak``); ``send_break()`` is the out-of-band hook.
With ``check_baud`` the slave's termios speed is compared with the device's rate (which COMM
changes): input at the wrong rate is dropped as line noise, as on a real wire.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import pty
import select
import socket
import struct
import termios
import threading
import time
import tty
from collections.abc import Callable

from devices.ndi.simulator import TrackerCore

log = logging.getLogger(__name__)

TIOCPKT_FLUSHREAD = 0x01
TIOCPKT_FLUSHWRITE = 0x02

_SPEEDS: dict[int, int] = {
    getattr(termios, f"B{b}"): b
    for b in (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)
    if hasattr(termios, f"B{b}")
}

WriteHook = Callable[[bytes, float], None]


class SimServer:
    """Runs one tracker core behind a pty (and one per TCP client if ``tcp_port`` is set)."""

    def __init__(
        self,
        core: TrackerCore,
        *,
        pty_enabled: bool = True,
        tcp_port: int | None = None,
        tcp_host: str = "127.0.0.1",
        core_factory: Callable[[], TrackerCore] | None = None,
        break_silence: float = 0.3,
        check_baud: bool = True,
        wire_delay: bool = False,
        clock: Callable[[], float] = time.monotonic,
        on_write: WriteHook | None = None,
    ) -> None:
        self.core = core
        self.break_silence = break_silence
        self.check_baud = check_baud
        self.wire_delay = wire_delay
        self.clock = clock
        self.on_write = on_write
        self.core_factory = core_factory
        self.counters: dict[str, int] = {
            "breaks": 0,
            "wrong_baud_bytes": 0,
            "writes": 0,
        }
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._break_at: float | None = None
        self._master = self._slave = -1
        self.slave_path = ""
        if pty_enabled:
            self._master, self._slave = pty.openpty()
            tty.setraw(self._slave)
            fcntl.ioctl(self._master, termios.TIOCPKT, struct.pack("i", 1))
            os.set_blocking(self._master, False)
            self.slave_path = os.ttyname(self._slave)
        self._listener: socket.socket | None = None
        self._clients: dict[socket.socket, TrackerCore] = {}
        self.tcp_port: int | None = None
        if tcp_port is not None:
            ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            ls.bind((tcp_host, tcp_port))
            ls.listen(1)
            ls.setblocking(False)
            self._listener = ls
            self.tcp_port = ls.getsockname()[1]

    def __repr__(self) -> str:
        return f"<SimServer {self.slave_path or '-'} tcp={self.tcp_port} {self.core!r}>"

    # -- life cycle --------------------------------------------------------------------------
    def start(self) -> SimServer:
        self._thread = threading.Thread(target=self._run, name="ndi-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for s in list(self._clients):
            s.close()
        self._clients.clear()
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1

    def __enter__(self) -> SimServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def send_break(self) -> None:
        """Out-of-band break (a real wire would carry it; a pty cannot)."""
        with self._lock:
            self._emit(self.core.on_break(self.clock()))
            self.counters["breaks"] += 1

    def locked(self) -> threading.Lock:
        """Hold this to change the core (faults, mute) from another thread."""
        return self._lock

    # -- loop --------------------------------------------------------------------------------
    def _host_baud(self) -> int | None:
        try:
            speed = termios.tcgetattr(self._slave)[5]
        except termios.error:
            return None
        return _SPEEDS.get(speed)

    def _emit(self, replies: list[bytes], sock: socket.socket | None = None) -> None:
        for r in replies:
            if not r:
                continue
            if self.wire_delay and sock is None:
                time.sleep(len(r) * 10 / self.core.baud)
            try:
                if sock is None:
                    self._write_pty(r)
                else:
                    sock.sendall(r)
            except OSError as e:  # a full pty buffer or a gone client: the bytes are lost
                log.debug("ndi sim: write failed: %s", e)
                continue
            self.counters["writes"] += 1
            if self.on_write is not None:
                self.on_write(r, self.clock())

    def _write_pty(self, data: bytes) -> None:
        """One write() when it fits (always, for real replies); wait for room when it does not."""
        view = memoryview(data)
        deadline = self.clock() + 1.0
        while view:
            try:
                n = os.write(self._master, view)
            except BlockingIOError:
                n = 0
            view = view[n:]
            if view:
                if self.clock() > deadline:
                    raise OSError(f"pty full, {len(view)} bytes dropped")
                select.select([], [self._master], [], 0.05)

    def _run(self) -> None:
        while not self._stop.is_set():
            rl: list[int | socket.socket] = []
            if self._master >= 0:
                rl.append(self._master)
            if self._listener is not None:
                rl.append(self._listener)
            rl.extend(self._clients)
            timeout = 0.05
            if self._break_at is not None:
                timeout = max(0.0, min(timeout, self._break_at - self.clock()))
            try:
                ready, _, _ = select.select(rl, [], [], timeout)
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                time.sleep(0.01)
                continue
            now = self.clock()
            with self._lock:
                if self._break_at is not None and now >= self._break_at:
                    self._break_at = None
                    self.counters["breaks"] += 1
                    self._emit(self.core.on_break(now))
                for r in ready:
                    if r == self._master:
                        self._read_pty(now)
                    elif r is self._listener:
                        self._accept()
                    elif isinstance(r, socket.socket):
                        self._read_tcp(r, now)

    def _read_pty(self, now: float) -> None:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            time.sleep(0.01)
            return
        if not data:
            return
        if data[0] != 0:  # packet-mode status byte
            if data[0] & TIOCPKT_FLUSHREAD and data[0] & TIOCPKT_FLUSHWRITE:
                self._break_at = now + self.break_silence
            return
        payload = data[1:]
        self._break_at = None
        if self.check_baud and self._host_baud() not in (None, self.core.baud):
            self.counters["wrong_baud_bytes"] += len(payload)
            return
        self._emit(self.core.receive(payload, now))

    def _accept(self) -> None:
        assert self._listener is not None
        try:
            s, _ = self._listener.accept()
        except OSError:
            return
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._clients[s] = self.core_factory() if self.core_factory else self.core

    def _read_tcp(self, s: socket.socket, now: float) -> None:
        try:
            data = s.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._clients.pop(s, None)
            s.close()
            return
        self._emit(self._clients[s].receive(data, now), sock=s)
