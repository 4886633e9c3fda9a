"""``get_mesh`` on the client side: collect the ``mesh_chunk`` messages, check, unpack.

The daemon answers ``get_mesh`` with a ``mesh_info`` reply (layout, sizes, SHA-256), then sends
``info["chunks"]`` ``mesh_chunk`` messages with the same ``transfer`` number on its bulk lane
(after every pose sample that is waiting). Each chunk's ``data`` holds bytes ``offset ..
offset + len`` of one blob: vertices (float32 x, y, z), then per-vertex normals (float32), then
faces (uint32 a, b, c), little-endian, metres, counter-clockwise seen from outside, in
``info["frame"]`` (``MRI`` for anatomy, ``tool_tcp`` for the instrument). With msgpack ``data``
is binary; with JSON it is base64url text (``-`` and ``_``, padded).

    dl = MeshDownload(client)
    mesh = await dl.get("head")
    mesh.vertices, mesh.normals, mesh.faces   # lists of 3-tuples: (N, 3), (N, 3), (M, 3)

Standard library only (``array``), as the rest of the stub: a Unity client reads the same bytes
straight into its vertex and index buffers.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import sys
from array import array
from dataclasses import dataclass, field
from typing import Any

from clients.unity_stub.client import StubClient

Triple = tuple[float, float, float]
Face = tuple[int, int, int]


class MeshError(Exception):
    """A transfer that does not reassemble (size or checksum)."""


@dataclass
class ReceivedMesh:
    info: dict[str, Any]
    blob: bytes
    vertices: list[Triple]  # (N, 3) float32 values, metres
    normals: list[Triple]  # (N, 3) float32 values, unit
    faces: list[Face]  # (M, 3) uint32


def unpack(info: dict[str, Any], blob: bytes) -> ReceivedMesh:
    """Split and check a reassembled blob against its ``mesh_info``."""
    n, m = int(info["vertex_count"]), int(info["face_count"])
    if len(blob) != info["total_bytes"] or len(blob) != 24 * n + 12 * m:
        raise MeshError(f"blob of {len(blob)} bytes for {n} vertices and {m} faces")
    if hashlib.sha256(blob).hexdigest() != info["sha256"]:
        raise MeshError("SHA-256 of the reassembled blob differs from mesh_info's")
    v = _little("f", blob[: 12 * n])
    nrm = _little("f", blob[12 * n : 24 * n])
    f = _little("I", blob[24 * n :])
    return ReceivedMesh(info, blob, _triples(v), _triples(nrm), _triples(f))


def _little(code: str, data: bytes) -> array[Any]:
    """Little-endian float32 (``f``) or uint32 (``I``) values."""
    a = array(code)
    if a.itemsize != 4:
        raise MeshError(f"this platform's array({code!r}) is not 4 bytes")
    a.frombytes(data)
    if sys.byteorder == "big":
        a.byteswap()
    return a


def _triples(a: array[Any]) -> list[Any]:
    it = iter(a.tolist())
    return list(zip(it, it, it, strict=True))


@dataclass
class _Transfer:
    parts: dict[int, bytes] = field(default_factory=dict)
    count: int | None = None
    done: asyncio.Event = field(default_factory=asyncio.Event)


class MeshDownload:
    """Receives the chunks of every transfer on ``client``; ``get`` asks for one mesh."""

    def __init__(self, client: StubClient) -> None:
        self.client = client
        self._transfers: dict[int, _Transfer] = {}
        client.on("mesh_chunk", self._on_chunk)

    def _on_chunk(self, msg: dict[str, Any]) -> None:
        data = msg["data"]
        raw = base64.urlsafe_b64decode(data) if isinstance(data, str) else bytes(data)
        t = self._transfers.setdefault(int(msg["transfer"]), _Transfer())
        t.parts[int(msg["offset"])] = raw
        t.count = int(msg["count"])
        if len(t.parts) == t.count:
            t.done.set()

    async def get(self, mesh: str, timeout: float = 60.0) -> ReceivedMesh:
        info = await self.client.request({"type": "get_mesh", "mesh": mesh}, timeout)
        t = self._transfers.setdefault(int(info["transfer"]), _Transfer())
        if info["chunks"] == 0:
            t.done.set()
        await asyncio.wait_for(t.done.wait(), timeout)
        self._transfers.pop(int(info["transfer"]), None)
        blob = b"".join(t.parts[k] for k in sorted(t.parts))
        return unpack(info, blob)
