"""Shared fixtures: an in-process daemon on an ephemeral port, and a raw TCP peer."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Any

import msgpack
import pytest

from server.app import Daemon
from server.config import load_config

MakeDaemon = Callable[..., Awaitable[Daemon]]

DEVICES_OFF = {"devices.ndi.mode": "off", "devices.iiwa.mode": "off", "devices.clicker.mode": "off"}


@pytest.fixture
async def make_daemon(tmp_path: Path) -> AsyncIterator[MakeDaemon]:
    """``await make_daemon(**{"server.token": "..."})``; devices are off unless overridden."""
    daemons: list[Daemon] = []

    async def _make(**overrides: Any) -> Daemon:
        cfg = {"server.port": 0, "data_dir": str(tmp_path / "data"), **DEVICES_OFF, **overrides}
        d = Daemon(load_config(None, cfg))
        await d.start()
        daemons.append(d)
        return d

    yield _make
    for d in daemons:
        await d.stop()


class RawPeer:
    """A hand-driven TCP peer: write any bytes, read frames."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer
        self.encoding = "json"

    @classmethod
    async def open(cls, port: int, rcvbuf: int | None = None) -> RawPeer:
        """Connect; ``rcvbuf`` shrinks the kernel receive buffer (a slow reader's window)."""
        sock = socket.socket()
        if rcvbuf is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        sock.connect(("127.0.0.1", port))
        sock.setblocking(False)
        r, w = await asyncio.open_connection(sock=sock)
        return cls(r, w)

    async def write(self, data: bytes) -> None:
        self.writer.write(data)
        await self.writer.drain()

    async def send(self, obj: dict[str, Any], encoding: str | None = None) -> None:
        enc = encoding or self.encoding
        payload = msgpack.packb(obj) if enc == "msgpack" else json.dumps(obj).encode()
        await self.write(struct.pack(">I", len(payload)) + payload)

    async def send_payload(self, payload: bytes) -> None:
        await self.write(struct.pack(">I", len(payload)) + payload)

    async def recv(self, timeout: float = 5.0, encoding: str | None = None) -> dict[str, Any]:
        enc = encoding or self.encoding
        head = await asyncio.wait_for(self.reader.readexactly(4), timeout)
        (n,) = struct.unpack(">I", head)
        payload = await asyncio.wait_for(self.reader.readexactly(n), timeout)
        obj = msgpack.unpackb(payload) if enc == "msgpack" else json.loads(payload)
        assert isinstance(obj, dict)
        return obj

    async def hello(self, **fields: Any) -> dict[str, Any]:
        msg = {"type": "hello", "version": "1.3", "encodings": ["json"], "client": "raw", **fields}
        await self.send(msg, "json")
        welcome = await self.recv(encoding="json")
        if welcome.get("type") == "welcome":
            self.encoding = welcome["encoding"]
        return welcome

    async def closed(self, timeout: float = 5.0) -> bool:
        """True once the server has closed the connection (reads EOF)."""
        try:
            while True:
                data = await asyncio.wait_for(self.reader.read(65536), timeout)
                if not data:
                    return True
        except ConnectionError:
            return True
        except TimeoutError:
            return False

    def close(self) -> None:
        self.writer.close()


@pytest.fixture
async def raw() -> AsyncIterator[Callable[[int], Awaitable[RawPeer]]]:
    peers: list[RawPeer] = []

    async def _open(port: int) -> RawPeer:
        p = await RawPeer.open(port)
        peers.append(p)
        return p

    yield _open
    for p in peers:
        p.close()
