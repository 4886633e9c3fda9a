"""The clicker event machine on a fake clock: clicks, long presses, nudges, lost/found."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from devices.clicker.codec import ClickerSample
from devices.clicker.events import ClickerEvent, ClickerEvents, EventConfig, EventKind
from devices.clicker.script import Script

K = EventKind


class Feed:
    """Feeds samples of one device with increasing seq to the machine."""

    def __init__(self, machine: ClickerEvents, dev: int = 1) -> None:
        self.m, self.dev, self.seq = machine, dev, 0

    def __call__(
        self, now: float, buttons: int = 0, jx: int = 0, jy: int = 0
    ) -> list[ClickerEvent]:
        self.seq += 1
        s = ClickerSample(self.dev, self.seq, int(now * 1000), buttons, jx, jy, 40)
        return self.m.on_sample(s, now)


def kinds(evs: list[ClickerEvent]) -> list[EventKind]:
    return [e.kind for e in evs]


def test_first_sample_is_found_then_idle_is_silent() -> None:
    m = ClickerEvents()
    f = Feed(m)
    evs = f(0.0)
    assert kinds(evs) == [K.FOUND]
    assert evs[0].battery == pytest.approx(0.4)
    assert evs[0].seq == 1
    assert f(0.02) == []


def test_click_selects_target_on_release() -> None:
    m = ClickerEvents(EventConfig(long_press_s=1.0))
    f = Feed(m)
    f(0.0)
    assert f(0.02, buttons=1) == []
    assert f(0.10, buttons=1) == []
    evs = f(0.20)
    assert kinds(evs) == [K.SELECT_TARGET]
    assert evs[0].stamp == 0.20
    assert evs[0].velocity_m_s is None


@pytest.mark.parametrize("action", ["confirm", "cancel"])
def test_long_press_fires_configured_action_once_and_no_select(action: str) -> None:
    m = ClickerEvents(EventConfig(long_press_s=0.5, long_press_action=action))  # type: ignore[arg-type]
    f = Feed(m)
    f(0.0)
    f(0.1, buttons=1)
    assert f(0.59, buttons=1) == []
    evs = f(0.61, buttons=1)
    assert kinds(evs) == [K(action)]
    assert f(0.8, buttons=1) == []
    assert f(1.0) == []  # release after the long press: nothing more


def test_long_press_needs_a_datagram_not_only_time() -> None:
    m = ClickerEvents(EventConfig(long_press_s=0.5, lost_after_s=1.0))
    f = Feed(m)
    f(0.0)
    f(0.1, buttons=1)
    assert m.handle_timer(0.7) == []  # held 0.6 s but no evidence since 0.1: nothing
    assert kinds(f(0.7, buttons=1)) == [K.CONFIRM]


def test_release_seen_after_threshold_fires_action() -> None:
    m = ClickerEvents(EventConfig(long_press_s=0.5))
    f = Feed(m)
    f(0.0)
    f(0.1, buttons=1)
    assert kinds(f(0.8)) == [K.CONFIRM]


def test_button_already_down_when_found_is_ignored_until_released() -> None:
    m = ClickerEvents(EventConfig(long_press_s=0.5, lost_after_s=1.0))
    f = Feed(m)
    assert kinds(f(0.0, buttons=1)) == [K.FOUND]
    assert f(0.6, buttons=1) == []  # held 0.6 s, but we never saw it start
    assert f(0.7) == []  # release: no select either
    f(0.8, buttons=1)
    assert kinds(f(0.9)) == [K.SELECT_TARGET]  # a fresh click counts
    f(1.0, buttons=1)  # press, then silence: lost, press abandoned
    assert kinds(m.handle_timer(2.0)) == [K.LOST]
    assert kinds(f(2.1, buttons=1)) == [K.FOUND]  # back, still held
    assert f(2.7, buttons=1) == []  # no confirm from a press that started before the loss
    assert f(2.8) == []


def test_nudge_proportional_with_dead_zone_and_mm_to_m() -> None:
    m = ClickerEvents(EventConfig(dead_zone=0.1, gain_mm_s=8.0))
    f = Feed(m)
    f(0.0)
    assert f(0.02, jx=3000) == []  # 0.0916 of full scale: inside the dead zone
    evs = f(0.04, jx=16384, jy=-8192)
    assert kinds(evs) == [K.NUDGE]
    vx, vy = evs[0].velocity_m_s or (None, None)
    assert vx == pytest.approx(0.008 * 16384 / 32767)
    assert vy == pytest.approx(-0.008 * 8192 / 32767)
    full = f(0.06, jx=32767)[0].velocity_m_s
    assert full == pytest.approx((0.008, 0.0))
    corner = f(0.08, jx=32767, jy=32767)[0].velocity_m_s
    assert corner is not None
    assert (corner[0] ** 2 + corner[1] ** 2) ** 0.5 == pytest.approx(0.008)  # gain is top speed
    stop = f(0.10)
    assert kinds(stop) == [K.NUDGE] and stop[0].velocity_m_s == (0.0, 0.0)
    assert f(0.12) == []


def test_lost_after_silence_and_found_again() -> None:
    m = ClickerEvents(EventConfig(lost_after_s=1.0))
    f = Feed(m)
    f(0.0)
    f(0.5, buttons=1, jx=20000)
    assert m.get_timer() == pytest.approx(1.5)
    assert m.handle_timer(1.49) == []
    evs = m.handle_timer(1.5)
    assert kinds(evs) == [K.LOST]
    assert evs[0].seq is None
    assert m.is_lost(1)
    assert m.get_timer() is None
    assert m.handle_timer(5.0) == []  # lost once
    evs = f(6.0)  # button released: the abandoned press selects nothing; stick centred
    assert kinds(evs) == [K.FOUND]
    assert not m.is_lost(1)


def test_sample_after_silence_without_timer_reports_lost_then_found() -> None:
    m = ClickerEvents(EventConfig(lost_after_s=1.0))
    f = Feed(m)
    f(0.0)
    assert kinds(f(3.0)) == [K.LOST, K.FOUND]


def test_devices_are_independent() -> None:
    m = ClickerEvents(EventConfig(lost_after_s=1.0))
    a, b = Feed(m, 1), Feed(m, 2)
    a(0.0)
    b(0.5)
    a(0.6, buttons=1)
    assert kinds(b(0.7)) == []
    assert kinds(a(0.8)) == [K.SELECT_TARGET]
    assert m.get_timer() == pytest.approx(1.7)
    evs = m.handle_timer(1.75)
    assert [(e.kind, e.device_id) for e in evs] == [(K.LOST, 2)]


def test_bad_config_refused() -> None:
    for kw in (
        {"dead_zone": 1.0},
        {"dead_zone": -0.1},
        {"gain_mm_s": -1.0},
        {"gain_mm_s": float("nan")},
        {"long_press_s": 0.0},
        {"lost_after_s": 0.0},
        {"long_press_action": "explode"},
    ):
        with pytest.raises(ValueError):
            EventConfig(**kw)  # type: ignore[arg-type]


def test_script_drives_expected_event_sequence() -> None:
    """The simulator's script, sampled at 50 Hz, gives click, long press and nudges."""
    script = Script.parse("idle:0.2,press:0.15,idle:0.2,hold:1.2,idle:0.2,sweep_x:1")
    m = ClickerEvents(EventConfig(long_press_s=1.0))
    f = Feed(m)
    seen: list[EventKind] = []
    t = 0.0
    while not script.done(t):
        s = script.state_at(t)
        seen += kinds(f(t, s.buttons, s.joy_x, s.joy_y))
        t += 0.02
    seen += kinds(f(t))
    compact = [k for i, k in enumerate(seen) if i == 0 or k != seen[i - 1]]
    assert compact == [K.FOUND, K.SELECT_TARGET, K.CONFIRM, K.NUDGE]
    assert seen.count(K.SELECT_TARGET) == 1
    assert seen.count(K.CONFIRM) == 1
    assert seen.count(K.NUDGE) > 10


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(0.0, 1.5),  # time step
            st.booleans(),  # button
            st.integers(-32767, 32767),
            st.integers(-32767, 32767),
            st.booleans(),  # a timer tick before the sample
        ),
        max_size=60,
    )
)
def test_invariants_under_arbitrary_streams(
    steps: list[tuple[float, bool, int, int, bool]],
) -> None:
    cfg = EventConfig(dead_zone=0.2, gain_mm_s=6.0, long_press_s=0.5, lost_after_s=1.0)
    m = ClickerEvents(cfg)
    f = Feed(m)
    now, presses, pressed, out = 0.0, 0, False, []
    for dt, button, jx, jy, tick in steps:
        now += dt
        if tick:
            out += m.handle_timer(now)
        if button and not pressed:
            presses += 1
        pressed = button
        evs = f(now, 1 if button else 0, jx, jy)
        out += evs
        for e in evs:
            assert e.stamp == now
            if e.kind is K.NUDGE:
                assert e.velocity_m_s is not None
                assert (e.velocity_m_s[0] ** 2 + e.velocity_m_s[1] ** 2) ** 0.5 <= 0.006 + 1e-12
            else:
                assert e.velocity_m_s is None
        timer = m.get_timer()
        assert timer is None or timer > now - 1e-9 or m.is_lost(1)
    decided = [e for e in out if e.kind in (K.SELECT_TARGET, K.CONFIRM)]
    assert len(decided) <= presses  # at most one decision per press
    assert all(e.kind is not K.CANCEL for e in out)
    ks = [e.kind for e in out if e.kind in (K.LOST, K.FOUND)]
    assert all(a != b for a, b in itertools.pairwise(ks))  # lost and found alternate
    assert not ks or ks[0] is K.FOUND
