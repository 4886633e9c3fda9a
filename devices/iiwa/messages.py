"""FRI 1.x message codec: ``FRIMonitoringMessage`` and ``FRICommandMessage``, both directions.

Sans-I/O: bytes in, frozen dataclasses out, and back. The wire format is proto2 as KUKA's SDK
(nanopb 0.2.8) emits it (spec sections 2-4); Python ``protobuf`` built from the reconstructed
schema (``proto/FRIMessages.proto``, generated ``FRIMessages_pb2``) re-encodes the SDK's golden
vectors byte for byte (tests/test_iiwa_messages.py). Rules beyond the schema:

- every JointValues field carries exactly 7 values and every ``driveState`` list 7 entries, in
  both directions (the SDK decoder keeps a write index across messages, spec section 3);
- datagrams over 1500 bytes, a wrong message id, missing required fields, a joint count other
  than 7 and non-finite doubles are rejected with a :class:`FriDecodeError` whose ``reason`` is a
  short counter key (``oversize``, ``parse``, ``missing_required``, ``wrong_id``, ``joint_count``,
  ``non_finite``, ``frame_length``, ``frame_crc``);
- FRI 2.7 framing (``u32 LE length`` + body + ``u32 LE zlib.crc32(body)``, spec section 7) is a
  separate layer: :func:`frame_27` / :func:`unframe_27`, selected by ``framing=True``.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np
from google.protobuf.message import DecodeError, EncodeError
from numpy.typing import NDArray

from devices.iiwa import FRIMessages_pb2 as pb

MONITORING_MESSAGE_ID = 0x245142  # 2380098, LBRMONITORMESSAGEID
COMMAND_MESSAGE_ID = 0x34001  # 212993, LBRCOMMANDMESSAGEID
MAX_DATAGRAM = 1500  # FRI_MONITOR_MSG_MAX_SIZE / FRI_COMMAND_MSG_MAX_SIZE
N_JOINTS = 7
DEFAULT_PORT = 30200

Array = NDArray[np.float64]


class SessionState(IntEnum):
    IDLE = 0
    MONITORING_WAIT = 1
    MONITORING_READY = 2
    COMMANDING_WAIT = 3
    COMMANDING_ACTIVE = 4


class Quality(IntEnum):
    POOR = 0
    FAIR = 1
    GOOD = 2
    EXCELLENT = 3


class SafetyState(IntEnum):
    NORMAL_OPERATION = 0
    SAFETY_STOP_LEVEL_0 = 1
    SAFETY_STOP_LEVEL_1 = 2
    SAFETY_STOP_LEVEL_2 = 3


class OperationMode(IntEnum):
    TEST_MODE_1 = 0
    TEST_MODE_2 = 1
    AUTOMATIC_MODE = 2


class DriveState(IntEnum):
    OFF = 0
    TRANSITIONING = 1
    ACTIVE = 2


class ControlMode(IntEnum):
    POSITION_CONTROLMODE = 0
    CARTESIAN_IMPEDANCE_CONTROLMODE = 1
    JOINT_IMPEDANCE_CONTROLMODE = 2
    NO_CONTROLMODE = 3


class ClientCommandMode(IntEnum):
    NO_COMMAND_MODE = 0
    POSITION = 1
    WRENCH = 2
    TORQUE = 3


class OverlayType(IntEnum):
    NO_OVERLAY = 0
    JOINT = 1
    CARTESIAN = 2


# -- errors (typed by blame) -----------------------------------------------------------------
class FriError(Exception):
    """Base of the FRI errors."""


class FriLocalError(FriError, ValueError):
    """Our own misuse: e.g. encoding a command with 6 joint values."""


class FriDecodeError(FriError):
    """What the peer sent is not a valid FRI message. ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# -- messages --------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class MonitoringMessage:
    """One ``FRIMonitoringMessage``. Joint arrays are (7,) float64 (rad, Nm), None if absent."""

    sequence_counter: int
    reflected_sequence_counter: int = 0
    session_state: SessionState = SessionState.IDLE  # absent connectionInfo decodes as IDLE
    quality: Quality = Quality.POOR
    send_period_ms: int | None = None
    receive_multiplier: int = 0  # absent decodes as 0: answer every message
    number_of_joints: int | None = None
    safety_state: SafetyState | None = None
    drive_states: tuple[DriveState, ...] = ()
    operation_mode: OperationMode | None = None
    control_mode: ControlMode | None = None
    measured_q: Array | None = None
    measured_torque: Array | None = None
    commanded_q: Array | None = None
    commanded_torque: Array | None = None
    external_torque: Array | None = None
    timestamp: tuple[int, int] | None = None  # Unix (sec, nanosec) of the sample
    ipo_q: Array | None = None
    client_command_mode: ClientCommandMode | None = None
    overlay_type: OverlayType | None = None
    tracking_performance: float | None = None

    @property
    def sample_time(self) -> float | None:
        """``sendPeriod`` in seconds (the SDK's ``getSampleTime()``)."""
        return None if self.send_period_ms is None else self.send_period_ms * 1e-3


