"""FRI reply latency while the daemon is busy: the budget behind devices/iiwa/README.md.

Three processes plus load, all on this machine:

- the robot-controller simulator (``rams-sim iiwa``, its own process), sending monitoring
  messages every 5 ms, then every 1 ms, and measuring each reply's latency (kernel receive
  timestamp minus send time) and the replies it never got;
- the daemon (``server.app.Daemon``, its own process) with ``devices.iiwa.mode = "real"``:
  the FRI client runs in the daemon's FRI child process and follows a slow joint trajectory;
  the daemon also runs a CPU-heavy job in a worker process;
- this process: 4 operator clients (``clients.unity_stub``) streaming 60 Hz HMD poses from
  ``clients.unity_stub.scenarios`` (one holds the lease, so the daemon applies its poses and
  rejects the others' with an error reply, after decoding them), all 4 subscribed to ``hmd``
  and ``robot_state``.

Budgets (issue 4): at 5 ms, zero missed replies and p99.9 < 1 ms; at 1 ms, p99 < 0.5 ms.

    python bench/fri_loop_bench.py            # 60 s per period, SCHED_FIFO 80 as the daemon
    python bench/fri_loop_bench.py --quick    # short runs, under 30 s in all
    python bench/fri_loop_bench.py --rt 0     # normal priority (fails the budget on 2 cores)
    python bench/fri_loop_bench.py --nice-worker 10   # the CPU job at a lower priority
    python bench/fri_loop_bench.py --no-record        # without the session recording (peer)
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import multiprocessing as mp
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# -- the daemon process --------------------------------------------------------------------------
def _cpu_job(seconds: float, nice: int) -> None:
    """A CPU-heavy job in the daemon's worker process (pure Python, holds its own GIL)."""
    if nice:
        os.nice(nice)
    end = time.monotonic() + seconds
    x = 0
    while time.monotonic() < end:
        x += sum(i * i for i in range(20000))


async def _daemon_main(args: argparse.Namespace) -> None:
    import numpy as np

    from devices.iiwa.trajectory import JointTrajectory
    from server.app import Daemon
    from server.config import load_config
    from server.devices.iiwa import IiwaService

    overrides: dict[str, Any] = {
        "server.port": 0,
        "data_dir": tempfile.mkdtemp(prefix="fri-bench-"),
        "logging.level": "warning",
        "devices.ndi.mode": "off",
        "devices.clicker.mode": "off",
        "devices.iiwa.mode": "real",
        "devices.iiwa.host": "127.0.0.1",
        "devices.iiwa.port": args.fri_port,
    }
    overrides["devices.iiwa.realtime_priority"] = args.rt or 0
    overrides["recording.enabled"] = not args.no_record
    d = Daemon(load_config(None, overrides))
    await d.start()
    worker = mp.get_context("spawn").Process(
        target=_cpu_job, args=(args.duration + 30, args.nice_worker)
    )
    worker.start()
    print(f"PORT {d.port}", flush=True)
    svc = d.devices["iiwa"]
    assert isinstance(svc, IiwaService) and svc.proc is not None
    end = time.monotonic() + args.duration + 30
    try:
        while time.monotonic() < end:  # wait for COMMANDING_ACTIVE, then follow a slow wave
            st = svc.proc.state()
            if st is not None and st.session_state == 4 and st.commanded_q is not None:
                q0 = st.commanded_q
                t = np.linspace(0.0, args.duration, max(2, int(args.duration * 10)))
                amp = np.array([0.2, 0.1, 0.2, 0.15, 0.2, 0.2, 0.3])
                # whole periods of about 8 s: 1 - cos starts and ends at rest (no velocity step)
                w = 2 * np.pi * max(1, round(args.duration / 8.0)) / args.duration
                pos = q0 + np.outer(1 - np.cos(w * t), amp)
                vel = np.outer(w * np.sin(w * t), amp)
                # no safety supervisor in this harness: the benchmark authorises its own motion
                svc.motion_authorised = lambda now: True
                try:
                    await svc.execute(JointTrajectory(t, pos, vel))
                except Exception as e:
                    print(f"execute refused: {e}", file=sys.stderr)
                break
            await asyncio.sleep(0.05)
        eof = asyncio.Event()  # the parent closes our stdin when it is done
        loop = asyncio.get_running_loop()

        def on_stdin() -> None:
            if not os.read(sys.stdin.fileno(), 1):
                eof.set()

        loop.add_reader(sys.stdin.fileno(), on_stdin)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(eof.wait(), max(0.0, end - time.monotonic()))
        loop.remove_reader(sys.stdin.fileno())
    finally:
        worker.terminate()
        t_stop = time.monotonic()
        await d.stop()
        print(f"daemon stopped in {time.monotonic() - t_stop:.2f} s", file=sys.stderr)


