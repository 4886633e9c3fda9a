"""Framing: a 4-byte big-endian length, then the payload. Sans-I/O: bytes in, payloads out.

A zero-length frame is a keepalive once the handshake is done (the server ignores it).
"""

from __future__ import annotations

import struct

from protocol.errors import ErrorCode, ProtocolError

HEADER = struct.Struct(">I")
DEFAULT_MAX_FRAME = 8 * 1024 * 1024


def frame(payload: bytes) -> bytes:
    return HEADER.pack(len(payload)) + payload


class FrameDecoder:
    """Feed bytes as they arrive; get complete payloads. Raises only :class:`ProtocolError`.

    After a ``frame_too_large`` error the stream cannot be re-synchronised: close it.
    """

    def __init__(self, max_size: int = DEFAULT_MAX_FRAME) -> None:
        if max_size < 1:
            raise ValueError("max_size must be positive")
        self.max_size = max_size
        self._buf = bytearray()
        self._need: int | None = None  # payload length of the frame being read
        self._failed = False

    def feed(self, data: bytes) -> list[bytes]:
        if self._failed:
            raise ProtocolError(ErrorCode.bad_frame, "stream already failed", fatal=True)
        self._buf += data
        out: list[bytes] = []
        while True:
            if self._need is None:
                if len(self._buf) < HEADER.size:
                    return out
                (n,) = HEADER.unpack_from(self._buf)
                if n > self.max_size:
                    self._failed = True
                    raise ProtocolError(
                        ErrorCode.frame_too_large,
                        f"frame of {n} bytes exceeds the maximum of {self.max_size} bytes",
                        fatal=True,
                    )
                del self._buf[: HEADER.size]
                self._need = n
            if len(self._buf) < self._need:
                return out
            out.append(bytes(self._buf[: self._need]))
            del self._buf[: self._need]
            self._need = None

    @property
    def buffered(self) -> int:
        """Bytes received but not yet part of a complete frame (non-zero at EOF = truncated)."""
        return len(self._buf) + (HEADER.size if self._need is not None else 0)
