"""The firmware's C codec (clients/clicker_fw/clicker_packet.c), compiled with gcc on the host,
checked byte for byte against the Python codec, hashlib, hmac, and the RFC 4231 vectors."""

from __future__ import annotations

import hashlib
import hmac
import random
import re
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from devices.clicker.codec import ClickerEncodeError, ClickerSample, encode
from protocol import clicker as wire

FW = Path(__file__).resolve().parent.parent / "clients" / "clicker_fw"
GCC = shutil.which("gcc")


class CHost:
    """The compiled host driver, one line in, one line out."""

    def __init__(self, exe: Path) -> None:
        self.proc = subprocess.Popen(
            [str(exe)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1
        )

    def ask(self, line: str) -> str:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        return self.proc.stdout.readline().strip()

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def c(tmp_path_factory: pytest.TempPathFactory) -> Iterator[CHost]:
    if GCC is None:
        pytest.skip("gcc not found on PATH: cannot build the C codec")
    out = tmp_path_factory.mktemp("clicker_c") / "clicker_host"
    cmd = [
        str(GCC),
        "-std=c99",
        "-Wall",
        "-Wextra",
        "-Wpedantic",
        "-Wconversion",
        "-Werror",
        "-O2",
        "-o",
        str(out),
        str(FW / "host" / "clicker_host.c"),
        str(FW / "clicker_packet.c"),
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"gcc failed:\n{r.stderr}"
    host = CHost(out)
    yield host
    host.close()


def hx(b: bytes) -> str:
    return b.hex() if b else "-"


# RFC 4231 section 4: (key, data, HMAC-SHA-256 hex; test case 5 is truncated to 128 bits).
RFC4231 = [
    (
        b"\x0b" * 20,
        b"Hi There",
        "b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7",
    ),
    (
        b"Jefe",
        b"what do ya want for nothing?",
        "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843",
    ),
    (
        b"\xaa" * 20,
        b"\xdd" * 50,
        "773ea91e36800e46854db8ebd09181a72959098b3ef8c122d9635514ced565fe",
    ),
    (
        bytes(range(1, 26)),
        b"\xcd" * 50,
        "82558a389a443c0ea4cc819899f2083a85f0faa3e578f8077a2e3ff46729665b",
    ),
    (b"\x0c" * 20, b"Test With Truncation", "a3b6167473100ee06e0c796c2955552b"),
    (
        b"\xaa" * 131,
        b"Test Using Larger Than Block-Size Key - Hash Key First",
        "60e431591ee0b67f0d8a26aacbf5b77f8e0bc6213728c5140546040f0ee37f54",
    ),
    (
        b"\xaa" * 131,
        b"This is a test using a larger than block-size key and a larger than block-size data."
        b" The key needs to be hashed before being used by the HMAC algorithm.",
        "9b09ffa71b942fcb27635fbcd5b0e944bfdc63644f0713938a7f51535c3a35e2",
    ),
]


@pytest.mark.parametrize(("key", "data", "expected"), RFC4231)
def test_rfc4231_vectors(c: CHost, key: bytes, data: bytes, expected: str) -> None:
    py = hmac.new(key, data, hashlib.sha256).hexdigest()
    assert py.startswith(expected)  # the table itself, against Python's hmac
    got = c.ask(f"hmac {hx(key)} {hx(data)}")
    assert got.startswith(expected)
    assert got == py


def test_sha256_all_padding_boundaries(c: CHost) -> None:
    rng = random.Random(4231)
    for n in [*range(0, 130), 191, 192, 193, 1000, 4095]:
        data = bytes(rng.getrandbits(8) for _ in range(n))
        assert c.ask(f"sha {hx(data)}") == hashlib.sha256(data).hexdigest(), n


def test_hmac_random_keys_and_messages(c: CHost) -> None:
    rng = random.Random(2104)
    for _ in range(150):
        key = bytes(rng.getrandbits(8) for _ in range(rng.choice([0, 1, 16, 32, 63, 64, 65, 200])))
        msg = bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 300)))
        assert c.ask(f"hmac {hx(key)} {hx(msg)}") == hmac.new(key, msg, "sha256").hexdigest()


KEY = bytes(range(1, 33))
VECTORS = [
    ClickerSample(258, 0x0A0B0C0D, 0x11223344, 1, -2, 4660, 87),  # the hand-built vector
    ClickerSample(1, 0, 0, 0, 0, 0, 0),
    ClickerSample(0xFFFF, 0xFFFFFFFF, 0xFFFFFFFF, 1, 32767, -32767, 100),
    ClickerSample(7, 1, 20, 0, -32767, 32767, 255),
    ClickerSample(42, 65536, 123456, 1, -1, 1, 50),
]


