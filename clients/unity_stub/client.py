"""An asyncio client of ramsd protocol v1: what the Unity/HoloLens app does, in Python.

It imports only ``protocol``: if a Unity developer could not write it from the schema, the
protocol is wrong. Messages are exchanged as plain dicts (what a JSON library gives you).

    async with StubClient("127.0.0.1", 7300, name="hl2", role="operator") as c:
        pong = await c.request({"type": "ping"})
        async for sample in await c.subscribe("status"):
            print(sample["devices"])

Reconnects with exponential backoff when the connection drops, and re-subscribes.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import logging
import random
import socket
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import msgpack

from protocol.framing import HEADER, FrameDecoder
from protocol.version import VERSION

log = logging.getLogger("rams_stub")


class StubError(Exception):
    """The server answered with an ``error`` message."""

    def __init__(self, msg: dict[str, Any]) -> None:
        super().__init__(f"{msg.get('code')}: {msg.get('message')}")
        self.code: str = str(msg.get("code"))
        self.message: str = str(msg.get("message"))
        self.msg = msg


class Disconnected(ConnectionError):
    pass


class Subscription:
    """An async iterator of one topic's samples. Latest-only topics keep only the newest."""

    def __init__(
        self, client: StubClient, topic: str, params: dict[str, Any], latest: bool
    ) -> None:
        self.client = client
        self.topic = topic
        self.params = params
        self.latest = latest
        self._q: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=1 if latest else 10000)
        self.received = 0

    def _put(self, msg: dict[str, Any]) -> None:
        self.received += 1
        if self._q.full():
            with contextlib.suppress(asyncio.QueueEmpty):
                self._q.get_nowait()
        self._q.put_nowait(msg)

    def __aiter__(self) -> AsyncIterator[dict[str, Any]]:
        return self

    async def __anext__(self) -> dict[str, Any]:
        return await self._q.get()

    async def next(self, timeout: float = 5.0) -> dict[str, Any]:
        return await asyncio.wait_for(self._q.get(), timeout)

    async def close(self) -> None:
        await self.client.unsubscribe(self.topic)


LATEST_TOPICS = {
    "status",
    "frames",
    "hmd",
    "sim",
    "tracking",
    "robot_state",
    "target",
    "instrument_preview",
    "avatar",
}


def encode_payload(msg: dict[str, Any], encoding: str) -> bytes:
    if encoding == "msgpack":
        return msgpack.packb(msg, use_bin_type=True)
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


def decode_payload(payload: bytes, encoding: str) -> dict[str, Any]:
    obj = msgpack.unpackb(payload, raw=False) if encoding == "msgpack" else json.loads(payload)
    if not isinstance(obj, dict):
        raise ValueError("server sent a non-object message")
    return obj


