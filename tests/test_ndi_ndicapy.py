"""Interop: PyPI ndicapi (module ndicapy, PLUS's client) drives our simulator's pty."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from devices.ndi import rom as romlib
from devices.ndi.sim_server import SimServer
from devices.ndi.simulator import SimConfig, TrackerCore

pytest.importorskip("ndicapy")

PEER = Path(__file__).with_name("ndi_ndicapy_peer.py")
NOISE = 0.25e-3
PARTS = ("RAMS-TOOL-01", "RAMS-HEAD-01", "RAMS-CLICK-01", "RAMS-REF-01")


def _truth() -> dict[str, np.ndarray | None]:
    out: dict[str, np.ndarray | None] = {}
    for i, pn in enumerate(("RAMS-TOOL-01", "RAMS-HEAD-01", "RAMS-CLICK-01")):
        a = 0.4 * (i + 1)
        T = np.eye(4)
        T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
        T[:3, 3] = (-0.1 + 0.1 * i, 0.05, -1.45)
        out[pn] = T
    out["RAMS-REF-01"] = None  # occluded
    return out


def _quat_to_R(q0: float, qx: float, qy: float, qz: float) -> np.ndarray:
    n = np.sqrt(q0 * q0 + qx * qx + qy * qy + qz * qz)
    w, x, y, z = q0 / n, qx / n, qy / n, qz / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_ndicapy_drives_the_simulator_pty() -> None:
    truth = _truth()
    core = TrackerCore(lambda tid, t: truth.get(tid), SimConfig(noise_rms_m=NOISE, seed=7))
    stems = ("tool", "patient", "clicker", "reference")
    roms = [str(romlib.synthetic_rom_path(s)) for s in stems]
    with SimServer(core, break_silence=0.3) as srv:
        proc = subprocess.run(
            [sys.executable, str(PEER), srv.slave_path, *roms],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert "error" not in out, out
    assert out["probe"] == 0
    assert (out["init"], out["apirev"], out["comm"]) == ("OKAY", "G.001.005", "OKAY")
    assert out["handles"] == [1, 2, 3, 4]
    assert out["phsr02"] == "04" + "01001" + "02001" + "03001" + "04001"
    assert out["phsr03"] == "04" + "01011" + "02011" + "03011" + "04011"
    assert out["tstart"] == "OKAY" and out["tstop"] == "OKAY"
    # 3 visible + 1 missing: body length 1 + 3*42 + 10 + 2 = 0x8B, ndicapy issue #46 reproduced
    assert out["bx_quirk"] is not None and "UnicodeDecodeError" in out["bx_quirk"]
    assert core.baud == 115200  # the host followed COMM (checked through the pty's termios)
    for reply in ("tx", "bx"):
        for h, pn in enumerate(PARTS, start=1):
            rec = out[reply][str(h)]
            assert rec["port_status"] == 0x31
            assert rec["frame"] >= 0
            T = truth[pn]
            if T is None:
                assert rec["transform"] == "MISSING"
                continue
            q0, qx, qy, qz, tx, ty, tz, err = rec["transform"]
            pos = np.array([tx, ty, tz]) * 1e-3
            assert np.linalg.norm(pos - T[:3, 3]) < 8 * NOISE, (reply, h)
            R = _quat_to_R(q0, qx, qy, qz)
            angle = np.arccos(np.clip((np.trace(R.T @ T[:3, :3]) - 1) / 2, -1, 1))
            assert angle < 0.01, (reply, h)  # radians; noise is ~0.003 rad per axis
            assert 0 < err < 1.0  # mm RMS


def test_ndicapy_probe_resets_a_tracker_left_at_another_rate() -> None:
    """Its INIT at 9600 goes unheard; ndicapy flushes and breaks; the pty heuristic: RESET."""
    core = TrackerCore(config=SimConfig(seed=1))
    core.baud = 115200  # as a previous session left it
    with SimServer(core, break_silence=0.3) as srv:
        proc = subprocess.run(
            [sys.executable, str(PEER), "--probe-only", srv.slave_path],
            capture_output=True,
            text=True,
            timeout=60,
        )
        breaks = srv.counters["breaks"]
        dropped = srv.counters["wrong_baud_bytes"]
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {"probe": 0}
    assert dropped > 0 and breaks >= 1
    assert core.baud == 9600
