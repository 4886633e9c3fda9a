"""``rams-sim replay``: a recorded simulated session played into a fresh daemon whose devices are
all real (pointed at the replay's endpoints) reproduces what was seen: the same tracker frames,
robot states, clicker events and navigation target. Plus the errors of files that are not
recordings and of recordings cut short."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from clients.unity_stub.scenarios import scenario
from devices.iiwa.messages import decode_monitoring
from devices.replay.recording import NotARecording, ReplayError, load_recording
from server.app import Daemon
from server.config import load_config
from tests.conftest import MakeDaemon
from tests.robot_rig import SIMULATED, operator, robot_ready
from tests.waiting import until

ROOT = Path(__file__).resolve().parent.parent
TOKEN = "replay-test-token-0123456789"


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def samples(path: Path, topic: str) -> list[dict[str, Any]]:
    rec = load_recording(path)
    return [json.loads(m.data) for m in rec.topic(f"/topic/{topic}")]


def select_events(clicker: list[dict[str, Any]]) -> list[tuple[str, int]]:
    return [
        (c["event"], c["device_seq"])
        for c in clicker
        if c["event"] in ("select_target", "confirm", "cancel", "long_press")
    ]


async def record_session(tmp_path: Path) -> Path:
    """A simulated TMS session: the operator takes the lease, streams its head and hands, the
    clicker is pressed, a named target is set."""
    cfg = {
        **SIMULATED,
        "server.port": 0,
        "server.token": TOKEN,
        "data_dir": str(tmp_path / "data"),
        "devices.clicker.mode": "simulated",
        "recording.flush_s": 0.1,
    }
    d = Daemon(load_config(None, cfg))
    await d.start()
    try:
        await until(lambda: robot_ready(d), 30.0, "the simulated robot and tracker")
        async with operator(d.port, name="replayed-op", token=TOKEN, encoding="msgpack") as op:
            await op.request({"type": "take_lease"})
            await op.subscribe("target")
            poses = scenario("standing", rate_hz=30.0, duration_s=3.0)
            t_start = time.time()
            for i, msg in enumerate(poses):
                msg = {**msg, "stamp": time.time()}
                msg["head"] = {**msg["head"], "stamp": msg["stamp"]}
                await op.send(msg)
                if i == 15:
                    await op.request({"type": "sim_clicker", "script": "press:0.2,idle:0.3"})
                if i == 50:
                    await op.request({"type": "set_target", "name": "M1_hand_left"})
                if i == 65:
                    preview = await op.request({"type": "move_to_joints", "named": "park"})
                    assert preview["type"] == "plan_preview"
                await asyncio.sleep(max(0.0, t_start + (i + 1) / 30.0 - time.time()))
    finally:
        await d.stop()
    assert d.recorder is not None
    (path,) = d.recorder.files()
    return path


_RECORDED: dict[str, Path] = {}


async def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One recorded session for the replays at each speed (recording it takes a while)."""
    if "path" not in _RECORDED:
        _RECORDED["path"] = await record_session(tmp_path_factory.mktemp("recorded"))
    return _RECORDED["path"]