@dataclass(frozen=True, eq=False)
class CommandMessage:
    """One ``FRICommandMessage``: joint position (rad), torque (Nm), wrench [N N N Nm Nm Nm]."""

    sequence_counter: int
    reflected_sequence_counter: int
    joint_position: Array | None = None
    joint_torque: Array | None = None
    wrench: Array | None = None


# -- helpers ---------------------------------------------------------------------------------
def _u32(value: int, name: str) -> int:
    if not 0 <= int(value) <= 0xFFFFFFFF:
        raise FriLocalError(f"{name} = {value} is not a uint32")
    return int(value)


def _joints_out(values: Sequence[float] | Array, name: str) -> list[float]:
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != (N_JOINTS,):
        raise FriLocalError(f"{name} needs exactly {N_JOINTS} values, got shape {arr.shape}")
    out: list[float] = arr.tolist()
    if not all(map(math.isfinite, out)):
        raise FriLocalError(f"{name} has a non-finite value: {out}")
    return out


def _joints_in(jv: Any, name: str) -> Array:
    values = list(jv.value)
    if len(values) != N_JOINTS:
        raise FriDecodeError("joint_count", f"{name} has {len(values)} values, expected 7")
    if not all(map(math.isfinite, values)):  # ~10x cheaper than numpy for 7 values
        raise FriDecodeError("non_finite", f"{name} has a non-finite value")
    return np.array(values, dtype=np.float64)


def _parse(cls: Any, data: bytes, what: str) -> Any:
    if len(data) > MAX_DATAGRAM:
        raise FriDecodeError("oversize", f"{what} of {len(data)} B exceeds {MAX_DATAGRAM} B")
    msg = cls()
    try:
        msg.MergeFromString(bytes(data))
    except (DecodeError, RuntimeError, ValueError) as e:
        raise FriDecodeError("parse", f"{what} is not a protobuf message ({e})") from None
    if not msg.IsInitialized():
        missing = ", ".join(msg.FindInitializationErrors())
        raise FriDecodeError("missing_required", f"{what} lacks required field(s) {missing}")
    return msg


_ENUM_TABLES: dict[type[IntEnum], dict[int, IntEnum]] = {}
_DRIVE_CACHE: dict[tuple[int, ...], tuple[Any, ...]] = {}


def _enum(cls: type[IntEnum], value: int, name: str) -> Any:
    table = _ENUM_TABLES.get(cls)
    if table is None:
        table = _ENUM_TABLES[cls] = {int(e): e for e in cls}
    member = table.get(value)
    if member is None:
        raise FriDecodeError("bad_enum", f"{name} = {value} is not a {cls.__name__}")
    return member


