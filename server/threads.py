"""The daemon's helper threads yield the CPU to its event loop.

The loop serves the 60 Hz streams; the helper threads that call :func:`lower_this_thread` (the
recorder's writer and the avatar's computation) do work that may wait a few milliseconds. The
store's writer (short writes, acknowledged to clients) and the execution service's watch (a
safety check) keep the loop's priority. Linux schedules each
thread on its own, and a thread woken while another of the same priority holds the CPU may wait
for that one's time slice to end (milliseconds): measured with bench/protocol_bench.py, a sample
then reached its subscribers 2-4 ms late. Run at a higher ``nice`` (lower priority), a helper
thread is preempted as soon as the loop wakes up, and still gets every cycle the loop leaves.

Per-thread priority is a Linux feature (``setpriority`` on the thread's id). Elsewhere the call
does nothing: on macOS the same call would change the whole process.
"""

from __future__ import annotations

import logging
import os
import sys
import threading

log = logging.getLogger("ramsd.threads")

HELPER_NICE = 5  # how much nicer than the loop a helper thread is


def lower_this_thread(nice: int = HELPER_NICE) -> bool:
    """Make the calling thread ``nice`` steps nicer than it is; False where not possible."""
    if sys.platform != "linux" or nice <= 0:
        return False
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + nice)
    except OSError as e:  # a sandbox that forbids it: the thread runs at the loop's priority
        log.debug("could not lower thread %s: %s", threading.current_thread().name, e)
        return False
    return True
