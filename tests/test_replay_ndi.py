"""The NDI part of the replay, without a pty: recorded bytes paired into exchanges, and the
answers a replayed tracker gives (in order, paced, repeated, unknown), on a fake clock."""

from __future__ import annotations

import pytest

from devices.ndi.crc import crc16, crc_hex
from devices.replay.ndi import (
    BREAK,
    RESET_REPLY,
    Exchange,
    ReplayTracker,
    error_reply,
    exchanges,
    first_tracking_ns,
    take_reply,
)
from devices.replay.recording import Message
from devices.replay.timeline import Timeline

MS = 1_000_000


def text(body: bytes) -> bytes:
    return body + crc_hex(body) + b"\r"


def binary(body: bytes) -> bytes:
    n = len(body)
    head = b"\xc4\xa5" + bytes([n & 0xFF, n >> 8])
    h = crc16(head)
    b = crc16(body)
    return head + bytes([h & 0xFF, h >> 8]) + body + bytes([b & 0xFF, b >> 8])


def msg(topic: str, data: bytes, t_ms: float) -> Message:
    return Message(f"/device/ndi/{topic}", "application/octet-stream", int(t_ms * MS), data, 0)


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


def test_the_error_reply_is_the_device_s_own_form() -> None:
    # "ERROR01" with its CRC-16 in 4 upper-case hex digits, then CR (the Combined API's form)
    assert error_reply(1) == b"ERROR01" + b"%04X" % crc16(b"ERROR01") + b"\r"
    assert text(b"RESET") == RESET_REPLY


def test_replies_are_framed_as_the_device_sends_them_whatever_the_reads() -> None:
    bx = binary(b"\x01\x0d\x0d\x02" * 5)  # CR bytes inside a binary frame are data
    buf = bytearray(bx[:3])
    assert take_reply(buf) is None
    buf += bx[3:] + text(b"OKAY")[:2]
    assert take_reply(buf) == bx
    assert take_reply(buf) is None
    buf += text(b"OKAY")[2:]
    assert take_reply(buf) == text(b"OKAY")


def test_recorded_bytes_pair_into_exchanges_in_order() -> None:
    init, bx_cmd = text(b"INIT:"), text(b"BX:0801")
    frame1, frame2 = binary(b"frame-1"), binary(b"frame-2")
    recorded = [
        msg("break", b"", 0),
        msg("rx", RESET_REPLY[:4], 5),
        msg("rx", RESET_REPLY[4:], 6),
        msg("tx", init, 10),
        msg("rx", text(b"OKAY"), 20),
        msg("tx", bx_cmd, 30),
        msg("rx", frame1[:5], 31),
        msg("rx", frame1[5:], 32),
        msg("tx", bx_cmd, 47),
        msg("rx", frame2, 48),
        msg("rx", text(b"RESET")[:0] + b"junk\r", 60),  # nobody asked
    ]
    ex, unpaired = exchanges(recorded)
    assert [(e.command, e.reply) for e in ex] == [
        (BREAK, RESET_REPLY),
        (init, text(b"OKAY")),
        (bx_cmd, frame1),
        (bx_cmd, frame2),
    ]
    assert ex[2].command_ns == 30 * MS and ex[2].reply_ns == 32 * MS
    assert unpaired == 1
    assert first_tracking_ns(ex) == 30 * MS


def tracker(ex: list[Exchange], clock: FakeClock, speed: float = 1.0) -> ReplayTracker:
    said: list[str] = []
    tl = Timeline(first_tracking_ns(ex) or 0, speed, clock=clock, sleep=clock.sleep)
    t = ReplayTracker(ex, tl, said.append)
    t.said = said  # type: ignore[attr-defined]
    return t


def test_commands_get_their_recorded_replies_and_unknown_ones_error01() -> None:
    phsr = text(b"PHSR:00")
    ex = [
        Exchange(phsr, text(b"01"), 0, 1),
        Exchange(phsr, text(b"02"), 2, 3),
        Exchange(text(b"BX:0801"), binary(b"f"), 10 * MS, 11 * MS),
    ]
    clock = FakeClock()
    t = tracker(ex, clock)
    assert t.receive(phsr, clock()) == [text(b"01")]
    assert t.receive(phsr + phsr, clock()) == [text(b"02"), text(b"02")]  # used up: the last
    assert t.receive(text(b"VER:4"), clock()) == [error_reply(1)]
    assert t.receive(text(b"VER:4"), clock()) == [error_reply(1)]
    said = t.said  # type: ignore[attr-defined]
    assert len(said) == 2  # once per command and case
    assert "no further reply to 'PHSR:00" in said[0]
    assert "no reply to 'VER:4" in said[1] and "ERROR01" in said[1]
    assert t.stats.unknown == 2 and t.stats.repeated == 1
    assert t.on_break(clock()) == [RESET_REPLY]  # no break recorded: what the device says


def test_tracking_frames_are_paced_by_their_recorded_times_and_scaled_by_speed() -> None:
    bx = text(b"BX:0801")
    ex = [
        Exchange(bx, binary(b"f%d" % i), 1000 * MS + i * 20 * MS, 1001 * MS + i * 20 * MS)
        for i in range(6)
    ]
    clock = FakeClock()
    t = tracker(ex, clock, speed=2.0)
    tl = t.timeline
    assert t.receive(bx, clock()) == [binary(b"f0")]
    assert tl.t0 == 100.0  # the first tracking command started the clock
    # the next frame was recorded 20 ms later: at x2 it is due 10 ms after the start
    assert tl.due(ex[1].reply_ns) - tl.t0 == pytest.approx(0.0105, abs=1e-12)
    clock.t = 100.0 + 0.0105
    assert t.receive(bx, clock()) == [binary(b"f1")]
    clock.t = 100.0 + 0.045  # frames 2..4 are due by now: the newest goes out, 2 skipped
    assert t.receive(bx, clock()) == [binary(b"f4")]
    assert t.stats.skipped_frames == 2
    clock.t = 100.0 + 0.048
    assert t.receive(bx, clock()) == [binary(b"f5")]  # waits for it: 2.5 ms
    assert abs(clock.t - tl.due(ex[5].reply_ns)) < 1e-9
    assert t.receive(bx, clock()) == [binary(b"f5")]  # the recording has ended: the last again
    assert any("has ended" in s for s in t.said)  # type: ignore[attr-defined]


def test_a_gap_in_the_recording_repeats_the_last_frame_rather_than_hold_the_daemon() -> None:
    bx = text(b"BX:0801")
    ex = [Exchange(bx, binary(b"a"), 0, 1 * MS), Exchange(bx, binary(b"b"), 0, 3000 * MS)]
    clock = FakeClock()
    t = tracker(ex, clock)
    assert t.receive(bx, clock()) == [binary(b"a")]
    clock.t += 0.02
    assert t.receive(bx, clock()) == [binary(b"a")]  # b is 3 s away: far beyond HOLD_S
    assert t.stats.gaps == 1
    clock.t += 3.0
    assert t.receive(bx, clock()) == [binary(b"b")]
