"""The daemon's persistent store: one SQLite file in WAL mode in the data directory.

What lives here: calibrations, registrations, plans, executions, the audit log (who did what,
when, from which session and client, with what result), and the last sequence number of each
clicker. docs/store.md describes the schema, the guarantees and the errors.

- **One thread.** Every SQLite call runs on one writer thread of the store's own (a
  ``ThreadPoolExecutor(max_workers=1)``, which owns the connection); the async methods await it,
  so the event loop never waits on the disk. Each method is one synchronous function run whole on
  that thread, so a transaction can never interleave with another coroutine's (the reason for
  not using aiosqlite, whose awaits inside a transaction would share one connection).
- **Acknowledged means committed.** A write method returns only after SQLite has committed (WAL,
  ``synchronous=FULL``: the commit is on disk, it survives a crash of the process or of the
  machine). A cancelled await is not an acknowledgement (the write may or may not have landed).
- **Never overwrite.** ``Store.open`` refuses, with a :class:`StoreError` naming the file and the
  reason: a file that is not an SQLite database, one that fails SQLite's quick integrity check, a
  database of another application or from a newer schema version, a directory or file it cannot
  write. It never deletes, truncates or recreates a file it did not create.
- **Versioned schema.** ``PRAGMA user_version`` is the number of :data:`MIGRATIONS` applied; a
  newer daemon appends migrations, each applied in one transaction with its version bump.
- **Append-only audit.** Triggers refuse UPDATE and DELETE on ``audit``.

Stamps stored here are Unix seconds (``now`` at construction, by default ``time.time``; the
daemon passes its clock's ``unix_now``): unlike the monotonic stamps on the wire, a stored record
outlives the process and the boot.
"""

from __future__ import annotations

import asyncio
import functools
import json
import os
import sqlite3
import tempfile
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

DB_NAME = "ramsd.sqlite3"
_HEADER = b"SQLite format 3\x00"
_T = TypeVar("_T")

# Each entry upgrades the schema by one version; never edit a released entry, append a new one.
MIGRATIONS: tuple[str, ...] = (
    # 1: the initial schema
    """
    CREATE TABLE calibrations (
        id INTEGER PRIMARY KEY,
        kind TEXT NOT NULL,
        data TEXT NOT NULL,
        meta TEXT NOT NULL,
        created REAL NOT NULL
    );
    CREATE INDEX calibrations_by_kind ON calibrations (kind, id);
    CREATE TABLE registrations (
        id INTEGER PRIMARY KEY,
        kind TEXT NOT NULL,
        data TEXT NOT NULL,
        meta TEXT NOT NULL,
        created REAL NOT NULL
    );
    CREATE INDEX registrations_by_kind ON registrations (kind, id);
    CREATE TABLE plans (
        id INTEGER PRIMARY KEY,
        kind TEXT NOT NULL,
        ref TEXT NOT NULL,
        data TEXT NOT NULL,
        meta TEXT NOT NULL,
        created REAL NOT NULL
    );
    CREATE INDEX plans_by_ref ON plans (ref, id);
    CREATE TABLE executions (
        id INTEGER PRIMARY KEY,
        plan_id INTEGER NOT NULL REFERENCES plans (id),
        state TEXT NOT NULL,
        data TEXT NOT NULL,
        meta TEXT NOT NULL,
        created REAL NOT NULL
    );
    CREATE INDEX executions_by_plan ON executions (plan_id, id);
    CREATE TABLE audit (
        id INTEGER PRIMARY KEY,
        at REAL NOT NULL,
        who TEXT NOT NULL,
        session TEXT NOT NULL,
        client TEXT NOT NULL,
        what TEXT NOT NULL,
        result TEXT NOT NULL,
        detail TEXT NOT NULL
    );
    CREATE TRIGGER audit_no_update BEFORE UPDATE ON audit
        BEGIN SELECT RAISE(ABORT, 'audit is append-only'); END;
    CREATE TRIGGER audit_no_delete BEFORE DELETE ON audit
        BEGIN SELECT RAISE(ABORT, 'audit is append-only'); END;
    CREATE TABLE clicker_seq (
        device TEXT PRIMARY KEY,
        seq INTEGER NOT NULL,
        updated REAL NOT NULL
    );
    """,
    # 2: procedure workflows, one row per change of step (the newest row of a workflow is its state)
    """
    CREATE TABLE workflow_states (
        id INTEGER PRIMARY KEY,
        workflow INTEGER NOT NULL,
        procedure TEXT NOT NULL,
        step TEXT NOT NULL,
        data TEXT NOT NULL,
        created REAL NOT NULL
    );
    CREATE INDEX workflow_states_by_workflow ON workflow_states (workflow, id);
    """,
)
SCHEMA_VERSION = len(MIGRATIONS)


