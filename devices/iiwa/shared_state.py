"""Lock-free hand-off of the robot state between the FRI process and the daemon: a seqlock.

One writer (the FRI loop) and any number of readers share a block of ``multiprocessing``
shared memory: ``[u64 sequence][f64 heartbeat][f64 x N state]``. The writer makes the sequence
odd, writes the state, makes it even; a reader copies the state and retries if the sequence was
odd or changed meanwhile. Neither side ever waits for the other: the FRI loop's cost is one
numpy copy of ~50 doubles per cycle. The ``heartbeat`` slot goes the other way: the daemon
writes its clock there (one aligned 8-byte store) and the FRI process reads it to decide whether
the trajectory's source is alive. ``time.monotonic`` is system-wide, so both sides compare it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

# state layout (float64 slots)
STAMP, SESSION, QUALITY, SAFETY, CONTROL, CCMODE = 0, 1, 2, 3, 4, 5
FOLLOWER, GENERATION, PROGRESS, HAS_CMD, RX, TX, DROPPED, CLAMPED, PERIOD = range(6, 15)
Q, TAU, EXT, CMD = 16, 23, 30, 37
N_SLOTS = 44
_HEADER = 16

FOLLOWER_CODES = ("idle", "pending", "following", "stopping", "stopped", "done", "fault")


@dataclass(frozen=True, eq=False)
class StateSnapshot:
    stamp: float  # monotonic time of the monitoring message
    session_state: int
    quality: int
    safety_state: int
    control_mode: int
    client_command_mode: int
    follower: str
    generation: int
    progress: float  # trajectory time reached, s
    q: Array
    torque: Array
    external_torque: Array
    commanded_q: Array | None
    received: int
    replies: int
    dropped: int
    clamped: int
    send_period_ms: int


class SharedState:
    """Create with ``SharedState.create()`` (owner) or ``SharedState.attach(name)``."""

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool) -> None:
        self._shm = shm
        self._owner = owner
        buf = shm.buf
        assert buf is not None
        self._seq = np.ndarray((1,), dtype=np.uint64, buffer=buf, offset=0)
        self._hb = np.ndarray((1,), dtype=np.float64, buffer=buf, offset=8)
        self._data = np.ndarray((N_SLOTS,), dtype=np.float64, buffer=buf, offset=_HEADER)
        self._scratch = np.zeros(N_SLOTS)

    @classmethod
    def create(cls) -> SharedState:
        shm = shared_memory.SharedMemory(create=True, size=_HEADER + 8 * N_SLOTS)
        s = cls(shm, owner=True)
        s._seq[0] = 0
        s._hb[0] = 0.0
        s._data[:] = np.nan
        return s

    @classmethod
    def attach(cls, name: str) -> SharedState:
        # a spawned child shares its parent's resource tracker, so attaching registers nothing
        # new and the owner's unlink() stays the only clean-up
        return cls(shared_memory.SharedMemory(name=name), owner=False)

    @property
    def name(self) -> str:
        return self._shm.name

    def close(self) -> None:
        # drop the numpy views first, or SharedMemory.close() fails on exported buffers
        del self._seq, self._hb, self._data
        self._shm.close()
        if self._owner:
            self._shm.unlink()

    # -- heartbeat (daemon -> FRI process) ---------------------------------------------------
    def beat(self, now: float) -> None:
        self._hb[0] = now

    def heartbeat(self) -> float:
        return float(self._hb[0])

    # -- state (FRI process -> daemon) -------------------------------------------------------
    def scratch(self) -> Array:
        """The writer's staging buffer: fill it, then :meth:`publish`."""
        return self._scratch

    def publish(self) -> None:
        self._seq[0] += np.uint64(1)  # odd: writing
        self._data[:] = self._scratch
        self._seq[0] += np.uint64(1)  # even: consistent

    def publish_values(self, values: list[float]) -> None:
        """Publish a whole state given as ``N_SLOTS`` floats in slot order (one copy)."""
        self._seq[0] += np.uint64(1)
        self._data[:] = values
        self._seq[0] += np.uint64(1)

    def read_raw(self, retries: int = 2000) -> Array | None:
        """A consistent copy of the state (None if never published, or the writer stayed
        mid-write for all ``retries``, e.g. preempted: the reader yields its CPU meanwhile)."""
        for k in range(retries):
            s1 = int(self._seq[0])
            if s1 & 1:
                if k % 50 == 49:
                    time.sleep(0)
                continue
            out = self._data.copy()
            if int(self._seq[0]) == s1:
                return None if s1 == 0 else out
        return None

    def read(self) -> StateSnapshot | None:
        d = self.read_raw()
        if d is None:
            return None
        code = int(d[FOLLOWER])
        return StateSnapshot(
            stamp=float(d[STAMP]),
            session_state=int(d[SESSION]),
            quality=int(d[QUALITY]),
            safety_state=int(d[SAFETY]),
            control_mode=int(d[CONTROL]),
            client_command_mode=int(d[CCMODE]),
            follower=FOLLOWER_CODES[code] if 0 <= code < len(FOLLOWER_CODES) else "idle",
            generation=int(d[GENERATION]),
            progress=float(d[PROGRESS]),
            q=d[Q : Q + 7].copy(),
            torque=d[TAU : TAU + 7].copy(),
            external_torque=d[EXT : EXT + 7].copy(),
            commanded_q=d[CMD : CMD + 7].copy() if d[HAS_CMD] > 0 else None,
            received=int(d[RX]),
            replies=int(d[TX]),
            dropped=int(d[DROPPED]),
            clamped=int(d[CLAMPED]),
            send_period_ms=int(d[PERIOD]),
        )
