"""The daemon over real TCP: handshake, bad input, access, lease, QoS, scale, shutdown."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest

from clients.unity_stub.client import StubClient, StubError
from clients.unity_stub.scenarios import scenario
from protocol.version import VERSION
from server.events import ClickerSelect
from tests.conftest import MakeDaemon, RawPeer

TOKEN = "correct-horse-battery-staple"

# -- handshake -------------------------------------------------------------------------------------


@pytest.mark.parametrize("encoding", ["json", "msgpack"])
async def test_handshake_and_ping_in_both_encodings(make_daemon: MakeDaemon, encoding: str) -> None:
    d = await make_daemon()
    async with StubClient(port=d.port, name="hl2", encoding=encoding) as c:
        assert c.welcome is not None
        assert c.welcome["version"] == VERSION and c.welcome["encoding"] == encoding
        assert c.welcome["server_version"] and c.welcome["session_id"]
        assert "status" in c.welcome["topics"]
        pong = await c.ping()
        assert pong["type"] == "pong" and pong["server_time"] > 0


async def test_lower_minor_is_answered_in_that_minor(make_daemon: MakeDaemon, raw) -> None:
    d = await make_daemon()
    p: RawPeer = await raw(d.port)
    w = await p.hello(version="1.0")
    assert w["type"] == "welcome" and w["version"] == "1.0"
    assert "tracking" not in w["topics"]  # added in 1.1
    await p.send({"type": "subscribe", "id": 1, "topic": "tracking"})
    err = await p.recv()
    assert err["code"] == "unknown_topic" and err["reply_to"] == 1


async def test_wrong_major_is_refused_with_supported_versions(make_daemon: MakeDaemon, raw) -> None:
    d = await make_daemon()
    p: RawPeer = await raw(d.port)
    err = await p.hello(version="2.0")
    assert err["type"] == "error" and err["code"] == "version_unsupported"
    assert err["supported"] == [VERSION]
    assert await p.closed()


@pytest.mark.parametrize(
    ("first", "code"),
    [
        (b"\x00\x00\x00\x05hello", "invalid_payload"),  # garbage payload
        (b"\x00\x00\x00\x00", "handshake_required"),  # empty frame
        (struct.pack(">I", 13) + b'{"type":"ping","id":1}'[:13], "invalid_payload"),
        (struct.pack(">I", 22) + b'{"type":"ping","id":1}', "handshake_required"),
        (struct.pack(">I", 12) + msgpack.packb({"type": "hello"}), "invalid_payload"),
    ],
    ids=["garbage", "empty", "cut-json", "not-hello", "msgpack-hello"],
)
async def test_bad_first_frame_gets_error_and_close(
    make_daemon: MakeDaemon, raw, first: bytes, code: str
) -> None:
    d = await make_daemon()
    p: RawPeer = await raw(d.port)
    await p.write(first)
    err = await p.recv()
    assert err["type"] == "error" and err["code"] == code, err
    assert await p.closed()


async def test_truncated_first_frame_then_eof(make_daemon: MakeDaemon, raw) -> None:
    d = await make_daemon()
    p: RawPeer = await raw(d.port)
    await p.write(struct.pack(">I", 100) + b'{"type": "hel')
    p.writer.write_eof()
    err = await p.recv()
    assert err["code"] == "bad_frame"
    assert await p.closed()


async def test_no_hello_within_timeout(make_daemon: MakeDaemon, raw) -> None:
    d = await make_daemon(**{"server.handshake_timeout_s": 0.3})
    p: RawPeer = await raw(d.port)
    t0 = time.monotonic()
    err = await p.recv(timeout=5.0)
    assert err["code"] == "handshake_timeout"
    assert time.monotonic() - t0 >= 0.25
    assert await p.closed()


async def test_frame_too_large_closes(make_daemon: MakeDaemon, raw) -> None:
    d = await make_daemon(**{"server.max_frame_bytes": 4096})
    p: RawPeer = await raw(d.port)
    await p.hello()
    await p.write(struct.pack(">I", 4097))
    err = await p.recv()
    assert err["code"] == "frame_too_large"
    assert await p.closed()


async def test_frame_too_large_as_first_frame(make_daemon: MakeDaemon, raw) -> None:
    d = await make_daemon()
    p: RawPeer = await raw(d.port)
    await p.write(struct.pack(">I", 9 * 1024 * 1024))
    err = await p.recv()
    assert err["code"] == "frame_too_large"
    assert await p.closed()


# -- bad input after the handshake changes nothing -----------------------------------------------


async def test_bad_messages_get_typed_errors_and_the_session_survives(
    make_daemon: MakeDaemon, raw
) -> None:
    d = await make_daemon()
    p: RawPeer = await raw(d.port)
    w = await p.hello(role="operator")
    assert w["lease"] is True
    await p.send_payload(b"{not json")
    assert (await p.recv())["code"] == "invalid_payload"
    await p.send({"type": "warp_drive", "id": 4})
    err = await p.recv()
    assert err["code"] == "unknown_type" and err["reply_to"] == 4
    head = {"position": [0, 0, 0], "frame": "W"}
    await p.send({"type": "hmd_pose", "stamp": 1, "head": {**head, "orientation": [0, 0, 0, 3]}})
    assert (await p.recv())["code"] == "invalid_pose"
    await p.send_payload(
        b'{"type":"hmd_pose","stamp":1,"head":{"position":[NaN,0,0],'
        b'"orientation":[0,0,0,1],"frame":"W"}}'
    )
    assert (await p.recv())["code"] in ("invalid_pose", "invalid_payload")
    assert d.frames.try_get("W", "H") is None  # nothing changed
    await p.send({"type": "subscribe", "id": 9, "topic": "frames"})
    assert (await p.recv())["code"] == "invalid_message"
    await p.send_payload(b"")  # keepalive: ignored
    await p.send({"type": "ping", "id": 10})
    assert (await p.recv())["type"] == "pong"
    await p.send({"type": "hmd_pose", "stamp": 1, "head": {**head, "orientation": [0, 0, 0, 1]}})
    await p.send({"type": "get_frame", "id": 11, "target": "W", "source": "H"})
    reply = await p.recv()
    assert reply["type"] == "frame" and reply["transform"]["available"] is True


def _frame(obj: dict) -> bytes:
    payload = json.dumps(obj).encode()
    return struct.pack(">I", len(payload)) + payload


async def test_frames_sent_with_the_hello_are_all_served_in_order(
    make_daemon: MakeDaemon, raw
) -> None:
    """A client that does not wait for the welcome: its requests, in the same write as the
    hello, are served after the welcome, in order, and so is what follows."""
    d = await make_daemon()
    p: RawPeer = await raw(d.port)
    hello = {"type": "hello", "version": "1.3", "encodings": ["json"], "client": "eager"}
    await p.write(_frame(hello) + b"".join(_frame({"type": "ping", "id": i}) for i in range(5)))
    assert (await p.recv())["type"] == "welcome"
    await p.send({"type": "ping", "id": 5})
    got = [await p.recv() for _ in range(6)]
    assert [m["type"] for m in got] == ["pong"] * 6
    assert [m["reply_to"] for m in got] == list(range(6))


async def test_frames_cut_anywhere_are_served_whole(make_daemon: MakeDaemon, raw) -> None:
    """After the handshake frames are cut into single bytes, and several frames share a chunk."""
    d = await make_daemon()
    p: RawPeer = await raw(d.port)
    await p.hello()
    data = b"".join(_frame({"type": "ping", "id": i}) for i in range(3))
    for k in range(len(data)):
        await p.write(data[k : k + 1])
    await p.write(b"".join(_frame({"type": "ping", "id": i}) for i in range(3, 8)))
    assert [(await p.recv())["reply_to"] for _ in range(8)] == list(range(8))


async def test_a_frame_cut_by_the_end_of_the_stream_is_reported(
    make_daemon: MakeDaemon, raw
) -> None:
    d = await make_daemon()
    p: RawPeer = await raw(d.port)
    await p.hello()
    await p.write(_frame({"type": "ping", "id": 1}) + struct.pack(">I", 100) + b'{"type": "pi')
    p.writer.write_eof()
    assert (await p.recv())["reply_to"] == 1
    err = await p.recv()
    assert err["code"] == "bad_frame" and "inside a frame" in err["message"]
    assert await p.closed()
    async with StubClient(port=d.port, name="next") as c:  # the daemon keeps serving
        assert (await c.ping())["type"] == "pong"


async def test_bye_ends_the_session_and_later_frames_are_ignored(
    make_daemon: MakeDaemon, raw
) -> None:
    d = await make_daemon()
    p: RawPeer = await raw(d.port)
    await p.hello()
    await p.write(_frame({"type": "bye"}) + _frame({"type": "ping", "id": 2}))
    assert await p.closed()
    for _ in range(200):  # torn down and unregistered soon after the close
        if not d.sessions:
            break
        await asyncio.sleep(0.01)
    assert not d.sessions


async def test_get_frame_unknown_is_reported_not_raised(make_daemon: MakeDaemon) -> None:
    d = await make_daemon()
    async with StubClient(port=d.port) as c:
        r = await c.request({"type": "get_frame", "target": "N", "source": "MRI"})
        assert r["transform"]["available"] is False and "N" in r["transform"]["reason"]


# -- access ------------------------------------------------------------------------------------


@pytest.mark.parametrize("token", [None, "wrong-token-of-some-length"])
async def test_wrong_or_missing_token(make_daemon: MakeDaemon, token: str | None) -> None:
    d = await make_daemon(**{"server.token": TOKEN})
    with pytest.raises(StubError) as e:
        await StubClient(port=d.port, token=token, reconnect=False).connect()
    assert e.value.code == "unauthorized"
    async with StubClient(port=d.port, token=TOKEN) as c:
        assert (await c.ping())["type"] == "pong"


def test_refuses_to_start_off_loopback_without_token() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "server", "--host", "0.0.0.0", "--port", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert "server.token" in r.stderr


async def test_viewer_may_not_change_state(make_daemon: MakeDaemon) -> None:
    d = await make_daemon()
    async with StubClient(port=d.port, role="viewer") as v:
        assert v.welcome is not None and v.welcome["lease"] is False
        for msg in ({"type": "take_lease"}, {"type": "release_lease"}):
            with pytest.raises(StubError) as e:
                await v.request(msg)
            assert e.value.code == "forbidden"
        await v.send(next(scenario("standing")))
        await v.ping()
        assert [e["code"] for e in v.errors] == ["forbidden"]
        assert d.frames.try_get("W", "H") is None
        sub = await v.subscribe("status")  # viewers may subscribe
        assert (await sub.next())["type"] == "status"


async def test_lease_rules(make_daemon: MakeDaemon) -> None:
    d = await make_daemon(**{"server.lease_force_after_s": 0.3})
    async with (
        # op1 speaks 1.3 (no clock probes to answer) and sends no keepalives: it can fall silent
        StubClient(port=d.port, name="op1", role="operator", version="1.3", keepalive_s=None) as a,
        StubClient(port=d.port, name="op2", role="operator") as b,
    ):
        assert a.welcome is not None and a.welcome["lease"] is True
        assert b.welcome is not None and b.welcome["lease"] is False
        gen = d.lease.generation
        with pytest.raises(StubError) as e:
            await b.request({"type": "take_lease"})
        assert e.value.code == "lease_held" and "op1" in e.value.message
        await b.send(next(scenario("standing")))  # hmd without the lease
        await b.ping()
        assert [x["code"] for x in b.errors] == ["lease_held"]
        # the holder is active: force is refused, and nothing changes
        with pytest.raises(StubError) as e:
            await b.request({"type": "take_lease", "force": True})
        assert e.value.code == "lease_held" and "silence" in e.value.message
        assert d.lease.holder is not None and d.lease.holder.client == "op1"
        assert d.lease.generation == gen
        # silent for longer than lease_force_after_s: force is allowed, and audited in the log
        await asyncio.sleep(0.4)
        r = await b.request({"type": "take_lease", "force": True})
        assert r["held"] is True and r["generation"] == gen + 1
        assert d.lease.holder is not None and d.lease.holder.client == "op2"
        await a.ping()
        assert any(m["type"] == "lease" and m["held"] is False for m in a.alerts)
        n_before = sum(m["type"] == "lease" for m in a.alerts)
        await b.request({"type": "release_lease"})
        assert d.lease.holder is None
        await a.ping()  # the other operator is told the lease is free
        freed = [m for m in a.alerts if m["type"] == "lease"][n_before:]
        assert freed and freed[-1]["held"] is False and freed[-1].get("holder") is None
        r = await a.request({"type": "take_lease"})
        assert r["held"] is True and r["generation"] == gen + 2
    await asyncio.sleep(0.1)
    assert d.lease.holder is None  # released when its holder disconnected


async def test_a_supervisor_may_force_the_lease_at_once(make_daemon: MakeDaemon) -> None:
    d = await make_daemon(**{"server.supervisors": ["safety-officer"]})
    async with (
        StubClient(port=d.port, name="op1", role="operator") as a,
        StubClient(port=d.port, name="safety-officer", role="operator") as sup,
    ):
        assert a.welcome is not None and a.welcome["lease"] is True
        r = await sup.request({"type": "take_lease", "force": True})
        assert r["held"] is True
        assert d.lease.holder is not None and d.lease.holder.client == "safety-officer"


async def test_the_lease_is_granted_only_to_a_registered_session(make_daemon: MakeDaemon) -> None:
    """The welcome's lease belongs to a session that ``status`` lists."""
    d = await make_daemon()
    async with StubClient(port=d.port, name="op1", role="operator") as a:
        assert a.welcome is not None and a.welcome["lease"] is True
        holder = d.lease.holder
        assert holder is not None and d.is_registered(holder)
        st = d.status_message()
        assert [c.lease for c in st.clients] == [True]


