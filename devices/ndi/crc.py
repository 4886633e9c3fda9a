"""CRC-16/ARC as the NDI Combined API uses it (spec ndi.md §1.3).

Polynomial 0x8005 reflected (0xA001), initial value 0, no final XOR, one byte at a time.
Check value: ``crc16(b"123456789") == 0xBB3D``. Text replies print it as 4 uppercase hex digits;
binary replies store it little-endian.
"""

from __future__ import annotations

import sys


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def _make_table16(t: tuple[int, ...]) -> tuple[int, ...]:
    """Two bytes at a time: for a 16-bit CRC, the state after bytes b0, b1 depends only on
    x = crc ^ (b0 | b1 << 8): with u = T[x & 0xFF], it is (u >> 8) ^ T[((x >> 8) ^ u) & 0xFF]."""
    out = []
    for x in range(65536):
        u = t[x & 0xFF]
        out.append((u >> 8) ^ t[((x >> 8) ^ u) & 0xFF])
    return tuple(out)


_TABLE16 = _make_table16(_TABLE)


def crc16_bytewise(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """The textbook one-byte-at-a-time loop (the reference the fast path is tested against)."""
    table = _TABLE
    for b in bytes(data):
        crc = (crc >> 8) ^ table[(crc ^ b) & 0xFF]
    return crc


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16/ARC of ``data``, continuing from ``crc`` (0 to start)."""
    raw = bytes(data)
    n = len(raw) & ~1
    t16 = _TABLE16
    if n:
        for w in memoryview(raw[:n]).cast("H") if _LITTLE else _words(raw[:n]):
            crc = t16[crc ^ w]
    if len(raw) & 1:
        crc = (crc >> 8) ^ _TABLE[(crc ^ raw[-1]) & 0xFF]
    return crc


def _words(raw: bytes) -> list[int]:
    return [raw[i] | raw[i + 1] << 8 for i in range(0, len(raw), 2)]


_LITTLE = sys.byteorder == "little"


def crc_hex(data: bytes) -> bytes:
    """The 4 uppercase hex digits the device appends to a text payload."""
    return b"%04X" % crc16(data)
