"""OpenIGTLink, sans I/O: framing and validation around ``pyigtl``'s message classes.

OpenIGTLink (what 3D Slicer's OpenIGTLinkIF module and PLUS speak, TCP port 18944) frames every
message as a 58-byte big-endian header (version u16, type char[12], device name char[20],
timestamp as u32 seconds + u32 fraction, body size u64, CRC-64 ECMA-182 of the body u64) followed
by the body. ``pyigtl`` packs and unpacks the bodies; this module adds what a server facing
untrusted peers needs and ``pyigtl`` leaves out: a bound on the body size, the CRC check, size
checks before unpacking, a ``STATUS`` message, and the unit and frame conventions.

Units: OpenIGTLink carries millimetres (Slicer's RAS world is in mm); ramsd is in metres inside.
``to_igtl_matrix`` and ``from_igtl_matrix`` convert at this boundary, once.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyigtl
from numpy.typing import NDArray
from pyigtl.messages import CRC64, MessageBase

HEADER = struct.Struct("> H 12s 20s I I Q Q")
assert HEADER.size == MessageBase.IGTL_HEADER_SIZE == 58
MAX_BODY = 64 * 1024 * 1024  # a mesh is the largest thing anyone sends us; more is an attack
MM_PER_M = 1000.0
DEVICE_NAME_BYTES = 20

# The STATUS codes of the OpenIGTLink standard (a subset we use)
STATUS_OK = 1
STATUS_UNKNOWN_ERROR = 2
STATUS_NOT_READY = 13
STATUS_DISABLED = 15


class IgtlError(ValueError):
    """A peer sent something this side refuses; ``fatal`` ones end the connection."""

    def __init__(self, message: str, *, fatal: bool = False) -> None:
        super().__init__(message)
        self.fatal = fatal


class StatusMessage(MessageBase):
    """OpenIGTLink ``STATUS``: code u16, subcode i64, error name char[20], status string + NUL."""

    _BODY = struct.Struct("> H q 20s")

    def __init__(
        self,
        code: int = STATUS_OK,
        subcode: int = 0,
        error_name: str = "",
        status: str = "",
        timestamp: float | None = None,
        device_name: str | None = None,
    ) -> None:
        super().__init__(timestamp=timestamp, device_name=device_name)
        self._message_type = "STATUS"
        self.code, self.subcode, self.error_name, self.status = code, subcode, error_name, status
        self._valid_message = True

    def _pack_content(self) -> bytes:
        name = self.error_name.encode("ascii", "replace")[:20]
        return self._BODY.pack(self.code, self.subcode, name) + self.status.encode() + b"\0"

    def _unpack_content(self, content: bytes) -> None:
        if len(content) < self._BODY.size + 1:
            raise IgtlError(f"STATUS body of {len(content)} bytes is too short")
        self.code, self.subcode, name = self._BODY.unpack_from(content)
        self.error_name = name.rstrip(b"\0").decode("ascii", "replace")
        self.status = content[self._BODY.size :].split(b"\0", 1)[0].decode("utf-8", "replace")


# what we accept from a peer, and the body sizes each must have (None: any)
_ACCEPTED: dict[str, tuple[type[MessageBase], int | None, int]] = {
    # type: (class, exact size or None, size of one item for a multiple)
    "TRANSFORM": (pyigtl.TransformMessage, 48, 0),
    "POINT": (pyigtl.PointMessage, None, 136),
    "STRING": (pyigtl.StringMessage, None, 1),
    "STATUS": (StatusMessage, None, 1),
}


@dataclass
class Received:
    message: MessageBase | None  # None: a type we do not accept (``body`` has its raw bytes)
    message_type: str
    device_name: str
    body: bytes = b""


class IgtlDecoder:
    """Bytes in, validated messages out. A bad header or CRC is fatal (the stream is lost)."""

    def __init__(self, max_body: int = MAX_BODY) -> None:
        self.max_body = max_body
        self._buf = bytearray()

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[Received]:
        self._buf += data
        out: list[Received] = []
        while len(self._buf) >= HEADER.size:
            version, mtype, name, _, _, size, crc = HEADER.unpack_from(self._buf)
            if version not in (1, 2):
                raise IgtlError(f"OpenIGTLink header version {version} (1 or 2)", fatal=True)
            if size > self.max_body:
                raise IgtlError(
                    f"message body of {size} bytes exceeds the {self.max_body}-byte limit",
                    fatal=True,
                )
            if len(self._buf) < HEADER.size + size:
                break
            body = bytes(self._buf[HEADER.size : HEADER.size + size])
            header = bytes(self._buf[: HEADER.size])
            del self._buf[: HEADER.size + size]
            if CRC64(body) != crc:
                raise IgtlError("CRC-64 of a message body does not match its header", fatal=True)
            out.append(_unpack(header, body, _text(mtype), _text(name)))
        return out


def _text(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("ascii", "replace").strip()


def _unpack(header: bytes, body: bytes, mtype: str, name: str) -> Received:
    spec = _ACCEPTED.get(mtype)
    if spec is None:
        return Received(None, mtype, name, body)
    cls, exact, item = spec
    fields = MessageBase.parse_header(header)
    content = len(body) - (12 if fields["header_version"] > 1 else 0)
    if exact is not None and content != exact:
        raise IgtlError(f"{mtype} {name!r}: body of {content} bytes, expected {exact}")
    if exact is None and item > 1 and content % item:
        raise IgtlError(f"{mtype} {name!r}: body of {content} bytes is not a multiple of {item}")
    msg = cls()
    try:
        msg.unpack(fields, body)
    except (struct.error, ValueError, IndexError, UnicodeDecodeError) as e:
        raise IgtlError(f"{mtype} {name!r}: {e}") from None
    return Received(msg, mtype, name)


# -- conversions at the boundary ------------------------------------------------------------
def to_igtl_matrix(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """A 4x4 transform in metres -> the same in millimetres (what OpenIGTLink carries)."""
    out = np.array(T, dtype=np.float64)
    out[:3, 3] *= MM_PER_M
    return out


def from_igtl_matrix(M: NDArray[np.floating]) -> NDArray[np.float64]:
    """A received OpenIGTLink matrix (mm) -> a rigid 4x4 in metres, or IgtlError.

    The rotation must be orthonormal within 1e-4 (float32 on the wire) and the last row
    ``[0, 0, 0, 1]``; values must be finite."""
    m = np.asarray(M, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise IgtlError("transform must be a finite 4x4 matrix")
    R = m[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > 1e-4 or np.linalg.det(R) < 0:
        raise IgtlError(f"transform rotation is not orthonormal and right-handed (error {err:.2g})")
    out = np.eye(4)
    u, _, vt = np.linalg.svd(R)
    out[:3, :3] = u @ vt  # the nearest rotation
    out[:3, 3] = m[:3, 3] / MM_PER_M
    return out


def point_in_metres(position: Sequence[float]) -> NDArray[np.float64]:
    p = np.asarray(position, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or not all(math.isfinite(x) for x in p):
        raise IgtlError("point must be 3 finite coordinates")
    return p / MM_PER_M


def device_name(name: str) -> str:
    """OpenIGTLink device names are at most 20 ASCII bytes."""
    raw = name.encode("ascii")
    if not raw or len(raw) > DEVICE_NAME_BYTES:
        raise ValueError(f"device name {name!r} must be 1..{DEVICE_NAME_BYTES} ASCII characters")
    return name


def transform_message(name: str, T: NDArray[np.float64], unix_time: float) -> bytes:
    return bytes(
        pyigtl.TransformMessage(to_igtl_matrix(T), timestamp=unix_time, device_name=name).pack()
    )


def status_message(name: str, code: int, error_name: str, status: str, unix_time: float) -> bytes:
    msg = StatusMessage(code, 0, error_name, status, timestamp=unix_time, device_name=name)
    return bytes(msg.pack())


def polydata_message(
    name: str, vertices_m: NDArray[np.floating], faces: NDArray[np.integer], unix_time: float
) -> bytes:
    """A triangle mesh (metres) as ``POLYDATA`` in millimetres. A plain function of plain data:
    pyigtl counts the cells in a Python loop, so a large mesh takes a fraction of a second and
    the service packs it in the worker pool."""
    v = np.asarray(vertices_m, dtype=np.float64) * MM_PER_M
    f = np.asarray(faces, dtype=np.int64)
    cells = np.empty((f.shape[0], 4), dtype=np.uint32)
    cells[:, 0] = 3
    cells[:, 1:] = f
    msg = pyigtl.PolyDataMessage(
        points=v.astype(np.float32),
        polygons=cells.reshape(-1),
        timestamp=unix_time,
        device_name=name,
    )
    return bytes(msg.pack())
