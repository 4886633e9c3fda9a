"""The ndicapy (PyPI ``ndicapi``) side of the interop test, run in its own process.

ndicapy's ``ndiProbe`` and ``ndiPVWRFromFile`` hold the GIL while they block on the port, so the
client cannot share a process with a Python-thread simulator. Usage:
``python tests/ndi_ndicapy_peer.py <pty path> <rom> [<rom> ...]``; prints one JSON object.
"""

from __future__ import annotations

import json
import sys
from typing import Any

import ndicapy


def main(path: str, roms: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {"probe": ndicapy.ndiProbe(path)}
    dev = ndicapy.ndiOpen(path)
    if dev is None:
        out["error"] = "ndiOpen failed"
        return out
    try:
        out["init"] = ndicapy.ndiCommand(dev, "INIT:")
        out["apirev"] = ndicapy.ndiCommand(dev, "APIREV:")
        out["comm"] = ndicapy.ndiCommand(dev, "COMM:50000")
        handles = []
        for rom in roms:
            ndicapy.ndiCommand(dev, "PHRQ:*********1****")
            h = ndicapy.ndiGetPHRQHandle(dev)
            if ndicapy.ndiPVWRFromFile(dev, h, rom) != 0:
                out["error"] = f"PVWR failed for {rom}: {ndicapy.ndiGetError(dev):#x}"
                return out
            handles.append(h)
        out["phsr02"] = ndicapy.ndiCommand(dev, "PHSR:02")
        for h in handles:
            out[f"pinit{h}"] = ndicapy.ndiCommand(dev, f"PINIT:{h:02X}")
        out["phsr03"] = ndicapy.ndiCommand(dev, "PHSR:03")
        for h in handles:
            out[f"pena{h}"] = ndicapy.ndiCommand(dev, f"PENA:{h:02X}D")
        out["handles"] = handles
        out["tstart"] = ndicapy.ndiCommand(dev, "TSTART:")
        ndicapy.ndiCommand(dev, "TX:0801")
        out["tx"] = {
            str(h): {
                "transform": ndicapy.ndiGetTXTransform(dev, bytes([h])),
                "port_status": ndicapy.ndiGetTXPortStatus(dev, bytes([h])),
                "frame": ndicapy.ndiGetTXFrame(dev, bytes([h])),
            }
            for h in handles
        }
        try:
            ndicapy.ndiCommand(dev, "BX:0801")
            out["bx_quirk"] = None
        except UnicodeDecodeError as e:  # spec §6.1: >= 3 visible tools -> length byte >= 0x80
            out["bx_quirk"] = f"UnicodeDecodeError: {e}"
        out["bx"] = {
            str(h): {
                "transform": ndicapy.ndiGetBXTransform(dev, bytes([h])),
                "port_status": ndicapy.ndiGetBXPortStatus(dev, bytes([h])),
                "frame": ndicapy.ndiGetBXFrame(dev, bytes([h])),
            }
            for h in handles
        }
        out["tstop"] = ndicapy.ndiCommand(dev, "TSTOP:")
    except OSError as e:
        out["error"] = f"OSError: {e}"
    finally:
        ndicapy.ndiClose(dev)
    return out


if __name__ == "__main__":
    if sys.argv[1] == "--probe-only":  # ndiProbe alone (its break/RESET path)
        print(json.dumps({"probe": ndicapy.ndiProbe(sys.argv[2])}))
    else:
        print(json.dumps(main(sys.argv[1], sys.argv[2:])))
