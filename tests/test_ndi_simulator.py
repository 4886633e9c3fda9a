"""The simulated tracker's firmware core (sans-I/O): replies byte for byte."""

from __future__ import annotations

import numpy as np
import pytest

from devices.ndi import rom as romlib
from devices.ndi.commands import Command
from devices.ndi.crc import crc16
from devices.ndi.simulator import SimConfig, ToolTruth, TrackerCore, reply
from devices.ndi.tracking import parse_bx, parse_tx

OKAY = b"OKAYA896\r"


def _run(core: TrackerCore, *cmds: Command | bytes, now: float = 0.0) -> list[bytes]:
    out: list[bytes] = []
    for c in cmds:
        out += core.receive(c.encode() if isinstance(c, Command) else c, now)
    return out


def _pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, 0.1, -1.5)
    return T


def _loaded_core(**cfg: object) -> tuple[TrackerCore, dict[str, np.ndarray | None]]:
    truth: dict[str, np.ndarray | None] = {
        "RAMS-TOOL-01": _pose(0.0),
        "RAMS-HEAD-01": _pose(0.1),
        "RAMS-REF-01": None,
    }
    core = TrackerCore(lambda tid, t: truth.get(tid), SimConfig(seed=3, **cfg))  # type: ignore[arg-type]
    assert _run(core, Command("INIT")) == [OKAY]
    for i, stem in enumerate(("tool", "patient", "reference"), start=1):
        assert _run(core, Command("PHRQ", "*********1****")) == [reply(b"%02X" % i)]
        data = romlib.synthetic_rom_path(stem).read_bytes()
        cmds = romlib.pvwr_commands(i, data)
        assert len(cmds) == 12  # 752 bytes -> ceil(752/64) chunks
        assert _run(core, *reversed(cmds)) == [OKAY] * 12  # any order
        assert _run(core, Command("PINIT", f"{i:02X}"), Command("PENA", f"{i:02X}D")) == [OKAY] * 2
    return core, truth


def test_spec_replies_for_init_apirev_and_empty_phsr() -> None:
    core = TrackerCore()
    assert _run(core, b"INIT:E3A5\r") == [OKAY]
    assert _run(core, b"APIREV:443E\r") == [b"G.001.0056001\r"]
    assert _run(core, b"PHSR:00" + b"%04X" % crc16(b"PHSR:00") + b"\r") == [b"001414\r"]


def test_bad_crc_unknown_command_and_bare_cr() -> None:
    core = TrackerCore()
    assert _run(core, b"INIT:E3A6\r") == [b"ERROR046802\r"]
    assert _run(core, b"FOO:" + b"%04X" % crc16(b"FOO:") + b"\r") == [b"ERROR016BC2\r"]
    assert _run(core, b"\r") == [b"ERROR016BC2\r"]


def test_space_form_and_lowercase_hex() -> None:
    core = TrackerCore()
    assert _run(core, b"INIT \r") == [OKAY]
    assert _run(core, b"PHRQ *********1****\r") == [reply(b"01")]
    data = romlib.synthetic_rom_path("tool").read_bytes()
    for c in romlib.pvwr_commands(1, data):
        line = f"PVWR {c.params.lower()}\r".encode()
        assert _run(core, line) == [OKAY]
    assert _run(core, b"pinit:01" + b"%04x" % crc16(b"pinit:01") + b"\r") == [OKAY]
    assert _run(core, b"PENA 01d\r") == [OKAY]
    assert core.handles[1].tool_id == "RAMS-TOOL-01"


def test_sixteen_padded_chunks_as_ndicapi_sends() -> None:
    core = TrackerCore()
    _run(core, Command("INIT"), Command("PHRQ", "*********1****"))
    cmds = romlib.pvwr_commands(1, romlib.synthetic_rom_path("hmd").read_bytes(), True)
    assert len(cmds) == 16 and cmds[-1].params[2:6] == "03C0"
    assert _run(core, *cmds) == [OKAY] * 16
    assert core.handles[1].tool_id == "RAMS-HOLO-01"


def test_port_handle_errors() -> None:
    core = TrackerCore(config=SimConfig(max_handles=2))
    _run(core, Command("INIT"))
    assert _run(core, Command("PINIT", "05")) == [reply(b"ERROR2B")]
    _run(core, Command("PHRQ", "*********1****"), Command("PHRQ", "*********1****"))
    assert _run(core, Command("PHRQ", "*********1****")) == [reply(b"ERROR2D")]
    assert _run(core, Command("PINIT", "01")) == [reply(b"ERROR0D")]  # no PVWR
    assert _run(core, Command("PENA", "01D")) == [reply(b"ERROR0E")]
    assert _run(core, Command("PVWR", "01" + "0010" + "00" * 64)) == [reply(b"ERROR23")]
    assert _run(core, Command("PHSR", "00")) == [reply(b"020100002000")]
    assert _run(core, Command("PHF", "02"), Command("PHSR", "00")) == [OKAY, reply(b"0101000")]


