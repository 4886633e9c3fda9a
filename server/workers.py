"""Worker processes for CPU-heavy jobs (OMPL planning, ICP, mesh preparation).

``WorkerPool`` runs module-level functions in ``size`` processes started with the *spawn* method
(no forked copy of the daemon's threads, sockets or event loop). The event loop never blocks on
a worker: each process is driven by one thread of its own in the daemon, which starts it, sends it
jobs, reads its pipe (blocking reads release the GIL), and restarts it. The loop only queues jobs
and receives results, progress and deaths through ``call_soon_threadsafe``.

- ``await pool.start()``: warm start. The processes are started and each imports the ``preload``
  modules and runs ``initializer(*initargs)`` before ``start()`` returns, so the first job does
  not pay import time.
- ``await pool.run(fn, *args, timeout=s, progress=cb)``: ``fn`` is pickled by name, so it must be
  a module-level function (``functools.partial`` of one for keyword arguments). A job reports
  progress with :func:`report_progress`; ``cb(fraction, text)`` is then called on the loop (the
  newest report only, when several arrive faster than the loop takes them).
- Cancelling the awaiting task, or ``timeout`` running out (``WorkerTimeout``), kills the worker
  process running the job (SIGKILL: a job stuck in C code cannot ignore it) and starts a
  replacement; a job still waiting in the queue is just dropped.
- A worker that dies on its own (``os._exit``, a segfault, the OOM killer) gives
  ``WorkerCrashed`` with its exit code or signal, and is replaced.
- The queue is bounded: ``run`` raises ``PoolBusy`` at once when ``max_queue`` jobs already wait.
- Workers run at a lower CPU priority (``nice``, default +10), so on a small machine the daemon's
  event loop and the FRI process win the CPU over a planner.

Results and arguments are pickled in the driver threads, not on the loop; very large arrays still
cost a copy under the GIL there, so pass meshes of hundreds of MB by file or shared memory.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import functools
import importlib
import itertools
import logging
import multiprocessing
import os
import queue
import signal
import threading
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any, TypeVar

log = logging.getLogger("ramsd.workers")

ProgressCallback = Callable[[float, str], None]
_R = TypeVar("_R")


class WorkerError(Exception):
    """Base of the worker pool's errors."""


class WorkerCrashed(WorkerError):
    """The worker process died while running the job."""

    def __init__(self, job: str, pid: int | None, exitcode: int | None) -> None:
        if exitcode is not None and exitcode < 0:
            try:
                how = f"was killed by signal {signal.Signals(-exitcode).name}"
            except ValueError:
                how = f"was killed by signal {-exitcode}"
        else:
            how = f"exited with code {exitcode}"
        super().__init__(f"worker pid {pid} {how} while running {job}")
        self.job = job
        self.pid = pid
        self.exitcode = exitcode


class WorkerTimeout(WorkerError, TimeoutError):
    """The job did not finish within its timeout; its worker was killed and replaced."""

    def __init__(self, job: str, timeout: float) -> None:
        super().__init__(f"{job} did not finish within {timeout:g} s; its worker was replaced")
        self.job = job
        self.timeout = timeout


class PoolBusy(WorkerError):
    """The bounded queue is full."""


class PoolClosed(WorkerError):
    """The pool is not started, or closed."""


class RemoteTraceback(Exception):
    """The traceback of an exception raised in a worker, attached as ``__cause__``."""

    def __init__(self, text: str) -> None:
        super().__init__(text)
        self.text = text

    def __str__(self) -> str:
        return f'\n"""\n{self.text}"""'


# -- the worker process side -----------------------------------------------------------------

_conn: Connection | None = None  # set in a worker process: where report_progress writes


def report_progress(fraction: float, text: str = "") -> None:
    """From inside a job: tell the daemon how far it is (0..1). A no-op outside a worker."""
    if _conn is not None:
        _conn.send(("progress", float(fraction), str(text)))