# -- monitoring ------------------------------------------------------------------------------
def decode_monitoring(data: bytes) -> MonitoringMessage:
    """Decode a monitoring datagram (1.x, unframed); raise :class:`FriDecodeError`."""
    m = _parse(pb.FRIMonitoringMessage, data, "monitoring datagram")
    h = m.header
    if h.messageIdentifier != MONITORING_MESSAGE_ID:
        raise FriDecodeError(
            "wrong_id",
            f"message id 0x{h.messageIdentifier:x}, expected 0x{MONITORING_MESSAGE_ID:x}",
        )
    fields: dict[str, Any] = {
        "sequence_counter": h.sequenceCounter,
        "reflected_sequence_counter": h.reflectedSequenceCounter,
    }
    if m.HasField("connectionInfo"):
        ci = m.connectionInfo
        fields["session_state"] = _enum(SessionState, ci.sessionState, "sessionState")
        fields["quality"] = _enum(Quality, ci.quality, "quality")
        if ci.HasField("sendPeriod"):
            fields["send_period_ms"] = ci.sendPeriod
        fields["receive_multiplier"] = ci.receiveMultiplier
    if m.HasField("robotInfo"):
        ri = m.robotInfo
        if ri.HasField("numberOfJoints"):
            fields["number_of_joints"] = ri.numberOfJoints
        if ri.HasField("safetyState"):
            fields["safety_state"] = _enum(SafetyState, ri.safetyState, "safetyState")
        if len(ri.driveState) not in (0, N_JOINTS):
            raise FriDecodeError(
                "joint_count", f"driveState has {len(ri.driveState)} values, expected 7"
            )
        raw = tuple(ri.driveState)
        ds = _DRIVE_CACHE.get(raw)
        if ds is None:  # the 7 drive states rarely change: decode each combination once
            ds = tuple(_enum(DriveState, d, "driveState") for d in raw)
            if len(_DRIVE_CACHE) < 64:
                _DRIVE_CACHE[raw] = ds
        fields["drive_states"] = ds
        if ri.HasField("operationMode"):
            fields["operation_mode"] = _enum(OperationMode, ri.operationMode, "operationMode")
        if ri.HasField("controlMode"):
            fields["control_mode"] = _enum(ControlMode, ri.controlMode, "controlMode")
    if m.HasField("monitorData"):
        md = m.monitorData
        for pb_name, py_name in (
            ("measuredJointPosition", "measured_q"),
            ("measuredTorque", "measured_torque"),
            ("commandedJointPosition", "commanded_q"),
            ("commandedTorque", "commanded_torque"),
            ("externalTorque", "external_torque"),
        ):
            if md.HasField(pb_name):
                fields[py_name] = _joints_in(getattr(md, pb_name), pb_name)
        if md.HasField("timestamp"):
            fields["timestamp"] = (md.timestamp.sec, md.timestamp.nanosec)
    if m.HasField("ipoData"):
        ipo = m.ipoData
        if ipo.HasField("jointPosition"):
            fields["ipo_q"] = _joints_in(ipo.jointPosition, "ipoData.jointPosition")
        if ipo.HasField("clientCommandMode"):
            fields["client_command_mode"] = _enum(
                ClientCommandMode, ipo.clientCommandMode, "clientCommandMode"
            )
        if ipo.HasField("overlayType"):
            fields["overlay_type"] = _enum(OverlayType, ipo.overlayType, "overlayType")
        if ipo.HasField("trackingPerformance"):
            tp = ipo.trackingPerformance
            if not math.isfinite(tp):
                raise FriDecodeError("non_finite", "trackingPerformance is not finite")
            fields["tracking_performance"] = tp
    return MonitoringMessage(**fields)


