"""Shared wire types: poses, hand joints, names.

Conventions (also in the JSON Schema): positions in metres; quaternions ``[x, y, z, w]``,
right-handed frames; ``stamp`` in seconds on the sender's clock. The daemon's clock is monotonic
(seconds since an arbitrary origin, never stepped); ``welcome`` and ``status`` carry
``server_time`` and ``unix_time`` read at one instant, so ``unix = stamp + unix_time -
server_time``. A client's own stamps (``hmd_pose.stamp``) are on the client's clock; the daemon
maps them onto its own with the offset it estimates from ``time_probe`` round trips. Unity's
left-handed, Y-up data is converted by the client before it is sent.
"""

from __future__ import annotations

import binascii
import math
import struct
import sys
from collections.abc import Mapping, Sequence
from enum import StrEnum
from typing import Annotated, Any, Literal, cast, get_args

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, Strict, model_validator

QUAT_NORMALISE_TOL = 1e-3
"""Inputs whose quaternion norm is within this of 1 are normalised; others are rejected."""


def _type_is_required(schema: dict[str, Any]) -> None:
    """In the JSON Schema, ``type`` is required on every message (``{}`` is not a message)."""
    if "type" in schema.get("properties", {}):
        required = schema.setdefault("required", [])
        if "type" not in required:
            required.insert(0, "type")


class WireModel(BaseModel):
    """Base of every wire model: unknown optional fields are ignored; no NaN or infinity."""

    model_config = ConfigDict(
        extra="ignore", allow_inf_nan=False, frozen=True, json_schema_extra=_type_is_required
    )


Float = Annotated[float, Strict()]
"""A JSON number: ``"1.5"``, ``true`` and ``null`` are refused (integers are numbers)."""
Int = Annotated[int, Strict()]
"""A JSON integer: ``"5"``, ``5.0`` and ``true`` are refused."""
Bool = Annotated[bool, Strict()]
"""``true`` or ``false`` only: ``1`` and ``"yes"`` are refused."""
RequestId = Annotated[Int, Field(ge=0, le=2**53)]
"""Chosen by the client per request and echoed as ``reply_to``."""

Name = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z][A-Za-z0-9_.\-]*$")]
FrameName = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z][A-Za-z0-9_]*$")]
Stamp = Annotated[Float, Field(ge=0.0, description="seconds on the sender's clock")]
Vec3 = tuple[Float, Float, Float]


