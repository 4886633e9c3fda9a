"""The one table that decides the tracker's mode, shared by the host codec and the simulator.

The device has three modes (spec ndi.md §2, §3.1, §4.1): ``RESET`` after power-on or a break
(9600 baud, not initialised), ``SETUP`` after INIT (port handles may be set up), ``TRACKING``
after TSTART. ``TRANSITIONS[(mode, command)]`` is the mode after a successful reply; a command
absent for a mode is refused by the device with ``REFUSAL[mode]`` (``ERROR10`` "system not
initialized" before INIT, ``ERROR0C`` "invalid in the current mode" otherwise), and the host
codec refuses to send it (:class:`~devices.ndi.errors.NdiLocalError`).

A break (or a ``RESET`` reply) takes any mode back to ``RESET``; that is not a command and is
handled by :func:`after_reset`.
"""

from __future__ import annotations

import enum


class Mode(enum.Enum):
    RESET = "reset"
    SETUP = "setup"
    TRACKING = "tracking"


#: commands that only query or change line settings: allowed in every mode that lists them
_ANY_MODE = ("VER", "APIREV", "BEEP", "GETINFO", "RESET")
_SETUP_ONLY = ("COMM", "PHRQ", "PVWR", "PINIT", "PENA", "PHSR", "PHINF", "PDIS", "PHF", "IRATE")
_TRACKING_ONLY = ("TX", "BX")

TRANSITIONS: dict[tuple[Mode, str], Mode] = {
    # before INIT: line set-up and identification only (spec §2.2 "accepted before INIT")
    **{(Mode.RESET, c): Mode.RESET for c in ("VER", "APIREV", "BEEP", "GETINFO", "COMM")},
    (Mode.RESET, "RESET"): Mode.RESET,
    (Mode.RESET, "INIT"): Mode.SETUP,
    # initialised, not tracking: port handles, COMM, TSTART
    **{(Mode.SETUP, c): Mode.SETUP for c in _ANY_MODE + _SETUP_ONLY},
    (Mode.SETUP, "RESET"): Mode.RESET,
    (Mode.SETUP, "INIT"): Mode.SETUP,
    (Mode.SETUP, "TSTART"): Mode.TRACKING,
    # tracking: TX/BX, TSTOP; INIT leaves tracking (spec §2.3)
    **{(Mode.TRACKING, c): Mode.TRACKING for c in _ANY_MODE + _TRACKING_ONLY},
    (Mode.TRACKING, "RESET"): Mode.RESET,
    (Mode.TRACKING, "INIT"): Mode.SETUP,
    (Mode.TRACKING, "TSTOP"): Mode.SETUP,
}

REFUSAL: dict[Mode, int] = {Mode.RESET: 0x10, Mode.SETUP: 0x0C, Mode.TRACKING: 0x0C}

COMMANDS: frozenset[str] = frozenset(c for _, c in TRANSITIONS)
"""Every command this table knows; any other name is answered ``ERROR01`` by the simulator."""


def allowed(mode: Mode, command: str) -> bool:
    return (mode, command) in TRANSITIONS


def next_mode(mode: Mode, command: str) -> Mode:
    """The mode after a successful reply to ``command``; KeyError if the mode forbids it."""
    return TRANSITIONS[(mode, command)]


def after_reset() -> Mode:
    return Mode.RESET


def mermaid() -> str:
    """The state diagram of README.md, generated from the table (a test keeps them in sync)."""
    lines = ["stateDiagram-v2", "    [*] --> reset: power-on / break"]
    edges: dict[tuple[Mode, Mode], list[str]] = {}
    for (a, c), b in TRANSITIONS.items():
        if a != b:
            edges.setdefault((a, b), []).append(c)
    for (a, b), cmds in sorted(edges.items(), key=lambda kv: (kv[0][0].value, kv[0][1].value)):
        lines.append(f"    {a.value} --> {b.value}: {' / '.join(sorted(cmds))}")
    for m in Mode:
        stay = sorted(c for (a, c), b in TRANSITIONS.items() if a == m and b == m)
        lines.append(f"    note right of {m.value}: stays on {', '.join(stay)}")
    lines.append("    setup --> reset: break")
    lines.append("    tracking --> reset: break")
    return "\n".join(lines)
