"""Replaying the operator: the recorded ``in`` messages of one session, sent to a new daemon.

The session replayed is the one that held the control lease (its ``welcome`` or a ``lease``
reply says so), else the operator with the most messages; ``--session`` picks another. The
replay connects as that client (its name, role, protocol version and encoding from the
channel's metadata; the token from the command line: the ``hello`` is never recorded), sends
what the client sent at the recorded times (``hmd_pose`` stream, subscriptions, requests: the
recorded bytes themselves, so their ``id``s are the recorded ones), and sends keepalives.

Two things are not replayed but answered: a recorded ``time_reply`` answered the old daemon's
probe, so the new daemon's ``time_probe`` is answered live, with the recorded client's clock
(the replay clock plus the client's clock offset, estimated from the recorded replies). Its
replies, topics and errors are read (never left to back up) and errors are reported.
"""

from __future__ import annotations

import contextlib
import json
import socket
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack

from devices.replay.recording import Message, Recording, ReplayError
from devices.replay.timeline import Timeline
from protocol.framing import HEADER, FrameDecoder

NOT_REPLAYED = frozenset({"time_reply"})
KEEPALIVE_S = 0.5


def decode(data: bytes, encoding: str) -> dict[str, Any]:
    try:
        obj = msgpack.unpackb(data) if encoding == "msgpack" else json.loads(data)
    except Exception:
        return {}
    return obj if isinstance(obj, dict) else {}


def encode(obj: dict[str, Any], encoding: str) -> bytes:
    if encoding == "msgpack":
        return bytes(msgpack.packb(obj))
    return json.dumps(obj).encode()


@dataclass(frozen=True)
class RecordedSession:
    session_id: str
    client: str
    role: str
    version: str
    encoding: str
    inbound: list[Message]
    held_lease: bool
    clock_offset_s: float  # the client's clock minus the daemon's Unix time, as recorded


def sessions(rec: Recording) -> list[RecordedSession]:
    out = []
    for sid in rec.sessions():
        inbound = rec.topic(f"/session/{sid}/in")
        meta = rec.metadata.get(f"/session/{sid}/in", {})
        enc = meta.get("encoding", rec.encodings.get(f"/session/{sid}/in", "json"))
        held = False
        for m in rec.topic(f"/session/{sid}/out"):
            msg = decode(m.data, enc)
            if (msg.get("type") == "welcome" and msg.get("lease")) or (
                msg.get("type") == "lease" and msg.get("held") and msg.get("reply_to") is not None
            ):
                held = True
                break
        offsets = []
        for m in inbound:
            msg = decode(m.data, enc)
            t = msg.get("client_time")
            if msg.get("type") == "time_reply" and isinstance(t, int | float):
                offsets.append(float(t) - m.unix_ns / 1e9)
        out.append(
            RecordedSession(
                sid,
                meta.get("client", "replay"),
                meta.get("role", "operator"),
                meta.get("version", ""),
                enc,
                inbound,
                held,
                statistics.median(offsets) if offsets else 0.0,
            )
        )
    return out


def choose_session(rec: Recording, session_id: str | None = None) -> RecordedSession | None:
    """The session to replay (see the module docstring); None when the recording has none."""
    all_ = sessions(rec)
    if session_id is not None:
        for s in all_:
            if s.session_id == session_id:
                return s
        known = ", ".join(s.session_id for s in all_) or "none"
        raise ReplayError(f"the recording has no session {session_id!r} (it has: {known})")
    if not all_:
        return None
    for pool in (
        [s for s in all_ if s.held_lease],
        [s for s in all_ if s.role == "operator"],
        all_,
    ):
        if pool:
            return max(pool, key=lambda s: len(s.inbound))
    return None


@dataclass
class SessionStats:
    sent: int = 0
    not_replayed: int = 0
    probes_answered: int = 0
    received: int = 0
    errors: list[dict[str, Any]] = field(default_factory=list)