def encode_monitoring(msg: MonitoringMessage) -> bytes:
    """Encode a monitoring message as the controller sends it (simulator side)."""
    m: Any = pb.FRIMonitoringMessage()
    m.header.messageIdentifier = MONITORING_MESSAGE_ID
    m.header.sequenceCounter = _u32(msg.sequence_counter, "sequenceCounter")
    m.header.reflectedSequenceCounter = _u32(
        msg.reflected_sequence_counter, "reflectedSequenceCounter"
    )
    ri = m.robotInfo
    if msg.number_of_joints is not None:
        ri.numberOfJoints = msg.number_of_joints
    if msg.safety_state is not None:
        ri.safetyState = int(msg.safety_state)
    if msg.drive_states:
        if len(msg.drive_states) != N_JOINTS:
            raise FriLocalError(f"driveState needs 7 values, got {len(msg.drive_states)}")
        ri.driveState.extend(int(d) for d in msg.drive_states)
    if msg.operation_mode is not None:
        ri.operationMode = int(msg.operation_mode)
    if msg.control_mode is not None:
        ri.controlMode = int(msg.control_mode)
    if not ri.ListFields():
        m.ClearField("robotInfo")
    md = m.monitorData
    for py_name, pb_name in (
        ("measured_q", "measuredJointPosition"),
        ("measured_torque", "measuredTorque"),
        ("commanded_q", "commandedJointPosition"),
        ("commanded_torque", "commandedTorque"),
        ("external_torque", "externalTorque"),
    ):
        values = getattr(msg, py_name)
        if values is not None:
            getattr(md, pb_name).value.extend(_joints_out(values, pb_name))
    if msg.timestamp is not None:
        md.timestamp.sec = _u32(msg.timestamp[0], "timestamp.sec")
        md.timestamp.nanosec = _u32(msg.timestamp[1], "timestamp.nanosec")
    if not md.ListFields():
        m.ClearField("monitorData")
    ci = m.connectionInfo
    ci.sessionState = int(msg.session_state)
    ci.quality = int(msg.quality)
    if msg.send_period_ms is not None:
        ci.sendPeriod = _u32(msg.send_period_ms, "sendPeriod")
    ci.receiveMultiplier = _u32(msg.receive_multiplier, "receiveMultiplier")
    ipo = m.ipoData
    if msg.ipo_q is not None:
        ipo.jointPosition.value.extend(_joints_out(msg.ipo_q, "ipoData.jointPosition"))
    if msg.client_command_mode is not None:
        ipo.clientCommandMode = int(msg.client_command_mode)
    if msg.overlay_type is not None:
        ipo.overlayType = int(msg.overlay_type)
    if msg.tracking_performance is not None:
        ipo.trackingPerformance = float(msg.tracking_performance)
    if not ipo.ListFields():
        m.ClearField("ipoData")
    return _serialize(m)


# -- command ---------------------------------------------------------------------------------
def encode_command(msg: CommandMessage) -> bytes:
    """Encode a command reply exactly as the SDK would (always 7 joints, wrench packed)."""
    m: Any = pb.FRICommandMessage()
    m.header.messageIdentifier = COMMAND_MESSAGE_ID
    m.header.sequenceCounter = _u32(msg.sequence_counter, "sequenceCounter")
    m.header.reflectedSequenceCounter = _u32(
        msg.reflected_sequence_counter, "reflectedSequenceCounter"
    )
    if msg.joint_position is not None:
        m.commandData.jointPosition.value.extend(_joints_out(msg.joint_position, "jointPosition"))
    if msg.wrench is not None:
        w = np.asarray(msg.wrench, dtype=np.float64)
        if w.shape != (6,) or not np.all(np.isfinite(w)):
            raise FriLocalError(f"cartesianWrenchFeedForward needs 6 finite values, got {w}")
        m.commandData.cartesianWrenchFeedForward.element.extend(float(v) for v in w)
    if msg.joint_torque is not None:
        m.commandData.jointTorque.value.extend(_joints_out(msg.joint_torque, "jointTorque"))
    return _serialize(m)