# -- subscriptions and QoS -------------------------------------------------------------------


async def test_hmd_poses_flow_to_the_frame_graph_and_subscribers(make_daemon: MakeDaemon) -> None:
    d = await make_daemon()
    async with (
        StubClient(port=d.port, name="hl2", role="operator") as op,
        StubClient(port=d.port, name="viewer") as v,
    ):
        sub = await v.subscribe("hmd")
        msgs = list(scenario("reach-in", rate_hz=60, duration_s=0.2))
        for m in msgs:
            await op.send(m)
        got = await sub.next()
        while got["stamp"] != msgs[-1]["stamp"]:
            got = await sub.next()
        assert len(got["right"]["joints"]) == 26 and got["client"] == "hl2"
        T = d.frames.get("W", "H").T
        assert T[:3, 3] == pytest.approx(msgs[-1]["head"]["position"], abs=1e-9)
        assert d.world is None  # all devices off: no simulated world


async def test_frames_topic_streams_requested_transforms(make_daemon: MakeDaemon) -> None:
    d = await make_daemon()
    import numpy as np

    from server import transforms as tf

    d.frames.set("N", "O_head", tf.translation(0, 0, -1.5), source="test")
    d.frames.set("O_head", "MRI", tf.translation(0, 0.1, 0), static=True)
    d.frames.set("N", "W", tf.rot_axis((0, 0, 1), np.pi / 2), static=True)
    async with StubClient(port=d.port) as c:
        sub = await c.subscribe(
            "frames",
            rate_hz=50,
            frames=[{"target": "W", "source": "MRI"}, {"target": "W", "source": "flange"}],
        )
        t0 = time.monotonic()
        first = await sub.next()
        for _ in range(4):
            await sub.next()
        assert time.monotonic() - t0 < 2.0
        ok, missing = first["transforms"]
        assert ok["available"] and missing["available"] is False
        want = tf.invert(tf.rot_axis((0, 0, 1), np.pi / 2)) @ tf.translation(0, 0.1, -1.5)
        assert ok["pose"]["position"] == pytest.approx(list(want[:3, 3]), abs=1e-12)


