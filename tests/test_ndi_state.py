"""The state table: every mode reachable, every forbidden command refused by both sides."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from devices.ndi import state as st
from devices.ndi.commands import Command
from devices.ndi.connection import NdiConnection
from devices.ndi.errors import NdiLocalError
from devices.ndi.simulator import TrackerCore, reply

_PARAMS = {
    "COMM": "00000",
    "PHRQ": "*********1****",
    "PVWR": "01" + "0000" + "00" * 64,
    "PINIT": "01",
    "PENA": "01D",
    "PDIS": "01",
    "PHF": "01",
    "PHSR": "00",
    "PHINF": "010001",
    "TX": "0801",
    "BX": "0801",
    "VER": "0",
    "BEEP": "1",
    "IRATE": "0",
    "GETINFO": "Features.Firmware.Version",
}


def test_every_mode_is_reachable_from_reset() -> None:
    seen = {st.Mode.RESET}
    frontier = [st.Mode.RESET]
    while frontier:
        m = frontier.pop()
        for (a, _), b in st.TRANSITIONS.items():
            if a == m and b not in seen:
                seen.add(b)
                frontier.append(b)
    assert seen == set(st.Mode)


def _core_in(mode: st.Mode) -> TrackerCore:
    core = TrackerCore()
    path = {
        st.Mode.RESET: [],
        st.Mode.SETUP: ["INIT"],
        st.Mode.TRACKING: ["INIT", "TSTART"],
    }[mode]
    for name in path:
        assert core.receive(Command(name).encode(), 0.0) == [reply(b"OKAY")]
    assert core.mode is mode
    return core


@pytest.mark.parametrize("mode", list(st.Mode))
@pytest.mark.parametrize("name", sorted(st.COMMANDS))
def test_forbidden_commands_are_refused_on_both_sides(mode: st.Mode, name: str) -> None:
    if st.allowed(mode, name):
        return
    conn = NdiConnection()
    conn.mode = mode
    with pytest.raises(NdiLocalError):
        conn.send(Command(name, _PARAMS.get(name, "")), 0.0)
    core = _core_in(mode)
    wire = f"{name}:{_PARAMS.get(name, '')}".encode()
    from devices.ndi.crc import crc_hex

    out = core.receive(wire + crc_hex(wire) + b"\r", 0.0)
    assert out == [reply(b"ERROR%02X" % st.REFUSAL[mode])]
    assert core.mode is mode


def test_refusal_codes_are_the_specs() -> None:
    assert st.REFUSAL == {st.Mode.RESET: 0x10, st.Mode.SETUP: 0x0C, st.Mode.TRACKING: 0x0C}


def test_readme_diagram_is_generated_from_the_table() -> None:
    readme = (Path(__file__).parents[1] / "devices" / "ndi" / "README.md").read_text()
    m = re.search(r"```mermaid\n(.*?)\n```", readme, re.DOTALL)
    assert m is not None, "README.md must contain the mermaid state diagram"
    assert m.group(1) == st.mermaid()