class StoreError(Exception):
    """The store cannot be used; the message names the file and the reason."""

    def __init__(self, path: Path | str, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = str(path)
        self.reason = reason


@dataclass(frozen=True)
class Record:
    """A stored calibration, registration or plan."""

    id: int
    kind: str
    data: dict[str, Any]
    meta: dict[str, Any]
    created: float  # Unix seconds


@dataclass(frozen=True)
class Execution:
    id: int
    plan_id: int
    state: str
    data: dict[str, Any]
    meta: dict[str, Any]
    created: float


@dataclass(frozen=True)
class WorkflowState:
    """One stored state of a procedure's workflow (``workflow`` numbers the procedure run)."""

    id: int
    workflow: int
    procedure: str
    step: str
    data: dict[str, Any]
    created: float  # Unix seconds


@dataclass(frozen=True)
class AuditEntry:
    id: int
    at: float  # Unix seconds
    who: str
    session: str
    client: str
    what: str
    result: str
    detail: dict[str, Any]


def default_data_dir(env: Mapping[str, str] | None = None) -> Path:
    """``$XDG_DATA_HOME/ramsd``, else ``~/.local/share/ramsd``: always absolute.

    A relative ``XDG_DATA_HOME`` is ignored, as the XDG base directory specification says.
    """
    env = os.environ if env is None else env
    xdg = env.get("XDG_DATA_HOME", "")
    if xdg and os.path.isabs(xdg):
        return Path(xdg) / "ramsd"
    home = env.get("HOME") or os.path.expanduser("~")
    if not os.path.isabs(home):
        raise StoreError(home, "HOME is not an absolute path: no default data directory")
    return Path(home) / ".local" / "share" / "ramsd"


def _jsonable(o: object) -> object:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"cannot store a {type(o).__name__} (JSON types and numpy arrays only)")


def _dumps(value: Mapping[str, Any] | None, what: str) -> str:
    if value is None:
        return "{}"
    if not isinstance(value, Mapping):
        raise TypeError(f"{what} must be a dict, got {type(value).__name__}")
    try:
        return json.dumps(dict(value), default=_jsonable, allow_nan=False, sort_keys=True)
    except ValueError as e:
        raise ValueError(f"{what}: {e} (NaN and infinity cannot be stored)") from None


def _check_text(value: object, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what} must be a non-empty string, got {value!r}")
    return value


