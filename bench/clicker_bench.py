"""Clicker latency: datagram sent -> ``clicker`` event received by a stub client, on loopback.

Starts the daemon in-process (clicker in real mode on an ephemeral UDP port, other devices off),
connects a stub client subscribed to ``clicker``, then sends authentic datagrams one at a time
(the joystick alternating between two deflections, so each gives exactly one ``nudge``) and times
each from just before ``sendto`` to the stub client's receipt of the matching event (by
``device_seq``). Also times the receiver's per-datagram cost (valid, bad tag, garbage), which
bounds what a flood costs the event loop.

Budget: p99 < 5 ms. Usage: python bench/clicker_bench.py [--quick] [--n N] [--no-uvloop]
The last stdout line is one JSON object.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from clients.unity_stub.client import StubClient
from devices.clicker.codec import ClickerSample, encode
from devices.clicker.receiver import ClickerReceiver
from server.app import Daemon
from server.config import DaemonConfig, DevicesConfig, ServerConfig
from server.devices import clicker as adapter

BUDGET_MS = 5.0
KEY_HEX = "b7" * 32
KEY = bytes.fromhex(KEY_HEX)


def percentile(xs: list[float], q: float) -> float:
    s = sorted(xs)
    i = min(len(s) - 1, max(0, round(q / 100.0 * (len(s) - 1))))
    return s[i]


async def end_to_end(n: int, warmup: int) -> list[float]:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = DaemonConfig(
            server=ServerConfig(port=0),
            devices=DevicesConfig.model_validate(
                {
                    "ndi": {"mode": "off"},
                    "iiwa": {"mode": "off"},
                    "clicker": {
                        "mode": "real",
                        "host": "127.0.0.1",
                        "port": 0,
                        "devices": [{"id": 1, "key_hex": KEY_HEX}],
                        "lost_after_s": 30.0,
                    },
                }
            ),
            data_dir=tmp,
        )
        d = Daemon(cfg)
        await d.start()
        try:
            svc = d.devices["clicker"]
            assert isinstance(svc, adapter.ClickerService) and svc.listener is not None
            addr = svc.listener.address
            assert addr is not None
            lat: list[float] = []
            async with StubClient("127.0.0.1", d.port, name="bench", reconnect=False) as c:
                sub = await c.subscribe("clicker")
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.setblocking(False)
                try:
                    for seq in range(1, n + warmup + 1):
                        jx = 16000 if seq % 2 else -16000
                        data = encode(ClickerSample(1, seq, seq * 10, 0, jx, 0, 90), KEY)
                        t0 = time.perf_counter()
                        sock.sendto(data, addr)
                        while True:
                            m = await sub.next(timeout=5.0)
                            if m.get("device_seq") == seq and m["event"] == "nudge":
                                break
                        dt = time.perf_counter() - t0
                        if seq > warmup:
                            lat.append(dt * 1000.0)
                        await asyncio.sleep(0.005)  # stay well under the 250 Hz rate limit
                finally:
                    sock.close()
            return lat
        finally:
            await d.stop()


def receiver_cost_us(n: int) -> dict[str, float]:
    quiet = logging.getLogger("clicker_bench.quiet")
    quiet.setLevel(logging.ERROR)
    rx = ClickerReceiver({1: KEY}, max_rate_hz=1e9, burst=1e9, log=quiet)
    valid = [encode(ClickerSample(1, s, 0, 0, 0, 0, 50), KEY) for s in range(1, n + 1)]
    forged = bytearray(valid[0])
    forged[-1] ^= 1
    cases = {"valid": valid, "bad_tag": [bytes(forged)] * n, "garbage": [b"x" * 37] * n}
    out: dict[str, float] = {}
    for name, datagrams in cases.items():
        t0 = time.perf_counter()
        for i, data in enumerate(datagrams):
            rx.receive(data, i * 1e-3)
        out[name] = (time.perf_counter() - t0) / n * 1e6
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer samples (finishes in seconds)")
    ap.add_argument("--n", type=int, default=None, help="measured datagrams")
    ap.add_argument("--no-uvloop", action="store_true", help="use the stock asyncio loop")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    n = args.n or (300 if args.quick else 2000)
    loop_name = "asyncio"
    if not args.no_uvloop:
        try:
            import uvloop

            uvloop.install()
            loop_name = "uvloop"
        except ImportError:
            pass
    lat = asyncio.run(end_to_end(n, warmup=20))
    cost = receiver_cost_us(20000 if not args.quick else 5000)
    p50, p99 = percentile(lat, 50), percentile(lat, 99)
    rows = [
        ("datagram -> stub client event, p50", f"{p50:.3f} ms"),
        ("datagram -> stub client event, p99", f"{p99:.3f} ms"),
        ("datagram -> stub client event, max", f"{max(lat):.3f} ms"),
        ("datagram -> stub client event, mean", f"{statistics.fmean(lat):.3f} ms"),
        ("receiver cost, valid datagram", f"{cost['valid']:.2f} us"),
        ("receiver cost, bad tag", f"{cost['bad_tag']:.2f} us"),
        ("receiver cost, garbage", f"{cost['garbage']:.2f} us"),
        ("budget p99", f"{BUDGET_MS:.1f} ms"),
    ]
    print(f"clicker latency on loopback ({loop_name}, n={len(lat)})")
    w = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"  {k:<{w}}  {v:>12}")
    result = {
        "bench": "clicker_bench",
        "ok": p99 < BUDGET_MS,
        "n": len(lat),
        "loop": loop_name,
        "p50_ms": round(p50, 4),
        "p99_ms": round(p99, 4),
        "max_ms": round(max(lat), 4),
        "receiver_valid_us": round(cost["valid"], 3),
        "receiver_bad_tag_us": round(cost["bad_tag"], 3),
        "budget": BUDGET_MS,
        "ratio": round(p99 / BUDGET_MS, 4),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
