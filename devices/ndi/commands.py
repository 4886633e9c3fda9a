"""Commands: the host encodes the colon form with CRC; the device parses either form.

Spec ndi.md §1.1: ``NAME:`` + parameters + 4 uppercase hex CRC + CR (CRC over everything from the
first letter of the name through the last parameter, colon included), or the space form
``NAME `` + parameters + CR without CRC. Parameters are fixed-width fields; hex may be any case.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from devices.ndi.crc import crc16
from devices.ndi.errors import NdiLocalError

_NAME = re.compile(rb"^[A-Z0-9]{1,8}$")
_HEX = frozenset(b"0123456789abcdefABCDEF")
MAX_COMMAND = 1024  # bytes on the wire; longer is ERROR02 on the device


@dataclass(frozen=True)
class Command:
    """One host command. ``params`` is the concatenated fixed-width parameter string."""

    name: str
    params: str = ""

    def encode(self) -> bytes:
        """Colon form with CRC: ``Command("TX", "0801").encode() == b"TX:0801C19B\\r"``."""
        name = self.name.encode("ascii", "replace")
        if not _NAME.match(name):
            raise NdiLocalError(f"invalid command name {self.name!r}")
        try:
            params = self.params.encode("ascii")
        except UnicodeEncodeError:
            raise NdiLocalError(f"{self.name} parameters must be ASCII") from None
        if any(b < 0x20 or b > 0x7E for b in params):
            raise NdiLocalError(f"{self.name} parameters contain control characters")
        body = name + b":" + params
        wire = body + b"%04X\r" % crc16(body)
        if len(wire) > MAX_COMMAND:
            raise NdiLocalError(f"{self.name} command is {len(wire)} bytes (max {MAX_COMMAND})")
        return wire


@dataclass(frozen=True)
class ParsedCommand:
    """Device side: what a command line said. ``crc_ok`` is None for the space form."""

    name: str
    params: str
    crc_ok: bool | None


def parse_command_line(line: bytes) -> ParsedCommand | None:
    """Parse one command line without its CR. None when it has no command name at all."""
    m = re.match(rb"^([A-Za-z0-9]+)([: ]?)(.*)$", line, re.DOTALL)
    if m is None or not m.group(1):
        return None
    name = m.group(1).upper().decode("ascii")
    sep = m.group(2)
    rest = m.group(3)
    if sep == b":":
        if len(rest) < 4:
            return ParsedCommand(name, "", False)
        tail = rest[-4:]
        if not all(c in _HEX for c in tail):
            return ParsedCommand(name, "", False)
        ok = int(tail, 16) == crc16(line[:-4])
        return ParsedCommand(name, rest[:-4].decode("ascii", "replace"), ok)
    return ParsedCommand(name, rest.decode("ascii", "replace"), None)