class StubClient:
    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 7300,
        *,
        name: str = "rams-stub",
        role: str = "viewer",
        token: str | None = None,
        encoding: str = "json",
        version: str = VERSION,
        reconnect: bool = True,
        backoff_initial: float = 0.2,
        backoff_max: float = 5.0,
        max_frame: int = 64 * 1024 * 1024,
        keepalive_s: float | None = 5.0,
        clock: Callable[[], float] = time.time,
    ) -> None:
        """``keepalive_s``: send an empty frame this often (the daemon closes a client that sent
        nothing for ``server.idle_timeout_s``, 30 s by default); None = never."""
        self.host = host
        self.port = port
        self.name = name
        self.role = role
        self.token = token
        self.encodings = [encoding]
        self.version = version
        self.reconnect = reconnect
        self.backoff_initial = backoff_initial
        self.backoff_max = backoff_max
        self.max_frame = max_frame
        self.keepalive_s = keepalive_s
        self.clock = clock  # the clock of this client's stamps; answers the daemon's time probes
        self.welcome: dict[str, Any] | None = None
        self.encoding = encoding
        self.connections = 0
        self.bye: dict[str, Any] | None = None
        self.alerts: list[dict[str, Any]] = []
        self.errors: list[dict[str, Any]] = []  # errors with no reply_to
        self._ids = itertools.count(1)
        self._pending: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self._subs: dict[str, Subscription] = {}
        self._handlers: dict[str, Callable[[dict[str, Any]], None]] = {}
        self._writer: asyncio.StreamWriter | None = None
        self._reader_task: asyncio.Task[None] | None = None
        self._keepalive_task: asyncio.Task[None] | None = None
        self._connected = asyncio.Event()
        self._closed = False

    def __repr__(self) -> str:
        state = "connected" if self._connected.is_set() else "disconnected"
        return f"<StubClient {self.name!r} {self.role} {self.host}:{self.port} {state}>"

    # -- connection ------------------------------------------------------------------------------
    async def connect(self, timeout: float = 5.0) -> dict[str, Any]:
        """Connect and handshake once; raises StubError if the server refuses."""
        reader, writer = await asyncio.wait_for(
            asyncio.open_connection(self.host, self.port), timeout
        )
        sock = writer.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        hello: dict[str, Any] = {
            "type": "hello",
            "version": self.version,
            "encodings": self.encodings,
            "client": self.name,
            "role": self.role,
        }
        if self.token is not None:
            hello["token"] = self.token
        writer.write(HEADER.pack(len(p := encode_payload(hello, "json"))) + p)
        await writer.drain()
        decoder = FrameDecoder(self.max_frame)
        pending: list[bytes] = []
        try:
            while not pending:
                data = await asyncio.wait_for(reader.read(65536), timeout)
                if not data:
                    raise Disconnected("server closed the connection during the handshake")
                pending.extend(decoder.feed(data))
        except BaseException:
            writer.close()
            raise
        first = decode_payload(pending.pop(0), "json")
        if first.get("type") == "error":
            writer.close()
            raise StubError(first)
        if first.get("type") != "welcome":
            writer.close()
            raise Disconnected(f"expected welcome, got {first.get('type')!r}")
        self.welcome = first
        self.encoding = str(first["encoding"])
        self._writer = writer
        self.connections += 1
        self._connected.set()
        self._reader_task = asyncio.create_task(self._read_loop(reader, decoder, pending))
        if self.keepalive_s and self._keepalive_task is None:
            self._keepalive_task = asyncio.create_task(self._keepalive_loop(self.keepalive_s))
        for topic, sub in list(self._subs.items()):  # re-subscribe after a reconnect
            await self._send_subscribe(topic, sub.params)
        return first

    async def _read_loop(
        self, reader: asyncio.StreamReader, decoder: FrameDecoder, pending: list[bytes]
    ) -> None:
        try:
            while True:
                for payload in pending:
                    if payload:
                        self._handle(decode_payload(payload, self.encoding))
                pending = []
                data = await reader.read(65536)
                if not data:
                    break
                pending = decoder.feed(data)
        except (ConnectionError, ValueError) as e:
            log.warning("connection lost: %s", e)
        finally:
            self._connected.clear()
            for fut in self._pending.values():
                if not fut.done():
                    fut.set_exception(Disconnected("connection lost"))
            self._pending.clear()
            if self.reconnect and not self._closed:
                asyncio.get_running_loop().create_task(self._reconnect_loop())

    def _answer_probe(self, msg: dict[str, Any]) -> None:
        w = self._writer
        if w is None or w.is_closing():
            return
        reply = {"type": "time_reply", "probe": msg.get("probe", 0), "client_time": self.clock()}
        payload = encode_payload(reply, self.encoding)
        with contextlib.suppress(ConnectionError, RuntimeError):
            w.write(HEADER.pack(len(payload)) + payload)

    async def _keepalive_loop(self, period: float) -> None:
        """An empty frame every ``period`` seconds while connected."""
        while not self._closed:
            await asyncio.sleep(period)
            w = self._writer
            if w is not None and self._connected.is_set() and not w.is_closing():
                with contextlib.suppress(ConnectionError, RuntimeError):
                    w.write(HEADER.pack(0))

    async def _reconnect_loop(self) -> None:
        delay = self.backoff_initial
        while not self._closed:
            await asyncio.sleep(delay * (0.5 + random.random()))
            try:
                await self.connect()
                log.info("reconnected to %s:%s", self.host, self.port)
                return
            except (OSError, TimeoutError, StubError, Disconnected) as e:
                log.info("reconnect failed (%s); retrying", e)
                delay = min(self.backoff_max, delay * 2)

    def _handle(self, msg: dict[str, Any]) -> None:
        kind = msg.get("type")
        rid = msg.get("reply_to")
        if kind == "time_probe":  # answer at once with our clock (the one of our stamps)
            self._answer_probe(msg)
            return
        if rid is not None and rid in self._pending:
            fut = self._pending.pop(rid)
            if not fut.done():
                if kind == "error":
                    fut.set_exception(StubError(msg))
                else:
                    fut.set_result(msg)
            return
        if kind == "bye":
            self.bye = msg
            return
        if kind == "alert" or kind == "lease":
            self.alerts.append(msg)
            return
        if kind == "error":
            self.errors.append(msg)
            return
        handler = self._handlers.get(str(kind))
        if handler is not None:
            handler(msg)
            return
        sub = self._subs.get(str(kind))
        if sub is not None:
            sub._put(msg)

    def on(self, kind: str, handler: Callable[[dict[str, Any]], None] | None) -> None:
        """Pass every unsolicited message of ``kind`` (e.g. ``mesh_chunk``) to ``handler``."""
        if handler is None:
            self._handlers.pop(kind, None)
        else:
            self._handlers[kind] = handler

    async def wait_connected(self, timeout: float = 10.0) -> None:
        await asyncio.wait_for(self._connected.wait(), timeout)

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    @property
    def minor(self) -> int:
        """The protocol minor both sides speak (from ``welcome``; 0 before it)."""
        if self.welcome is None:
            return 0
        return int(str(self.welcome.get("version", "1.0")).partition(".")[2] or 0)

    async def close(self) -> None:
        self._closed = True
        if self._writer is not None:
            with contextlib.suppress(Exception):
                self._writer.close()
        for task in (self._reader_task, self._keepalive_task):
            if task is not None:
                task.cancel()
                with contextlib.suppress(BaseException):
                    await task

    async def __aenter__(self) -> StubClient:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # -- messages --------------------------------------------------------------------------------
    async def send(self, msg: dict[str, Any]) -> None:
        """Send one message (no reply expected), e.g. an ``hmd_pose``."""
        if self._writer is None or not self._connected.is_set():
            raise Disconnected("not connected")
        p = encode_payload(msg, self.encoding)
        self._writer.write(HEADER.pack(len(p)) + p)
        await self._writer.drain()

    async def request(self, msg: dict[str, Any], timeout: float = 5.0) -> dict[str, Any]:
        """Send a request (an ``id`` is added) and wait for its reply; StubError on ``error``."""
        rid = next(self._ids)
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._pending[rid] = fut
        try:
            await self.send({**msg, "id": rid})
            return await asyncio.wait_for(fut, timeout)
        finally:
            self._pending.pop(rid, None)

    async def _send_subscribe(self, topic: str, params: dict[str, Any]) -> dict[str, Any]:
        return await self.request({"type": "subscribe", "topic": topic, **params})

    async def subscribe(self, topic: str, **params: Any) -> Subscription:
        """Subscribe (``rate_hz=``, ``frames=[{"target": .., "source": ..}]``)."""
        sub = Subscription(self, topic, params, latest=topic in LATEST_TOPICS)
        self._subs[topic] = sub
        try:
            await self._send_subscribe(topic, params)
        except BaseException:
            self._subs.pop(topic, None)
            raise
        return sub

    def subscription(self, topic: str) -> Subscription | None:
        """The current subscription of ``topic``, if any."""
        return self._subs.get(topic)

    async def unsubscribe(self, topic: str) -> None:
        self._subs.pop(topic, None)
        if self.connected:
            await self.request({"type": "unsubscribe", "topic": topic})

    async def ping(self, timeout: float = 5.0) -> dict[str, Any]:
        return await self.request({"type": "ping"}, timeout)
