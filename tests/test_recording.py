"""Session recording: MCAP files readable by the ``mcap`` package, rotation, kill safety, and what
a daemon records (topics, protocol messages in and out with their session, raw device bytes)."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest
from mcap.reader import make_reader

from clients.unity_stub.client import StubClient
from server.recording import Recorder, bytes_spec, json_schema_spec, read_recording
from tests.conftest import MakeDaemon
from tests.waiting import until

ROOT = Path(__file__).resolve().parent.parent


def wait_recorded(rec: Recorder, n: int) -> None:
    deadline = time.monotonic() + 10.0
    while rec.stats.recorded < n:
        assert time.monotonic() < deadline, f"recorded {rec.stats.recorded} of {n}"
        time.sleep(0.01)


# -- the recorder ----------------------------------------------------------------------------------
def test_messages_channels_and_metadata_are_read_back_by_the_mcap_package(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, flush_s=0.05)
    rec.start()
    raw = rec.channel(bytes_spec("/device/x/rx", port="/dev/ttyUSB0"))
    js = rec.channel(json_schema_spec("/topic/t", "T", {"type": "object"}))
    assert rec.channel(bytes_spec("/device/x/rx", port="/dev/ttyUSB0")) == raw  # same spec
    for i in range(100):
        rec.record(raw, bytes([i]) * 3, unix_ns=1_000_000 + i)
        rec.record(js, json.dumps({"i": i}).encode(), unix_ns=1_000_000 + i)
    rec.close()
    (path,) = rec.files()
    with open(path, "rb") as f:
        reader = make_reader(f)  # a complete file: summary, index and statistics
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 200
        topics = {c.topic: c for c in summary.channels.values()}
        assert topics["/device/x/rx"].metadata == {"port": "/dev/ttyUSB0"}
        assert topics["/device/x/rx"].message_encoding == "application/octet-stream"
        assert summary.schemas[topics["/topic/t"].schema_id].encoding == "jsonschema"
        got = [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages()]
    assert got[0] == ("/device/x/rx", 1_000_000, b"\0\0\0")
    assert [json.loads(d)["i"] for t, _, d in got if t == "/topic/t"] == list(range(100))
    assert rec.stats.recorded == 200 and rec.stats.dropped == 0 and rec.stats.errors == 0


def test_files_rotate_by_size_and_the_oldest_go_beyond_the_total_bound(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, max_file_bytes=20_000, keep_bytes=70_000, flush_s=0.02)
    rec.start()
    key = rec.channel(bytes_spec("/noise"))
    rng = __import__("random").Random(3)
    for _ in range(60):  # incompressible bytes: the sizes are what they say
        for _ in range(10):
            rec.record(key, rng.randbytes(500))
        time.sleep(0.03)
    rec.close()
    files = rec.files()
    sizes = [p.stat().st_size for p in files]
    assert rec.stats.files >= 8, rec.stats  # 300 kB in 20 kB files
    assert len(files) < rec.stats.files  # the oldest were deleted
    assert sum(sizes) <= 70_000 + 25_000  # the bound, give or take the file being written
    for p in files:
        assert list(read_recording(p))  # each one is whole and readable


def test_a_full_queue_drops_and_counts_rather_than_waiting(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, queue_limit=100)  # not started: nothing drains the queue
    key = rec.channel(bytes_spec("/x"))
    t0 = time.perf_counter()
    for _ in range(1000):
        rec.record(key, b"x")
    assert rec.stats.dropped == 900
    assert time.perf_counter() - t0 < 1.0  # never waited on the writer


def test_a_recording_cut_short_is_readable_up_to_the_last_flush(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, flush_s=0.05)
    rec.start()
    key = rec.channel(bytes_spec("/x"))
    for i in range(500):
        rec.record(key, b"%d" % i)
    wait_recorded(rec, 500)
    time.sleep(0.3)  # more than one flush period
    (path,) = rec.files()
    cut = path.read_bytes()  # the file as a kill would leave it: no summary, no footer
    rec.close()
    copy = tmp_path / "cut.mcap"
    copy.write_bytes(cut)
    assert [int(m.data) for m in read_recording(copy)] == list(range(500))


# -- the daemon ----------------------------------------------------------------------------------
async def test_a_daemon_records_topics_sessions_and_device_bytes(make_daemon: MakeDaemon) -> None:
    d = await make_daemon(
        **{
            "devices.ndi.mode": "simulated",
            "server.token": "s3cret-token-for-recording",
            "recording.flush_s": 0.1,
        }
    )
    assert d.recorder is not None
    async with StubClient(
        port=d.port, name="rec-test", encoding="msgpack", token="s3cret-token-for-recording"
    ) as c:
        sub = await c.subscribe("tracking")
        await sub.next(timeout=10.0)
        await c.ping()
        session = c.welcome["session_id"] if c.welcome else ""
    await until(lambda: d.recorder is not None and d.recorder.stats.recorded > 50, 10.0, "records")
    health = {h.name: h for h in d.service_health()}
    assert health["recording"].state == "recording" and health["recording"].ok
    await d.stop()
    (path,) = d.recorder.files()
    by_topic: dict[str, list] = {}
    for m in read_recording(path):
        by_topic.setdefault(m.topic, []).append(m)
    tracking = by_topic["/topic/tracking"]
    assert json.loads(tracking[0].data)["type"] == "tracking"
    ins = by_topic[f"/session/{session}/in"]
    outs = by_topic[f"/session/{session}/out"]
    assert ins[0].encoding == "msgpack" and ins[0].metadata["client"] == "rec-test"
    assert {msgpack.unpackb(m.data)["type"] for m in ins} >= {"subscribe", "ping"}
    assert {msgpack.unpackb(m.data)["type"] for m in outs} >= {"welcome", "subscribed", "pong"}
    rx = b"".join(m.data for m in by_topic["/device/ndi/rx"])
    tx = b"".join(m.data for m in by_topic["/device/ndi/tx"])
    assert b"BX" in tx and b"OKAY" in rx  # the tracker's own bytes, both ways
    assert b"s3cret-token-for-recording" not in path.read_bytes()  # the hello is never recorded


async def test_a_directory_it_cannot_use_leaves_the_daemon_serving_without_recording(
    make_daemon: MakeDaemon, tmp_path: Path
) -> None:
    data = tmp_path / "d"
    data.mkdir()
    (data / "recordings").write_text("a file where the directory should be")
    d = await make_daemon(data_dir=str(data))
    assert d.recorder is None
    health = {h.name: h for h in d.service_health()}
    assert health["recording"].state == "off" and not health["recording"].ok
    assert "cannot record" in health["recording"].detail
    async with StubClient(port=d.port, name="still-serving") as c:
        assert (await c.ping())["type"] == "pong"


def test_a_killed_daemon_leaves_a_readable_recording(tmp_path: Path) -> None:
    data = tmp_path / "data"
    cmd = [
        sys.executable, "-m", "server", "--port", "0", "--data-dir", str(data),
        "--set", "devices.iiwa.mode=off", "--set", "devices.clicker.mode=off",
        "--set", "recording.flush_s=0.2",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        for line in proc.stderr:
            if "listening" in line:
                break
        time.sleep(3.0)  # the simulated tracker streams at 60 Hz
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    (path,) = sorted((data / "recordings").glob("*.mcap"))
    msgs = list(read_recording(path))
    tracking = [m for m in msgs if m.topic == "/topic/tracking"]
    assert len(tracking) > 60  # over a second of the 60 Hz stream survived the kill
    span_s = (tracking[-1].unix_ns - tracking[0].unix_ns) / 1e9
    assert span_s > 1.0
    assert any(m.topic == "/device/ndi/rx" for m in msgs)


@pytest.mark.parametrize("enabled", [False])
async def test_recording_can_be_switched_off(make_daemon: MakeDaemon, enabled: bool) -> None:
    d = await make_daemon(**{"recording.enabled": enabled})
    assert d.recorder is None
    assert {h.name: h for h in d.service_health()}["recording"].ok


# -- the FRI process's datagrams ------------------------------------------------------------------
def test_the_fri_tap_never_blocks_and_hands_over_whole_records() -> None:
    from devices.iiwa.datagram_tap import MAX_DATAGRAM, TapReader, TapWriter

    r, w = os.pipe()
    writer, reader = TapWriter(w), TapReader(r)
    try:
        t0 = time.perf_counter()
        for i in range(5000):  # far more than a pipe holds: the rest is dropped, not waited on
            writer.write(i % 2, bytes([i % 251]) * 1000)
        assert time.perf_counter() - t0 < 2.0
        assert writer.dropped > 0 and writer.written + writer.dropped == 5000
        got = list(reader.read())
        assert len(got) == writer.written
        for k, (direction, t_ns, data) in enumerate(got):
            assert direction == k % 2 and len(data) == 1000 and len(set(data)) == 1
            assert abs(t_ns - time.time_ns()) < 60e9
        writer.write(0, b"x" * (MAX_DATAGRAM + 1))  # too big for one atomic write: dropped
        assert list(reader.read()) == []
    finally:
        writer.close()
        reader.close()


async def test_the_fri_datagrams_are_recorded_both_ways(make_daemon: MakeDaemon) -> None:
    from devices.iiwa.messages import decode_command, decode_monitoring

    d = await make_daemon(**{"devices.iiwa.mode": "simulated", "recording.flush_s": 0.1})
    assert d.recorder is not None
    await until(lambda: d.devices["iiwa"].status().state == "commanding_active", 30.0, "FRI")
    await asyncio.sleep(0.5)
    await d.stop()
    (path,) = d.recorder.files()
    msgs = list(read_recording(path))
    rx = [m for m in msgs if m.topic == "/device/iiwa/rx"]
    tx = [m for m in msgs if m.topic == "/device/iiwa/tx"]
    assert len(rx) > 50 and len(tx) > 50  # 200 Hz for over half a second
    version = d.devices["iiwa"].config.fri_version
    assert decode_monitoring(rx[-1].data, version).sequence_counter > 0  # the controller's
    assert decode_command(tx[-1].data, version) is not None  # ... and our replies, as sent