def decode_command(data: bytes) -> CommandMessage:
    """Decode a command datagram (simulator side); raise :class:`FriDecodeError`."""
    m = _parse(pb.FRICommandMessage, data, "command datagram")
    h = m.header
    if h.messageIdentifier != COMMAND_MESSAGE_ID:
        raise FriDecodeError(
            "wrong_id", f"message id 0x{h.messageIdentifier:x}, expected 0x{COMMAND_MESSAGE_ID:x}"
        )
    fields: dict[str, Any] = {
        "sequence_counter": h.sequenceCounter,
        "reflected_sequence_counter": h.reflectedSequenceCounter,
    }
    if m.HasField("commandData"):
        cd = m.commandData
        if cd.HasField("jointPosition"):
            fields["joint_position"] = _joints_in(cd.jointPosition, "jointPosition")
        if cd.HasField("jointTorque"):
            fields["joint_torque"] = _joints_in(cd.jointTorque, "jointTorque")
        if cd.HasField("cartesianWrenchFeedForward"):
            w = list(cd.cartesianWrenchFeedForward.element)
            if len(w) != 6:
                raise FriDecodeError("joint_count", f"wrench has {len(w)} values, expected 6")
            wa = np.array(w, dtype=np.float64)
            if not np.all(np.isfinite(wa)):
                raise FriDecodeError("non_finite", "wrench has a non-finite value")
            fields["wrench"] = wa
    return CommandMessage(**fields)


def _serialize(m: Any) -> bytes:
    try:
        out: bytes = m.SerializeToString()
    except EncodeError as e:  # pragma: no cover - every required field is set above
        raise FriLocalError(str(e)) from None
    if len(out) > MAX_DATAGRAM:
        raise FriLocalError(f"encoded message of {len(out)} B exceeds {MAX_DATAGRAM} B")
    return out


# -- FRI 2.7 framing -------------------------------------------------------------------------
_U32 = struct.Struct("<I")


def frame_27(body: bytes) -> bytes:
    """FRI 2.7 datagram: ``u32 LE length`` + body + ``u32 LE zlib.crc32(body)``."""
    if len(body) + 8 > MAX_DATAGRAM:
        raise FriLocalError(f"framed datagram of {len(body) + 8} B exceeds {MAX_DATAGRAM} B")
    return _U32.pack(len(body)) + body + _U32.pack(zlib.crc32(body) & 0xFFFFFFFF)


def unframe_27(data: bytes) -> bytes:
    """Check length and CRC of an FRI 2.7 datagram and return its protobuf body."""
    if len(data) > MAX_DATAGRAM:
        raise FriDecodeError("oversize", f"datagram of {len(data)} B exceeds {MAX_DATAGRAM} B")
    if len(data) < 8:
        raise FriDecodeError("frame_length", f"framed datagram of {len(data)} B is under 8 B")
    (n,) = _U32.unpack_from(data, 0)
    if n != len(data) - 8:
        raise FriDecodeError(
            "frame_length", f"length field says {n} B, datagram carries {len(data) - 8} B"
        )
    body = bytes(data[4 : 4 + n])
    (crc,) = _U32.unpack_from(data, 4 + n)
    if crc != zlib.crc32(body) & 0xFFFFFFFF:
        raise FriDecodeError("frame_crc", f"CRC 0x{crc:08x} != 0x{zlib.crc32(body):08x}")
    return body


@dataclass(frozen=True)
class FriCodec:
    """The 1.x/2.5 codec with the optional 2.7 length + CRC framing layered around it."""

    framing: bool = False

    def encode_command(self, msg: CommandMessage) -> bytes:
        body = encode_command(msg)
        return frame_27(body) if self.framing else body

    def decode_monitoring(self, data: bytes) -> MonitoringMessage:
        return decode_monitoring(unframe_27(data) if self.framing else data)

    def encode_monitoring(self, msg: MonitoringMessage) -> bytes:
        body = encode_monitoring(msg)
        return frame_27(body) if self.framing else body

    def decode_command(self, data: bytes) -> CommandMessage:
        return decode_command(unframe_27(data) if self.framing else data)