@pytest.mark.parametrize("speed", [1.0, 2.0])
async def test_a_recorded_session_replays_into_a_fresh_daemon_with_real_devices(
    tmp_path: Path, tmp_path_factory: pytest.TempPathFactory, speed: float
) -> None:
    path = await recorded(tmp_path_factory)
    fri_port, clicker_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    daemon_port = free_port(socket.SOCK_STREAM)
    cfg_path = tmp_path / "replay.toml"
    link = tmp_path / "ndi-tty"  # at x2 the config names a symlink to the pty instead
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "devices.sim_cli",
            "replay",
            str(path),
            "--fri",
            f"127.0.0.1:{fri_port}",
            "--clicker",
            f"127.0.0.1:{clicker_port}",
            "--daemon",
            f"127.0.0.1:{daemon_port}",
            "--token",
            TOKEN,
            "--write-config",
            str(cfg_path),
            "--speed",
            str(speed),
            "--start-timeout",
            "60",
            *(["--ndi-link", str(link)] if speed != 1.0 else []),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        await until(lambda: cfg_path.exists() or proc.poll() is not None, 20.0, "the config")
        assert proc.poll() is None, proc.communicate()
        overrides = {
            "data_dir": str(tmp_path / "b"),
            "server.token": TOKEN,
            "recording.flush_s": 0.1,
            "devices.iiwa.realtime_priority": 0,
            "services.planning.warm_up": False,
        }
        cfg = load_config(cfg_path, overrides)
        assert cfg.devices.ndi.mode == "serial" and cfg.devices.iiwa.mode == "real"
        if speed != 1.0:
            assert cfg.devices.ndi.port == str(link) and link.is_symlink()
        assert cfg.devices.clicker.mode == "real" and not cfg.simulated
        cal = cfg.services.calibration  # type: ignore[attr-defined]
        assert cal.patient_registration is not None and cal.hmd_calibration is not None
        b = Daemon(cfg)
        await b.start()
        try:
            loop = asyncio.get_running_loop()
            rc = await loop.run_in_executor(None, lambda: proc.wait(60.0))
        finally:
            await b.stop()
        out, err = proc.communicate()
        assert rc == 0, (out, err)
        assert f"replay: started (x{speed:g}" in out
        assert not os.path.lexists(link)  # the replay removes its symlink when it ends
        last = [line for line in out.splitlines() if line.startswith("replay: ")][-1]
        assert all(part in last for part in ("ndi", "fri", "clicker", "session")), last
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert b.recorder is not None
    (replayed,) = b.recorder.files()

    # the tracker: every frame the new daemon saw is a recorded frame, tool by tool
    def frames(p: Path) -> list[dict[str, Any]]:  # not the notices of leaving tracking
        return [
            s
            for s in samples(p, "tracking")
            if not any(x.startswith("tracker_") for x in s["system_status"])
        ]

    # the new daemon's frames are a subsequence of the recorded ones (frames it polled past are
    # skipped, a frame repeated in a gap of the recording is seen twice); frame numbers restart
    # when a tracker re-synchronises, so frames are matched in order, not by number alone
    was = frames(path)
    seen = [s for s in frames(replayed) if s["tools"]]
    matched: list[tuple[dict[str, Any], dict[str, Any]]] = []
    i = 0
    for s in seen:
        j = next(
            (k for k in range(i, len(was)) if was[k]["frame_number"] == s["frame_number"]), None
        )
        assert j is not None, f"frame {s['frame_number']} was not recorded after {i}"
        matched.append((s, was[j]))
        i = j
    # how many it saw depends on how fast each daemon polled (a loaded machine polls slower than
    # 60 Hz); it must see a good part of them, not only the first and the last
    assert len({old["frame_number"] for _, old in matched}) > len(was) // 4, (len(matched), err)
    stale = 0  # frames one of the daemons judged stale
    for s, old in matched:
        stale += any(
            t["status"] != u["status"] for t, u in zip(s["tools"], old["tools"], strict=True)
        )
        for t_new, t_old in zip(s["tools"], old["tools"], strict=True):
            assert t_new["name"] == t_old["name"]
            if t_new["status"] != t_old["status"]:
                # staleness is each daemon's own judgement of when frames came (where the
                # recorded daemon did not ask, its loop busy at start-up, the replay repeats
                # the last frame and the new daemon rightly calls it stale)
                assert "stale" in t_new["reason"] + t_old["reason"], (t_new, t_old)
                continue
            if t_new.get("pose") is not None:
                np.testing.assert_allclose(
                    t_new["pose"]["position"], t_old["pose"]["position"], rtol=0, atol=1e-12
                )
                np.testing.assert_allclose(
                    t_new["pose"]["orientation"], t_old["pose"]["orientation"], rtol=0, atol=1e-12
                )

    assert stale < len(matched) // 4, (stale, len(matched))  # most frames: the same verdict

    # the robot: the states the new daemon published are recorded controller states
    rec = load_recording(path)
    monitored = [decode_monitoring(m.data).measured_q for m in rec.topic("/device/iiwa/rx")]
    recorded_q = {tuple(float(v) for v in q) for q in monitored if q is not None}
    states = samples(replayed, "robot_state")
    assert len(states) > 10  # published at 50 Hz while the states came (the FRI replay: seconds)
    assert all(tuple(s["q"]) in recorded_q for s in states)

    # the clicker: the same presses, from the same datagrams
    presses = select_events(samples(path, "clicker"))
    assert presses, "the recording has no clicker press"
    assert select_events(samples(replayed, "clicker")) == presses

    # navigation: the same targets, one after the other: the press selects where the probe's
    # ray meets the anatomy (the new daemon has the recorded registrations from the printed
    # configuration), then the named target
    def targets(p: Path) -> list[list[dict[str, Any]]]:
        """The target samples, grouped by target (source and name)."""
        groups: list[list[dict[str, Any]]] = []
        for sample in samples(p, "target"):
            t = sample.get("target")
            if t is None:
                continue
            if not groups or (t["source"], t.get("name")) != (
                groups[-1][-1]["source"],
                groups[-1][-1].get("name"),
            ):
                groups.append([])
            groups[-1].append(t)
        return groups

    was_t, new_t = targets(path), targets(replayed)
    assert (
        [(g[0]["source"], g[0].get("name")) for g in new_t]
        == [(g[0]["source"], g[0].get("name")) for g in was_t]
        == [("ray", None), ("named", "M1_hand_left")]
    )
    # the press lands on a frame or two from where it did: each frame's tracker noise (0.25 mm
    # RMS per marker, moved along the probe's lever to the scalp) moves the hit by a few mm
    ray_was, ray_new = (np.array(g[0][0]["spot"]["point"]) for g in (was_t, new_t))
    assert np.linalg.norm(ray_new - ray_was) < 0.005
    named_was, named_new = was_t[1][-1], new_t[1][-1]
    for k in ("point", "normal", "triangle"):  # the named target: exactly where it was
        assert named_new["spot"][k] == named_was["spot"][k]

    # ... and in W (through the replayed HMD stream and the tracker's headset marker: W is gone
    # once the stream ends), within the spread the recorded W point shows from frame to frame
    def in_w(group: list[dict[str, Any]]) -> np.ndarray:
        return np.array([t["spot"]["point_w"] for t in group if "point_w" in t["spot"]])

    w_was, w_new = in_w(was_t[1]), in_w(new_t[1])
    assert len(w_was) > 5 and len(w_new) > 5
    spread = float(np.max(np.linalg.norm(w_was - w_was.mean(axis=0), axis=1)))
    assert np.linalg.norm(w_new.mean(axis=0) - w_was.mean(axis=0)) < spread

    # the plan preview for the same request, from the same robot state: the same plan
    def previews(p: Path) -> list[dict[str, Any]]:
        r = load_recording(p)
        (sid,) = [
            s for s in r.sessions() if r.metadata[f"/session/{s}/in"]["client"] == "replayed-op"
        ]
        return [
            m
            for m in (msgpack.unpackb(x.data) for x in r.topic(f"/session/{sid}/out"))
            if m["type"] == "plan_preview"
        ]

    (was_plan,) = previews(path)
    (new_plan,) = previews(replayed)
    # it starts from the measured joints the daemon had when the request came: a recorded state,
    # the one the recorded daemon used or one a few FRI cycles from it (the simulated joints
    # carry 1e-6 rad of noise per sample)
    assert tuple(new_plan["start"]) in recorded_q
    np.testing.assert_allclose(new_plan["start"], was_plan["start"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(new_plan["goal"], was_plan["goal"], rtol=0, atol=1e-12)
    assert new_plan["duration_s"] == pytest.approx(was_plan["duration_s"], abs=1e-3)
    if new_plan["start"] == was_plan["start"]:  # the same state: the same plan, the same id
        assert new_plan == was_plan
    assert "the recording has no reply" not in err  # every command the daemon sent was recorded


# -- files that are not (whole) recordings -------------------------------------------------------
def test_a_file_that_is_not_mcap_is_a_typed_readable_error(tmp_path: Path) -> None:
    p = tmp_path / "notes.mcap"
    p.write_text("not a recording at all\n")
    with pytest.raises(NotARecording, match="not an MCAP recording"):
        load_recording(p)
    with pytest.raises(ReplayError, match="no such file"):
        load_recording(tmp_path / "missing.mcap")
    r = subprocess.run(
        [sys.executable, "-m", "devices.sim_cli", "replay", str(p), "--clicker", "7399"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1 and "not an MCAP recording" in r.stderr
    assert "Traceback" not in r.stderr


def test_a_recording_cut_short_replays_what_it_has_and_says_what_is_missing(
    tmp_path: Path,
) -> None:
    from devices.clicker.codec import ClickerSample, encode
    from server.recording import Recorder, bytes_spec

    key = bytes(range(32))
    rec = Recorder(tmp_path / "rec", flush_s=0.05)
    rec.start()
    ch = rec.channel(bytes_spec("/device/clicker/rx", sim_key_hex=key.hex()))
    t0 = time.time_ns()
    sent = [encode(ClickerSample(7, 100 + i, 20 * i, 0, 0, 0, 90), key) for i in range(40)]
    for i, data in enumerate(sent):
        rec.record(ch, data, unix_ns=t0 + i * 20_000_000)  # 50 Hz over 0.8 s
    deadline = time.monotonic() + 10.0
    while rec.stats.recorded < len(sent):
        assert time.monotonic() < deadline
        time.sleep(0.01)
    time.sleep(0.3)  # flushed: the file holds every datagram, but no summary yet
    (path,) = rec.files()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes())  # the file as a kill leaves it
    rec.close()

    loaded = load_recording(cut)
    assert "cut short" in loaded.truncated and len(loaded.messages) == len(sent)
    assert [m.data for m in loaded.messages] == sent
    assert load_recording(path).truncated == ""  # the closed file is whole

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(10.0)
        port = rx.getsockname()[1]
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "devices.sim_cli",
                "replay",
                str(cut),
                "--clicker",
                f"127.0.0.1:{port}",
                "--speed",
                "4",
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        got = [rx.recv(100) for _ in sent]
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert got == sent  # every datagram, in order, as recorded
    assert "cut short" in err
    assert "no NDI tracker bytes" in err and "no FRI monitoring datagrams" in err
    assert 'key_hex = "' + key.hex() in out and "id = 7" in out  # the config to use


def test_a_non_recording_and_a_bad_speed_exit_with_one_line(tmp_path: Path) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    r = subprocess.run(
        [sys.executable, "-m", "devices.sim_cli", "replay", str(empty), "--speed", "0"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1 and "--speed must be between" in r.stderr
    with pytest.raises(NotARecording, match="0 bytes"):
        load_recording(empty)


# -- the calibration keys a replay configures, and the static edges it reads them from ----------
async def test_configured_registrations_apply_without_a_world_and_are_recorded(
    make_daemon: MakeDaemon,
) -> None:
    from devices.replay.player import recorded_calibrations

    T = np.eye(4)
    T[:3, 3] = [0.01, -0.02, 0.3]
    c, s_ = np.cos(0.3), np.sin(0.3)
    T[:2, :2] = [[c, -s_], [s_, c]]
    H = np.eye(4)
    H[:3, 3] = [0.0, 0.05, -0.02]
    d = await make_daemon(
        **{
            "services.calibration.patient_registration": [float(v) for v in T.reshape(-1)],
            "services.calibration.hmd_calibration": [float(v) for v in H.reshape(-1)],
            "recording.flush_s": 0.1,
        }
    )
    assert d.world is None
    edge = d.frames.edge("O_head", "MRI")
    assert edge is not None and edge.source == "registration" and edge.static
    np.testing.assert_allclose(edge.T, T, rtol=0, atol=1e-15)
    hmd = d.frames.edge("H", "O_holo")
    assert hmd is not None and hmd.source == "calibration:config"
    np.testing.assert_allclose(hmd.T, H, rtol=0, atol=1e-15)
    assert d.recorder is not None
    rec = d.recorder

    def static_recorded() -> bool:  # the file being written is read up to its last flush
        files = rec.files()
        try:
            return bool(files) and bool(load_recording(files[-1]).topic("/frames/static"))
        except ReplayError:  # opened, its magic not written yet
            return False

    await until(static_recorded, 10.0, "the static edges recorded")
    await d.stop()
    (path,) = d.recorder.files()
    loaded = load_recording(path)
    got = recorded_calibrations(loaded, time.time_ns())
    np.testing.assert_allclose(got["patient_registration"][0], T.reshape(-1), rtol=0, atol=0)
    np.testing.assert_allclose(got["hmd_calibration"][0], H.reshape(-1), rtol=0, atol=0)
    assert "robot_base_in_tracker" not in got  # none configured, none recorded


async def test_a_configured_registration_that_is_not_rigid_is_refused(
    make_daemon: MakeDaemon,
) -> None:
    bad = [float(v) for v in (2.0 * np.eye(4)).reshape(-1)]  # a scaling, not a rigid transform
    d = await make_daemon(**{"services.calibration.patient_registration": bad})
    assert "patient_registration" in d.service_faults["calibration"]
    assert d.frames.edge("O_head", "MRI") is None


def test_the_tracker_over_tcp_answers_recorded_commands_and_error01_to_others(
    tmp_path: Path,
) -> None:
    from devices.ndi.crc import crc_hex
    from server.recording import Recorder, bytes_spec

    def cmd(body: bytes) -> bytes:
        return body + crc_hex(body) + b"\r"

    init, okay, ver = cmd(b"INIT:"), cmd(b"OKAY"), cmd(b"VER:4")
    rec = Recorder(tmp_path / "rec")
    rec.start()
    tx, rx = (rec.channel(bytes_spec(f"/device/ndi/{w}")) for w in ("tx", "rx"))
    t0 = time.time_ns()
    rec.record(tx, init, t0)
    rec.record(rx, okay[:3], t0 + 1_000_000)  # a reply read in two pieces
    rec.record(rx, okay[3:], t0 + 2_000_000)
    bx = cmd(b"BX:0801")
    frame = b"\xc4\xa5\x01\x00" + b"\x00\x00" + b"\x00" + b"\x00\x00"  # length 1 (CRCs unchecked)
    rec.record(tx, bx, t0 + 3_000_000)
    rec.record(rx, frame, t0 + 4_000_000)
    rec.close()
    (path,) = rec.files()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "devices.sim_cli",
            "replay",
            str(path),
            "--no-pty",
            "--ndi-tcp",
            "0",
            "--start-timeout",
            "20",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("replay: waiting"):
                break
        (addr,) = [ln.split()[-1] for ln in lines if ln.startswith("ndi tcp ")]
        assert 'mode = "tcp"' in "".join(lines)
        host, port = addr.rsplit(":", 1)
        with socket.create_connection((host, int(port)), timeout=10) as s:
            s.sendall(init + ver + bx)
            got = b""
            while len(got) < len(okay) + 12 + len(frame):
                got += s.recv(100)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    assert got == okay + b"ERROR01" + crc_hex(b"ERROR01") + b"\r" + frame
    assert "ndi: the recording has no reply to 'VER:4" in err