async def test_sim_topic_only_in_simulated_mode(make_daemon: MakeDaemon) -> None:
    d = await make_daemon()
    async with StubClient(port=d.port) as c:
        with pytest.raises(StubError) as e:
            await c.subscribe("sim")
        assert e.value.code == "not_simulated"


async def test_sim_topic_exposes_ground_truth(make_daemon: MakeDaemon) -> None:
    d = await make_daemon(**{"devices.clicker.mode": "simulated"})
    assert d.world is not None
    async with StubClient(port=d.port) as c:
        assert c.welcome is not None and "sim" in c.welcome["topics"]
        sub = await c.subscribe("sim")
        s = await sub.next()
        edges = {(e["parent"], e["child"]) for e in s["edges"]}
        assert ("N", "W") in edges and ("H", "O_holo") in edges and ("O_head", "MRI") in edges


async def test_slow_client_does_not_delay_a_fast_one(make_daemon: MakeDaemon) -> None:
    """A viewer that never reads gets no backlog; the fast one keeps receiving promptly."""
    d = await make_daemon()
    slow = await RawPeer.open(d.port, rcvbuf=4096)
    await slow.hello(client="slow")
    await slow.send({"type": "subscribe", "id": 1, "topic": "hmd"})
    async with (
        StubClient(port=d.port, name="op", role="operator") as op,
        StubClient(port=d.port, name="fast") as fast,
    ):
        sub = await fast.subscribe("hmd")
        lags: list[float] = []
        msgs = list(scenario("reach-in", rate_hz=240, duration_s=2.0))
        for m in msgs:
            sent = time.monotonic()
            await op.send(m)
            got = await sub.next(timeout=5.0)
            while got["stamp"] != m["stamp"]:
                got = await sub.next(timeout=5.0)
            lags.append(time.monotonic() - sent)
        lags.sort()
        assert lags[len(lags) // 2] < 0.05, f"median publish->receipt {lags[len(lags) // 2]:.3f} s"
        slow_session = next(s for s in d.sessions.values() if s.client == "slow")
        assert slow_session.outbox.overwritten > 0  # latest-only replaced unsent samples
        # the slow client now reads: it gets a bounded amount, then the newest sample
        seqs: list[int] = []
        while True:
            try:
                m = await slow.recv(timeout=1.0)
            except TimeoutError:
                break
            if m["type"] == "hmd":
                seqs.append(m["seq"])
        assert seqs, "slow client got nothing"
        assert len(seqs) < len(msgs) / 2, f"slow client got a backlog of {len(seqs)} samples"
        assert seqs[-1] == d.hub.seq["hmd"]
    slow.close()


async def test_client_over_its_reliable_bound_is_disconnected(make_daemon: MakeDaemon) -> None:
    d = await make_daemon(
        **{
            "server.reliable_queue_limit": 8,
            "server.slow_client_timeout_s": 0.5,
            "server.write_buffer_bytes": 4096,
        }
    )
    p = await RawPeer.open(d.port, rcvbuf=4096)
    await p.hello(client="hog")
    ping = json.dumps({"type": "ping", "id": 1}).encode()
    batch = (struct.pack(">I", len(ping)) + ping) * 2000
    deadline = time.monotonic() + 20
    with pytest.raises((ConnectionError, OSError)):
        while time.monotonic() < deadline:
            await p.write(batch)
            await asyncio.sleep(0.05)
            if not any(s.client == "hog" for s in d.sessions.values()):
                raise ConnectionResetError("disconnected")
    assert not any(s.client == "hog" for s in d.sessions.values())
    async with StubClient(port=d.port) as c:  # the daemon keeps serving
        await c.ping()
    p.close()


async def test_fifty_concurrent_clients(make_daemon: MakeDaemon) -> None:
    d = await make_daemon()
    clients = [
        StubClient(port=d.port, name=f"c{i}", encoding=("json", "msgpack")[i % 2])
        for i in range(50)
    ]
    await asyncio.gather(*(c.connect() for c in clients))
    try:
        subs = await asyncio.gather(*(c.subscribe("status") for c in clients))
        pongs = await asyncio.gather(*(c.ping() for c in clients))
        assert all(p["type"] == "pong" for p in pongs)
        first = await asyncio.gather(*(s.next(timeout=5.0) for s in subs))
        assert all(f["type"] == "status" for f in first)
        assert len(d.sessions) == 50
        latest = await subs[0].next(timeout=5.0)
        assert len(latest["clients"]) == 50
    finally:
        await asyncio.gather(*(c.close() for c in clients))


async def test_stub_reconnects_and_resubscribes(tmp_path: Path) -> None:
    from server.app import Daemon
    from server.config import load_config
    from tests.conftest import DEVICES_OFF

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = load_config(None, {"server.port": port, "data_dir": str(tmp_path), **DEVICES_OFF})
    d1 = Daemon(cfg)
    await d1.start()
    c = StubClient(port=port, backoff_initial=0.05, backoff_max=0.2)
    await c.connect()
    sub = await c.subscribe("status")
    await sub.next()
    first_session = c.welcome["session_id"] if c.welcome else None
    await d1.stop()
    d2 = Daemon(cfg)
    await d2.start()
    try:
        got = await sub.next(timeout=10.0)
        while got["uptime_s"] > 5:  # a sample from the new daemon
            got = await sub.next(timeout=10.0)
        assert c.connections == 2 and c.welcome is not None
        assert c.welcome["session_id"] != first_session
    finally:
        await c.close()
        await d2.stop()


# -- shutdown ----------------------------------------------------------------------------------


def test_graceful_shutdown_on_sigterm(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "server", "--port", "0", "--data-dir", str(tmp_path)],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert proc.stderr is not None
        port = None
        deadline = time.monotonic() + 60
        while port is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            m = re.search(r"listening .*port=(\d+)", line)
            if m:
                port = int(m.group(1))
        assert port is not None, "daemon did not start"

        async def session() -> dict[str, object] | None:
            c = StubClient(port=port, reconnect=False)
            await c.connect()
            await c.subscribe("status")
            proc.send_signal(signal.SIGTERM)
            for _ in range(100):
                if c.bye is not None:
                    break
                await asyncio.sleep(0.05)
            await c.close()
            return c.bye

        bye = asyncio.run(session())
        assert bye is not None and "shutting down" in str(bye["reason"])
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


async def test_simulated_hmd_marker_follows_the_streamed_head(make_daemon: MakeDaemon) -> None:
    """The tracker's view of the headset marker is driven by the stub's head poses."""
    import numpy as np

    from server import transforms as tf

    d = await make_daemon(**{"devices.clicker.mode": "simulated"})
    assert d.world is not None and d.world.fk is not None
    tool = d.world.marker_pose("tool")  # the instrument follows the simulated joints
    assert tool is not None
    np.testing.assert_allclose(
        tool,
        d.world.T_N_robot_base @ d.world.fk(d.world.q) @ d.world.T_flange_O_tool,
        atol=1e-12,
    )
    async with StubClient(port=d.port, role="operator") as op:
        msg = list(scenario("reach-in", rate_hz=60, duration_s=0.5))[-1]
        await op.send(msg)
        await op.ping()
    head = tf.from_pos_quat(msg["head"]["position"], msg["head"]["orientation"])
    want = d.world.T_N_W @ head @ d.world.T_H_O_holo
    got = d.world.marker_pose("hmd")
    assert got is not None
    np.testing.assert_allclose(got, want, atol=1e-9)


async def test_clicker_events_are_handed_to_pipelines(make_daemon: MakeDaemon) -> None:
    """A simulated click reaches both the ``clicker`` topic and a typed event subscriber."""
    d = await make_daemon(
        **{
            "devices.clicker.mode": "simulated",
            "devices.clicker.sim_script": "idle:0.2,press:0.1,loop",
        }
    )
    handed: list[ClickerSelect] = []
    d.events.subscribe(ClickerSelect, handed.append)
    async with StubClient(port=d.port) as c:
        sub = await c.subscribe("clicker")
        while (await sub.next(timeout=5.0))["event"] != "select_target":
            pass
    assert handed and all(isinstance(e, ClickerSelect) for e in handed)
    assert handed[0].device_id == d.config.devices.clicker.sim_device_id
