"""``rams-sim clicker``: the console entry point sends authentic datagrams to a UDP port."""

from __future__ import annotations

import socket

import pytest

from devices.clicker.codec import ClickerSample, decode
from devices.clicker.script import Script, ScriptError
from devices.sim_cli import build_parser, main

KEY_HEX = "3c" * 24


def test_rams_sim_clicker_sends_the_script() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(5.0)
        port = rx.getsockname()[1]
        argv = ["clicker", "--port", str(port), "--key-hex", KEY_HEX, "--device-id", "9"]
        argv += ["--script", "idle:0.05,press:0.1", "--seq-start", "500", "--battery", "255"]
        assert main(argv) == 0
        samples: list[ClickerSample] = []
        rx.settimeout(0.5)
        while True:
            try:
                data = rx.recv(2048)
            except TimeoutError:
                break
            s = decode(data, bytes.fromhex(KEY_HEX))
            assert isinstance(s, ClickerSample), s
            samples.append(s)
    assert samples, "nothing received"
    assert [s.seq for s in samples] == list(range(500, 500 + len(samples)))
    assert {s.device_id for s in samples} == {9}
    assert all(s.battery_fraction is None for s in samples)
    pressed = [s.pressed for s in samples]
    assert pressed[0] is False and True in pressed and pressed[-1] is False
    assert 8 <= len(samples) <= 40  # 0.25 s at 50 Hz plus the changes


@pytest.mark.parametrize(
    "extra",
    [
        ["--key-hex", "00"],  # too short
        ["--key-hex", "xyz"],
        ["--key-hex", KEY_HEX, "--script", "wiggle:1"],
        ["--key-hex", KEY_HEX, "--device-id", "0"],
    ],
)
def test_rams_sim_clicker_refuses_bad_arguments(
    extra: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["clicker", *extra]) == 2
    assert "rams-sim clicker:" in capsys.readouterr().err


def test_rams_sim_clicker_needs_a_key(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("RAMS_CLICKER_KEY_HEX", raising=False)
    assert main(["clicker"]) == 2
    assert "--key-hex" in capsys.readouterr().err
    assert "clicker" in build_parser().format_help()


def test_script_parsing_and_shape() -> None:
    s = Script.parse("idle:0.5, press:0.2, sweep_x:2:0.5, stick:1:0.3:-0.3, loop")
    assert s.loop
    assert s.duration_s == pytest.approx(0.5 + 0.3 + 2 + 1)
    assert s.state_at(0.6).buttons == 1
    assert s.state_at(0.75).buttons == 0  # the release gap
    assert s.state_at(0.8 + 0.5).joy_x == round(0.5 * 32767)  # a quarter period of the sweep
    assert (s.state_at(3.5).joy_x, s.state_at(3.5).joy_y) == (round(0.3 * 32767), -9830)
    assert s.state_at(3.8 + 0.6).buttons == 1  # looped
    for bad in ("jump:1", "idle", "idle:0", "idle:-1", "sweep_x:1:2", "idle:x", "loop", "idle:nan"):
        with pytest.raises(ScriptError):
            Script.parse(bad)
