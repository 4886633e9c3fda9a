"""Errors, typed by blame.

* :class:`NdiLocalError`: our misuse of the API (a command the state forbids, a second request
  while one is outstanding, parameters that cannot be encoded). Nothing was sent.
* :class:`NdiRemoteError`: what the device (or the line) did. :class:`NdiDeviceError` is an
  ``ERRORxx`` reply, carrying the Combined API's meaning of the code (spec ndi.md §1.5);
  :class:`NdiProtocolError` is a reply we cannot accept (bad CRC, garbage, truncated or oversized
  binary frame, a reply that does not fit the command); :class:`NdiTimeout` is silence.
"""

from __future__ import annotations

ERROR_MEANINGS: dict[int, str] = {
    0x01: "invalid command",
    0x02: "command too long",
    0x03: "command too short",
    0x04: "bad CRC in command",
    0x05: "timeout on command execution",
    0x06: "unable to set new COMM parameters",
    0x07: "wrong number of parameters",
    0x08: "invalid port handle",
    0x09: "invalid tracking priority (must be S, D or B)",
    0x0A: "invalid LED",
    0x0B: "invalid LED state (must be B, F or S)",
    0x0C: "command invalid in the current mode",
    0x0D: "no tool assigned to port handle",
    0x0E: "port handle not initialized",
    0x0F: "port handle not enabled",
    0x10: "system not initialized",
    0x11: "unable to stop tracking",
    0x12: "unable to start tracking",
    0x13: "unable to initialize tool-in-port (tool/SROM fault)",
    0x14: "invalid position-sensor characterization parameters",
    0x15: "unable to initialize the system",
    0x16: "unable to start diagnostic mode",
    0x17: "unable to stop diagnostic mode",
    0x18: "unable to determine environmental IR",
    0x19: "unable to read firmware version",
    0x1A: "internal system error",
    0x1B: "unable to initialize IR diagnostics",
    0x1C: "unable to set marker firing signature",
    0x1D: "unable to search SROM IDs",
    0x1E: "unable to read SROM",
    0x1F: "unable to write SROM",
    0x20: "unable to select SROM",
    0x21: "tool current test failed",
    0x22: "no camera parameters for this volume/marker wavelength",
    0x23: "command parameter out of range",
    0x24: "unable to select volume",
    0x25: "unable to determine feature list",
    0x28: "too many tools enabled / too many frames / tool type unsupported",
    0x2A: "no memory (heap full)",
    0x2B: "port handle not allocated",
    0x2C: "port handle has become unoccupied",
    0x2D: "all port handles allocated",
    0x2E: "incompatible firmware versions",
    0x2F: "invalid port description",
    0x30: "port already assigned a handle",
    0x32: "invalid operation for the device on this handle",
    0x33: "feature not available",
    0x34: "user parameter does not exist",
    0x35: "invalid value type",
    0x36: "parameter value out of range",
    0x37: "parameter index out of range",
    0x38: "parameter size incorrect",
    0x39: "permission denied",
    0x3B: "file not found",
    0x3C: "error writing file",
    0x3D: "error reading or removing file",
    0x40: "tool definition file error (CRC/format)",
    0x41: "tool characteristics not supported (too many markers, faces, groups)",
    0x42: "required device not present",
    0xF1: "too much environmental infrared",
    0xF4: "unable to erase flash",
    0xF5: "unable to write flash",
    0xF6: "unable to read flash",
}

WARNING_MEANINGS: dict[int, str] = {
    0x00: "warning (no code)",
    0x01: "possible hardware fault",
    0x02: "tool violates unique-geometry constraints",
    0x03: "tool incompatible with other loaded tools",
    0x04: "tool incompatible with other loaded tools and violates design constraints",
    0x05: "tool defines no marker wavelength, default used",
}


def error_meaning(code: int) -> str:
    return ERROR_MEANINGS.get(code, "reserved error code")


class NdiError(Exception):
    """Base of every NDI error."""


class NdiLocalError(NdiError):
    """Our misuse: nothing was sent to the device."""


class NdiRemoteError(NdiError):
    """The device or the line did something we cannot accept."""


class NdiDeviceError(NdiRemoteError):
    """The device answered ``ERRORxx``."""

    def __init__(self, code: int, command: str = "") -> None:
        self.code = code
        self.command = command
        self.meaning = error_meaning(code)
        where = f" to {command}" if command else ""
        super().__init__(f"ERROR{code:02X}{where}: {self.meaning}")


class NdiProtocolError(NdiRemoteError):
    """A reply that breaks the framing or does not fit the command (bad CRC, garbage, ...)."""

    def __init__(self, reason: str, kind: str = "garbage") -> None:
        self.kind = kind  # "bad_crc" | "garbage" | "truncated" | "oversized" | "unexpected"
        super().__init__(reason)


class NdiTimeout(NdiRemoteError):
    """No (complete) reply within the command's deadline."""
