"""The FRI process's datagrams, handed to the daemon for recording without ever waiting.

The FRI process writes each datagram it received or sent into a non-blocking pipe as one record
(a ``write`` of at most ``PIPE_BUF`` bytes is atomic: the record goes in whole or not at all).
When the pipe is full (the daemon is not reading) the record is dropped and counted: the FRI
loop never blocks on recording. The daemon reads the other end whenever it likes.

Record: direction u8 (0 received, 1 sent), Unix time u64 ns, length u16, then the datagram;
little-endian.
"""

from __future__ import annotations

import os
import select
import struct
import time
from collections.abc import Iterator

RECORD = struct.Struct("<BQH")
PIPE_BUF = select.PIPE_BUF  # 4096 on Linux
MAX_DATAGRAM = PIPE_BUF - RECORD.size
RX, TX = 0, 1


class TapWriter:
    """The FRI process's end. ``write`` is one non-blocking syscall, or nothing."""

    def __init__(self, fd: int) -> None:
        os.set_blocking(fd, False)
        self.fd = fd
        self.written = 0
        self.dropped = 0  # pipe full, or a datagram over MAX_DATAGRAM

    def write(self, direction: int, data: bytes) -> None:
        if len(data) > MAX_DATAGRAM:
            self.dropped += 1
            return
        try:
            os.write(self.fd, RECORD.pack(direction, time.time_ns(), len(data)) + data)
            self.written += 1
        except BlockingIOError:
            self.dropped += 1
        except OSError:  # the daemon closed its end
            self.dropped += 1

    def close(self) -> None:
        os.close(self.fd)


class TapReader:
    """The daemon's end: ``read`` returns the whole records available now, never waits."""

    def __init__(self, fd: int) -> None:
        os.set_blocking(fd, False)
        self.fd = fd
        self._buf = bytearray()

    def read(self, max_bytes: int = 1 << 20) -> Iterator[tuple[int, int, bytes]]:
        try:
            while max_bytes > 0:
                chunk = os.read(self.fd, min(max_bytes, 1 << 16))
                if not chunk:
                    break
                self._buf += chunk
                max_bytes -= len(chunk)
        except BlockingIOError:
            pass
        buf, pos = self._buf, 0
        while len(buf) - pos >= RECORD.size:
            direction, t_ns, n = RECORD.unpack_from(buf, pos)
            if len(buf) - pos - RECORD.size < n:
                break
            start = pos + RECORD.size
            yield direction, t_ns, bytes(buf[start : start + n])
            pos = start + n
        del buf[:pos]

    def close(self) -> None:
        os.close(self.fd)
