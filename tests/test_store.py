"""server/store.py: SQLite (WAL) on one writer thread; refuses what it must not overwrite.

Real files and a real process killed with SIGKILL. Read-only cases: the tests run as root, for
whom a chmod'ed directory is still writable, so for root the directory or file is made immutable
with ``chattr +i`` (which binds root too); for other users a chmod is enough.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from server.store import DB_NAME, SCHEMA_VERSION, Store, StoreError, default_data_dir

ROOT = Path(__file__).resolve().parent.parent


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@contextlib.contextmanager
def read_only(path: Path) -> Iterator[None]:
    """Make ``path`` unwritable for this process, root included."""
    if os.geteuid() == 0:
        r = subprocess.run(["chattr", "+i", str(path)], capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"root, and chattr +i is not available here: {r.stderr.strip()}")
        try:
            yield
        finally:
            subprocess.run(["chattr", "-i", str(path)], check=True)
    else:
        mode = path.stat().st_mode
        path.chmod(0o555 if path.is_dir() else 0o444)
        try:
            yield
        finally:
            path.chmod(mode)


# -- invalid inputs and refusals -----------------------------------------------------------------


def test_default_data_dir_is_absolute() -> None:
    assert default_data_dir({"XDG_DATA_HOME": "/srv/x", "HOME": "/root"}) == Path("/srv/x/ramsd")
    # a relative XDG_DATA_HOME is ignored (XDG spec); never relative to the working directory
    assert default_data_dir({"XDG_DATA_HOME": "rel", "HOME": "/home/u"}) == Path(
        "/home/u/.local/share/ramsd"
    )
    assert default_data_dir({"HOME": "/home/u"}) == Path("/home/u/.local/share/ramsd")
    assert default_data_dir().is_absolute()
    with pytest.raises(StoreError, match="not an absolute path"):
        default_data_dir({"HOME": "relative/home"})


async def test_invalid_values_are_refused_and_change_nothing(tmp_path: Path) -> None:
    store = await Store.open(tmp_path)
    try:
        with pytest.raises(ValueError, match="NaN"):
            await store.put_calibration("hand_eye", {"T": [float("nan")]})
        with pytest.raises(TypeError, match="cannot store a"):
            await store.put_calibration("hand_eye", {"x": object()})
        with pytest.raises(TypeError, match="must be a dict"):
            await store.put_calibration("hand_eye", [1, 2])  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="kind"):
            await store.put_calibration("", {})
        with pytest.raises(ValueError, match="refused by the store"):
            await store.put_execution(12345, "started")  # no such plan (foreign key)
        with pytest.raises(ValueError, match="seq"):
            await store.set_clicker_seq("clicker-1", -1)
        assert await store.latest_calibration("hand_eye") is None
        assert store.status()["writes"] == 0
    finally:
        await store.close()
    with pytest.raises(StoreError, match="closed"):
        await store.latest_calibration("hand_eye")


async def test_a_newer_schema_is_refused_untouched(tmp_path: Path) -> None:
    db = tmp_path / DB_NAME
    with contextlib.closing(sqlite3.connect(db)) as c:
        c.execute("CREATE TABLE calibrations (id INTEGER PRIMARY KEY)")
        c.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 6}")
        c.commit()
    before = digest(db)
    with pytest.raises(StoreError) as e:
        await Store.open(tmp_path)
    msg = str(e.value)
    assert str(db) in msg and f"schema version {SCHEMA_VERSION + 6}" in msg and "newer" in msg
    assert digest(db) == before and not (tmp_path / f"{DB_NAME}-wal").exists()


async def test_a_file_that_is_not_a_database_is_refused_untouched(tmp_path: Path) -> None:
    db = tmp_path / DB_NAME
    db.write_bytes(b"calibration notes, not a database\n" * 200)
    before = digest(db)
    with pytest.raises(StoreError, match="is not an SQLite database") as e:
        await Store.open(tmp_path)
    assert str(db) in str(e.value) and digest(db) == before


async def test_a_corrupted_database_is_refused_untouched(tmp_path: Path) -> None:
    store = await Store.open(tmp_path)
    for k in range(300):
        await store.append_audit("alice", "s1", "hmd", f"action {k}", "ok", {"pad": "x" * 200})
    await store.close()
    db = tmp_path / DB_NAME
    raw = bytearray(db.read_bytes())
    page = 4096
    assert len(raw) > 8 * page
    rng = np.random.default_rng(3)
    raw[3 * page : 3 * page + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
    db.write_bytes(bytes(raw))
    before = digest(db)
    with pytest.raises(StoreError, match=r"corrupted|integrity check") as e:
        await Store.open(tmp_path)
    assert str(db) in str(e.value) and digest(db) == before


async def test_another_applications_database_is_refused(tmp_path: Path) -> None:
    db = tmp_path / DB_NAME
    with contextlib.closing(sqlite3.connect(db)) as c:
        c.execute("CREATE TABLE photos (id INTEGER PRIMARY KEY)")
        c.commit()
    with pytest.raises(StoreError, match="another application"):
        await Store.open(tmp_path)


async def test_a_read_only_directory_is_refused(tmp_path: Path) -> None:
    d = tmp_path / "data"
    d.mkdir()
    with read_only(d), pytest.raises(StoreError, match="directory is not writable") as e:
        await Store.open(d)
    assert str(d / DB_NAME) in str(e.value)
    assert not (d / DB_NAME).exists()


async def test_a_read_only_database_file_is_refused(tmp_path: Path) -> None:
    store = await Store.open(tmp_path)
    await store.put_calibration("pivot:clicker", {"tip": [0.0, 0.0, 0.12]})
    await store.close()
    db = tmp_path / DB_NAME
    before = digest(db)
    with read_only(db), pytest.raises(StoreError, match="cannot be opened for writing") as e:
        await Store.open(tmp_path)
    assert str(db) in str(e.value) and digest(db) == before


async def test_a_missing_parent_is_created_but_a_file_in_the_way_is_not_replaced(
    tmp_path: Path,
) -> None:
    store = await Store.open(tmp_path / "a" / "b")
    await store.close()
    assert (tmp_path / "a" / "b" / DB_NAME).is_file()
    (tmp_path / "file").write_text("x")
    with pytest.raises(StoreError, match=r"cannot create its directory|not a directory"):
        await Store.open(tmp_path / "file")
    assert (tmp_path / "file").read_text() == "x"


# -- behaviour -------------------------------------------------------------------------------------


async def test_records_survive_a_restart_and_the_schema_is_versioned(tmp_path: Path) -> None:
    clock = iter(float(1_700_000_000 + k) for k in range(1000))
    store = await Store.open(tmp_path, now=lambda: next(clock))
    T = np.eye(4)
    T[:3, 3] = (0.1, -0.2, 0.3)
    c1 = await store.put_calibration("hand_eye", {"T": T}, {"rms_m": np.float64(1e-4)})
    c2 = await store.put_calibration("hand_eye", {"T": np.eye(4)})
    await store.put_calibration("pivot:clicker", {"tip": [0, 0, 0.12]})
    r1 = await store.put_registration("MRI<-O_head", {"T": T.tolist()}, {"fre_m": 0.0012})
    p1 = await store.put_plan("tms", {"waypoints": [[0.0] * 7, [0.1] * 7]}, ref="9f3c")
    p2 = await store.put_plan("tms", {"waypoints": [[0.0] * 7]}, ref="9f3c")  # previewed again
    e1 = await store.put_execution(p1, "started", {"by": "alice"})
    e2 = await store.put_execution(p1, "completed")
    a1 = await store.append_audit("alice", "4f2a", "hololens", f"confirm plan {p1}", "ok")
    await store.set_clicker_seq("clicker-1", 41)
    await store.set_clicker_seq("clicker-1", 42)
    assert c2 > c1 and e2 > e1
    await store.close()

    store = await Store.open(tmp_path)
    try:
        cal = await store.latest_calibration("hand_eye")
        assert cal is not None and cal.id == c2 and cal.data == {"T": np.eye(4).tolist()}
        assert cal.created == 1_700_000_001.0
        reg = await store.latest_registration("MRI<-O_head")
        assert reg is not None and reg.id == r1 and reg.meta == {"fre_m": 0.0012}
        np.testing.assert_allclose(np.array(reg.data["T"]), T, atol=0)
        plan = await store.get_plan(p1)
        assert plan is not None and plan.kind == "tms" and len(plan.data["waypoints"]) == 2
        latest = await store.latest_plan("9f3c")
        assert latest is not None and latest.id == p2 and await store.latest_plan("x") is None
        assert [(x.id, x.state) for x in await store.executions(p1)] == [
            (e1, "started"),
            (e2, "completed"),
        ]
        (entry,) = await store.audit()
        assert (entry.id, entry.who, entry.session, entry.client, entry.what, entry.result) == (
            a1,
            "alice",
            "4f2a",
            "hololens",
            f"confirm plan {p1}",
            "ok",
        )
        assert await store.clicker_seq("clicker-1") == 42
        assert await store.clicker_seq("clicker-2") is None
    finally:
        await store.close()
    with contextlib.closing(sqlite3.connect(tmp_path / DB_NAME)) as c:
        assert c.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


async def test_the_audit_log_is_append_only(tmp_path: Path) -> None:
    store = await Store.open(tmp_path)
    await store.append_audit("alice", "s", "c", "lease taken", "ok")
    await store.close()
    with contextlib.closing(sqlite3.connect(tmp_path / DB_NAME)) as c:
        for sql in ("UPDATE audit SET result = 'forged'", "DELETE FROM audit"):
            with pytest.raises(sqlite3.IntegrityError, match="append-only"):
                c.execute(sql)
        assert c.execute("SELECT result FROM audit").fetchall() == [("ok",)]


WRITER = textwrap.dedent(
    """
    import asyncio, sys
    sys.path.insert(0, {root!r})
    from server.store import Store

    async def main():
        store = await Store.open({data!r})
        k = 0
        while True:
            if k % 2:
                i = await store.append_audit("w", "s", "c", f"row {{k}}", "ok", {{"k": k}})
                print("audit", i, k, flush=True)
            else:
                i = await store.put_calibration("kind", {{"k": k}})
                print("calibration", i, k, flush=True)
            k += 1

    asyncio.run(main())
    """
)


async def test_sigkill_in_a_tight_write_loop_loses_no_acknowledged_row(tmp_path: Path) -> None:
    script = WRITER.format(root=str(ROOT), data=str(tmp_path))
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-c", script, stdout=asyncio.subprocess.PIPE
    )
    assert proc.stdout is not None
    acked: list[tuple[str, int, int]] = []
    try:
        async with asyncio.timeout(60):
            while len(acked) < 500:
                line = await proc.stdout.readline()
                assert line, "the writer ended early"
                kind, i, k = line.split()
                acked.append((kind.decode(), int(i), int(k)))
    finally:
        proc.send_signal(signal.SIGKILL)
    rest = await proc.stdout.read()  # acknowledged before the kill, still in the pipe
    for line in rest.decode().splitlines():
        if line.count(" ") == 2:  # a line cut by the kill was never acknowledged
            kind, i, k = line.split()
            acked.append((kind, int(i), int(k)))
    assert await proc.wait() == -signal.SIGKILL
    store = await Store.open(tmp_path)  # readable, passes the integrity check
    try:
        audit = {e.id: e for e in await store.audit(limit=100_000)}
        for kind, i, k in acked:
            if kind == "audit":
                assert audit[i].detail == {"k": k}
        last_cal = max((i, k) for kind, i, k in acked if kind == "calibration")
        rec = await store.latest_calibration("kind")
        assert rec is not None and rec.id >= last_cal[0]
    finally:
        await store.close()
    with contextlib.closing(sqlite3.connect(tmp_path / DB_NAME)) as c:
        cal_ids = {r[0] for r in c.execute("SELECT id FROM calibrations")}
        assert {i for kind, i, _ in acked if kind == "calibration"} <= cal_ids
        assert c.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


async def lag_during(work: asyncio.Future[object] | None, period: float = 5e-4) -> np.ndarray:
    """Overshoot of a short timer, sampled while ``work`` runs (or for 0.1 s with no work)."""
    lags: list[float] = []
    end = time.perf_counter() + 0.1
    while not work.done() if work is not None else time.perf_counter() < end:
        t0 = time.perf_counter()
        await asyncio.sleep(period)
        lags.append(time.perf_counter() - t0 - period)
    if work is not None:
        await work
    return np.array(lags)


async def test_store_calls_never_block_the_loop(tmp_path: Path) -> None:
    """Bursts of committed writes (each an fsync) and reads while the loop is watched.

    Two checks. Every SQL statement runs on the store's writer thread, never on the loop's: the
    direct proof. And during a burst the loop answers a 0.5 ms timer within 1 ms of how it
    answers with no store work (90th percentiles). The watch measures wall time, and on a loaded
    2-core machine the loop is preempted for milliseconds whatever the store does, hence the
    idle baseline measured just before, the percentile rather than the maximum, and up to three
    tries. The same writes run on the loop thread give a 90th percentile near 20 ms here (an
    fsync per commit), so the watch does tell the two apart."""
    store = await Store.open(tmp_path)
    threads: set[int] = set()
    await store.set_trace(lambda sql: threads.add(threading.get_ident()))
    try:

        async def burst() -> None:
            for k in range(50):
                await asyncio.gather(
                    store.put_calibration("hand_eye", {"T": np.eye(4), "k": k}),
                    store.append_audit("a", "s", "c", f"w{k}", "ok"),
                    store.set_clicker_seq("clicker-1", k),
                    store.latest_calibration("hand_eye"),
                )

        runs = []
        for _ in range(3):
            idle = await lag_during(None)
            busy = await lag_during(asyncio.ensure_future(burst()))
            runs.append((np.percentile(idle, 90), np.percentile(busy, 90), busy.max()))
            if runs[-1][1] < runs[-1][0] + 1e-3:
                break
        assert threads and threading.get_ident() not in threads and len(threads) == 1
        figures = [
            f"idle p90 {i * 1e3:.2f}, burst p90 {b * 1e3:.2f}, max {m * 1e3:.2f} ms"
            for i, b, m in runs
        ]
        assert any(b < i + 1e-3 for i, b, _ in runs), f"loop lag per run: {figures}"
        assert store.status()["writes"] >= 150
    finally:
        await store.close()


async def test_a_version_1_database_is_migrated_to_the_workflow_table_and_keeps_its_rows(
    tmp_path: Path,
) -> None:
    from server.store import MIGRATIONS

    db = tmp_path / DB_NAME
    with contextlib.closing(sqlite3.connect(db)) as c:  # what a daemon of schema 1 left behind
        c.executescript(MIGRATIONS[0])
        c.execute(
            "INSERT INTO calibrations (kind, data, meta, created) VALUES (?, ?, ?, ?)",
            ("pivot:clicker", '{"tip": [0, 0, 0.16]}', "{}", 1.0),
        )
        c.execute("PRAGMA user_version = 1")
        c.commit()
    store = await Store.open(tmp_path)
    try:
        rec = await store.latest_calibration("pivot:clicker")
        assert rec is not None and rec.data == {"tip": [0, 0, 0.16]}
        assert await store.get_calibration(rec.id) == rec
        assert await store.get_registration(rec.id) is None  # another table
        assert await store.latest_workflow_state() is None
        a = await store.put_workflow_state(1, "tms", "target", {"step": "target"})
        b = await store.put_workflow_state(2, "femoroplasty", "hmd_calibration", {"n": 2})
        last = await store.latest_workflow_state()
        assert last is not None and (last.id, last.workflow, last.procedure, last.step) == (
            b,
            2,
            "femoroplasty",
            "hmd_calibration",
        )
        assert a < b and last.data == {"n": 2}
        for bad in (
            (0, "tms", "x", {}),
            (True, "tms", "x", {}),
            (1, "", "x", {}),
            (1, "t", "x", []),
        ):
            with pytest.raises((ValueError, TypeError)):
                await store.put_workflow_state(*bad)  # type: ignore[arg-type]
        assert (await store.latest_workflow_state()) == last  # nothing written
    finally:
        await store.close()
    with contextlib.closing(sqlite3.connect(db)) as c:
        assert c.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 2