class SessionPlayer:
    """Plays one recorded session into ``address`` as a client (one thread, blocking I/O)."""

    def __init__(
        self,
        session: RecordedSession,
        address: tuple[str, int],
        timeline: Timeline,
        token: str | None = None,
        report: Callable[[str], None] = lambda _s: None,
        connect_timeout_s: float = 20.0,
    ) -> None:
        self.session = session
        self.address = address
        self.timeline = timeline
        self.token = token
        self.report = report
        self.connect_timeout_s = connect_timeout_s
        self.stats = SessionStats()
        self.welcome: dict[str, Any] = {}
        self.done = threading.Event()
        self._sock: socket.socket | None = None
        self._wlock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="replay-session", daemon=True)
        self._reader: threading.Thread | None = None

    def __repr__(self) -> str:
        s = self.session
        return f"<SessionPlayer {s.client!r} {s.session_id} sent={self.stats.sent}>"

    def start(self) -> SessionPlayer:
        self._thread.start()
        return self

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def close(self) -> None:
        self.timeline.stopped.set()
        self._thread.join(5.0)
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()
        if self._reader is not None:
            self._reader.join(5.0)

    # -- the client's clock ------------------------------------------------------------------
    def client_time(self) -> float:
        return self.timeline.recorded_ns() / 1e9 + self.session.clock_offset_s

    # -- I/O ---------------------------------------------------------------------------------
    def _send(self, payload: bytes) -> None:
        sock = self._sock
        if sock is None:
            raise ConnectionError("not connected")
        with self._wlock:
            sock.sendall(HEADER.pack(len(payload)) + payload)

    def _connect(self) -> bool:
        s = self.session
        end = time.monotonic() + self.connect_timeout_s
        last = ""
        while not self.timeline.stopped.is_set():
            try:
                sock = socket.create_connection(self.address, timeout=5.0)
                break
            except OSError as e:
                last = str(e)
                if time.monotonic() > end:
                    self.report(f"session: cannot connect to {self.address}: {last}")
                    return False
                time.sleep(0.1)
        else:
            return False
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        hello: dict[str, Any] = {
            "type": "hello",
            "version": s.version or "1.0",
            "encodings": [s.encoding] if s.encoding == "json" else [s.encoding, "json"],
            "client": s.client,
            "role": s.role,
        }
        if self.token is not None:
            hello["token"] = self.token
        payload = json.dumps(hello).encode()
        sock.sendall(HEADER.pack(len(payload)) + payload)
        decoder = FrameDecoder()
        frames: list[bytes] = []
        while not frames:
            data = sock.recv(65536)
            if not data:
                self.report("session: the daemon closed the connection during the handshake")
                sock.close()
                return False
            frames = decoder.feed(data)
        first = decode(frames.pop(0), "json")
        if first.get("type") != "welcome":
            self.report(f"session: the daemon refused the hello: {first}")
            sock.close()
            return False
        self.welcome = first
        if first.get("encoding") != s.encoding:
            self.report(
                f"session: the daemon chose {first.get('encoding')}, the recording is "
                f"{s.encoding}: the recorded payloads cannot be sent as they are"
            )
            sock.close()
            return False
        sock.settimeout(None)
        self._sock = sock
        self._reader = threading.Thread(
            target=self._read, args=(sock, decoder, frames), name="replay-session-rx", daemon=True
        )
        self._reader.start()
        return True

    def _read(self, sock: socket.socket, decoder: FrameDecoder, frames: list[bytes]) -> None:
        enc = self.session.encoding
        try:
            while True:
                for f in frames:
                    if f:
                        self._handle(decode(f, enc))
                data = sock.recv(65536)
                if not data:
                    return
                frames = decoder.feed(data)
        except (OSError, ValueError):
            return

    def _handle(self, msg: dict[str, Any]) -> None:
        self.stats.received += 1
        kind = msg.get("type")
        if kind == "time_probe":
            reply = {"type": "time_reply", "probe": msg.get("probe", 0)}
            reply["client_time"] = self.client_time()
            with contextlib.suppress(OSError, ConnectionError):
                self._send(encode(reply, self.session.encoding))
                self.stats.probes_answered += 1
        elif kind == "error":
            self.stats.errors.append(msg)
            self.report(
                f"session: the daemon answered request {msg.get('reply_to')} with "
                f"{msg.get('code')}: {msg.get('message')}"
            )

    def _run(self) -> None:
        tl = self.timeline
        try:
            if not tl.wait_started() or not self._connect():
                return
            last_keepalive = time.monotonic()
            for m in self.session.inbound:
                while not tl.stopped.is_set():
                    left = tl.due(m.unix_ns) - tl.clock()
                    if left <= 0:
                        break
                    tl.stopped.wait(min(left, KEEPALIVE_S))
                    if time.monotonic() - last_keepalive >= KEEPALIVE_S:
                        self._send(b"")
                        last_keepalive = time.monotonic()
                if tl.stopped.is_set():
                    return
                if decode(m.data, self.session.encoding).get("type") in NOT_REPLAYED:
                    self.stats.not_replayed += 1
                    continue
                self._send(m.data)
                self.stats.sent += 1
        except (OSError, ConnectionError) as e:
            self.report(f"session: the connection failed: {e}")
        finally:
            self.done.set()
