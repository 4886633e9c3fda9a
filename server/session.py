"""One client connection: handshake, request dispatch, subscriptions, and its writer.

The handshake (``hello`` -> ``welcome`` | ``error``) is always JSON; afterwards frames use the
negotiated encoding. Any bad input gets a typed ``error`` and changes nothing; only fatal errors
(handshake, framing) close the connection.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import inspect
import logging
import socket
import uuid
from collections.abc import Awaitable, Callable, Coroutine, Iterable
from typing import TYPE_CHECKING, Any, SupportsIndex

from pydantic import BaseModel

from protocol import codec
from protocol.errors import ErrorCode, ProtocolError
from protocol.framing import FrameDecoder
from protocol.messages import (
    Bye,
    Encoding,
    Error,
    Hello,
    Ping,
    Pong,
    Role,
    Subscribe,
    Subscribed,
    TimeProbe,
    TimeReply,
    Unsubscribe,
    Unsubscribed,
    Welcome,
    shaped_for,
)
from protocol.topics import TOPICS, FramesMessage
from protocol.version import VERSION, negotiate
from server.clock import ClockError, ClockSync
from server.hub import Outbox, Subscription
from server.log import kv
from server.recording import ChannelSpec, Recorder
from server.routing import Request, Route, Rule

if TYPE_CHECKING:
    from server.app import Daemon

log = logging.getLogger("ramsd.session")
READ_CHUNK = 65536
MAX_PENDING_REQUESTS = 32
CLOCK_MINOR = 4  # protocol 1.4: the server probes the client's clock
PROBE_BURST = 8  # probes at connect, PROBE_BURST_PERIOD_S apart, for a quick first estimate
PROBE_BURST_PERIOD_S = 0.05
PROBE_PERIOD_S = 2.0


class Inbox(asyncio.StreamReader):
    """A connection's ``StreamReader`` with a direct lane for the session.

    During the handshake bytes are buffered and read the ordinary way (``buffered_bytes`` counts
    what is buffered and not yet read). Once the session sets ``sink``, each chunk the transport
    delivers goes straight to it, from the protocol's ``data_received``: a request is decoded and
    served in the loop callback that read it, instead of waking the session's task through the
    buffer one loop iteration later, behind the other ready callbacks (on a 2-core VM, from the
    bytes' arrival to the start of decoding: median 60-75 us before, 45 us after).
    ``on_end(exc)`` is called when the connection ends: at the end of the stream (None) or on a
    transport error.
    """

    def __init__(self, limit: int) -> None:
        super().__init__(limit=limit)
        self.sink: Callable[[bytes], None] | None = None
        self.on_end: Callable[[Exception | None], None] | None = None
        self.buffered_bytes = 0

    def feed_data(self, data: Iterable[SupportsIndex]) -> None:
        chunk = data if isinstance(data, bytes) else bytes(data)  # a transport gives bytes
        if self.sink is not None:
            self.sink(chunk)
            return
        self.buffered_bytes += len(chunk)
        super().feed_data(chunk)

    def feed_eof(self) -> None:
        super().feed_eof()
        if self.on_end is not None:
            self.on_end(None)

    def set_exception(self, exc: Exception) -> None:
        super().set_exception(exc)
        if self.on_end is not None:
            self.on_end(exc)


async def start_server(
    client_connected: Callable[[Inbox, asyncio.StreamWriter], Awaitable[None]],
    host: str,
    port: int,
    limit: int,
) -> asyncio.Server:
    """``asyncio.start_server`` with an :class:`Inbox` as each connection's reader."""
    loop = asyncio.get_running_loop()

    def factory() -> asyncio.StreamReaderProtocol:
        return asyncio.StreamReaderProtocol(Inbox(limit), client_connected)  # type: ignore[arg-type]

    return await loop.create_server(factory, host, port, reuse_address=True)


def _discard(data: bytes) -> None:
    """The sink once a session stops reading (it is closing): what arrives is dropped."""


class ClientSession:
    def __init__(self, daemon: Daemon, reader: Inbox, writer: asyncio.StreamWriter) -> None:
        self.daemon = daemon
        self.reader = reader
        self.writer = writer
        self.session_id = uuid.uuid4().hex[:12]
        peer = writer.get_extra_info("peername")
        self.address = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)
        cfg = daemon.config.server
        self.decoder = FrameDecoder(cfg.max_frame_bytes)
        self.outbox = Outbox(
            cfg.reliable_queue_limit,
            daemon.clock,
            transport=writer.transport,
            high_water=cfg.write_buffer_bytes,
            unsent=_kernel_unsent(writer),
        )
        self.client = "?"
        self.role = Role.viewer
        self.encoding = Encoding.json
        self.minor = 0
        self.subs: dict[str, Subscription] = {}
        self.last_rx = daemon.clock()  # daemon clock of the last frame received (keepalives too)
        self._tasks: list[asyncio.Task[None]] = []
        self._requests: set[asyncio.Task[None]] = set()
        self._closing = False
        self._close_reason = ""
        self._payloads: list[bytes] = []
        self._lane_done: asyncio.Future[Awaitable[None] | None] | None = None
        self.clock_sync = ClockSync()
        self._probes: dict[int, float] = {}  # probe number -> daemon time it was sent
        self._probe_count = 0
        self.bad_time_replies = 0
        self._rec: tuple[Recorder, int, int] | None = None  # recorder, in and out channel keys
        self._builtins: dict[str, Callable[[Any], None]] = {
            "ping": self._on_ping,
            "subscribe": self._subscribe,
            "unsubscribe": self._unsubscribe,
            "bye": self._on_bye,
            "hello": self._on_hello,
            "time_reply": self._on_time_reply,
        }

    def __repr__(self) -> str:
        return (
            f"<ClientSession {self.session_id} {self.client!r} {self.role.value} {self.address} "
            f"subs={sorted(self.subs)}>"
        )

    @property
    def closing(self) -> bool:
        """The connection is being closed (or is gone): the client can no longer be heard."""
        return self._closing

    @property
    def has_lease(self) -> bool:
        return self.daemon.lease.holds(self)

    # -- life cycle ----------------------------------------------------------------------------
    async def run(self) -> None:
        sock = self.writer.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sock.setsockopt(
                    socket.SOL_SOCKET,
                    socket.SO_SNDBUF,
                    self.daemon.config.server.socket_send_buffer_bytes,
                )
        transport = self.writer.transport
        transport.set_write_buffer_limits(high=self.daemon.config.server.write_buffer_bytes)
        try:
            hello = await self._handshake()
            if hello is None:
                return
            # Registered first, then the lease, then the welcome: a lease is only ever held by a
            # session that ``status`` lists and ``Daemon.stop`` closes.
            self.daemon.register(self)
            if self.role == Role.operator and self.daemon.lease.holder is None:
                self.daemon.lease.take(self)
            await self._welcome()
            writer_task = asyncio.create_task(self._write_loop(), name=f"writer-{self.session_id}")
            self._tasks.append(writer_task)
            if self.minor >= CLOCK_MINOR:
                self._tasks.append(
                    asyncio.create_task(self._probe_loop(), name=f"clock-{self.session_id}")
                )
            await self._read_loop()
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            await self._teardown()

    async def _handshake(self) -> Hello | None:
        timeout = self.daemon.config.server.handshake_timeout_s
        try:
            payload = await asyncio.wait_for(self._next_payload(), timeout)
        except TimeoutError:
            await self._fail(
                ProtocolError(
                    ErrorCode.handshake_timeout, f"no hello within {timeout:g} s", fatal=True
                )
            )
            return None
        except ProtocolError as e:
            await self._fail(e)
            return None
        if payload is None:
            return None
        try:
            hello = codec.decode_hello(payload)
            _, self.minor = negotiate(hello.version)
        except ProtocolError as e:
            await self._fail(e)
            return None
        token = self.daemon.config.server.token
        if token is not None and not hmac.compare_digest(
            (hello.token or "").encode(), token.encode()
        ):
            log.warning("rejected client: bad token", **kv(client=hello.client, addr=self.address))
            await self._fail(
                ProtocolError(ErrorCode.unauthorized, "wrong or missing token", fatal=True)
            )
            return None
        if self.daemon.stopping:
            await self._fail(
                ProtocolError(ErrorCode.shutting_down, "the daemon is shutting down", fatal=True)
            )
            return None
        self.client = hello.client
        self.role = hello.role
        self.encoding = hello.encodings[0]  # the client's preference; both are supported
        return hello

    async def _welcome(self) -> None:
        welcome = Welcome(
            version=f"1.{self.minor}",
            encoding=self.encoding,
            session_id=self.session_id,
            server_version=self.daemon.server_version,
            role=self.role,
            lease=self.has_lease,
            capabilities=self.daemon.capabilities(),
            topics=[
                n
                for n, t in TOPICS.items()
                if t.since_minor <= self.minor and self.daemon.topic_available(n)
            ],
            **self.daemon.clock_anchor(),
        )
        self._start_recording()
        if self._rec is not None:  # recorded in the session's encoding, like the rest
            self._record_out(codec.encode_frame(welcome, self.encoding))
        self.writer.write(codec.encode_frame(welcome, Encoding.json))
        await self.writer.drain()
        log.info(
            "client connected",
            **kv(
                client=self.client,
                role=self.role.value,
                addr=self.address,
                session=self.session_id,
                version=f"1.{self.minor}",
                encoding=self.encoding.value,
                lease=self.has_lease,
            ),
        )

    async def _next_payload(self) -> bytes | None:
        """The next frame the ordinary way (the handshake), or None at the end of the stream."""
        while not self._payloads:
            if not await self._read_more():
                return None
        return self._payloads.pop(0)

    async def _read_more(self) -> bool:
        """Read one buffered chunk into ``_payloads``; False at the end of the stream."""
        data = await self.reader.read(READ_CHUNK)
        self.reader.buffered_bytes -= len(data)
        if not data:
            if self.decoder.buffered:
                raise self._cut_off()
            return False
        self._payloads.extend(self.decoder.feed(data))
        self.last_rx = self.daemon.clock()
        return True

    async def _read_loop(self) -> None:
        """Serve what came with the hello, then every chunk from the direct lane (``Inbox``)."""
        reader = self.reader
        try:
            while reader.buffered_bytes:  # bytes that arrived before the welcome went out
                await self._read_more()
        except ProtocolError as e:
            await self._fail(e)
            return
        done: asyncio.Future[Awaitable[None] | None] = asyncio.get_running_loop().create_future()
        self._lane_done = done
        reader.on_end = self._on_end
        reader.sink = self._on_bytes  # from here on, no await between a read and its dispatch
        payloads, self._payloads = self._payloads, []
        self._serve_all(payloads)
        ended = reader.at_eof() or reader.exception() is not None  # before the lane opened
        if ended and not done.done():
            self._on_end(reader.exception())
        then = await done
        if then is not None:
            await then

    def _on_bytes(self, data: bytes) -> None:
        """One chunk from the transport (inside its ``data_received``): frame, decode, serve."""
        self.last_rx = self.daemon.clock()
        try:
            payloads = self.decoder.feed(data)
        except ProtocolError as e:
            self._stop_reading(self._fail(e))
            return
        self._serve_all(payloads)

    def _serve_all(self, payloads: list[bytes]) -> None:
        """Serve frames in order until one is fatal or the session closes (a ``bye``)."""
        for payload in payloads:
            if self._closing:
                break
            try:
                fatal = self._serve(payload)
            except Exception:  # a bug here must not escape into the transport's callback
                self._internal_error(None, "reading a frame")
                fatal = None
            if fatal is not None:
                self._stop_reading(self.close(fatal.message))
                return
        if self._closing:
            self._stop_reading(None)

    def _on_end(self, exc: Exception | None) -> None:
        """The connection ended. A reset ends the session quietly, as a failed read did."""
        if exc is None and self.decoder.buffered and not self._closing:
            self._stop_reading(self._fail(self._cut_off()))
            return
        if exc is None:
            self._close_reason = self._close_reason or "client closed"
        self._stop_reading(None)

    def _cut_off(self) -> ProtocolError:
        return ProtocolError(
            ErrorCode.bad_frame,
            f"connection closed inside a frame ({self.decoder.buffered} bytes pending)",
            fatal=True,
        )

    def _stop_reading(self, then: Coroutine[Any, Any, None] | None) -> None:
        """Leave the direct lane; the read loop ends after ``then`` (a close) has run."""
        self.reader.sink = _discard
        self.reader.on_end = None
        done = self._lane_done
        if done is not None and not done.done():
            done.set_result(then)
        elif then is not None:
            then.close()  # the loop has already ended: never started, nothing to undo

    def _serve(self, payload: bytes) -> ProtocolError | None:
        """Decode and dispatch one frame; a typed error for bad input. Returns the error when
        it is fatal (the connection must close), else None."""
        if not payload:
            return None  # keepalive
        if self._rec is not None:
            self._rec[0].record(self._rec[1], payload)
        what = "decoding a request"
        try:
            msg = codec.decode_client(payload, self.encoding)
            what = f"serving {getattr(msg, 'type', '?')!r}"
            self._dispatch(msg)
        except ProtocolError as e:
            self.send(
                Error(code=e.code, message=e.message, reply_to=_request_id(payload, self.encoding))
            )
            if e.fatal:
                return e
        except Exception:
            self._internal_error(_request_id(payload, self.encoding), what)
        return None

    def _internal_error(self, rid: int | None, what: str) -> None:
        """A bug on our side: log it with a correlation id the client also gets."""
        ref = uuid.uuid4().hex[:8]
        log.exception(
            "internal error %s (ref %s)",
            what,
            ref,
            **kv(ref=ref, session=self.session_id, client=self.client),
        )
        self.send(
            Error(
                code=ErrorCode.internal,
                message=f"internal error (ref {ref}); the daemon log has the details",
                reply_to=rid,
                ref=ref,
            )
        )

    async def _write_loop(self) -> None:
        try:
            while True:
                batch = await self.outbox.get()
                if not batch:
                    return
                self.outbox.write(b"".join(batch))
                await self.writer.drain()
        except (ConnectionError, RuntimeError):
            self._closing = True

    def check_slow(self) -> None:
        """Called by the daemon's tick: close a client that is stuck, over its bound, or idle."""
        cfg = self.daemon.config.server
        now = self.daemon.clock()
        reason = ""
        if self.outbox.reliable_len > self.outbox.hard_limit:
            reason = f"slow_consumer: reliable queue over {self.outbox.hard_limit}"
        elif self.outbox.over_for() > cfg.slow_client_timeout_s:
            reason = (
                f"slow_consumer: reliable queue over {self.outbox.limit} "
                f"for {cfg.slow_client_timeout_s:g} s"
            )
        elif self.outbox.stuck_for() > cfg.slow_client_timeout_s:
            reason = f"slow_consumer: socket has not drained for {cfg.slow_client_timeout_s:g} s"
        elif cfg.idle_timeout_s and now - self.last_rx > cfg.idle_timeout_s:
            reason = f"idle: nothing received for {cfg.idle_timeout_s:g} s (send keepalives)"
        if reason:
            log.warning(
                "disconnecting client",
                **kv(
                    client=self.client,
                    session=self.session_id,
                    reason=reason,
                    queued=self.outbox.reliable_len,
                ),
            )
            self._abort(reason)

    def _abort(self, reason: str) -> None:
        """Close now without waiting for queued data (the client does not read)."""
        self._closing = True
        self._close_reason = reason
        self.outbox.close()
        self.writer.transport.abort()

    async def _fail(self, e: ProtocolError) -> None:
        extra: dict[str, object] = {}
        if e.code == ErrorCode.version_unsupported:
            extra["supported"] = [VERSION]
        err = Error(code=e.code, message=e.message, **extra)
        log.info("closing connection", **kv(addr=self.address, code=e.code.value, reason=e.message))
        with contextlib.suppress(ConnectionError, RuntimeError, TimeoutError):
            enc = self.encoding if self.daemon.is_registered(self) else Encoding.json
            self.writer.write(codec.encode_frame(err, enc))
            await asyncio.wait_for(self.writer.drain(), 1.0)
        self._closing = True
        self._close_reason = e.message

    async def close(self, reason: str) -> None:
        """Send ``bye`` after what is queued, then close."""
        if self._closing:
            return
        self._closing = True
        self._close_reason = reason
        with contextlib.suppress(ConnectionError, RuntimeError, TimeoutError):
            for data in self.outbox.pop_batch(budget=1 << 30):
                self.outbox.write(data)
            self.outbox.write(codec.encode_frame(Bye(reason=reason), self.encoding))
            await asyncio.wait_for(self.writer.drain(), 1.0)
        self.outbox.close()
        self.writer.transport.close()

    async def _teardown(self) -> None:
        self._closing = True
        self.outbox.close()
        for sub in self.subs.values():
            self.daemon.hub.remove(sub)
        self.subs.clear()
        tasks = [*self._tasks, *self._requests]
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        was = self.daemon.is_registered(self)
        self.daemon.unregister(self)
        with contextlib.suppress(Exception):
            self.writer.close()
        if was:
            log.info(
                "client disconnected",
                **kv(
                    client=self.client,
                    session=self.session_id,
                    reason=self._close_reason or "closed",
                ),
            )

    # -- sending -------------------------------------------------------------------------------
    def send(self, msg: BaseModel) -> None:
        """Queue a reliable message (reply, alert, error), in the shape of the session's minor."""
        data = codec.encode_frame(shaped_for(msg, self.minor), self.encoding)
        self._record_out(data)
        if not self.outbox.put_reliable(data):
            self._abort("slow_consumer: reliable queue overflow")

    def send_bulk(self, msg: BaseModel) -> None:
        """Queue a bulk frame (a mesh chunk): sent only when nothing else waits (``Outbox``)."""
        data = codec.encode_frame(msg, self.encoding)
        self._record_out(data)
        self.outbox.put_bulk(data)

    # -- recording -----------------------------------------------------------------------------
    def _start_recording(self) -> None:
        """Channels ``/session/ID/in`` and ``/out`` (the hello, with its token, is not recorded:
        its fields are the channels' metadata)."""
        rec = self.daemon.recorder
        if rec is None:
            return
        meta = {
            "session_id": self.session_id,
            "client": self.client,
            "role": self.role.value,
            "address": self.address,
            "version": f"1.{self.minor}",
            "encoding": self.encoding.value,
        }
        keys = [
            rec.channel(
                ChannelSpec(
                    f"/session/{self.session_id}/{way}",
                    self.encoding.value,
                    metadata=tuple(sorted(meta.items())),
                )
            )
            for way in ("in", "out")
        ]
        self._rec = (rec, keys[0], keys[1])

    def _record_out(self, framed: bytes) -> None:
        if self._rec is not None:
            rec, _, out = self._rec
            rec.record(out, framed[4:])

    # -- dispatch ------------------------------------------------------------------------------
    def _dispatch(self, msg: BaseModel) -> None:
        kind = str(getattr(msg, "type", ""))
        builtin = self._builtins.get(kind)
        if builtin is not None:
            builtin(msg)
            return
        route = self.daemon.router.route(kind)
        if route is None:
            raise ProtocolError(ErrorCode.unknown_type, f"no service serves {kind!r} here")
        if route.since_minor > self.minor:
            need, have = route.since_minor, self.minor
            raise ProtocolError(
                ErrorCode.unknown_type,
                f"{kind!r} needs protocol 1.{need}; this session speaks 1.{have}",
            )
        self._check_rule(route)
        req: Request[Any] = Request(msg, self, self.daemon.clock())
        result = route.handler(req)
        if inspect.isawaitable(result):
            if len(self._requests) >= MAX_PENDING_REQUESTS:
                close = getattr(result, "close", None)
                if close is not None:
                    close()
                raise ProtocolError(
                    ErrorCode.busy,
                    f"{MAX_PENDING_REQUESTS} requests of this client are still running",
                )
            task = asyncio.create_task(self._finish(req, result), name=f"{kind}-{self.session_id}")
            self._requests.add(task)
            task.add_done_callback(self._requests.discard)
        else:
            self._reply(req, result)

    def _check_rule(self, route: Route) -> None:
        if route.rule == Rule.any:
            return
        if self.role != Role.operator:
            raise ProtocolError(
                ErrorCode.forbidden,
                f"'{route.kind}' needs the operator role; this client is a viewer",
            )
        if route.rule == Rule.lease_holder and not self.has_lease:
            raise ProtocolError(
                ErrorCode.lease_held,
                f"'{route.kind}' needs the control lease, held by "
                f"{self.daemon.lease.describe_holder()}",
            )

    async def _finish(self, req: Request[Any], pending: Awaitable[BaseModel | None]) -> None:
        try:
            reply = await pending
        except asyncio.CancelledError:
            raise
        except ProtocolError as e:
            self.send(Error(code=e.code, message=e.message, reply_to=req.id))
        except Exception:
            self._internal_error(req.id, f"serving {getattr(req.msg, 'type', '?')!r}")
        else:
            self._reply(req, reply)

    def _reply(self, req: Request[Any], reply: BaseModel | None) -> None:
        if reply is None:
            return
        if "reply_to" in type(reply).model_fields and getattr(reply, "reply_to", None) is None:
            reply = reply.model_copy(update={"reply_to": req.id})
        self.send(reply)

    # -- the client's clock ----------------------------------------------------------------------
    async def _probe_loop(self) -> None:
        """Probe the client's clock: a burst at connect, then every ``PROBE_PERIOD_S``."""
        n = 0
        while not self._closing:
            self._probe_count += 1
            probe = self._probe_count
            now = self.daemon.clock()
            self._probes[probe] = now
            if len(self._probes) > 2 * PROBE_BURST:  # unanswered ones are forgotten
                self._probes.pop(min(self._probes))
            self.send(TimeProbe(probe=probe, server_time=now))
            n += 1
            await asyncio.sleep(PROBE_BURST_PERIOD_S if n < PROBE_BURST else PROBE_PERIOD_S)

    def _on_time_reply(self, msg: TimeReply) -> None:
        t1 = self.daemon.clock()
        t0 = self._probes.pop(msg.probe, None)
        if t0 is None:
            self.bad_time_replies += 1  # never sent, answered twice, or forgotten: ignored
            return
        try:
            self.clock_sync.add(t0, msg.client_time, t1)
        except ClockError:
            self.bad_time_replies += 1

    def clock_info(self) -> dict[str, Any]:
        """The clock estimate, for ``status`` (``ClientInfo``)."""
        cs = self.clock_sync
        if not cs.synchronised:
            return {"clock_synchronised": False}
        rtt = cs.rtt_min
        return {
            "clock_synchronised": True,
            "clock_offset_s": cs.offset_at(self.daemon.clock()),
            "clock_rtt_ms": None if rtt is None else rtt * 1e3,
            "clock_drift_ppm": cs.drift_ppm,
        }

    def daemon_time(self, client_stamp: float) -> float | None:
        """A stamp of this client's clock on the daemon's clock; None until synchronised."""
        if not self.clock_sync.synchronised:
            return None
        return self.clock_sync.to_server(client_stamp)

    # -- built-in requests (the connection itself) ---------------------------------------------
    def _on_ping(self, msg: Ping) -> None:
        self.send(Pong(reply_to=msg.id, server_time=self.daemon.clock()))

    def _on_bye(self, msg: Bye) -> None:
        self._closing = True
        self._close_reason = f"client said bye: {msg.reason}" if msg.reason else "client said bye"

    def _on_hello(self, msg: Hello) -> None:
        raise ProtocolError(ErrorCode.invalid_message, "hello was already received")

    def _unsubscribe(self, msg: Unsubscribe) -> None:
        sub = self.subs.pop(msg.topic, None)
        if sub is not None:
            self.daemon.hub.remove(sub)
        self.send(Unsubscribed(reply_to=msg.id, topic=msg.topic))

    def _subscribe(self, msg: Subscribe) -> None:
        topic = TOPICS[msg.topic]
        if topic.since_minor > self.minor:
            raise ProtocolError(
                ErrorCode.unknown_topic,
                f"topic {msg.topic!r} needs protocol 1.{topic.since_minor}; "
                f"this session speaks 1.{self.minor}",
            )
        if topic.simulated_only and not self.daemon.simulated:
            raise ProtocolError(
                ErrorCode.not_simulated, f"topic {msg.topic!r} exists only in simulated mode"
            )
        if msg.topic == "frames" and not msg.frames:
            raise ProtocolError(
                ErrorCode.invalid_message,
                "the frames topic needs 'frames': [{target, source}, ...]",
            )
        old = self.subs.pop(msg.topic, None)
        if old is not None:
            self.daemon.hub.remove(old)
        sub = Subscription(
            topic=msg.topic,
            outbox=self.outbox,
            encoding=self.encoding,
            min_interval=(1.0 / msg.rate_hz) if (msg.rate_hz and msg.topic != "frames") else 0.0,
            minor=self.minor,
        )
        self.subs[msg.topic] = sub
        self.send(Subscribed(reply_to=msg.id, topic=msg.topic))
        if msg.topic == "frames":
            assert msg.frames is not None
            pairs = [(f.target, f.source) for f in msg.frames]
            task = asyncio.create_task(self._stream_frames(sub, pairs, msg.rate_hz or 30.0))
            self._tasks.append(task)
            sub.key = f"frames:{id(task)}"
        else:
            self.daemon.hub.add(sub)

    async def _stream_frames(
        self, sub: Subscription, pairs: list[tuple[str, str]], rate: float
    ) -> None:
        period = 1.0 / rate
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while self.subs.get("frames") is sub and not self._closing:
            samples = [self.daemon.frame_sample(t, s) for t, s in pairs]
            msg = FramesMessage(seq=sub.sent + 1, stamp=self.daemon.clock(), transforms=samples)
            self.daemon.hub.send_to(sub, msg)
            next_t += period
            await asyncio.sleep(max(0.0, next_t - loop.time()))


def _kernel_unsent(writer: asyncio.StreamWriter) -> Callable[[], int] | None:
    """Bytes in the socket's kernel send queue (Linux ``SIOCOUTQ``), for the bulk lane."""
    import fcntl
    import struct
    import termios

    sock = writer.get_extra_info("socket")
    request = getattr(termios, "TIOCOUTQ", None)  # SIOCOUTQ on a socket
    if sock is None or request is None:
        return None
    fd = sock.fileno()
    buf = bytes(4)

    def unsent() -> int:
        try:
            return int(struct.unpack("i", fcntl.ioctl(fd, request, buf))[0])
        except OSError:
            return 0

    return unsent


def _request_id(payload: bytes, encoding: Encoding) -> int | None:
    """Best effort: the ``id`` of a request that failed validation, for ``reply_to``."""
    try:
        if encoding == Encoding.json:
            import json

            obj = json.loads(payload)
        else:
            import msgpack

            obj = msgpack.unpackb(payload, raw=False)
    except Exception:
        return None
    rid = obj.get("id") if isinstance(obj, dict) else None
    return rid if isinstance(rid, int) and not isinstance(rid, bool) and 0 <= rid <= 2**53 else None


__all__ = ["ClientSession"]