# -- the HMD clients ---------------------------------------------------------------------------
async def _hmd_client(port: int, i: int, duration: float, counts: dict[str, int]) -> None:
    from clients.unity_stub.client import StubClient, StubError
    from clients.unity_stub.scenarios import scenario

    async with StubClient("127.0.0.1", port, name=f"hmd{i}", role="operator") as c:
        subs = [await c.subscribe("hmd"), await c.subscribe("robot_state")]

        async def drain(sub: Any) -> None:
            with contextlib.suppress(Exception):
                while True:
                    await sub.next(timeout=30)
                    counts["received"] += 1

        tasks = [asyncio.create_task(drain(s)) for s in subs]
        if i == 0:
            with contextlib.suppress(StubError):
                await c.request({"type": "take_lease", "force": True})
        t0 = time.monotonic()
        for n, msg in enumerate(scenario("reach-in", 60.0, duration, t0=time.time()), 1):
            with contextlib.suppress(ConnectionError):
                await c.send(msg)
            counts["sent"] += 1
            await asyncio.sleep(max(0.0, t0 + n / 60.0 - time.monotonic()))
        for t in tasks:
            t.cancel()


async def _clients(port: int, duration: float) -> dict[str, int]:
    counts = {"sent": 0, "received": 0}
    await asyncio.gather(*(_hmd_client(port, i, duration, counts) for i in range(4)))
    return counts


