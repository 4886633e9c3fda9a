"""CRC-16/ARC as the NDI Combined API uses it (spec ndi.md §1.3).

Polynomial 0x8005 reflected (0xA001), initial value 0, no final XOR, one byte at a time.
Check value: ``crc16(b"123456789") == 0xBB3D``. Text replies print it as 4 uppercase hex digits;
binary replies store it little-endian.
"""

from __future__ import annotations


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16/ARC of ``data``, continuing from ``crc`` (0 to start)."""
    table = _TABLE
    for b in bytes(data):
        crc = (crc >> 8) ^ table[(crc ^ b) & 0xFF]
    return crc


def crc_hex(data: bytes) -> bytes:
    """The 4 uppercase hex digits the device appends to a text payload."""
    return b"%04X" % crc16(data)