class Store:
    """Use ``store = await Store.open(data_dir)``; ``await store.close()`` at shutdown."""

    def __init__(self, path: Path, now: Callable[[], float]) -> None:
        self.path = path
        self._now = now
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ramsd-store")
        self._conn: sqlite3.Connection | None = None  # used on the writer thread only
        self._writes = 0
        self._closed = False

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<Store {self.path} {state} v{SCHEMA_VERSION} writes={self._writes}>"

    # -- opening -----------------------------------------------------------------------------
    @classmethod
    async def open(
        cls, data_dir: Path | str | None = None, now: Callable[[], float] = time.time
    ) -> Store:
        """Open (or create) ``<data_dir>/ramsd.sqlite3`` and bring its schema up to date."""
        directory = Path(default_data_dir() if data_dir is None else data_dir).absolute()
        store = cls(directory / DB_NAME, now)
        try:
            await store._call(store._open_sync)
        except BaseException:
            store._executor.shutdown(wait=False)
            raise
        return store

    def _open_sync(self) -> None:
        path, directory = self.path, self.path.parent
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise StoreError(path, f"cannot create its directory: {e.strerror or e}") from None
        if not directory.is_dir():
            raise StoreError(path, f"{directory} is not a directory")
        # a real write probe (os.access says yes to root, whatever the mode or mount)
        try:
            fd, probe = tempfile.mkstemp(prefix=".ramsd-write-probe-", dir=directory)
            os.close(fd)
            os.unlink(probe)
        except OSError as e:
            raise StoreError(
                path,
                f"its directory is not writable ({e.strerror or e}); SQLite needs to "
                "create its -wal and -shm files beside it",
            ) from None
        existed = path.exists()
        if existed:
            if not path.is_file():
                raise StoreError(path, "exists but is not a regular file")
            try:
                fd = os.open(path, os.O_RDWR)
            except OSError as e:
                raise StoreError(
                    path, f"cannot be opened for writing ({e.strerror or e})"
                ) from None
            try:
                header = os.read(fd, len(_HEADER))
            finally:
                os.close(fd)
            if header and header != _HEADER:
                raise StoreError(path, f"is not an SQLite database (it begins {header[:8]!r})")
        try:
            conn = sqlite3.connect(path, isolation_level=None, timeout=5.0)
        except sqlite3.Error as e:
            raise StoreError(path, f"cannot be opened: {e}") from None
        try:
            self._prepare(conn, existed)
        except BaseException:
            conn.close()
            raise
        self._conn = conn

    def _prepare(self, conn: sqlite3.Connection, existed: bool) -> None:
        path = self.path
        try:
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            tables = [r[0] for r in conn.execute("SELECT name FROM sqlite_master")]
        except sqlite3.DatabaseError as e:
            raise StoreError(path, f"is corrupted or not a database: {e}") from None
        if version > SCHEMA_VERSION:
            raise StoreError(
                path,
                f"has schema version {version}, newer than this ramsd knows ({SCHEMA_VERSION}): "
                "refusing to open it; run the newer ramsd or choose another data_dir",
            )
        if version == 0 and tables:
            raise StoreError(path, f"is another application's database (tables {tables[:5]})")
        if existed and tables:
            try:
                problems = [r[0] for r in conn.execute("PRAGMA quick_check(5)")]
            except sqlite3.DatabaseError as e:
                raise StoreError(path, f"is corrupted: {e}") from None
            if problems != ["ok"]:
                raise StoreError(path, f"fails the integrity check: {'; '.join(problems)}")
        try:
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
        except sqlite3.Error as e:
            raise StoreError(path, f"cannot be prepared for writing: {e}") from None
        if mode != "wal":
            raise StoreError(path, f"cannot use WAL mode (journal mode is {mode!r})")
        for v in range(version, SCHEMA_VERSION):
            try:
                conn.executescript(
                    f"BEGIN IMMEDIATE;\n{MIGRATIONS[v]}\nPRAGMA user_version = {v + 1};\nCOMMIT;"
                )
            except sqlite3.Error as e:
                if conn.in_transaction:
                    conn.rollback()
                raise StoreError(path, f"migration to schema version {v + 1} failed: {e}") from None

    # -- the writer thread -----------------------------------------------------------------
    async def _call(self, fn: Callable[..., _T], *args: Any) -> _T:
        if self._closed:
            raise StoreError(self.path, "the store is closed")
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, functools.partial(fn, *args))

    def _db(self) -> sqlite3.Connection:
        assert self._conn is not None, "store not open"
        return self._conn

    def _write(self, sql: str, params: tuple[Any, ...]) -> int:
        """One statement, its own transaction: committed when this returns."""
        try:
            cur = self._db().execute(sql, params)
        except sqlite3.IntegrityError as e:
            raise ValueError(f"refused by the store: {e}") from None
        except sqlite3.Error as e:
            raise StoreError(self.path, f"write failed: {e}") from None
        self._writes += 1
        return int(cur.lastrowid or 0)

    def _read(self, sql: str, params: tuple[Any, ...]) -> list[tuple[Any, ...]]:
        try:
            return self._db().execute(sql, params).fetchall()
        except sqlite3.Error as e:
            raise StoreError(self.path, f"read failed: {e}") from None

    def _put_record(self, table: str, kind: str, data: Any, meta: Any) -> int:
        row = (
            _check_text(kind, "kind"),
            _dumps(data, "data"),
            _dumps(meta, "meta"),
            self._now(),
        )
        return self._write(
            f"INSERT INTO {table} (kind, data, meta, created) VALUES (?, ?, ?, ?)", row
        )

    def _latest_record(self, table: str, kind: str) -> Record | None:
        rows = self._read(
            f"SELECT id, kind, data, meta, created FROM {table} WHERE kind = ? "
            "ORDER BY id DESC LIMIT 1",
            (kind,),
        )
        return _record(rows[0]) if rows else None

    def _get_record(self, table: str, id: int) -> Record | None:
        rows = self._read(f"SELECT id, kind, data, meta, created FROM {table} WHERE id = ?", (id,))
        return _record(rows[0]) if rows else None

    # -- calibrations, registrations, plans ----------------------------------------------------
    async def put_calibration(
        self, kind: str, data: Mapping[str, Any], meta: Mapping[str, Any] | None = None
    ) -> int:
        """Store a calibration (``kind`` e.g. "hand_eye", "pivot:clicker"); return its id."""
        return await self._call(self._put_record, "calibrations", kind, data, meta)

    async def latest_calibration(self, kind: str) -> Record | None:
        return await self._call(self._latest_record, "calibrations", kind)

    async def put_registration(
        self, kind: str, data: Mapping[str, Any], meta: Mapping[str, Any] | None = None
    ) -> int:
        """Store a registration (``kind`` e.g. "MRI<-O_head"); return its id."""
        return await self._call(self._put_record, "registrations", kind, data, meta)

    async def latest_registration(self, kind: str) -> Record | None:
        return await self._call(self._latest_record, "registrations", kind)

    async def get_calibration(self, id: int) -> Record | None:
        """The calibration with this row id."""
        return await self._call(self._get_record, "calibrations", int(id))

    async def get_registration(self, id: int) -> Record | None:
        """The registration with this row id."""
        return await self._call(self._get_record, "registrations", int(id))

    def _put_plan(self, kind: str, ref: str, data: Any, meta: Any) -> int:
        if not isinstance(ref, str):
            raise ValueError(f"ref must be a string, got {ref!r}")
        row = (_check_text(kind, "kind"), ref, _dumps(data, "data"), _dumps(meta, "meta"))
        return self._write(
            "INSERT INTO plans (kind, ref, data, meta, created) VALUES (?, ?, ?, ?, ?)",
            (*row, self._now()),
        )

    async def put_plan(
        self,
        kind: str,
        data: Mapping[str, Any],
        meta: Mapping[str, Any] | None = None,
        ref: str = "",
    ) -> int:
        """Store a plan (``kind`` e.g. "tms", "joint_move"); return its row id. ``ref`` is the
        plan's own identifier, if it has one (e.g. the content hash of its motion)."""
        return await self._call(self._put_plan, kind, ref, data, meta)

    async def get_plan(self, plan_id: int) -> Record | None:
        """The plan with this row id."""
        return await self._call(self._get_record, "plans", int(plan_id))

    def _latest_plan(self, ref: str) -> Record | None:
        rows = self._read(
            "SELECT id, kind, data, meta, created FROM plans WHERE ref = ? "
            "ORDER BY id DESC LIMIT 1",
            (ref,),
        )
        return _record(rows[0]) if rows else None

    async def latest_plan(self, ref: str) -> Record | None:
        """The newest plan stored with this ``ref``."""
        return await self._call(self._latest_plan, ref)

    # -- executions --------------------------------------------------------------------------
    def _put_execution(self, plan_id: int, state: str, data: Any, meta: Any) -> int:
        row = (
            int(plan_id),
            _check_text(state, "state"),
            _dumps(data, "data"),
            _dumps(meta, "meta"),
        )
        return self._write(
            "INSERT INTO executions (plan_id, state, data, meta, created) VALUES (?, ?, ?, ?, ?)",
            (*row, self._now()),
        )

    async def put_execution(
        self,
        plan_id: int,
        state: str,
        data: Mapping[str, Any] | None = None,
        meta: Mapping[str, Any] | None = None,
    ) -> int:
        """Record an execution event of a stored plan (``state`` e.g. "started", "stopped")."""
        return await self._call(self._put_execution, plan_id, state, data, meta)

    def _executions(self, plan_id: int) -> list[Execution]:
        rows = self._read(
            "SELECT id, plan_id, state, data, meta, created FROM executions WHERE plan_id = ? "
            "ORDER BY id",
            (int(plan_id),),
        )
        return [Execution(r[0], r[1], r[2], json.loads(r[3]), json.loads(r[4]), r[5]) for r in rows]

    async def executions(self, plan_id: int) -> list[Execution]:
        return await self._call(self._executions, plan_id)

    # -- workflows ---------------------------------------------------------------------------
    def _put_workflow_state(self, workflow: int, procedure: str, step: str, data: Any) -> int:
        if isinstance(workflow, bool) or not isinstance(workflow, int) or workflow < 1:
            raise ValueError(f"workflow must be an int >= 1, got {workflow!r}")
        row = (
            workflow,
            _check_text(procedure, "procedure"),
            _check_text(step, "step"),
            _dumps(data, "data"),
            self._now(),
        )
        return self._write(
            "INSERT INTO workflow_states (workflow, procedure, step, data, created) "
            "VALUES (?, ?, ?, ?, ?)",
            row,
        )

    async def put_workflow_state(
        self, workflow: int, procedure: str, step: str, data: Mapping[str, Any]
    ) -> int:
        """Append the state of workflow number ``workflow``; return its row id."""
        return await self._call(self._put_workflow_state, workflow, procedure, step, data)

    def _latest_workflow_state(self) -> WorkflowState | None:
        rows = self._read(
            "SELECT id, workflow, procedure, step, data, created FROM workflow_states "
            "ORDER BY id DESC LIMIT 1",
            (),
        )
        if not rows:
            return None
        r = rows[0]
        return WorkflowState(r[0], r[1], r[2], r[3], json.loads(r[4]), r[5])

    async def latest_workflow_state(self) -> WorkflowState | None:
        """The newest stored workflow state (of the newest workflow), or None."""
        return await self._call(self._latest_workflow_state)

    # -- audit -------------------------------------------------------------------------------
    def _append_audit(
        self, who: str, session: str, client: str, what: str, result: str, detail: Any
    ) -> int:
        row = (
            self._now(),
            str(who),
            str(session),
            str(client),
            _check_text(what, "what"),
            _check_text(result, "result"),
            _dumps(detail, "detail"),
        )
        return self._write(
            "INSERT INTO audit (at, who, session, client, what, result, detail) "
            "VALUES (?, ?, ?, ?, ?, ?, ?)",
            row,
        )

    async def append_audit(
        self,
        who: str,
        session: str,
        client: str,
        what: str,
        result: str,
        detail: Mapping[str, Any] | None = None,
    ) -> int:
        """Append to the audit log (e.g. who="alice", what="confirm plan 12", result="ok")."""
        return await self._call(self._append_audit, who, session, client, what, result, detail)

    def _audit(self, since_id: int, limit: int) -> list[AuditEntry]:
        rows = self._read(
            "SELECT id, at, who, session, client, what, result, detail FROM audit "
            "WHERE id > ? ORDER BY id LIMIT ?",
            (int(since_id), int(limit)),
        )
        return [
            AuditEntry(r[0], r[1], r[2], r[3], r[4], r[5], r[6], json.loads(r[7])) for r in rows
        ]

    async def audit(self, since_id: int = 0, limit: int = 1000) -> list[AuditEntry]:
        """Audit entries with id > ``since_id``, oldest first."""
        return await self._call(self._audit, since_id, limit)

    # -- clicker sequence numbers -------------------------------------------------------------
    def _set_clicker_seq(self, device: str, seq: int) -> None:
        if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
            raise ValueError(f"seq must be an int >= 0, got {seq!r}")
        self._write(
            "INSERT INTO clicker_seq (device, seq, updated) VALUES (?, ?, ?) "
            "ON CONFLICT (device) DO UPDATE SET seq = excluded.seq, updated = excluded.updated",
            (_check_text(device, "device"), seq, self._now()),
        )

    async def set_clicker_seq(self, device: str, seq: int) -> None:
        await self._call(self._set_clicker_seq, device, seq)

    def _clicker_seq(self, device: str) -> int | None:
        rows = self._read("SELECT seq FROM clicker_seq WHERE device = ?", (device,))
        return int(rows[0][0]) if rows else None

    async def clicker_seq(self, device: str) -> int | None:
        """The last sequence number stored for ``device``, or None."""
        return await self._call(self._clicker_seq, device)

    # -- state and shutdown --------------------------------------------------------------------
    async def set_trace(self, callback: Callable[[str], None] | None) -> None:
        """Call ``callback(sql)`` for every statement (on the writer thread), for debugging."""

        def install() -> None:
            self._db().set_trace_callback(callback)

        await self._call(install)

    def status(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "schema_version": SCHEMA_VERSION,
            "writes": self._writes,
            "open": not self._closed,
        }

    def _close_sync(self) -> None:
        if self._conn is not None:
            self._conn.close()  # the last connection checkpoints the WAL into the file
            self._conn = None

    async def close(self) -> None:
        if self._closed:
            return
        await self._call(self._close_sync)
        self._closed = True
        self._executor.shutdown(wait=False)


def _record(r: tuple[Any, ...]) -> Record:
    return Record(r[0], r[1], json.loads(r[2]), json.loads(r[3]), r[4])