# -- one run -------------------------------------------------------------------------------------
def run_one(
    period_ms: int,
    duration: float,
    rt: int | None,
    warmup: float,
    nice_worker: int,
    record: bool = True,
) -> dict[str, Any]:
    fri_port = _free_udp_port()
    py = sys.executable
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    daemon_cmd = [py, __file__, "--role", "daemon", "--fri-port", str(fri_port)]
    daemon_cmd += ["--duration", str(duration + warmup), "--nice-worker", str(nice_worker)]
    daemon_cmd += ["--rt", str(rt or 0)] + ([] if record else ["--no-record"])
    daemon = subprocess.Popen(
        daemon_cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert daemon.stdout is not None
        line = daemon.stdout.readline()
        if not line.startswith("PORT "):
            raise RuntimeError(f"daemon did not start: {line!r}")
        port = int(line.split()[1])
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
            report_path = f.name
        sim_cmd = [py, "-m", "devices.sim_cli", "iiwa", "--client", f"127.0.0.1:{fri_port}"]
        sim_cmd += ["--bind", "127.0.0.1:0", "--period", str(period_ms), "--quiet"]
        sim_cmd += ["--duration", str(duration + warmup), "--report", report_path]
        sim_cmd += ["--warmup", str(warmup)]
        if rt:
            sim_cmd += ["--realtime-priority", str(rt)]
        sim = subprocess.Popen(sim_cmd, env=env, stderr=subprocess.DEVNULL)
        counts = asyncio.run(_clients(port, duration + warmup))
        sim.wait(timeout=duration + warmup + 30)
        report: dict[str, Any] = json.loads(Path(report_path).read_text())
        os.unlink(report_path)
        report["hmd_sent"] = counts["sent"]
        report["client_samples"] = counts["received"]
        return report
    finally:
        if daemon.stdin is not None:
            with contextlib.suppress(OSError):
                daemon.stdin.close()
        try:
            daemon.wait(timeout=20)
        except subprocess.TimeoutExpired:
            print("bench: the daemon did not stop within 20 s; killed", file=sys.stderr)
            daemon.kill()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short runs, under 30 s in all")
    ap.add_argument("--duration", type=float, default=None, help="s per period (default 60)")
    ap.add_argument(
        "--rt",
        type=int,
        default=80,
        help="SCHED_FIFO priority for the FRI process and simulator, as the daemon's default "
        "(devices.iiwa.realtime_priority = 80); 0 = normal priority",
    )
    ap.add_argument("--nice-worker", type=int, default=0, help="nice value of the CPU job")
    ap.add_argument(
        "--no-record",
        action="store_true",
        help="run the daemon without its session recording (on by default, as in ramsd)",
    )
    ap.add_argument("--role", default="bench", help=argparse.SUPPRESS)
    ap.add_argument("--fri-port", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "daemon":
        asyncio.run(_daemon_main(args))
        return 0
    duration = args.duration or (5.0 if args.quick else 60.0)
    warmup = 1.5 if args.quick else 3.0
    results = {}
    for period in (5, 1):
        results[period] = run_one(
            period, duration, args.rt, warmup, args.nice_worker, not args.no_record
        )
    rec = "off" if args.no_record else "on (every FRI datagram recorded)"
    print(
        f"FRI reply latency, {duration:g} s per run, daemon busy (4 x 60 Hz HMD + CPU job), "
        f"recording {rec}"
    )
    print(
        f"{'period':>7} {'replies':>8} {'missed':>7} {'late':>5} {'p50 ms':>8} "
        f"{'p99 ms':>8} {'p99.9 ms':>9} {'max ms':>8} {'HMD sent':>9}"
    )
    for period, r in results.items():
        print(
            f"{period:>5}ms {r['replies']:>8} {r['missed']:>7} {r['late']:>5} "
            f"{r.get('p50_ms', float('nan')):>8.3f} {r.get('p99_ms', float('nan')):>8.3f} "
            f"{r.get('p999_ms', float('nan')):>9.3f} {r.get('max_ms', float('nan')):>8.3f} "
            f"{r['hmd_sent']:>9}"
        )
    r5, r1 = results[5], results[1]
    p999_5 = r5.get("p999_ms", float("inf"))
    p99_1 = r1.get("p99_ms", float("inf"))
    ok5 = r5["missed"] == 0 and p999_5 < 1.0
    ok1 = p99_1 < 0.5
    ratio = max(p999_5 / 1.0, p99_1 / 0.5)
    print(f"latency clock: {r5.get('latency_clock', 'not reported')}")
    print(
        f"5 ms budget (0 missed, p99.9 < 1 ms): {'ok' if ok5 else 'FAILED'}; "
        f"1 ms budget (p99 < 0.5 ms): {'ok' if ok1 else 'FAILED'}"
    )
    summary = {
        "bench": "fri_loop_bench",
        "ok": bool(ok5 and ok1),
        "duration_s": duration,
        "rt_priority": args.rt or None,
        "nice_worker": args.nice_worker,
        "recording": not args.no_record,
        "latency_clock": r5.get("latency_clock"),
        "p50_5ms": r5.get("p50_ms"),
        "p99_5ms": r5.get("p99_ms"),
        "p999_5ms": r5.get("p999_ms"),
        "missed_5ms": r5["missed"],
        "p50_1ms": r1.get("p50_ms"),
        "p99_1ms": r1.get("p99_ms"),
        "p999_1ms": r1.get("p999_ms"),
        "missed_1ms": r1["missed"],
        "budget": {"p999_5ms_ms": 1.0, "missed_5ms": 0, "p99_1ms_ms": 0.5},
        "ratio": ratio,
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
