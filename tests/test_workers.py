"""server/workers.py: spawned worker processes, driven from threads, awaited from the loop.

Real processes throughout: a killed job's process must really be gone, a crash must be a real
exit or signal, and the loop's responsiveness is measured with real TCP pings.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import os
import signal
import socket
import sys
import threading
import time

import numpy as np
import pytest

from server.workers import (
    PoolBusy,
    PoolClosed,
    RemoteTraceback,
    WorkerCrashed,
    WorkerPool,
    WorkerTimeout,
    report_progress,
)
from tests.waiting import until

PRELOAD = ("tests.test_workers",)  # the jobs below live here: warm it so jobs start at once


# -- jobs (module level: a worker imports them by name) ----------------------------------------


def square(x: float) -> float:
    return x * x


def scaled(x: float, *, factor: float) -> float:
    return x * factor


def pid() -> int:
    return os.getpid()


def spin(seconds: float) -> int:
    """Pure-Python busy loop holding its interpreter's GIL, like OMPL's solve()."""
    end, n = time.perf_counter() + seconds, 0
    while time.perf_counter() < end:
        n += 1
    return n


def spin_forever() -> None:
    while True:
        pass


def exit_hard(code: int) -> None:
    os._exit(code)


def segfault() -> None:
    os.kill(os.getpid(), signal.SIGSEGV)


def fail(text: str) -> None:
    raise ValueError(text)


def steps(n: int) -> int:
    for i in range(n + 1):
        report_progress(i / n, f"step {i}")
        time.sleep(0.002)
    return n


def flood(n: int) -> int:
    for i in range(1, n + 1):
        report_progress(i / n, "flood")
    return n


def is_imported(name: str) -> bool:
    return name in sys.modules


def marker() -> str | None:
    return os.environ.get("RAMSD_TEST_MARKER")


def set_marker(value: str) -> None:
    os.environ["RAMSD_TEST_MARKER"] = value


def process_gone(p: int, within: float = 5.0) -> bool:
    end = time.monotonic() + within
    while time.monotonic() < end:
        try:
            os.kill(p, 0)
        except ProcessLookupError:
            return True
        # a zombie still answers kill(0): it is dead once its /proc state says Z or it is reaped
        with contextlib.suppress(OSError), open(f"/proc/{p}/stat") as f:
            if f.read().split(")")[-1].split()[0] == "Z":
                return True
        time.sleep(0.01)
    return False


# -- invalid inputs ------------------------------------------------------------------------------


async def test_invalid_use_is_refused() -> None:
    with pytest.raises(ValueError):
        WorkerPool(size=0)
    with pytest.raises(ValueError):
        WorkerPool(max_queue=-1)
    pool = WorkerPool(size=1)
    with pytest.raises(PoolClosed):
        await pool.run(square, 2.0)
    async with WorkerPool(size=1, preload=PRELOAD) as pool:
        with pytest.raises(TypeError, match="module-level"):
            await pool.run(lambda: 1)

        def local() -> int:
            return 1

        with pytest.raises(TypeError, match="module-level"):
            await pool.run(local)
        with pytest.raises(ValueError):
            await pool.run(square, 1.0, timeout=0)
        with pytest.raises(TypeError, match="not transferable"):
            await pool.run(square, threading.Lock())  # an argument that does not pickle
        assert await pool.run(square, 3.0) == 9.0  # and the worker is still fine
    with pytest.raises(PoolClosed):
        await pool.run(square, 2.0)


async def test_initializer_failure_stops_start() -> None:
    pool = WorkerPool(size=1, preload=("no_such_module_ramsd",))
    with pytest.raises(Exception, match="no_such_module_ramsd"):
        await pool.start()


# -- behaviour -------------------------------------------------------------------------------------


async def test_results_errors_warm_start_and_progress() -> None:
    pool = WorkerPool(
        size=2, preload=(*PRELOAD, "colorsys"), initializer=set_marker, initargs=("warm",)
    )
    await pool.start()
    try:
        pids = pool.pids()
        assert len(set(pids)) == 2 and os.getpid() not in pids
        assert await pool.run(is_imported, "colorsys")  # imported at start()
        assert not await pool.run(is_imported, "wave")
        assert await pool.run(marker) == "warm"
        got = await asyncio.gather(*(pool.run(square, float(x)) for x in range(8)))
        assert got == [float(x * x) for x in range(8)]
        assert await pool.run(functools.partial(scaled, factor=3.0), 2.0) == 6.0
        with pytest.raises(ValueError, match="boom") as e:
            await pool.run(fail, "boom")
        assert isinstance(e.value.__cause__, RemoteTraceback)
        assert "in fail" in e.value.__cause__.text
        seen: list[tuple[float, str]] = []
        assert await pool.run(steps, 10, progress=lambda f, t: seen.append((f, t))) == 10
        fractions = [f for f, _ in seen]
        assert seen and fractions == sorted(fractions) and all(0 <= f <= 1 for f in fractions)
        assert all(t == f"step {round(f * 10)}" for f, t in seen) and seen[-1][0] == 1.0
        # a flood of reports: the loop gets the newest, not a backlog; the last one arrives
        flooded: list[float] = []
        assert await pool.run(flood, 20000, progress=lambda f, t: flooded.append(f)) == 20000
        assert 0 < len(flooded) < 20000 and flooded[-1] == 1.0 and flooded == sorted(flooded)
        st = pool.status()
        assert st["completed"] == 14 and st["failed"] == 1 and st["crashed"] == 0
        assert st["busy"] == 0 and st["queued"] == 0 and st["alive"] == 2
        assert pool.pids() == pids  # no restart
    finally:
        await pool.close()
    assert all(process_gone(p) for p in pids if p is not None)


async def test_cancel_and_timeout_kill_the_process_and_replace_it() -> None:
    async with WorkerPool(size=1, preload=PRELOAD) as pool:
        (first,) = pool.pids()
        assert first is not None
        task = asyncio.create_task(pool.run(spin_forever))
        while pool.status()["busy"] == 0:
            await asyncio.sleep(0.01)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert process_gone(first)
        assert await pool.run(square, 4.0) == 16.0  # the replacement serves
        (second,) = pool.pids()
        assert second not in (None, first)
        with pytest.raises(WorkerTimeout, match=r"within 0\.3 s"):
            await pool.run(spin_forever, timeout=0.3)
        assert second is not None and process_gone(second)
        assert await pool.run(pid) not in (first, second)
        st = pool.status()
        assert st["restarts"] == 2 and st["timeouts"] == 1 and st["cancelled"] == 2
        assert st["crashed"] == 0


async def test_a_crash_is_typed_and_the_worker_replaced() -> None:
    async with WorkerPool(size=1, preload=PRELOAD) as pool:
        with pytest.raises(WorkerCrashed, match="exited with code 3") as e:
            await pool.run(exit_hard, 3)
        assert e.value.exitcode == 3 and "exit_hard" in e.value.job
        with pytest.raises(WorkerCrashed, match="SIGSEGV") as e:
            await pool.run(segfault)
        assert e.value.exitcode == -signal.SIGSEGV
        assert await pool.run(square, 5.0) == 25.0
        st = pool.status()
        assert st["crashed"] == 2 and st["restarts"] == 2 and st["completed"] == 1


def nap(seconds: float) -> float:
    time.sleep(seconds)
    return seconds


async def test_a_kill_racing_completion_never_hits_the_next_job() -> None:
    """Timeouts that land about when jobs finish: each next job still gets a live worker."""
    rng = np.random.default_rng(8)
    async with WorkerPool(size=1, preload=PRELOAD) as pool:
        outcomes = []
        for t in rng.uniform(0.015, 0.025, 6):
            try:
                outcomes.append(await pool.run(nap, 0.02, timeout=float(t)))
            except WorkerTimeout:
                outcomes.append("timeout")
            assert await pool.run(square, 2.0) == 4.0  # never WorkerCrashed
        st = pool.status()
        assert st["crashed"] == 0 and st["restarts"] >= outcomes.count("timeout")


async def test_the_queue_is_bounded() -> None:
    async with WorkerPool(size=1, max_queue=1, preload=PRELOAD) as pool:
        running = asyncio.create_task(pool.run(spin_forever))
        waiting = asyncio.create_task(pool.run(square, 2.0))
        while pool.status()["busy"] == 0:
            await asyncio.sleep(0.01)
        with pytest.raises(PoolBusy, match="queue bound 1"):
            await pool.run(square, 3.0)
        assert pool.status()["queued"] + pool.status()["busy"] == 2
        waiting.cancel()  # a queued job is only dropped: no process is killed for it
        with pytest.raises(asyncio.CancelledError):
            await waiting
        running.cancel()
        with pytest.raises(asyncio.CancelledError):
            await running
        assert await pool.run(square, 3.0) == 9.0
        assert pool.status()["restarts"] == 1


async def test_close_fails_pending_jobs_and_ends_processes() -> None:
    pool = WorkerPool(size=1, preload=PRELOAD)
    await pool.start()
    pids = pool.pids()
    running = asyncio.create_task(pool.run(spin_forever))
    queued = asyncio.create_task(pool.run(square, 1.0))
    await asyncio.sleep(0.05)
    await pool.close()
    for t in (running, queued):
        with pytest.raises(PoolClosed):
            await t
    assert all(p is not None and process_gone(p) for p in pids)


# -- the loop stays responsive: real TCP pings while jobs spin and crash -------------------------


async def echo(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    with contextlib.suppress(ConnectionError, asyncio.IncompleteReadError):
        while data := await reader.readexactly(8):
            writer.write(data)
    writer.close()


def pinger(port: int, stop: threading.Event, rtts: list[float]) -> None:
    """A client in its own thread: a ping every 5 ms, the round trip timed."""
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        while not stop.is_set():
            t0 = time.perf_counter()
            s.sendall(b"ping1234")
            got = b""
            while len(got) < 8:
                got += s.recv(8 - len(got))
            rtts.append(time.perf_counter() - t0)
            time.sleep(0.005)


async def pings_during_jobs(pool: WorkerPool) -> np.ndarray:
    """A real TCP client pings a tiny asyncio server on our loop while the pool runs a job that
    spins 1.5 s, one that crashes, and one killed by its timeout. Returns the round trips."""
    server = await asyncio.start_server(echo, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    rtts: list[float] = []
    stop = threading.Event()
    client = threading.Thread(target=pinger, args=(port, stop, rtts))
    client.start()
    try:
        busy = pool.run(spin, 1.5)
        crashing = pool.run(exit_hard, 9)
        killed = pool.run(spin_forever, timeout=0.5)
        results = await asyncio.gather(busy, crashing, killed, return_exceptions=True)
    finally:
        stop.set()
        await asyncio.to_thread(client.join)
        server.close()
        await server.wait_closed()
    assert isinstance(results[0], int) and results[0] > 0
    assert isinstance(results[1], WorkerCrashed) and isinstance(results[2], WorkerTimeout)
    return np.array(rtts)


async def test_pings_are_answered_within_5_ms_while_jobs_spin_and_crash() -> None:
    """p99 of the ping round trip < 5 ms. The machine is shared (2 cores), so a run disturbed
    by other load is tried again, up to three runs: a pool that blocked the loop (reading pipes
    or joining processes on it) would fail every run."""
    runs = []
    async with WorkerPool(size=2, preload=PRELOAD) as pool:
        for _ in range(3):
            r = await pings_during_jobs(pool)
            assert len(r) > 50, f"only {len(r)} pings"
            runs.append((float(np.percentile(r, 99)), float(r.max()), len(r)))
            if runs[-1][0] < 5e-3:
                break
    figures = [f"p99 {p * 1e3:.2f} ms, max {m * 1e3:.2f} ms, n={n}" for p, m, n in runs]
    assert min(p for p, _, _ in runs) < 5e-3, f"ping round trips per run: {figures}"


async def test_workers_being_spawned_count_as_starting_not_dead() -> None:
    pool = WorkerPool(size=2, preload=PRELOAD)
    starting = asyncio.create_task(pool.start())
    try:
        await until(lambda: pool.status()["starting"] == 2, 10.0, "the spawns to begin")
        assert pool.status()["alive"] == 0  # nothing ready yet, and nothing dead either
        await starting
        st = pool.status()
        assert (st["alive"], st["starting"]) == (2, 0)
    finally:
        await starting
        await pool.close()