def _unit_quaternion(q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    x, y, z, w = q
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if n == 1.0:
        return q
    if abs(n - 1.0) > QUAT_NORMALISE_TOL:
        raise ValueError(
            f"quaternion norm {n:.6g} is not 1 within {QUAT_NORMALISE_TOL} (order is [x, y, z, w])"
        )
    return (x / n, y / n, z / n, w / n)


Quaternion = Annotated[
    tuple[Float, Float, Float, Float],
    AfterValidator(_unit_quaternion),
    Field(description="unit quaternion [x, y, z, w]; normalised on receipt if within 1e-3"),
]


class Pose(WireModel):
    """A rigid pose of ``child`` (optional) expressed in ``frame``."""

    position: Vec3 = Field(description="metres")
    orientation: Quaternion
    frame: FrameName = Field(description="the frame the pose is expressed in")
    stamp: Stamp = 0.0


class Handedness(StrEnum):
    left = "left"
    right = "right"


HandJointName = Literal[
    "palm",
    "wrist",
    "thumb_metacarpal",
    "thumb_proximal",
    "thumb_distal",
    "thumb_tip",
    "index_metacarpal",
    "index_proximal",
    "index_intermediate",
    "index_distal",
    "index_tip",
    "middle_metacarpal",
    "middle_proximal",
    "middle_intermediate",
    "middle_distal",
    "middle_tip",
    "ring_metacarpal",
    "ring_proximal",
    "ring_intermediate",
    "ring_distal",
    "ring_tip",
    "little_metacarpal",
    "little_proximal",
    "little_intermediate",
    "little_distal",
    "little_tip",
]
"""The 26 OpenXR hand joints (XR_EXT_hand_tracking order: PALM = 0, WRIST = 1), lower-case."""

HAND_JOINTS: tuple[str, ...] = get_args(HandJointName)


class HandJoint(WireModel):
    position: Vec3 = Field(description="metres, in the message's frame")
    orientation: Quaternion
    radius: Float = Field(default=0.01, ge=0.0, le=0.2, description="joint to skin, metres")


# -- the packed hand (1.6) -------------------------------------------------------------------
PACKED_FIELDS = ("px", "py", "pz", "qx", "qy", "qz", "qw", "radius")
"""One packed joint: position (m), unit quaternion [x, y, z, w], radius (m), float32 each."""
_PACKED_ROW = struct.Struct("<8f")
PACKED_BYTES = len(HAND_JOINTS) * _PACKED_ROW.size  # 26 joints x 8 float32 = 832 bytes
PACKED_CHARS = 4 * ((PACKED_BYTES + 2) // 3)  # 1112 base64 characters
_PACKED_ALL = struct.Struct(f"<{len(HAND_JOINTS) * len(PACKED_FIELDS)}f")
_UNIT_EXACT = 1e-6  # float32 quaternions this close to unit are forwarded as they came
_RADIUS_MAX = struct.unpack("<f", struct.pack("<f", 0.2))[0]  # 0.2 m as float32 rounds it
_EXACT_LO, _EXACT_HI = 1.0 - _UNIT_EXACT, 1.0 + _UNIT_EXACT
_NATIVE_LE = sys.byteorder == "little"  # the packed form is little-endian

JointRow = tuple[Vec3, tuple[float, float, float, float], float]
"""One joint as plain numbers: (position, quaternion [x, y, z, w], radius)."""


def pack_hand(joints: Mapping[str, JointRow]) -> str:
    """The ``packed`` form of a hand: base64 of 26 rows of 8 little-endian float32.

    Rows are in OpenXR order (``HAND_JOINTS``); a joint that is not tracked is a row of NaN.
    """
    unknown = set(joints) - set(HAND_JOINTS)
    if unknown:
        raise ValueError(f"not OpenXR hand joints: {sorted(unknown)}")
    nan = math.nan
    flat: list[float] = []
    for name in HAND_JOINTS:
        row = joints.get(name)
        if row is None:
            flat.extend((nan,) * len(PACKED_FIELDS))
        else:
            (px, py, pz), (qx, qy, qz, qw), r = row
            flat.extend((px, py, pz, qx, qy, qz, qw, r))
    return binascii.b2a_base64(_PACKED_ALL.pack(*flat), newline=False).decode("ascii")


def unpack_hand(packed: str) -> dict[str, JointRow]:
    """The tracked joints of a packed hand (already validated), by OpenXR name."""
    v = _PACKED_ALL.unpack(binascii.a2b_base64(packed))
    out: dict[str, JointRow] = {}
    for i, name in enumerate(HAND_JOINTS):
        px, py, pz, qx, qy, qz, qw, r = v[8 * i : 8 * i + 8]
        if px == px:  # not NaN: tracked
            out[name] = ((px, py, pz), (qx, qy, qz, qw), r)
    return out


def _floats(raw: bytes) -> Sequence[float]:
    """The 208 float32 of a packed hand: a view on a little-endian machine (no float objects are
    made until read: at 60 Hz with cold caches that is a tenth of the check), else unpacked."""
    return memoryview(raw).cast("f") if _NATIVE_LE else _PACKED_ALL.unpack(raw)


def _check_packed(packed: str) -> str:
    """Validate a packed hand; return it, re-packed if a quaternion had to be normalised.

    Each row is all NaN (not tracked) or all finite, with a radius in [0, 0.2] m and a quaternion
    whose norm is within ``QUAT_NORMALISE_TOL`` of 1. Written for the 60 Hz hot path: whole-array
    checks first (the sum of float32 values is finite in float64 iff all of them are)."""
    try:
        raw = binascii.a2b_base64(packed, strict_mode=True)
    except binascii.Error as e:
        raise ValueError(f"packed hand is not base64: {e}") from None
    if len(raw) != PACKED_BYTES:
        raise ValueError(
            f"packed hand must be {PACKED_BYTES} bytes (26 joints x 8 float32), got {len(raw)}"
        )
    v = _floats(raw)
    total = sum(v)
    if total - total != 0.0:  # some NaN or infinity: only whole untracked rows may be NaN
        rows = [v[k : k + 8] for k in range(0, len(v), 8)]
        for name, row in zip(HAND_JOINTS, rows, strict=True):
            if not all(math.isfinite(x) for x in row) and not all(x != x for x in row):
                raise ValueError(f"joint {name}: a row is either all NaN (untracked) or all finite")
        v = tuple(x for row in rows if row[0] == row[0] for x in row)  # the tracked rows
    radii = v[7::8]
    if radii and not (min(radii) >= 0.0 and max(radii) <= _RADIUS_MAX):
        bad = next(r for r in radii if not 0.0 <= r <= _RADIUS_MAX)
        raise ValueError(f"joint radius {bad:.4g} m is outside [0, 0.2]")
    norms = list(map(math.hypot, v[3::8], v[4::8], v[5::8], v[6::8]))  # no Python-level loop
    if not norms or (min(norms) >= _EXACT_LO and max(norms) <= _EXACT_HI):
        return packed
    lo, hi = 1.0 - QUAT_NORMALISE_TOL, 1.0 + QUAT_NORMALISE_TOL
    if not (min(norms) >= lo and max(norms) <= hi):
        n = next(q for q in norms if not lo <= q <= hi)
        raise ValueError(f"a joint's quaternion norm {n:.6g} is not 1 within {QUAT_NORMALISE_TOL}")
    rows_out: dict[str, JointRow] = {}
    for name, (p, (qx, qy, qz, qw), r) in unpack_hand(packed).items():
        n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        rows_out[name] = (p, (qx / n, qy / n, qz / n, qw / n), r)
    return pack_hand(rows_out)


PackedHand = Annotated[
    str,
    Strict(),
    Field(
        min_length=PACKED_CHARS,
        max_length=PACKED_CHARS,
        description="base64 of 26 joints in OpenXR order x 8 little-endian float32 (px, py, pz, "
        "qx, qy, qz, qw, radius; metres); an untracked joint is a row of NaN",
    ),
    AfterValidator(_check_packed),
]


class Hand(WireModel):
    """One tracked hand, in one of two forms (exactly one is given).

    ``joints``: keyed by OpenXR joint name (all 26, or those tracked), about 4 KB of JSON.
    ``packed`` (1.6): the same numbers as 832 bytes of float32 in base64; a whole ``hmd_pose``
    is decoded about three times faster. What a 60 Hz headset should send. Subscribers that
    speak 1.6 receive a hand in the form its sender used; older ones always receive ``joints``.
    """

    joints: dict[HandJointName, HandJoint] | None = Field(default=None, max_length=len(HAND_JOINTS))
    packed: PackedHand | None = None

    @model_validator(mode="after")
    def _one_form(self) -> Hand:
        if (self.joints is None) == (self.packed is None):
            raise ValueError("a hand has exactly one of 'joints' and 'packed'")
        return self

    def rows(self) -> dict[str, JointRow]:
        """The tracked joints as plain numbers, whichever form the hand came in."""
        if self.packed is not None:
            return unpack_hand(self.packed)
        assert self.joints is not None
        return {n: (j.position, j.orientation, j.radius) for n, j in self.joints.items()}

    def unpacked(self) -> Hand:
        """This hand in the ``joints`` form (what subscribers older than 1.6 receive)."""
        if self.packed is None:
            return self
        joints: dict[HandJointName, HandJoint] = {
            cast(HandJointName, n): HandJoint.model_construct(position=p, orientation=q, radius=r)
            for n, (p, q, r) in unpack_hand(self.packed).items()
        }
        return Hand.model_construct(joints=joints, packed=None)
