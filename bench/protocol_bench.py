"""Protocol benchmark: codec cost and pose fan-out latency.

1. encode + decode of a 10-tool ``tracking`` frame, JSON vs msgpack (the peer of each other);
2. a 60 Hz ``hmd`` pose topic (head + 2 x 26 joints, packed as a headset sends them in 1.6;
   ``--hands joints`` for the 1.0 form) fanned out by the daemon to 8 clients on
   loopback (half JSON, half msgpack): publish-to-receipt latency p50/p99, from the publisher's
   write to the frame's arrival at each subscriber's socket (the clients' own decoding is left
   out: it is the client's cost, not the daemon's). Daemon, publisher and subscribers run in three
   processes on the shared CLOCK_MONOTONIC. Budget: p99 < 1 ms, and msgpack encode + decode at
   most JSON's time;
3. the same run against the peer, a bare relay (decode once, re-encode once, write to each tap,
   no validation or sessions): the machine's own floor for the path (kernel loopback sends and
   process wake-ups), and the daemon's p99 as a ratio of it.

The daemon (and the relay in its run) is pinned to CPU 0 and the publisher and the subscribers to
the other CPUs, as if the clients were on their own machines (a headset is): sharing a core with
its own eight subscribers, every loopback write wakes a subscriber that preempts the daemon on
the spot, and the writes to the last clients cost three to four times as much (measured on a
2-core VM: 30-40 us per write instead of 9). ``--no-pin`` measures that shared case.

    python bench/protocol_bench.py [--quick] [--clients 8] [--seconds 20] [--no-pin]

The last line of stdout is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import re
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from clients.unity_stub.client import StubClient  # noqa: E402
from clients.unity_stub.scenarios import scenario  # noqa: E402
from protocol import codec  # noqa: E402
from protocol.common import Pose  # noqa: E402
from protocol.messages import Encoding  # noqa: E402
from protocol.topics import TrackedTool, TrackingMessage  # noqa: E402
from protocol.version import VERSION  # noqa: E402

BUDGET_P99_MS = 1.0


def tracking_frame() -> TrackingMessage:
    tools = [
        TrackedTool(
            name=f"tool{i}",
            role="tool",
            child_frame="O_tool",
            visible=True,
            pose=Pose(
                position=(0.1 * i, -0.2, -1.5 - 0.01 * i),
                orientation=(0.1, 0.2, 0.3, 0.9273618495495703),
                frame="N",
                stamp=1234.5,
            ),
            rms_error_m=0.00025,
            status="ok",
        )
        for i in range(10)
    ]
    return TrackingMessage(seq=1, stamp=1234.5, frame_number=4711, tools=tools)


def bench_codec(n: int, rounds: int = 5) -> dict[str, dict[str, float]]:
    """Encode and decode times per message: the encodings take turns, ``rounds`` rounds of
    ``n / rounds`` messages each, and each figure is its best round (like ``timeit``), so a
    hiccup of the machine during one encoding's turn does not decide the ratio."""
    msg = tracking_frame()
    encs = (Encoding.json, Encoding.msgpack)
    payloads = {enc: codec.encode(msg, enc) for enc in encs}
    for enc in encs:
        for _ in range(200):
            codec.decode_server(codec.encode(msg, enc), enc)
    per = max(1, n // rounds)
    best = {(enc, step): float("inf") for enc in encs for step in ("encode", "decode")}
    for _ in range(rounds):
        for enc in encs:
            t0 = time.perf_counter()
            for _ in range(per):
                codec.encode(msg, enc)
            t1 = time.perf_counter()
            for _ in range(per):
                codec.decode_server(payloads[enc], enc)
            t2 = time.perf_counter()
            best[enc, "encode"] = min(best[enc, "encode"], (t1 - t0) / per)
            best[enc, "decode"] = min(best[enc, "decode"], (t2 - t1) / per)
    out: dict[str, dict[str, float]] = {}
    for enc in encs:
        t_enc, t_dec = best[enc, "encode"], best[enc, "decode"]
        out[enc.value] = {
            "bytes": len(payloads[enc]),
            "encode_us": t_enc * 1e6,
            "decode_us": t_dec * 1e6,
            "total_us": (t_enc + t_dec) * 1e6,
        }
    return out


def server_cpus(pin: bool) -> tuple[set[int] | None, set[int] | None]:
    """(the daemon's CPUs, the clients' CPUs), or (None, None) unpinned or on one CPU."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if not pin or len(cpus) < 2:
        return None, None
    return {cpus[0]}, set(cpus[1:])


def start_daemon(sets: list[str], cpus: set[int] | None) -> tuple[subprocess.Popen[str], int]:
    cmd = [
        sys.executable, "-m", "server", "--port", "0", "--data-dir", "/tmp/ramsd-bench",
        "--set", "devices.ndi.mode=off", "--set", "devices.iiwa.mode=off",
        "--set", "devices.clicker.mode=off",
    ]  # fmt: skip
    for kv in sets:
        cmd += ["--set", kv]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=None if cpus is None else (lambda: os.sched_setaffinity(0, cpus)),
    )
    assert proc.stderr is not None
    while True:
        line = proc.stderr.readline()
        if not line:
            raise RuntimeError("daemon did not start")
        m = re.search(r"listening .*port=(\d+)", line)
        if m:
            return proc, int(m.group(1))


def publisher(port: int, seconds: float, ready: Any, sent: Any, packed: bool) -> None:
    """Stream a 60 Hz operator; ``sent[i]`` = CLOCK_MONOTONIC just before sample i hit the socket.

    Each sample's ``stamp`` is its index, so receivers can pair it with its send time.
    """

    async def run() -> None:
        async with StubClient(port=port, name="bench-hmd", role="operator") as c:
            assert c._writer is not None
            frames = []
            for i, msg in enumerate(scenario("reach-in", 60.0, seconds, packed=packed)):
                msg["stamp"] = float(i)
                payload = json.dumps(msg).encode()
                frames.append(len(payload).to_bytes(4, "big") + payload)
            ready.wait()
            period = 1 / 60
            t_start = time.monotonic()
            for i, data in enumerate(frames[: len(sent)]):
                sent[i] = time.monotonic()
                c._writer.write(data)
                await c._writer.drain()
                await asyncio.sleep(max(0.0, t_start + (i + 1) * period - time.monotonic()))
            await asyncio.sleep(0.3)

    import uvloop

    uvloop.run(run())


def relay(port_out: Any, cpus: set[int] | None) -> None:
    """The peer: the least a correct server must do on this path, on the same machine. It
    reads the publisher's frames, decodes each JSON payload once, re-encodes it once as msgpack,
    and writes the right one to each subscriber (TCP_NODELAY, uvloop, one process). No
    validation, no sessions, no topics: its latency is this machine's floor for the path."""
    if cpus is not None:
        os.sched_setaffinity(0, cpus)
    import msgpack
    import uvloop

    from protocol.framing import FrameDecoder

    async def run() -> None:
        subs: list[tuple[asyncio.WriteTransport, bool]] = []

        class Conn(asyncio.Protocol):
            def __init__(self) -> None:
                self.dec = FrameDecoder(1 << 24)
                self.role: str | None = None
                self.transport: asyncio.WriteTransport | None = None

            def connection_made(self, transport: Any) -> None:
                self.transport = transport
                sock = transport.get_extra_info("socket")
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

            def data_received(self, data: bytes) -> None:
                for payload in self.dec.feed(data):
                    if self.role is None:
                        hello = json.loads(payload)
                        self.role = hello.get("role", "viewer")
                        if self.role == "viewer":
                            assert self.transport is not None
                            subs.append((self.transport, hello["encodings"][0] == "msgpack"))
                        continue
                    if self.role != "operator":
                        continue  # the taps' subscribe request
                    msg = json.loads(payload)
                    if msg.get("type") != "hmd_pose":
                        continue
                    msg["type"] = "hmd"
                    js = json.dumps(msg).encode()
                    mp_ = msgpack.packb(msg)
                    frames = (len(js).to_bytes(4, "big") + js, len(mp_).to_bytes(4, "big") + mp_)
                    for t, is_mp in subs:
                        t.write(frames[is_mp])

        loop = asyncio.get_running_loop()
        server = await loop.create_server(Conn, "127.0.0.1", 0)
        port_out.value = server.sockets[0].getsockname()[1]
        await asyncio.Event().wait()

    uvloop.run(run())


def raw_publisher(port: int, seconds: float, ready: Any, sent: Any, packed: bool) -> None:
    """The publisher of the relay run: the same frames as ``publisher``, on a bare socket."""
    s = socket.create_connection(("127.0.0.1", port))
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    hello = json.dumps({"type": "hello", "role": "operator", "encodings": ["json"]}).encode()
    s.sendall(len(hello).to_bytes(4, "big") + hello)
    frames = []
    for i, msg in enumerate(scenario("reach-in", 60.0, seconds, packed=packed)):
        msg["stamp"] = float(i)
        payload = json.dumps(msg).encode()
        frames.append(len(payload).to_bytes(4, "big") + payload)
    ready.wait()
    period = 1 / 60
    t_start = time.monotonic()
    for i, data in enumerate(frames[: len(sent)]):
        sent[i] = time.monotonic()
        s.sendall(data)
        time.sleep(max(0.0, t_start + (i + 1) * period - time.monotonic()))
    time.sleep(0.3)
    s.close()


async def subscribers(port: int, n: int, seconds: float, ready: Any) -> list[tuple[int, float]]:
    """n clients; each frame is timestamped on arrival, decoded only after the run."""
    from protocol.framing import FrameDecoder

    arrivals: list[list[tuple[float, bytes]]] = [[] for _ in range(n)]
    loop = asyncio.get_running_loop()

    class Tap(asyncio.Protocol):
        def __init__(self, k: int) -> None:
            self.k = k
            self.dec = FrameDecoder(1 << 24)

        def data_received(self, data: bytes) -> None:
            now = time.monotonic()
            for payload in self.dec.feed(data):
                arrivals[self.k].append((now, payload))

    taps = []
    for i in range(n):
        _, w = await asyncio.open_connection("127.0.0.1", port)
        # taps speak the current protocol (hands in their sender's form), and answer no clock
        # probes (the daemon does not need them to stream)
        hello = {"type": "hello", "version": VERSION, "encodings": [("json", "msgpack")[i % 2]],
                 "client": f"tap{i}", "role": "viewer"}  # fmt: skip
        p = json.dumps(hello).encode()
        w.write(len(p).to_bytes(4, "big") + p)
        sub = {"type": "subscribe", "id": 1, "topic": "hmd"}
        q = json.dumps(sub).encode() if i % 2 == 0 else __import__("msgpack").packb(sub)
        w.write(len(q).to_bytes(4, "big") + q)
        await w.drain()
        sock = w.transport.get_extra_info("socket").dup()
        w.transport.pause_reading()  # type: ignore[attr-defined]

        def tap(k: int = i) -> Tap:
            return Tap(k)

        transport, _ = await loop.create_connection(tap, sock=sock)
        taps.append((w, transport))
    await asyncio.sleep(0.2)
    for a in arrivals:
        a.clear()
    ready.set()
    await asyncio.sleep(seconds + 1.0)
    for w, t in taps:
        t.close()
        w.close()
    import msgpack

    out: list[tuple[int, float]] = []
    for i, a in enumerate(arrivals):
        for now, payload in a:
            msg = msgpack.unpackb(payload) if i % 2 else json.loads(payload)
            if msg.get("type") == "hmd":
                out.append((int(msg["stamp"]), now))
    return out


def pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p / 100 * len(xs)))]


