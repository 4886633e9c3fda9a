"""Session recording to MCAP: every topic sample, every protocol message, the raw device streams.

One :class:`Recorder` per daemon. ``record`` is what the hot paths call (the hub, the sessions,
the device adapters): an append to a bounded in-memory queue, never a write and never a thread
wake-up; one writer thread owns the files and drains the queue every ``POLL_S`` (20 ms). Waking
the writer for each message (a ``queue.Queue`` put notifies a condition) made it preempt the
event loop in the middle of a fan-out a thousand times a second; polling batches the writes and
leaves the loop alone. A full queue drops the message and counts it (the disk is not allowed to
slow the daemon).

Files: ``DATA_DIR/recordings/ramsd-YYYYmmdd-HHMMSS-N.mcap``, chunked and zstd-compressed by the
``mcap`` package. A file is closed (with its summary and index) and the next one started when it
exceeds ``max_file_bytes`` or ``max_file_age_s``; the oldest files are deleted when all of them
together exceed ``keep_bytes``. The writer flushes its open chunk every ``flush_s``, so a killed
daemon loses at most the last ``flush_s`` of data; a file without its summary is still read by
``mcap``'s stream reader and by Foxglove.

Channels (an MCAP channel is a topic name, a message encoding, a schema and string metadata):

- ``/topic/NAME``: each published sample, JSON, with the topic model's JSON Schema;
- ``/session/ID/in`` and ``/session/ID/out``: the payloads a client sent and the replies, errors
  and alerts it was sent, in the session's encoding (``json`` or ``msgpack``), with the client's
  name, role, address and protocol version as metadata (topic samples are recorded once, on their
  topic, not once per subscriber);
- ``/device/ndi/rx`` and ``/device/ndi/tx``: the bytes read from and written to the tracker;
  ``/device/clicker/rx``: each datagram; ``/device/iiwa/rx`` and ``/device/iiwa/tx``: the FRI
  datagrams (encoding ``application/octet-stream``).

Log times are Unix nanoseconds (what MCAP readers and Foxglove expect).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from server.threads import lower_this_thread

log = logging.getLogger("ramsd.recording")

OCTETS = "application/octet-stream"


@dataclass(frozen=True)
class ChannelSpec:
    topic: str
    encoding: str  # message encoding: json, msgpack, application/octet-stream
    schema_name: str = ""
    schema_encoding: str = ""  # jsonschema, or "" for none
    schema: bytes = b""
    metadata: tuple[tuple[str, str], ...] = ()


@dataclass
class RecorderStats:
    recorded: int = 0
    dropped: int = 0
    files: int = 0
    bytes_written: int = 0
    errors: int = 0
    current: str = ""


@dataclass
class _File:
    path: Path
    writer: Writer
    stream: Any
    opened: float
    channels: dict[int, int] = field(default_factory=dict)  # our channel key -> mcap channel id


POLL_S = 0.02  # how often the writer thread drains the queue


class Recorder:
    """Record to rotating MCAP files from any thread, never blocking the caller."""

    def __init__(
        self,
        directory: str | os.PathLike[str],
        *,
        max_file_bytes: int = 256 * 1024 * 1024,
        max_file_age_s: float = 3600.0,
        keep_bytes: int = 4 * 1024 * 1024 * 1024,
        flush_s: float = 1.0,
        queue_limit: int = 100_000,
        unix_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.directory = Path(directory)
        self.max_file_bytes = max_file_bytes
        self.max_file_age_s = max_file_age_s
        self.keep_bytes = keep_bytes
        self.flush_s = flush_s
        self.unix_ns = unix_ns
        self.stats = RecorderStats()
        self.queue_limit = queue_limit
        self._queue: deque[tuple[int, int, bytes]] = deque()
        self._stop = threading.Event()
        self._specs: list[ChannelSpec] = []
        self._keys: dict[ChannelSpec, int] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._file: _File | None = None
        self._counter = 0

    def __repr__(self) -> str:
        return f"<Recorder {self.directory} {self.stats.current or 'idle'}>"

    # -- the API of the hot paths ------------------------------------------------------------
    def channel(self, spec: ChannelSpec) -> int:
        """A key for ``spec`` (the same spec gives the same key); cheap after the first call."""
        key = self._keys.get(spec)
        if key is not None:
            return key
        with self._lock:
            key = self._keys.get(spec)
            if key is None:
                key = len(self._specs)
                self._specs.append(spec)
                self._keys[spec] = key
        return key

    def record(self, key: int, data: bytes, unix_ns: int | None = None) -> None:
        """Queue one message on channel ``key``; dropped (and counted) if the writer is behind.
        Safe from any thread: a deque append is atomic, and nothing is woken."""
        if len(self._queue) >= self.queue_limit:
            self.stats.dropped += 1
            return
        self._queue.append((key, self.unix_ns() if unix_ns is None else unix_ns, data))

    # -- life cycle -------------------------------------------------------------------------
    def start(self) -> None:
        """Create the directory (``OSError`` if it cannot) and start the writer thread."""
        self.directory.mkdir(parents=True, exist_ok=True)
        if not os.access(self.directory, os.W_OK):
            raise PermissionError(f"recording directory {self.directory} is not writable")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="ramsd-recorder", daemon=True)
        self._thread.start()

    def close(self, timeout: float = 5.0) -> None:
        """Write what is queued, close the file with its summary, stop the thread."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout)
        self._thread = None

    def files(self) -> list[Path]:
        return sorted(self.directory.glob("ramsd-*.mcap"))

    # -- the writer thread ------------------------------------------------------------------
    def _run(self) -> None:
        lower_this_thread()  # the loop first: a chunk's compression can take milliseconds
        last_flush = time.monotonic()
        while True:
            stopping = self._stop.wait(POLL_S)
            try:
                self._drain()
                now = time.monotonic()
                if self._file is not None and now - last_flush >= self.flush_s:
                    self._file.writer.flush()
                    self._file.stream.flush()
                    last_flush = now
                    self._maybe_rotate()
            except Exception:
                self.stats.errors += 1
                if self.stats.errors <= 3:
                    log.exception("recording: a write failed")
                self._abandon()
            if stopping:
                break
        self._close_file()

    def _drain(self) -> None:
        """Write what is queued now. Between messages the thread yields the GIL (``sleep(0)``),
        so a long backlog is written beside the event loop, not in one stretch that holds it."""
        q = self._queue
        while q:
            self._write(*q.popleft())
            time.sleep(0)

    def _write(self, key: int, unix_ns: int, data: bytes) -> None:
        f = self._file or self._open()
        cid = f.channels.get(key)
        if cid is None:
            cid = f.channels[key] = self._register(f.writer, self._specs[key])
        f.writer.add_message(cid, log_time=unix_ns, data=data, publish_time=unix_ns)
        self.stats.recorded += 1

    @staticmethod
    def _register(w: Writer, spec: ChannelSpec) -> int:
        schema_id = 0
        if spec.schema_encoding:
            schema_id = w.register_schema(spec.schema_name, spec.schema_encoding, spec.schema)
        return w.register_channel(spec.topic, spec.encoding, schema_id, dict(spec.metadata))

    def _open(self) -> _File:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        self._counter += 1
        path = self.directory / f"ramsd-{stamp}-{self._counter}.mcap"
        stream = open(path, "wb")  # noqa: SIM115 - owned by the writer thread until rotation
        writer = Writer(stream, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        writer.start(profile="", library="ramsd")
        self._file = _File(path, writer, stream, time.monotonic())
        self.stats.files += 1
        self.stats.current = str(path)
        self._prune()
        return self._file

    def _maybe_rotate(self) -> None:
        f = self._file
        if f is None:
            return
        size = f.stream.tell()
        if size >= self.max_file_bytes or time.monotonic() - f.opened >= self.max_file_age_s:
            self._close_file()

    def _close_file(self) -> None:
        f, self._file = self._file, None
        if f is None:
            return
        try:
            f.writer.finish()
            self.stats.bytes_written += f.stream.tell()
        finally:
            f.stream.close()
            self.stats.current = ""

    def _abandon(self) -> None:
        """After a failed write: drop the file handle (what is on disk stays readable)."""
        f, self._file = self._file, None
        if f is not None:
            with contextlib.suppress(Exception):
                f.stream.close()

    def _prune(self) -> None:
        """Delete the oldest closed files while all files together exceed ``keep_bytes``."""
        files = self.files()
        sizes = {p: p.stat().st_size for p in files}
        total = sum(sizes.values())
        for p in files:
            if total <= self.keep_bytes or (self._file is not None and p == self._file.path):
                break
            with contextlib.suppress(OSError):
                p.unlink()
                total -= sizes[p]


def json_schema_spec(topic: str, name: str, schema: dict[str, Any]) -> ChannelSpec:
    return ChannelSpec(
        topic=topic,
        encoding="json",
        schema_name=name,
        schema_encoding="jsonschema",
        schema=json.dumps(schema).encode(),
    )


def bytes_spec(topic: str, **metadata: str) -> ChannelSpec:
    return ChannelSpec(topic=topic, encoding=OCTETS, metadata=tuple(sorted(metadata.items())))


class Tap:
    """Records raw bytes on one channel: ``tap(data)``, or ``tap(data, unix_ns)`` with the time
    the bytes were seen when that was elsewhere (the FRI process)."""

    def __init__(self, recorder: Recorder, key: int) -> None:
        self._recorder, self._key = recorder, key

    def __call__(self, data: bytes, unix_ns: int | None = None) -> None:
        self._recorder.record(self._key, bytes(data), unix_ns)


def tap(recorder: Recorder | None, topic: str, **metadata: str) -> Tap | None:
    """A :class:`Tap` on ``topic`` (None when nothing is recorded)."""
    if recorder is None:
        return None
    return Tap(recorder, recorder.channel(bytes_spec(topic, **metadata)))


@dataclass(frozen=True)
class Recorded:
    topic: str
    encoding: str
    metadata: dict[str, str]
    unix_ns: int
    data: bytes


def read_recording(path: str | os.PathLike[str]) -> Iterator[Recorded]:
    """Every message of one recording file in file order, also of a file cut short by a kill
    (its last, unflushed chunk is missing and its summary absent: reading stops there)."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            for _, channel, message in reader.iter_messages(log_time_order=False):
                yield Recorded(
                    channel.topic,
                    channel.message_encoding,
                    dict(channel.metadata),
                    message.log_time,
                    message.data,
                )
        except McapError:  # EndOfFile and friends: a file that was being written when cut
            return
