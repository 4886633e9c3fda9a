"""A headset on a slow link, in a process of its own, for the bulk-lane test.

``python -m tests.mesh_transfer_probe PORT MESH RATE_BYTES_S`` connects (JSON), subscribes to
``tracking``, and reads its socket no faster than ``RATE_BYTES_S`` through small buffers (its
kernel receive buffer and its stream buffer), as a headset behind a WLAN link would drain it. It
records each tracking sample's arrival on ``time.monotonic`` (the daemon's own time base on this
machine) for ``BASELINE_S``, then asks for ``MESH`` and keeps recording until the transfer is
reassembled and checked, and prints one JSON object: arrivals ``[time, stamp, seq]``, the
transfer's window and size. Its own process, so its decoding never runs on the daemon's loop.
"""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import sys
import time
from typing import Any

from clients.unity_stub.mesh import unpack
from protocol.framing import FrameDecoder

BASELINE_S = 1.0
READ_BYTES = 8192
RCVBUF = 16384


async def main(port: int, mesh: str, rate: float) -> dict[str, Any]:
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.connect(("127.0.0.1", port))
    sock.setblocking(False)
    reader, writer = await asyncio.open_connection(sock=sock, limit=READ_BYTES)
    decoder = FrameDecoder(64 << 20)

    def send(obj: dict[str, Any]) -> None:
        p = json.dumps(obj).encode()
        writer.write(struct.pack(">I", len(p)) + p)

    send({"type": "hello", "version": "1.7", "encodings": ["json"], "client": "slow-headset"})
    send({"type": "subscribe", "id": 1, "topic": "tracking"})
    arrivals: list[tuple[float, float, int]] = []
    info: dict[str, Any] | None = None
    parts: dict[int, bytes] = {}
    window = [0.0, 0.0]
    t0 = time.monotonic()
    due = t0
    asked = False
    while info is None or len(parts) < info["chunks"]:
        if not asked and time.monotonic() - t0 > BASELINE_S:
            asked = True
            window[0] = time.monotonic()
            send({"type": "get_mesh", "id": 2, "mesh": mesh})
        data = await reader.read(READ_BYTES)
        if not data:
            raise ConnectionError("the daemon closed the connection")
        for payload in decoder.feed(data):
            if not payload:
                continue
            msg = json.loads(payload)
            kind = msg.get("type")
            if kind == "tracking":
                arrivals.append((time.monotonic(), msg["stamp"], msg["seq"]))
            elif kind == "mesh_info":
                info = msg
            elif kind == "mesh_chunk":
                import base64

                parts[msg["offset"]] = base64.urlsafe_b64decode(msg["data"])
            elif kind == "time_probe":
                send({"type": "time_reply", "probe": msg["probe"], "client_time": time.time()})
        due = max(due, time.monotonic() - 0.002) + len(data) / rate  # the link's pace, no credit
        await asyncio.sleep(max(0.0, due - time.monotonic()))
    window[1] = time.monotonic()
    assert info is not None
    got = unpack(info, b"".join(parts[k] for k in sorted(parts)))
    writer.close()
    return {
        "window": window,
        "bytes": info["total_bytes"],
        "chunks": info["chunks"],
        "vertices": len(got.vertices),
        "arrivals": arrivals,
    }


if __name__ == "__main__":
    out = asyncio.run(main(int(sys.argv[1]), sys.argv[2], float(sys.argv[3])))
    print(json.dumps(out))
