"""Replaying a datagram stream (FRI monitoring messages, clicker datagrams) at its recorded times.

One thread per stream sends each recorded datagram to the daemon when the replay clock says it
is due (monotonic pacing: a late send does not shift the ones after it). Datagrams recorded
before the clock's origin (before the daemon under replay was tracking) are skipped: they
belong to a start-up the new daemon has made on its own. Replies (the FRI client's commands)
are read and counted, never waited for.
"""

from __future__ import annotations

import contextlib
import socket
import threading
from dataclasses import dataclass

from devices.replay.recording import Message
from devices.replay.timeline import Timeline


@dataclass
class DatagramStats:
    sent: int = 0
    skipped_before_start: int = 0
    send_errors: int = 0
    replies: int = 0
    late_max_s: float = 0.0  # the latest any datagram left after it was due


class DatagramPlayer:
    def __init__(
        self,
        name: str,
        messages: list[Message],
        target: tuple[str, int],
        timeline: Timeline,
    ) -> None:
        self.name = name
        self.messages = messages
        self.target = target
        self.timeline = timeline
        self.stats = DatagramStats()
        self.done = threading.Event()
        family = socket.AF_INET6 if ":" in target[0] else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._thread = threading.Thread(target=self._run, name=f"replay-{name}", daemon=True)

    def __repr__(self) -> str:
        s = self.stats
        return f"<DatagramPlayer {self.name} -> {self.target} sent={s.sent}/{len(self.messages)}>"

    def start(self) -> DatagramPlayer:
        self._thread.start()
        return self

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def close(self) -> None:
        self.timeline.stopped.set()
        self._thread.join(5.0)
        self._sock.close()

    def _drain(self) -> None:
        while True:
            try:
                self._sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self.stats.replies += 1

    def _run(self) -> None:
        tl = self.timeline
        try:
            if not tl.wait_started():
                return
            for m in self.messages:
                if m.unix_ns < tl.origin_ns:
                    self.stats.skipped_before_start += 1
                    continue
                if not tl.wait_until(m.unix_ns):
                    return
                self.stats.late_max_s = max(self.stats.late_max_s, tl.clock() - tl.due(m.unix_ns))
                try:
                    self._sock.sendto(m.data, self.target)
                    self.stats.sent += 1
                except OSError:
                    self.stats.send_errors += 1
                self._drain()
            with contextlib.suppress(OSError):
                self._drain()
        finally:
            self.done.set()
