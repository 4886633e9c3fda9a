"""Passive tool definition files (``.rom``): read, check, chunk for PVWR, and make synthetic ones.

The real format is undocumented (spec ndi.md §3.3). What is known: a file starts with ``NDI\\0``,
SKS's 8700339.rom is 752 bytes, with the ASCII manufacturer ``NDI`` at 0x244 and the part number at
0x250. The files in ``devices/ndi/roms/`` are SYNTHETIC: they have that size and those fields, and
our own marker block (``SYNTHETIC_TAG`` at 0x10, a marker count and float32 xyz in mm), so the
simulator can tell tools apart by part number and PVWR chunking is exercised as for real files.
They are not valid tool definitions for a real tracker.
"""

from __future__ import annotations

import struct
from pathlib import Path

from devices.ndi.commands import Command
from devices.ndi.errors import NdiLocalError

ROM_SIZE = 752
MAX_ROM = 1024  # ndicapi pads to 1024 and sends 16 chunks (spec §3.3)
CHUNK = 64
MAGIC = b"NDI\x00"
MANUFACTURER_AT = 0x244
PART_NUMBER_AT = 0x250
PART_NUMBER_LEN = 20
SYNTHETIC_TAG = b"RAMSD-SYNTHETIC"
ROMS_DIR = Path(__file__).parent / "roms"

#: the synthetic tools shipped in roms/: file stem -> (part number, marker geometry in mm)
SYNTHETIC_TOOLS: dict[str, tuple[str, tuple[tuple[float, float, float], ...]]] = {
    "patient": ("RAMS-HEAD-01", ((0, 0, 0), (0, 50, 0), (40, 85, 0), (-35, 120, 0))),
    "clicker": ("RAMS-CLICK-01", ((0, 0, 0), (0, 60, 0), (35, 95, 0), (-30, 135, 0))),
    "tool": ("RAMS-TOOL-01", ((0, 0, 0), (0, 45, 0), (50, 80, 0), (-40, 110, 0))),
    "hmd": ("RAMS-HOLO-01", ((0, 0, 0), (0, 70, 0), (45, 100, 0), (-45, 140, 0))),
    "reference": ("RAMS-REF-01", ((0, 0, 0), (0, 55, 0), (55, 90, 0), (-50, 100, 0))),
    "spare": ("RAMS-SPARE-01", ((0, 0, 0), (0, 65, 0), (30, 105, 0), (-55, 125, 0))),
}


def make_synthetic_rom(part_number: str, markers: tuple[tuple[float, float, float], ...]) -> bytes:
    if len(part_number) > PART_NUMBER_LEN:
        raise ValueError("part number longer than 20 characters")
    rom = bytearray(ROM_SIZE)
    rom[0:4] = MAGIC
    rom[0x10 : 0x10 + len(SYNTHETIC_TAG)] = SYNTHETIC_TAG
    rom[0x20] = len(markers)
    for i, m in enumerate(markers):
        struct.pack_into("<3f", rom, 0x24 + 12 * i, *m)
    rom[MANUFACTURER_AT : MANUFACTURER_AT + 3] = b"NDI"
    pn = part_number.encode("ascii").ljust(PART_NUMBER_LEN, b" ")
    rom[PART_NUMBER_AT : PART_NUMBER_AT + PART_NUMBER_LEN] = pn
    return bytes(rom)


def part_number(rom: bytes) -> str | None:
    """The part number at 0x250, or None if the image does not look like a tool definition."""
    if len(rom) < PART_NUMBER_AT + PART_NUMBER_LEN or rom[:4] != MAGIC:
        return None
    raw = rom[PART_NUMBER_AT : PART_NUMBER_AT + PART_NUMBER_LEN].split(b"\x00")[0]
    text = raw.decode("ascii", "replace").strip()
    return text or None


def load_rom(path: str | Path) -> bytes:
    """Read and check a .rom file (validated one by one, spec summary)."""
    p = Path(path)
    data = p.read_bytes()
    if not data or len(data) > MAX_ROM:
        raise NdiLocalError(f"{p}: a tool definition is 1..{MAX_ROM} bytes, this is {len(data)}")
    if data[:4] != MAGIC:
        raise NdiLocalError(f"{p}: not a tool definition file (no NDI header)")
    return data


def pvwr_commands(handle: int, rom: bytes, pad_to_1024: bool = False) -> list[Command]:
    """PVWR commands for ``rom``: ceil(size/64) chunks (SAW/MITK), or 16 as ndicapi does."""
    if not 0 <= handle <= 0xFF:
        raise NdiLocalError(f"port handle {handle} out of range")
    size = MAX_ROM if pad_to_1024 else -(-len(rom) // CHUNK) * CHUNK
    data = rom.ljust(size, b"\x00")
    return [
        Command("PVWR", f"{handle:02X}{addr:04X}{data[addr : addr + CHUNK].hex().upper()}")
        for addr in range(0, size, CHUNK)
    ]


def write_synthetic_roms(directory: Path = ROMS_DIR) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for stem, (pn, markers) in SYNTHETIC_TOOLS.items():
        p = directory / f"{stem}.rom"
        p.write_bytes(make_synthetic_rom(pn, markers))
        out.append(p)
    return out


def synthetic_rom_path(stem: str) -> Path:
    return ROMS_DIR / f"{stem}.rom"


if __name__ == "__main__":  # regenerate devices/ndi/roms/
    write_synthetic_roms()