def test_phsr_states_and_phinf() -> None:
    core, _ = _loaded_core()
    assert _run(core, Command("PHSR", "04")) == [reply(b"03" + b"01031" + b"02031" + b"03031")]
    assert _run(core, Command("PHSR", "02")) == [reply(b"00")]
    info = _run(core, Command("PHINF", "010005"))[0]
    assert info[:2] == b"02" and b"RAMS-TOOL-01" in info
    assert _run(core, Command("PHINF", "090001")) == [reply(b"UNOCCUPIED")]


def test_setup_refused_while_tracking() -> None:
    core, _ = _loaded_core()
    assert _run(core, Command("TSTART")) == [OKAY]
    assert _run(core, Command("PHRQ", "*********1****")) == [reply(b"ERROR0C")]
    assert _run(core, Command("PINIT", "01")) == [reply(b"ERROR0C")]
    assert _run(core, Command("TSTOP"), Command("TX", "0801")) == [OKAY, reply(b"ERROR0C")]


def test_tx_and_bx_report_truth_within_noise() -> None:
    core, truth = _loaded_core(noise_rms_m=0.25e-3)
    _run(core, Command("TSTART"))
    tx = _run(core, Command("TX", "0801"), now=1.0)[0]
    r = parse_tx(tx[:-5], 0x0801)
    bx = _run(core, Command("BX", "0801"), now=1.0)[0]
    b = parse_bx(bx[6:-2], 0x0801)
    for rep in (r, b):
        assert [t.state for t in rep.tools] == ["valid", "valid", "missing"]
        for t, key in zip(rep.tools[:2], ("RAMS-TOOL-01", "RAMS-HEAD-01"), strict=True):
            T, ref = t.matrix(), truth[key]
            assert T is not None and ref is not None
            assert np.linalg.norm(T[:3, 3] - ref[:3, 3]) < 2e-3  # 8 sigma of 0.25 mm RMS
            assert t.frame_number == 60  # 1 s at 60 Hz
    # same measurement polled twice: same frame, same pose (SKS issue #90 behaviour)
    assert r.tools[0].position_m == pytest.approx(b.tools[0].position_m, abs=1e-5)


def test_frame_counter_and_measurement_rate_are_separate() -> None:
    core, _ = _loaded_core(frame_rate_hz=60.0, measurement_rate_hz=20.0)
    _run(core, Command("TSTART", "80"), now=10.0)  # 80: reset the frame counter
    frames = []
    for k in range(7):
        bx = _run(core, Command("BX", "0801"), now=10.0 + k / 60 + 1e-4)[0]
        frames.append(parse_bx(bx[6:-2], 0x0801).tools[0].frame_number)
    assert frames == [0, 0, 0, 3, 3, 3, 6]  # new poses every 3 counts (Vicra at 20 Hz)


def test_visibility_and_option_0800() -> None:
    vis = {"RAMS-TOOL-01": "out_of_volume", "RAMS-HEAD-01": "partial"}
    core = TrackerCore(
        lambda tid, t: ToolTruth(_pose(0.0), vis[tid]) if tid in vis else None,  # type: ignore[arg-type]
        SimConfig(seed=1),
    )
    _run(core, Command("INIT"))
    for i, stem in enumerate(("tool", "patient"), start=1):
        _run(core, Command("PHRQ", "*********1****"))
        _run(core, *romlib.pvwr_commands(i, romlib.synthetic_rom_path(stem).read_bytes()))
        _run(core, Command("PINIT", f"{i:02X}"), Command("PENA", f"{i:02X}D"))
    _run(core, Command("TSTART"))
    without = parse_tx(_run(core, Command("TX", "0001"))[0][:-5], 0x0001)
    assert without.tools[0].state == "missing" and without.tools[0].port_status.out_of_volume
    assert without.tools[1].state == "valid"
    assert without.tools[1].port_status.partially_out_of_volume
    with_all = parse_tx(_run(core, Command("TX", "0801"))[0][:-5], 0x0801)
    assert with_all.tools[0].state == "valid" and with_all.tools[0].port_status.out_of_volume


def test_comm_changes_rate_and_break_resets() -> None:
    core, _ = _loaded_core()
    assert _run(core, Command("COMM", "50000")) == [OKAY]
    assert core.baud == 115200
    assert _run(core, Command("COMM", "90000")) == [reply(b"ERROR06")]
    assert core.on_break(1.0) == [b"RESETBE6F\r"]
    assert core.baud == 9600 and core.handles == {} and core.mode.value == "reset"
    core.muted = True
    assert core.on_break(2.0) == []
    assert _run(core, Command("INIT")) == []