def _die_with_parent() -> None:
    """Linux: SIGKILL this worker when the daemon thread that started it ends (prctl)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


def _worker_main(
    conn: Connection,
    preload: Sequence[str],
    initializer: Callable[..., object] | None,
    initargs: Sequence[object],
    nice: int,
) -> None:
    global _conn
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the daemon's to handle
    _die_with_parent()
    if nice:
        os.nice(nice)
    try:
        for name in preload:
            importlib.import_module(name)
        if initializer is not None:
            initializer(*initargs)
    except BaseException:
        conn.send(("init_error", traceback.format_exc()))
        return
    conn.send(("ready", os.getpid()))
    _conn = conn
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        fn, args = msg
        try:
            out: tuple[Any, ...] = ("ok", fn(*args))
        except BaseException as exc:
            out = ("error", exc, traceback.format_exc())
        try:
            conn.send(out)
        except Exception as exc:  # the result or the exception does not pickle
            conn.send(("error", WorkerError(f"result not transferable: {exc!r}"), ""))


# -- the daemon side -------------------------------------------------------------------------


def _job_name(fn: Callable[..., object]) -> str:
    f = fn.func if isinstance(fn, functools.partial) else fn
    return f"{getattr(f, '__module__', '?')}.{getattr(f, '__qualname__', repr(f))}"


@dataclass(eq=False)
class _Job:
    id: int
    fn: Callable[..., object]
    args: tuple[object, ...]
    future: asyncio.Future[Any]
    loop: asyncio.AbstractEventLoop
    progress: ProgressCallback | None
    name: str
    state: str = "queued"  # queued | running | done; guarded by the pool's lock
    cancelled: bool = False
    progress_latest: tuple[float, str] | None = None
    progress_scheduled: bool = False
    pid: int | None = None


@dataclass
class _Stats:
    completed: int = 0
    failed: int = 0
    crashed: int = 0
    cancelled: int = 0
    timeouts: int = 0
    restarts: int = 0
    busy: int = 0
    queued: int = 0


class _Slot:
    """One worker process and the daemon thread that drives it."""

    def __init__(self, pool: WorkerPool, index: int) -> None:
        self.pool = pool
        self.index = index
        self.proc: Any = None  # multiprocessing.process.BaseProcess (spawn context)
        self.conn: Connection | None = None
        self.job: _Job | None = None  # guarded by the pool's lock
        self.killed = False  # a kill was sent to this process (guarded by the pool's lock)
        self.starting = False  # a process is being spawned (importing its preload)
        self.thread = threading.Thread(target=self._main, name=f"ramsd-worker-{index}", daemon=True)

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def _spawn(self) -> None:
        self.starting = True
        try:
            self._spawn_one()
        finally:
            self.starting = False

    def _spawn_one(self) -> None:
        pool = self.pool
        parent, child = pool._ctx.Pipe(duplex=True)
        proc = pool._ctx.Process(
            target=_worker_main,
            args=(child, pool._preload, pool._initializer, pool._initargs, pool._nice),
            name=f"ramsd-worker-{self.index}",
            daemon=True,
        )
        proc.start()
        child.close()
        try:
            msg = parent.recv()
        except (EOFError, OSError):
            proc.join()
            parent.close()
            raise WorkerError(
                f"worker {self.index} exited with code {proc.exitcode} while starting"
            ) from None
        if msg[0] != "ready":
            proc.join()
            parent.close()
            raise WorkerError(f"worker {self.index} failed to start:\n{msg[1]}")
        with pool._lock:
            self.proc, self.conn = proc, parent

    def _reap(self) -> int | None:
        with self.pool._lock:  # the loop only touches self.proc under the lock (to kill it)
            proc, conn = self.proc, self.conn
            self.proc = self.conn = None
        if conn is not None:
            conn.close()
        if proc is None:
            return None
        proc.join(5.0)
        if proc.exitcode is None:
            proc.kill()
            proc.join()
        code: int | None = proc.exitcode
        proc.close()
        return code

    def _main(self) -> None:
        pool = self.pool
        try:
            self._spawn()
        except Exception as exc:
            pool._post_ready(self, exc)
            return
        pool._post_ready(self, None)
        while True:
            job = pool._jobs.get()
            if job is None:
                break
            with pool._lock:
                if job.cancelled:
                    continue
                job.state = "running"
                job.pid = self.pid
                self.job = job
                pool._stats.queued -= 1
                pool._stats.busy += 1
            alive = self._run(job)  # its outcome went through pool._finish, which freed us
            with pool._lock:
                # a kill sent just as the job finished still lands: never reuse that process
                alive, self.killed = alive and not self.killed, False
            if not alive:
                self._restart()
        self._shutdown()

    def _run(self, job: _Job) -> bool:
        """Run one job; deliver its outcome; return whether the process is still usable."""
        pool, conn = self.pool, self.conn
        assert conn is not None
        try:
            conn.send((job.fn, job.args))
        except (EOFError, OSError):
            pass  # the process died (or was killed): the recv below sees it
        except Exception as exc:  # the arguments do not pickle: nothing was written
            err = TypeError(f"{job.name}: arguments not transferable to a worker: {exc!r}")
            pool._finish(job, "failed", exc=err)
            return True
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                code = self._reap()
                if job.cancelled:
                    pool._finish(job, "cancelled")
                else:
                    pool._finish(job, "crashed", exc=WorkerCrashed(job.name, job.pid, code))
                return False
            except Exception as exc:  # a result that does not unpickle here
                pool._finish(job, "failed", exc=WorkerError(f"{job.name}: bad result: {exc!r}"))
                return True
            kind = msg[0]
            if kind == "progress":
                pool._post_progress(job, msg[1], msg[2])
            elif kind == "ok":
                pool._finish(job, "completed", result=msg[1])
                return True
            else:
                raised: BaseException = msg[1]
                if msg[2]:
                    raised.__cause__ = RemoteTraceback(msg[2])
                pool._finish(job, "failed", exc=raised)
                return True

    def _restart(self) -> None:
        pool = self.pool
        if self.proc is not None:  # killed just as its job finished: make sure it is gone
            self.proc.kill()
            self._reap()
        delay = 0.1
        while not pool._closing:
            try:
                self._spawn()
            except Exception as exc:
                log.error("worker %d could not be restarted: %s", self.index, exc)
                pool._closing_event.wait(delay)
                delay = min(delay * 2, 5.0)
                continue
            with pool._lock:
                pool._stats.restarts += 1
            return

    def _shutdown(self) -> None:
        if self.conn is not None:
            with contextlib.suppress(OSError):
                self.conn.send(None)
            if self.proc is not None:
                self.proc.join(self.pool._grace)
                if self.proc.exitcode is None:
                    self.proc.kill()
        self._reap()


class WorkerPool:
    """A bounded pool of spawned worker processes, driven from threads, awaited from the loop."""

    def __init__(
        self,
        size: int = 2,
        max_queue: int = 16,
        initializer: Callable[..., object] | None = None,
        initargs: Sequence[object] = (),
        preload: Sequence[str] = (),
        nice: int = 10,
        grace: float = 2.0,
    ) -> None:
        if not (isinstance(size, int) and 1 <= size <= 64):
            raise ValueError(f"size must be an int in 1..64, got {size!r}")
        if not (isinstance(max_queue, int) and max_queue >= 0):
            raise ValueError(f"max_queue must be an int >= 0, got {max_queue!r}")
        if not (isinstance(nice, int) and 0 <= nice <= 19):
            raise ValueError(f"nice must be an int in 0..19, got {nice!r}")
        self.size = size
        self.max_queue = max_queue
        self._initializer = initializer
        self._initargs = tuple(initargs)
        self._preload = tuple(preload)
        self._nice = nice
        self._grace = grace
        self._ctx = multiprocessing.get_context("spawn")
        self._jobs: queue.SimpleQueue[_Job | None] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._stats = _Stats()
        self._slots: list[_Slot] = []
        self._ids = itertools.count(1)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready: list[asyncio.Future[None]] = []
        self._started = False
        self._closing = False
        self._closing_event = threading.Event()
        self._pending: set[_Job] = set()

    def __repr__(self) -> str:
        s = self._stats
        state = "closed" if self._closing else ("running" if self._started else "new")
        return (
            f"<WorkerPool {state} size={self.size} busy={s.busy} queued={s.queued} "
            f"completed={s.completed} crashed={s.crashed} restarts={s.restarts}>"
        )

    @property
    def started(self) -> bool:
        return self._started

    # -- lifecycle -------------------------------------------------------------------------
    async def start(self) -> None:
        """Start the processes; return when every one has imported ``preload`` and is ready."""
        if self._started or self._closing:
            raise PoolClosed("the pool was already started")
        self._loop = asyncio.get_running_loop()
        self._started = True
        self._ready = [self._loop.create_future() for _ in range(self.size)]
        self._slots = [_Slot(self, i) for i in range(self.size)]
        for slot in self._slots:
            slot.thread.start()
        results = await asyncio.gather(*self._ready, return_exceptions=True)
        errors = [r for r in results if isinstance(r, BaseException)]
        if errors:
            await self.close()
            raise errors[0]
        log.info("worker pool started", extra={"fields": {"size": self.size, "pids": self.pids()}})

    async def close(self) -> None:
        """Stop: queued and running jobs fail with PoolClosed, processes end, threads join."""
        if self._closing:
            return
        self._closing = True
        self._closing_event.set()
        with self._lock:
            jobs = list(self._pending)
            for job in jobs:
                job.cancelled = True
            running = [s for s in self._slots if s.job is not None and s.proc is not None]
            for slot in running:
                slot.proc.kill()
                slot.killed = True
        for job in jobs:
            if not job.future.done():
                job.future.set_exception(PoolClosed(f"{job.name}: the worker pool closed"))
        for _ in self._slots:
            self._jobs.put(None)
        threads = [s.thread for s in self._slots if s.thread.is_alive()]
        if threads:

            def join_all() -> None:
                for t in threads:
                    t.join()

            await asyncio.to_thread(join_all)

    async def __aenter__(self) -> WorkerPool:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # -- jobs --------------------------------------------------------------------------------
    async def run(
        self,
        fn: Callable[..., _R],
        *args: object,
        timeout: float | None = None,
        progress: ProgressCallback | None = None,
    ) -> _R:
        """Run ``fn(*args)`` in a worker and return its result (or raise its exception)."""
        name = _job_name(fn)
        qual = getattr(fn.func if isinstance(fn, functools.partial) else fn, "__qualname__", "")
        if "<" in qual:  # <lambda>, <locals>: pickled by name, they cannot be found in a worker
            raise TypeError(f"{name} is not a module-level function; a worker cannot import it")
        if timeout is not None and not timeout > 0:
            raise ValueError(f"timeout must be > 0 s, got {timeout!r}")
        if not self._started or self._closing:
            raise PoolClosed("the worker pool is not running")
        loop = asyncio.get_running_loop()
        job = _Job(next(self._ids), fn, args, loop.create_future(), loop, progress, name)
        with self._lock:
            if self._stats.busy + self._stats.queued >= self.size + self.max_queue:
                raise PoolBusy(
                    f"{name}: {self._stats.queued} jobs already wait for the {self.size} busy "
                    f"workers (queue bound {self.max_queue})"
                )
            self._stats.queued += 1
            self._pending.add(job)
        self._jobs.put(job)
        try:
            async with asyncio.timeout(timeout):
                return await asyncio.shield(job.future)
        except TimeoutError:
            if self._cancel(job, timed_out=True):
                raise WorkerTimeout(name, float(timeout or 0)) from None
            return await job.future  # it finished just as the time ran out
        except asyncio.CancelledError:
            self._cancel(job, timed_out=False)
            raise

    def _cancel(self, job: _Job, timed_out: bool) -> bool:
        """Stop a job from the loop; False if it had already finished."""
        with self._lock:
            if job.state == "done" or job.future.done():
                return False
            job.cancelled = True
            self._pending.discard(job)
            if timed_out:
                self._stats.timeouts += 1
            if job.state == "queued":
                self._stats.queued -= 1
                self._stats.cancelled += 1
            else:
                for slot in self._slots:
                    if slot.job is job and slot.proc is not None:
                        slot.proc.kill()  # SIGKILL; the slot's thread sees EOF and restarts it
                        slot.killed = True
        return True

    # -- called from the driver threads ------------------------------------------------------
    def _post(self, loop: asyncio.AbstractEventLoop, fn: Callable[..., None], *args: Any) -> None:
        with contextlib.suppress(RuntimeError):  # a closed loop: nobody is waiting any more
            loop.call_soon_threadsafe(fn, *args)

    def _post_ready(self, slot: _Slot, exc: BaseException | None) -> None:
        fut = self._ready[slot.index]
        assert self._loop is not None

        def done() -> None:
            if not fut.done():
                fut.set_exception(exc) if exc is not None else fut.set_result(None)

        self._post(self._loop, done)

    def _post_progress(self, job: _Job, fraction: float, text: str) -> None:
        if job.progress is None:
            return
        with self._lock:
            job.progress_latest = (fraction, text)
            if job.progress_scheduled:
                return
            job.progress_scheduled = True
        self._post(job.loop, self._deliver_progress, job)

    def _deliver_progress(self, job: _Job) -> None:
        with self._lock:
            latest, job.progress_latest = job.progress_latest, None
            job.progress_scheduled = False
        if latest is None or job.future.done() or job.progress is None:
            return
        try:
            job.progress(*latest)
        except Exception:
            log.exception("progress callback of %s failed", job.name)

    def _finish(
        self, job: _Job, outcome: str, result: object = None, exc: BaseException | None = None
    ) -> None:
        with self._lock:  # counted and freed before the awaiting task can see the outcome
            setattr(self._stats, outcome, getattr(self._stats, outcome) + 1)
            self._pending.discard(job)
            if job.state == "running":
                self._stats.busy -= 1
                for slot in self._slots:
                    if slot.job is job:
                        slot.job = None
            job.state = "done"
        if outcome == "crashed":
            log.warning("%s", exc)

        def deliver() -> None:
            if job.future.done():
                return
            if exc is not None:
                job.future.set_exception(exc)
            elif outcome == "cancelled":
                job.future.cancel()
            else:
                job.future.set_result(result)

        self._post(job.loop, deliver)

    # -- state ---------------------------------------------------------------------------------
    def pids(self) -> list[int | None]:
        return [s.pid for s in self._slots]

    def status(self) -> dict[str, Any]:
        """For the status topic."""
        with self._lock:
            s = self._stats
            return {
                "size": self.size,
                "alive": sum(1 for slot in self._slots if slot.pid is not None),
                "starting": sum(1 for slot in self._slots if slot.starting and slot.pid is None),
                "busy": s.busy,
                "queued": s.queued,
                "max_queue": self.max_queue,
                "completed": s.completed,
                "failed": s.failed,
                "crashed": s.crashed,
                "cancelled": s.cancelled,
                "timeouts": s.timeouts,
                "restarts": s.restarts,
            }
