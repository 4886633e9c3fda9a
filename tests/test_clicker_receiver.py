"""ClickerReceiver: authentication, per-device ordering, counting, rate limit, log limiting."""

from __future__ import annotations

import logging

import pytest

from devices.clicker.codec import ClickerSample, Drop, DropReason, encode
from devices.clicker.receiver import ClickerReceiver

K1 = bytes(range(16, 48))
K2 = bytes(range(100, 120))


def dg(dev: int, seq: int, key: bytes = K1, buttons: int = 0, jx: int = 0) -> bytes:
    return encode(ClickerSample(dev, seq, (seq * 20) & 0xFFFFFFFF, buttons, jx, 0, 50), key)


def test_accepts_increasing_sequence_and_counts() -> None:
    rx = ClickerReceiver({1: K1})
    for i, seq in enumerate((5, 6, 9, 1000)):
        r = rx.receive(dg(1, seq), i * 0.02)
        assert isinstance(r, ClickerSample) and r.seq == seq
    assert rx.stats.accepted == 4
    assert rx.stats.dropped_total == 0
    assert rx.devices[1].last_seq == 1000


def test_replay_and_reorder_dropped_and_change_nothing() -> None:
    rx = ClickerReceiver({1: K1})
    assert isinstance(rx.receive(dg(1, 10), 0.0), ClickerSample)
    r = rx.receive(dg(1, 10), 0.01)
    assert isinstance(r, Drop) and r.reason is DropReason.REPLAY
    r = rx.receive(dg(1, 9), 0.02)
    assert isinstance(r, Drop) and r.reason is DropReason.REORDER
    assert rx.devices[1].last_seq == 10
    assert rx.devices[1].last_accept == 0.0
    assert isinstance(rx.receive(dg(1, 11), 0.03), ClickerSample)
    assert rx.stats.dropped["replay"] == 1
    assert rx.stats.dropped["reorder"] == 1
    assert rx.stats.accepted == 2


def test_sequences_are_per_device() -> None:
    rx = ClickerReceiver({1: K1, 2: K2})
    assert isinstance(rx.receive(dg(1, 100), 0.0), ClickerSample)
    assert isinstance(rx.receive(dg(2, 1, K2), 0.0), ClickerSample)
    r = rx.receive(dg(2, 1, K2), 0.0)
    assert isinstance(r, Drop) and r.reason is DropReason.REPLAY


def test_keys_are_per_device() -> None:
    rx = ClickerReceiver({1: K1, 2: K2})
    r = rx.receive(dg(2, 1, K1), 0.0)  # device 2's id, device 1's key
    assert isinstance(r, Drop) and r.reason is DropReason.BAD_TAG
    assert rx.devices[2].last_seq is None


def test_unknown_device() -> None:
    rx = ClickerReceiver({1: K1})
    r = rx.receive(dg(7, 1), 0.0)
    assert isinstance(r, Drop) and r.reason is DropReason.UNKNOWN_DEVICE
    assert rx.stats.dropped["unknown_device"] == 1


def test_forged_high_seq_does_not_advance_sequence() -> None:
    rx = ClickerReceiver({1: K1})
    forged = bytearray(dg(1, 0xFFFFFFF0))
    forged[-1] ^= 0xFF
    r = rx.receive(bytes(forged), 0.0)
    assert isinstance(r, Drop) and r.reason is DropReason.BAD_TAG
    assert isinstance(rx.receive(dg(1, 1), 0.0), ClickerSample)


def test_rate_limit_per_device() -> None:
    rx = ClickerReceiver({1: K1}, max_rate_hz=100.0, burst=5)
    results = [rx.receive(dg(1, s), 0.0) for s in range(1, 11)]  # 10 at the same instant
    assert sum(isinstance(r, ClickerSample) for r in results) == 5
    assert rx.stats.dropped["rate"] == 5
    # A rate-limited datagram did not advance the sequence: seq 6 is still acceptable later.
    assert isinstance(rx.receive(dg(1, 6), 0.05), ClickerSample)


def test_bad_config_refused() -> None:
    with pytest.raises(ValueError):
        ClickerReceiver({1: b"short"})
    with pytest.raises(ValueError):
        ClickerReceiver({0: K1})


def test_drop_logging_is_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    rx = ClickerReceiver({1: K1}, log_interval_s=5.0)
    with caplog.at_level(logging.WARNING):
        for i in range(1000):
            rx.receive(b"", i * 0.001)  # 1000 drops within 1 s
        rx.receive(b"x", 0.5)  # another reason logs on its own
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2
    assert "empty" in lines[0] and "short" in lines[1]
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        rx.receive(b"", 6.0)
    assert len(caplog.records) == 1
    assert "+999 more" in caplog.records[0].getMessage()
    assert rx.stats.dropped["empty"] == 1001


def test_repr_shows_state() -> None:
    rx = ClickerReceiver({1: K1})
    rx.receive(dg(1, 1), 0.0)
    rx.receive(b"", 0.0)
    assert repr(rx) == "<ClickerReceiver devices=[1] accepted=1 dropped=1>"
    assert K1.hex() not in repr(rx.devices[1])