def fan_out(port: int, pub_fn: Any, clients: int, seconds: float, packed: bool) -> list[float]:
    """Latencies (s) of one run: ``pub_fn`` streams at 60 Hz, ``clients`` taps receive."""
    ready = mp.Event()
    sent = mp.Array("d", int(seconds * 60), lock=False)
    pub = mp.Process(target=pub_fn, args=(port, seconds, ready, sent, packed))
    pub.start()
    import uvloop

    got = uvloop.run(subscribers(port, clients, seconds, ready))
    pub.join(timeout=30)
    return [t - sent[i] for i, t in got if i < len(sent) and sent[i] > 0]


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="short run (under 30 s)")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument(
        "--hands",
        choices=("packed", "joints"),
        default="packed",
        help="the headset's hand form: packed (1.6, what a headset sends) or joints (1.0)",
    )
    ap.add_argument(
        "--no-pin",
        action="store_true",
        help="let the daemon share its CPUs with the publisher and the subscribers",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a daemon config override, e.g. recording.enabled=false (repeatable)",
    )
    args = ap.parse_args()
    seconds = args.seconds or (5.0 if args.quick else 20.0)

    codec_figs = bench_codec(2000 if args.quick else 20000)
    print("10-tool tracking frame, encode + decode")
    print(f"  {'encoding':<9}{'bytes':>7}{'encode us':>11}{'decode us':>11}{'total us':>10}")
    for enc, f in codec_figs.items():
        figs = f"{f['encode_us']:>11.1f}{f['decode_us']:>11.1f}{f['total_us']:>10.1f}"
        print(f"  {enc:<9}{f['bytes']:>7}{figs}")

    packed = args.hands == "packed"
    daemon_cpus, client_cpus = server_cpus(not args.no_pin)
    if client_cpus is not None:
        os.sched_setaffinity(0, client_cpus)  # the publisher and the subscribers (inherited)
    proc, port = start_daemon(args.set, daemon_cpus)
    try:
        lat = fan_out(port, publisher, args.clients, seconds, packed)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    peer_port = mp.Value("i", 0)
    peer = mp.Process(target=relay, args=(peer_port, daemon_cpus), daemon=True)
    peer.start()
    try:
        while peer_port.value == 0:
            time.sleep(0.01)
        peer_lat = fan_out(peer_port.value, raw_publisher, args.clients, seconds, packed)
    finally:
        peer.terminate()
        peer.join(timeout=10)
    expected = int(seconds * 60) * args.clients
    p50, p99 = pct(lat, 50) * 1e3, pct(lat, 99) * 1e3
    print(
        f"\n60 Hz hmd topic ({args.hands} hands) -> {args.clients} clients on loopback, "
        f"{seconds:g} s"
    )
    where = (
        "daemon and peer sharing every CPU with the clients"
        if daemon_cpus is None
        else f"daemon and peer on CPU {sorted(daemon_cpus)}, clients on {sorted(client_cpus or ())}"
    )
    print(f"  {where}")
    print(f"  samples received {len(lat)} of ~{expected}")
    print(f"  publish->receipt p50 {p50:.3f} ms   p99 {p99:.3f} ms   max {max(lat) * 1e3:.3f} ms")
    peer50, peer99 = pct(peer_lat, 50) * 1e3, pct(peer_lat, 99) * 1e3
    print(
        f"  peer (a bare relay: decode once, re-encode once, write; no validation) "
        f"p50 {peer50:.3f} ms   p99 {peer99:.3f} ms: this machine's floor for the path"
    )
    print(f"  budget p99 < {BUDGET_P99_MS} ms")
    codec_ratio = codec_figs["msgpack"]["total_us"] / codec_figs["json"]["total_us"]
    print(f"  msgpack / json codec time {codec_ratio:.2f} (budget <= 1)")
    ok = p99 < BUDGET_P99_MS and len(lat) >= 0.95 * expected and codec_ratio <= 1.0
    result = {
        "bench": "protocol_bench",
        "ok": ok,
        "codec_json_us": round(codec_figs["json"]["total_us"], 2),
        "codec_msgpack_us": round(codec_figs["msgpack"]["total_us"], 2),
        "msgpack_vs_json": round(
            codec_figs["msgpack"]["total_us"] / codec_figs["json"]["total_us"], 3
        ),
        "fanout_clients": args.clients,
        "hands": args.hands,
        "pinned": daemon_cpus is not None,
        "fanout_p50_ms": round(p50, 3),
        "fanout_p99_ms": round(p99, 3),
        "fanout_mean_ms": round(statistics.fmean(lat) * 1e3, 3),
        "received": len(lat),
        "expected": expected,
        "peer": "bare uvloop relay (decode once, re-encode once, write)",
        "peer_p50_ms": round(peer50, 3),
        "peer_p99_ms": round(peer99, 3),
        "budget": {"fanout_p99_ms": BUDGET_P99_MS, "msgpack_vs_json": 1.0},
        "ratio": round(p99 / peer99, 3),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