def enc_line(s: ClickerSample, key: bytes) -> str:
    return (
        f"enc {key.hex()} {s.device_id} {s.seq} {s.time_ms} {s.buttons} {s.joy_x} {s.joy_y} "
        f"{s.battery}"
    )


def test_encode_table_byte_for_byte(c: CHost) -> None:
    assert c.ask(enc_line(VECTORS[0], KEY)) == (
        "52434c4b0101020a0b0c0d1122334401fffe123457a04d7c12e3815f26b9e477c4c6208e73"
    )
    for s in VECTORS:
        got = bytes.fromhex(c.ask(enc_line(s, KEY)))
        assert len(got) == wire.DATAGRAM_SIZE
        assert got == encode(s, KEY), s


def test_encode_random_states_and_keys(c: CHost) -> None:
    rng = random.Random(7301)
    for _ in range(300):
        key = bytes(rng.getrandbits(8) for _ in range(rng.randint(16, 64)))
        s = ClickerSample(
            rng.randint(1, 0xFFFF),
            rng.getrandbits(32),
            rng.getrandbits(32),
            rng.randint(0, 1),
            rng.randint(-32767, 32767),
            rng.randint(-32767, 32767),
            rng.choice([*range(0, 101), 255]),
        )
        assert bytes.fromhex(c.ask(enc_line(s, key))) == encode(s, key)


@pytest.mark.parametrize(
    ("sample", "key"),
    [
        (ClickerSample(0, 1, 0, 0, 0, 0, 0), KEY),
        (ClickerSample(1, 1, 0, 2, 0, 0, 0), KEY),
        (ClickerSample(1, 1, 0, 0, -32768, 0, 0), KEY),
        (ClickerSample(1, 1, 0, 0, 0, -32768, 0), KEY),
        (ClickerSample(1, 1, 0, 0, 0, 0, 101), KEY),
        (ClickerSample(1, 1, 0, 0, 0, 0, 0), KEY[:15]),
        (ClickerSample(1, 1, 0, 0, 0, 0, 0), bytes(65)),
    ],
)
def test_encode_refuses_what_python_refuses(c: CHost, sample: ClickerSample, key: bytes) -> None:
    assert c.ask(enc_line(sample, key)) == "ERR"
    with pytest.raises(ClickerEncodeError):
        encode(sample, key)


def joy_reference(raw: int, centre: int, half: int, dead: int) -> int:
    d = raw - centre
    if half <= 0 or abs(d) <= dead:
        return 0
    v = abs(d) * 32767 // half * (1 if d > 0 else -1)  # truncation toward zero
    return max(-32767, min(32767, v))


def test_joystick_adc_mapping(c: CHost) -> None:
    cases = [(512, 512, 500, 4), (516, 512, 500, 4), (517, 512, 500, 4), (0, 512, 500, 4)]
    cases += [(1023, 512, 500, 4), (4095, 2048, 2000, 10), (100, 2048, 2000, 10), (5, 5, 0, 0)]
    rng = random.Random(3)
    cases += [(rng.randint(0, 4095), rng.randint(1500, 2500), 2000, 12) for _ in range(100)]
    for raw, centre, half, dead in cases:
        assert int(c.ask(f"joy {raw} {centre} {half} {dead}")) == joy_reference(
            raw, centre, half, dead
        )


def test_c_header_repeats_the_protocol_constants() -> None:
    """clicker_packet.h restates protocol/clicker.py (the one source of truth): same values."""
    text = (FW / "clicker_packet.h").read_text()
    defs = {
        m.group(1): m.group(2)
        for m in re.finditer(r"^#define (CLICKER_\w+) (0x[0-9A-Fa-f]+|\d+)\b", text, re.M)
    }
    got = {k: int(v, 0) for k, v in defs.items()}
    magic = bytes(got[f"CLICKER_MAGIC_{i}"] for i in range(4))
    assert magic == wire.MAGIC
    assert got["CLICKER_VERSION"] == wire.VERSION
    assert got["CLICKER_BODY_SIZE"] == wire.BODY_SIZE
    assert got["CLICKER_TAG_SIZE"] == wire.TAG_SIZE
    assert got["CLICKER_DEFAULT_PORT"] == wire.DEFAULT_PORT
    assert got["CLICKER_BUTTON_PRESS"] == wire.BUTTON_PRESS
    assert got["CLICKER_JOY_FULL_SCALE"] == wire.JOYSTICK_FULL_SCALE
    assert got["CLICKER_BATTERY_UNKNOWN"] == wire.BATTERY_UNKNOWN
    assert (got["CLICKER_KEY_MIN"], got["CLICKER_KEY_MAX"]) == (
        wire.KEY_MIN_BYTES,
        wire.KEY_MAX_BYTES,
    )
