"""NDI benchmark: parse time of 6-tool BX and TX replies; end-to-end latency over the pty.

End to end = from the simulator's write() of a BX reply to the frame-graph update made from it,
polling at 60 Hz through a real pty (simulator thread <-> our asyncio driver): once with 6 tools
and a minimal callback, once through the daemon adapter itself (SimWorld, 5 roles, tracking
topic payload built), and once with the simulator in its own process, as a real tracker is
(no GIL shared with the driver). Budget: p99 < 2 ms for all three; "ratio" uses the worst.
The last stdout line is one JSON object.

    python bench/ndi_bench.py [--quick]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import statistics
import sys
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from devices.ndi import rom as romlib
from devices.ndi import state as st
from devices.ndi.commands import Command
from devices.ndi.connection import NdiConnection
from devices.ndi.driver import DriverOptions, NdiDriver, ToolConfig, TrackingFrame
from devices.ndi.scripted import ScriptedWorld
from devices.ndi.sim_server import SimServer
from devices.ndi.simulator import SimConfig, TrackerCore, binary_reply, reply
from devices.ndi.tracking import DeviceSample, format_bx_body, format_tx, parse_bx
from devices.ndi.transport import ByteStream, SerialStream
from server.frames import FrameGraph

BUDGET_P99_MS = 2.0
STEMS = tuple(romlib.SYNTHETIC_TOOLS)  # 6 tools


def _samples() -> list[DeviceSample]:
    return [
        DeviceSample(i + 1, "valid", 0x31, 1234, (0.7071, 0.0, -0.7071, 0.0),
                     (100.0 + i, -50.0, -1500.0), 0.25)
        for i in range(6)
    ]  # fmt: skip


def _parse_time(wire: bytes, cmd: str, n: int) -> float:
    """Median seconds for send + receive_data + next_event of one reply."""
    times = []
    for _ in range(n):
        c = NdiConnection()
        c.mode = st.Mode.TRACKING
        c.send(Command(cmd, "0801"), 0.0)
        t0 = time.perf_counter()
        c.receive_data(wire)
        ev = c.next_event()
        times.append(time.perf_counter() - t0)
        assert len(ev.tools) == 6  # type: ignore[union-attr]
    return statistics.median(times)


def _graph_writer(arrivals: list[tuple[float, int | None]]) -> Callable[[TrackingFrame], None]:
    """What the daemon adapter does per frame: every tool into (or out of) a frame graph."""
    graph = FrameGraph(clock=time.perf_counter)

    def on_frame(f: TrackingFrame) -> None:
        for p in f.tools:
            if p.T is not None:
                graph.set("N", f"O_{p.name}", p.T, stamp=f.stamp, source="ndi")
            else:
                graph.remove("N", f"O_{p.name}")
        arrivals.append((time.perf_counter(), f.frame_number))

    return on_frame


async def _drive(
    path: str, seconds: float
) -> tuple[list[tuple[float, int | None]], dict[str, int]]:
    """Our driver on the pty at ``path``: frames that reached the graph during ``seconds``."""
    arrivals: list[tuple[float, int | None]] = []

    async def opener() -> ByteStream:
        return SerialStream(path)

    tools = [ToolConfig(s, romlib.synthetic_rom_path(s).read_bytes()) for s in STEMS]
    driver = NdiDriver(opener, tools, _graph_writer(arrivals), DriverOptions(rate_hz=60.0))
    await driver.start()
    t_end = time.perf_counter() + 15.0
    while not arrivals and time.perf_counter() < t_end:
        await asyncio.sleep(0.01)
    first = len(arrivals)
    await asyncio.sleep(seconds)
    measured = arrivals[first:]
    await driver.stop()
    return measured, dict(driver.counters)


async def _latency(seconds: float) -> tuple[list[float], dict[str, int]]:
    world = ScriptedWorld()
    core = TrackerCore(world, SimConfig(seed=1))
    writes: list[tuple[float, bytes]] = []

    def on_write(data: bytes, t: float) -> None:
        if data[:2] == b"\xc4\xa5":
            writes.append((t, data))  # decoded after the run, not on the measured path

    server = SimServer(core, break_silence=0.1, clock=time.perf_counter, on_write=on_write)
    server.start()
    measured, counters = await _drive(server.slave_path, seconds)
    server.stop()
    lat = _pair(writes, measured)
    counters["frames_measured"] = len(lat)
    return lat, counters


def _sim_process(pipe: Connection) -> None:
    """A tracker in its own process, as real hardware is: no GIL shared with the driver."""
    writes: list[tuple[float, bytes]] = []

    def on_write(data: bytes, t: float) -> None:
        if data[:2] == b"\xc4\xa5":
            writes.append((t, data))

    core = TrackerCore(ScriptedWorld(), SimConfig(seed=1))
    with SimServer(core, break_silence=0.1, clock=time.perf_counter, on_write=on_write) as srv:
        pipe.send(srv.slave_path)
        pipe.recv()  # "stop"
    pipe.send(writes)


async def _latency_other_process(seconds: float) -> tuple[list[float], dict[str, int]]:
    ctx = mp.get_context("spawn")
    ours, theirs = ctx.Pipe()
    proc = ctx.Process(target=_sim_process, args=(theirs,), daemon=True)
    proc.start()
    try:
        path = ours.recv() if ours.poll(30) else ""
        measured, counters = await _drive(path, seconds)
        ours.send("stop")
        writes = ours.recv() if ours.poll(30) else []
    finally:
        proc.join(timeout=10)
        if proc.is_alive():
            proc.kill()
    return _pair(writes, measured), counters


def _pair(
    writes: list[tuple[float, bytes]], arrivals: list[tuple[float, int | None]]
) -> list[float]:
    """Match each delivered frame with the first reply that carried its frame number (the
    driver skips replies that repeat a frame number, so counts alone do not pair them)."""
    first_write: dict[int, float] = {}
    for t, data in writes:
        fn = parse_bx(data[6:-2], 0x0801).frame_number
        if fn is not None and fn not in first_write:
            first_write[fn] = t
    return [t - first_write[fn] for t, fn in arrivals if fn is not None and fn in first_write]


async def _adapter_latency(seconds: float) -> tuple[list[float], dict[str, int]]:
    """The daemon's own path: NdiService (simulated mode, SimWorld, 5 roles) -> FrameGraph."""
    import logging

    from server.devices import ndi as adapter
    from server.devices.base import DeviceContext
    from server.simworld import SimWorld

    graph = FrameGraph(clock=time.perf_counter)
    writes: list[tuple[float, bytes]] = []
    arrivals: list[tuple[float, int | None]] = []

    def publish(topic: str, data: dict[str, object]) -> None:
        if topic == "tracking":  # called right after the frame-graph updates of a frame
            fn = data.get("frame_number")
            arrivals.append((time.perf_counter(), fn if isinstance(fn, int) else None))

    ctx = DeviceContext(
        frames=graph,
        publish=publish,
        world=SimWorld.default(),
        log=logging.getLogger("bench.ndi"),
        data_dir="/tmp",
        clock=time.perf_counter,
    )
    svc = adapter.NdiService(adapter.Config(sim=adapter.SimSettings(break_silence_s=0.1)))
    await svc.start(ctx)
    assert svc.sim is not None

    def on_write(data: bytes, t: float) -> None:
        if data[:2] == b"\xc4\xa5":
            writes.append((t, data))

    t_end = time.perf_counter() + 15.0
    while not arrivals and time.perf_counter() < t_end:
        await asyncio.sleep(0.01)
    svc.sim.on_write = on_write  # from the next reply on
    await asyncio.sleep(0.1)
    first = len(arrivals)
    await asyncio.sleep(seconds)
    status = svc.status()
    measured = arrivals[first:]  # before stop(): stopping publishes the loss of tracking
    await svc.stop()
    return _pair(writes, measured), dict(status.counters)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    n = 2000 if args.quick else 20000
    s = _samples()
    bx = binary_reply(format_bx_body(s, 0, 0x0801))
    tx = reply(format_tx(s, 0, 0x0801))
    t_bx = _parse_time(bx, "BX", n)
    t_tx = _parse_time(tx, "TX", n)
    secs = 5.0 if args.quick else 20.0
    lat, counters = asyncio.run(_latency(secs))
    alat, acounters = asyncio.run(_adapter_latency(secs))
    plat, pcounters = asyncio.run(_latency_other_process(secs))
    ok_run = len(lat) > 10 and counters["resyncs"] == 0
    ok_run = ok_run and len(alat) > 10 and acounters["resyncs"] == 0
    ok_run = ok_run and len(plat) > 10 and pcounters["resyncs"] == 0
    plat_ms = sorted(x * 1e3 for x in plat) or [float("nan")]
    q50 = float(np.percentile(plat_ms, 50))
    q99 = float(np.percentile(plat_ms, 99))
    lat_ms = sorted(x * 1e3 for x in lat) or [float("nan")]
    alat_ms = sorted(x * 1e3 for x in alat) or [float("nan")]
    p50 = float(np.percentile(lat_ms, 50))
    p99 = float(np.percentile(lat_ms, 99))
    a50 = float(np.percentile(alat_ms, 50))
    a99 = float(np.percentile(alat_ms, 99))
    worst99 = max(p99, a99, q99)
    print(f"{'figure':<42}{'value':>12}")
    print(f"{'parse 6-tool BX reply (' + str(len(bx)) + ' B), median':<42}{t_bx * 1e6:>9.1f} us")
    print(f"{'parse 6-tool TX reply (' + str(len(tx)) + ' B), median':<42}{t_tx * 1e6:>9.1f} us")
    print(f"{'sim write -> frame graph, p50 (60 Hz, pty)':<42}{p50:>9.3f} ms")
    print(f"{'sim write -> frame graph, p99':<42}{p99:>9.3f} ms")
    print(f"{'sim write -> frame graph, max':<42}{lat_ms[-1]:>9.3f} ms")
    print(f"{'frames measured':<42}{len(lat):>12}")
    print(f"{'daemon adapter (SimWorld, 5 roles), p50':<42}{a50:>9.3f} ms")
    print(f"{'daemon adapter, p99':<42}{a99:>9.3f} ms")
    print(f"{'daemon adapter, frames measured':<42}{len(alat):>12}")
    print(f"{'sim in its own process (as hardware), p50':<42}{q50:>9.3f} ms")
    print(f"{'sim in its own process, p99':<42}{q99:>9.3f} ms")
    print(f"{'sim in its own process, frames measured':<42}{len(plat):>12}")
    print(f"{'budget p99':<42}{BUDGET_P99_MS:>9.3f} ms")
    result = {
        "bench": "ndi_bench",
        "ok": bool(ok_run and worst99 < BUDGET_P99_MS),
        "parse_bx_6_us": round(t_bx * 1e6, 2),
        "parse_tx_6_us": round(t_tx * 1e6, 2),
        "latency_p50_ms": round(p50, 4),
        "latency_p99_ms": round(p99, 4),
        "latency_max_ms": round(lat_ms[-1], 4),
        "frames": len(lat),
        "adapter_latency_p50_ms": round(a50, 4),
        "adapter_latency_p99_ms": round(a99, 4),
        "adapter_frames": len(alat),
        "process_latency_p50_ms": round(q50, 4),
        "process_latency_p99_ms": round(q99, 4),
        "process_frames": len(plat),
        "resyncs": counters["resyncs"] + acounters["resyncs"] + pcounters["resyncs"],
        "budget": BUDGET_P99_MS,
        "ratio": round(worst99 / BUDGET_P99_MS, 4),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
