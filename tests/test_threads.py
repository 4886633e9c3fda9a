"""Helper threads run below the event loop's priority (server/threads.py)."""

from __future__ import annotations

import os
import sys
import threading

import pytest

from server.threads import HELPER_NICE, lower_this_thread


@pytest.mark.skipif(sys.platform != "linux", reason="per-thread priority is a Linux feature")
def test_a_helper_thread_is_lowered_and_the_caller_is_not() -> None:
    main = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    seen: dict[str, object] = {}

    def helper() -> None:
        seen["ok"] = lower_this_thread()
        seen["nice"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    t = threading.Thread(target=helper)
    t.start()
    t.join()
    assert seen == {"ok": True, "nice": min(19, main + HELPER_NICE)}
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main


def test_nothing_changes_for_a_nice_of_zero() -> None:
    before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    assert lower_this_thread(0) is False
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before
