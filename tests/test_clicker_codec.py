"""Clicker datagram codec: hand-built byte vectors (not only round trips), drops, fuzz."""

from __future__ import annotations

import hashlib
import hmac
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from devices.clicker.codec import (
    ClickerEncodeError,
    ClickerSample,
    Drop,
    DropReason,
    decode,
    decode_unverified,
    encode,
)
from devices.clicker.receiver import ClickerReceiver
from protocol import clicker as wire

KEY = bytes(range(1, 33))

# Built field by field from the layout table in protocol/clicker.py, by hand.
VECTOR_BODY = bytes.fromhex(
    "52434c4b"  # magic "RCLK"
    "01"  # version 1
    "0102"  # device id 0x0102 = 258
    "0a0b0c0d"  # seq
    "11223344"  # time_ms
    "01"  # buttons: press
    "fffe"  # joy_x = -2
    "1234"  # joy_y = 0x1234 = 4660
    "57"  # battery 87 %
)
VECTOR_SAMPLE = ClickerSample(258, 0x0A0B0C0D, 0x11223344, 1, -2, 4660, 87)
# HMAC-SHA256(KEY, VECTOR_BODY)[:16], recorded once from Python's hmac and checked below too.
VECTOR_TAG = bytes.fromhex("a04d7c12e3815f26b9e477c4c6208e73")


def test_layout_constants() -> None:
    assert wire.BODY_SIZE == 21
    assert wire.TAG_SIZE >= 8
    assert wire.DATAGRAM_SIZE == 37
    assert struct.calcsize(wire.BODY_FORMAT) == wire.BODY_SIZE


def test_vector_tag_is_truncated_hmac_sha256() -> None:
    full = hmac.new(KEY, VECTOR_BODY, hashlib.sha256).digest()
    assert full[:16] == VECTOR_TAG


def test_encode_matches_hand_built_vector() -> None:
    assert encode(VECTOR_SAMPLE, KEY) == VECTOR_BODY + VECTOR_TAG


def test_decode_hand_built_vector() -> None:
    s = decode(VECTOR_BODY + VECTOR_TAG, KEY)
    assert s == VECTOR_SAMPLE
    assert isinstance(s, ClickerSample)
    assert s.pressed
    assert s.deflection == pytest.approx((-2 / 32767, 4660 / 32767))
    assert s.battery_fraction == pytest.approx(0.87)


def test_battery_unknown() -> None:
    s = ClickerSample(1, 1, 0, 0, 0, 0, 255)
    d = decode(encode(s, KEY), KEY)
    assert isinstance(d, ClickerSample)
    assert d.battery_fraction is None


def test_extreme_values_round_trip() -> None:
    for s in (
        ClickerSample(1, 0, 0, 0, -32767, 32767, 0),
        ClickerSample(0xFFFF, 0xFFFFFFFF, 0xFFFFFFFF, 1, 32767, -32767, 100),
    ):
        assert decode(encode(s, KEY), KEY) == s


@pytest.mark.parametrize(
    "sample",
    [
        ClickerSample(0, 1, 0, 0, 0, 0, 0),  # device 0
        ClickerSample(1, 2**32, 0, 0, 0, 0, 0),
        ClickerSample(1, 1, 0, 2, 0, 0, 0),  # reserved button bit
        ClickerSample(1, 1, 0, 0, -32768, 0, 0),
        ClickerSample(1, 1, 0, 0, 0, 40000, 0),
        ClickerSample(1, 1, 0, 0, 0, 0, 101),
    ],
)
def test_encode_refuses_bad_fields(sample: ClickerSample) -> None:
    with pytest.raises(ClickerEncodeError):
        encode(sample, KEY)


def test_encode_refuses_bad_key() -> None:
    with pytest.raises(ClickerEncodeError):
        encode(VECTOR_SAMPLE, b"short")
    with pytest.raises(ClickerEncodeError):
        encode(VECTOR_SAMPLE, bytes(65))


def _flip(data: bytes, i: int) -> bytes:
    b = bytearray(data)
    b[i] ^= 0x01
    return bytes(b)


GOOD = VECTOR_BODY + VECTOR_TAG


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"", DropReason.EMPTY),
        (GOOD[:1], DropReason.SHORT),
        (GOOD[:-1], DropReason.SHORT),
        (GOOD + b"\x00", DropReason.LONG),
        (GOOD * 2, DropReason.LONG),
        (b"XCLK" + GOOD[4:], DropReason.BAD_MAGIC),
        (GOOD[:4] + b"\x02" + GOOD[5:], DropReason.BAD_VERSION),
        (GOOD[:5] + b"\x00\x00" + GOOD[7:], DropReason.UNKNOWN_DEVICE),
        (_flip(GOOD, 36), DropReason.BAD_TAG),  # tag bit
        (_flip(GOOD, 21), DropReason.BAD_TAG),
        (_flip(GOOD, 8), DropReason.BAD_TAG),  # seq bit: the body is authenticated
        (_flip(GOOD, 17), DropReason.BAD_TAG),  # joystick bit
    ],
)
def test_decode_drops(data: bytes, reason: DropReason) -> None:
    r = decode(data, KEY)
    assert isinstance(r, Drop)
    assert r.reason is reason


def test_authentic_but_out_of_range_field_is_bad_field() -> None:
    body = bytearray(VECTOR_BODY)
    body[wire.OFFSET_BUTTONS] = 0x81
    data = bytes(body) + hmac.digest(KEY, bytes(body), "sha256")[:16]
    r = decode(data, KEY)
    assert isinstance(r, Drop) and r.reason is DropReason.BAD_FIELD


def test_wrong_key_is_bad_tag() -> None:
    r = decode(GOOD, bytes(32))
    assert isinstance(r, Drop) and r.reason is DropReason.BAD_TAG


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=80))
def test_fuzz_decode_gives_sample_or_typed_drop(data: bytes) -> None:
    r = decode(data, KEY)
    assert isinstance(r, ClickerSample | Drop)
    u = decode_unverified(data)
    assert isinstance(u, Drop) or len(data) == wire.DATAGRAM_SIZE


@settings(max_examples=400, deadline=None)
@given(st.binary(min_size=wire.BODY_SIZE, max_size=wire.BODY_SIZE), st.integers(0, 1))
def test_fuzz_near_valid_datagrams(tail: bytes, keep_magic: int) -> None:
    """Right length and (often) right magic/version: any body gives a typed drop or, when
    authentic, a sample whose fields are in range."""
    head = wire.MAGIC + bytes([wire.VERSION]) if keep_magic else b""
    body = (head + tail)[: wire.BODY_SIZE]
    tag = hmac.digest(KEY, body, "sha256")[:16]
    r = decode(body + tag, KEY)
    assert isinstance(r, ClickerSample | Drop)
    if isinstance(r, ClickerSample):
        assert decode(encode(r, KEY), KEY) == r


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=60), max_size=20))
def test_fuzz_receiver_never_raises_and_counts(datagrams: list[bytes]) -> None:
    rx = ClickerReceiver({258: KEY})
    for i, d in enumerate(datagrams):
        r = rx.receive(d, float(i))
        assert isinstance(r, ClickerSample | Drop)
    assert rx.stats.accepted + rx.stats.dropped_total == len(datagrams)
    assert rx.stats.accepted == 0  # random bytes never authenticate
