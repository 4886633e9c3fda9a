"""The clicker listener against the simulator and hostile datagrams, over real UDP on loopback."""

from __future__ import annotations

import asyncio
import socket
from collections.abc import AsyncIterator, Callable

import pytest

from devices.clicker.codec import ClickerSample, encode
from devices.clicker.events import ClickerEvent, ClickerEvents, EventConfig, EventKind
from devices.clicker.listener import ClickerListener
from devices.clicker.receiver import ClickerReceiver
from devices.clicker.script import Script
from devices.clicker.simulator import run_simulator

KEY = bytes.fromhex("5a" * 32)
OTHER_KEY = bytes.fromhex("a5" * 32)
K = EventKind


async def wait_for(cond: Callable[[], bool], timeout: float = 5.0) -> None:
    deadline = asyncio.get_running_loop().time() + timeout
    while not cond():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.005)


class Rig:
    def __init__(self, listener: ClickerListener, events: list[ClickerEvent]) -> None:
        self.listener = listener
        self.events = events
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    @property
    def addr(self) -> tuple[str, int]:
        assert self.listener.address is not None
        return self.listener.address

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def dropped(self, reason: str) -> int:
        return self.listener.receiver.stats.dropped[reason]

    def kinds(self) -> list[EventKind]:
        return [e.kind for e in self.events]


@pytest.fixture
async def rig() -> AsyncIterator[Rig]:
    events: list[ClickerEvent] = []
    listener = ClickerListener(
        ClickerReceiver({1: KEY, 2: OTHER_KEY}),
        ClickerEvents(EventConfig(long_press_s=0.5, lost_after_s=0.3, gain_mm_s=10.0)),
        events.append,
    )
    await listener.start("127.0.0.1", 0)
    r = Rig(listener, events)
    yield r
    r.sock.close()
    await listener.stop()


def dg(seq: int, dev: int = 1, key: bytes = KEY, buttons: int = 0, jx: int = 0) -> bytes:
    return encode(ClickerSample(dev, seq, seq * 20, buttons, jx, 0, 80), key)


async def test_simulated_stream_gives_expected_events(rig: Rig) -> None:
    script = Script.parse("idle:0.1,press:0.1,idle:0.1,hold:0.8,idle:0.1,sweep_x:0.4")
    clicker = await run_simulator(*rig.addr, device_id=1, key=KEY, script=script)
    await wait_for(lambda: rig.listener.receiver.stats.accepted == clicker.sent)
    kinds = rig.kinds()
    compact = [k for i, k in enumerate(kinds) if i == 0 or k != kinds[i - 1]]
    assert compact == [K.FOUND, K.SELECT_TARGET, K.CONFIRM, K.NUDGE]
    nudges = [e for e in rig.events if e.kind is K.NUDGE]
    assert nudges[-1].velocity_m_s == (0.0, 0.0)  # back to centre at the end of the sweep
    top = max(abs(e.velocity_m_s[0]) for e in nudges if e.velocity_m_s)
    assert 0.005 < top <= 0.010  # gain 10 mm/s at full deflection, in m/s
    assert rig.listener.receiver.stats.dropped_total == 0
    await wait_for(lambda: K.LOST in rig.kinds())  # the script ended: silence -> lost
    assert rig.kinds()[-1] is K.LOST
    assert "accepted=" in repr(rig.listener)


async def test_hostile_datagrams_dropped_counted_and_change_nothing(rig: Rig) -> None:
    rig.send(dg(10))
    await wait_for(lambda: rig.listener.receiver.stats.accepted == 1)
    assert rig.kinds() == [K.FOUND]
    good = dg(11, buttons=1)
    forged = bytearray(dg(50, buttons=1))
    forged[-3] ^= 0x40
    cases = [
        (bytes(forged), "bad_tag"),
        (dg(51, buttons=1, key=OTHER_KEY), "bad_tag"),  # device 1's id, device 2's key
        (dg(52, dev=9, buttons=1), "unknown_device"),
        (dg(10), "replay"),
        (dg(9, buttons=1), "reorder"),
        (good[:20], "short"),
        (good[:-1], "short"),
        (good + b"\x00", "long"),
        (good + bytes(1400), "long"),
        (b"", "empty"),
    ]
    for data, _ in cases:
        rig.send(data)
    expected: dict[str, int] = {}
    for _, reason in cases:
        expected[reason] = expected.get(reason, 0) + 1
    await wait_for(lambda: rig.listener.receiver.stats.dropped_total == len(cases))
    for reason, n in expected.items():
        assert rig.dropped(reason) == n, reason
    assert rig.listener.receiver.stats.accepted == 1
    assert rig.kinds() == [K.FOUND]  # nothing moved
    assert rig.listener.receiver.devices[1].last_seq == 10
    # The real clicker carries on: a click still works.
    rig.send(good)
    rig.send(dg(12))
    await wait_for(lambda: K.SELECT_TARGET in rig.kinds())
    assert rig.kinds() == [K.FOUND, K.SELECT_TARGET]


async def test_lost_and_found_over_udp(rig: Rig) -> None:
    rig.send(dg(1))
    await wait_for(lambda: rig.kinds() == [K.FOUND])
    await wait_for(lambda: rig.kinds() == [K.FOUND, K.LOST])
    assert rig.listener.events.is_lost(1)
    rig.send(dg(2))
    await wait_for(lambda: rig.kinds() == [K.FOUND, K.LOST, K.FOUND])


async def test_handler_error_is_counted_not_fatal() -> None:
    calls: list[ClickerEvent] = []

    def bad_handler(ev: ClickerEvent) -> None:
        calls.append(ev)
        raise RuntimeError("navigation blew up")

    listener = ClickerListener(ClickerReceiver({1: KEY}), ClickerEvents(), bad_handler)
    await listener.start("127.0.0.1", 0)
    assert listener.address is not None
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(dg(1), listener.address)
        s.sendto(dg(2, buttons=1), listener.address)
        s.sendto(dg(3), listener.address)
        await wait_for(lambda: len(calls) == 2)
    assert listener.callback_errors == 2
    assert listener.receiver.stats.accepted == 3
    await listener.stop()
    assert "closed" in repr(listener)
