"""The frame graph: every transform is a timestamped edge with a source; any transform is a query.

Edges are stored as ``T_parent_child`` (maps child coordinates to parent coordinates). A query
``get(target, source)`` returns ``T_target_source``, composed along the shortest path of the
undirected graph, inverting edges walked backwards. Pure Python + numpy, no asyncio.

Frame names follow the paper's kinematic chain (DESIGN.md); other names are allowed if they are
plain identifiers, so a lab can add its own markers.
"""

from __future__ import annotations

import itertools
import re
import threading
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from server import transforms as tf

KNOWN_FRAMES: frozenset[str] = frozenset(
    {
        "N",
        "O_holo",
        "H",
        "W",
        "O_ref",
        "O_head",
        "MRI",
        "O_femur",
        "CT",
        "O_clicker",
        "clicker_tip",
        "O_tool",
        "tool_tcp",
        "robot_base",
        "flange",
    }
)
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,63}$")


class FrameError(LookupError):
    """Base of the frame graph's errors."""


class UnknownFrame(FrameError):
    pass


class NoPath(FrameError):
    pass


class StaleTransform(FrameError):
    def __init__(self, target: str, source: str, age: float, max_age: float, edge: str) -> None:
        super().__init__(
            f"{target} <- {source} is stale: edge {edge} is {age * 1e3:.0f} ms old "
            f"(budget {max_age * 1e3:.0f} ms)"
        )
        self.age = age
        self.max_age = max_age
        self.edge = edge


@dataclass(frozen=True)
class Edge:
    parent: str
    child: str
    T: np.ndarray  # T_parent_child, 4x4
    stamp: float  # seconds, the daemon's monotonic clock at the source's measurement
    source: str  # who set it: "ndi", "iiwa", "hmd", "calibration:<id>", ...
    static: bool = False  # calibrations: never stale


@dataclass(frozen=True)
class Transform:
    """The answer to a query: T_target_source plus where it came from."""

    target: str
    source: str
    T: np.ndarray
    stamp: float  # oldest non-static stamp on the path (inf if all static)
    sources: tuple[str, ...]
    path: tuple[str, ...]


def check_name(name: str) -> str:
    if not isinstance(name, str) or not _NAME.match(name):
        raise UnknownFrame(f"invalid frame name {name!r}")
    return name


class FrameGraph:
    """Thread-safe (drivers in threads may write); queries are cheap for graphs this small."""

    def __init__(self, clock: Callable[[], float] | None = None) -> None:
        import time

        self._clock = clock or time.monotonic
        self._edges: dict[tuple[str, str], Edge] = {}  # keyed (parent, child)
        self._adj: dict[str, set[str]] = {}
        self._lock = threading.Lock()
        self._version = 0

    # -- writing -----------------------------------------------------------------------------
    def set(
        self,
        parent: str,
        child: str,
        T: np.ndarray,
        stamp: float | None = None,
        source: str = "",
        static: bool = False,
    ) -> None:
        """Set ``T_parent_child``. Replaces an edge in either direction between the two frames."""
        check_name(parent)
        check_name(child)
        if parent == child:
            raise FrameError("an edge needs two different frames")
        m = tf.validate(T, f"{parent} <- {child}").copy()
        m.setflags(write=False)
        stamp = self._clock() if stamp is None else float(stamp)
        with self._lock:
            self._edges.pop((child, parent), None)
            self._edges[(parent, child)] = Edge(parent, child, m, stamp, source, static)
            self._adj.setdefault(parent, set()).add(child)
            self._adj.setdefault(child, set()).add(parent)
            self._version += 1

    def remove(self, parent: str, child: str) -> bool:
        """Drop an edge (e.g. a marker went missing): queries through it then fail."""
        with self._lock:
            e = self._edges.pop((parent, child), None) or self._edges.pop((child, parent), None)
            if e is None:
                return False
            self._adj[e.parent].discard(e.child)
            self._adj[e.child].discard(e.parent)
            self._version += 1
            return True

    # -- reading -----------------------------------------------------------------------------
    @property
    def version(self) -> int:
        return self._version

    def frames(self) -> list[str]:
        with self._lock:
            return sorted(f for f, n in self._adj.items() if n)

    def edges(self) -> list[Edge]:
        with self._lock:
            return list(self._edges.values())

    def edge(self, parent: str, child: str) -> Edge | None:
        with self._lock:
            return self._edges.get((parent, child))

    def _path(self, target: str, source: str) -> list[str]:
        if target not in self._adj:
            raise UnknownFrame(f"no transform involves frame {target!r}")
        if source not in self._adj:
            raise UnknownFrame(f"no transform involves frame {source!r}")
        prev: dict[str, str | None] = {target: None}
        queue = deque([target])
        while queue:
            f = queue.popleft()
            if f == source:
                break
            for n in sorted(self._adj[f]):
                if n not in prev:
                    prev[n] = f
                    queue.append(n)
        if source not in prev:
            raise NoPath(f"no chain of transforms connects {target!r} and {source!r}")
        path = [source]
        while (p := prev[path[-1]]) is not None:
            path.append(p)
        return path[::-1]  # target ... source

    def get(self, target: str, source: str, max_age: float | None = None) -> Transform:
        """``T_target_source``. With ``max_age`` (s), raise StaleTransform if any edge is older."""
        check_name(target)
        check_name(source)
        now = self._clock()
        with self._lock:
            if target == source:
                return Transform(target, source, np.eye(4), float("inf"), (), (target,))
            path = self._path(target, source)
            T = np.eye(4)
            oldest = float("inf")
            sources: list[str] = []
            for a, b in itertools.pairwise(path):
                e = self._edges.get((a, b))
                M = e.T if e is not None else None
                if e is None:
                    e = self._edges[(b, a)]
                    M = tf.invert(e.T)
                assert M is not None
                T = T @ M
                sources.append(e.source)
                if not e.static:
                    oldest = min(oldest, e.stamp)
                    if max_age is not None and now - e.stamp > max_age:
                        raise StaleTransform(
                            target, source, now - e.stamp, max_age, f"{e.parent} <- {e.child}"
                        )
        return Transform(target, source, T, oldest, tuple(sources), tuple(path))

    def age(self, target: str, source: str) -> float:
        """Seconds since the oldest non-static edge on the path was measured (0 if all static)."""
        t = self.get(target, source)
        return 0.0 if t.stamp == float("inf") else max(0.0, self._clock() - t.stamp)

    def is_stale(self, target: str, source: str, max_age: float) -> bool:
        try:
            self.get(target, source, max_age=max_age)
        except StaleTransform:
            return True
        return False

    def try_get(self, target: str, source: str, max_age: float | None = None) -> Transform | None:
        try:
            return self.get(target, source, max_age=max_age)
        except FrameError:
            return None

    def query_many(self, pairs: Iterable[tuple[str, str]]) -> list[Transform | None]:
        return [self.try_get(t, s) for t, s in pairs]
