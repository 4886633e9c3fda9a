"""protocol/: framing, codec, pose validation, version negotiation, schema freshness."""

from __future__ import annotations

import contextlib
import json
import math
import struct
import typing

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from protocol import codec, messages, schema, version
from protocol.common import HAND_JOINTS, Pose
from protocol.errors import ErrorCode, ProtocolError
from protocol.framing import FrameDecoder, frame
from protocol.messages import Encoding, Hello, HmdPose
from protocol.topics import TOPICS, TrackedTool, TrackingMessage
from tests.strategies import model_strategy

# -- invalid inputs --------------------------------------------------------------------------------


def hmd(position: list[float], orientation: list[float]) -> bytes:
    return json.dumps(
        {
            "type": "hmd_pose",
            "stamp": 1.0,
            "head": {"position": position, "orientation": orientation, "frame": "W"},
        }
    ).encode()


@pytest.mark.parametrize(
    ("payload", "code"),
    [
        (b"not json", ErrorCode.invalid_payload),
        (b"", ErrorCode.invalid_payload),
        (b"[1, 2]", ErrorCode.invalid_message),
        (b"{}", ErrorCode.invalid_message),
        (b'{"type": "launch_missiles", "id": 1}', ErrorCode.unknown_type),
        (b'{"type": "ping"}', ErrorCode.invalid_message),
        (b'{"type": "ping", "id": -1}', ErrorCode.invalid_message),
        (b'{"type": "subscribe", "id": 1, "topic": "nope"}', ErrorCode.invalid_message),
        (
            b'{"type": "subscribe", "id": 1, "topic": "status", "rate_hz": 0}',
            ErrorCode.invalid_message,
        ),
        (hmd([0, 0, float("nan")], [0, 0, 0, 1]), ErrorCode.invalid_pose),
        (hmd([0, 0, 0], [0, 0, 0, float("inf")]), ErrorCode.invalid_pose),
        (hmd([0, 0, 0], [0, 0, 0, 1.01]), ErrorCode.invalid_pose),
        (hmd([0, 0, 0], [0, 0, 0, 0]), ErrorCode.invalid_pose),
        (hmd([0, 0], [0, 0, 0, 1]), ErrorCode.invalid_message),
    ],
)
def test_bad_payloads_get_typed_errors(payload: bytes, code: ErrorCode) -> None:
    with pytest.raises(ProtocolError) as e:
        codec.decode_client(payload, Encoding.json)
    assert e.value.code == code, e.value.message


def test_nan_literal_in_json_is_rejected() -> None:
    payload = (
        b'{"type":"hmd_pose","stamp":1,"head":{"position":[0,0,NaN],'
        b'"orientation":[0,0,0,1],"frame":"W"}}'
    )
    with pytest.raises(ProtocolError) as e:
        codec.decode_client(payload)
    assert e.value.code in (ErrorCode.invalid_pose, ErrorCode.invalid_payload)


def test_quaternion_within_tolerance_is_normalised() -> None:
    msg = codec.decode_client(hmd([0.1, 0.2, 0.3], [0, 0, 0.0005, 1.0009]))
    assert isinstance(msg, HmdPose)
    q = msg.head.orientation
    assert abs(math.sqrt(sum(v * v for v in q)) - 1.0) < 1e-6


def test_unknown_optional_fields_are_ignored() -> None:
    msg = codec.decode_client(b'{"type": "ping", "id": 3, "future_field": {"x": 1}}')
    assert msg.type == "ping"


def test_msgpack_garbage_is_typed() -> None:
    with pytest.raises(ProtocolError) as e:
        codec.decode_client(b"\xc1\xc1\xc1", Encoding.msgpack)
    assert e.value.code == ErrorCode.invalid_payload
    with pytest.raises(ProtocolError) as e:
        codec.decode_client(msgpack.packb({"type": "ping", "id": 1.5}), Encoding.msgpack)
    assert e.value.code == ErrorCode.invalid_message


def test_hello_must_come_first_and_be_json() -> None:
    with pytest.raises(ProtocolError) as e:
        codec.decode_hello(b'{"type": "ping", "id": 1}')
    assert e.value.code == ErrorCode.handshake_required and e.value.fatal
    with pytest.raises(ProtocolError) as e:
        codec.decode_hello(msgpack.packb({"type": "hello"}))
    assert e.value.code == ErrorCode.invalid_payload
    with pytest.raises(ProtocolError) as e:
        codec.decode_hello(b"")
    assert e.value.code == ErrorCode.handshake_required


# -- framing -------------------------------------------------------------------------------------


def test_frame_layout_is_big_endian_length_prefix() -> None:
    assert frame(b"abc") == b"\x00\x00\x00\x03abc"
    wire = codec.encode_frame(Hello(version="1.0", encodings=[Encoding.json], client="u"))
    (n,) = struct.unpack(">I", wire[:4])
    assert n == len(wire) - 4 and json.loads(wire[4:])["type"] == "hello"


def test_decoder_reassembles_byte_by_byte() -> None:
    frames = [b"one", b"", b"three" * 100]
    wire = b"".join(frame(f) for f in frames)
    dec = FrameDecoder()
    got: list[bytes] = []
    for i in range(len(wire)):
        got.extend(dec.feed(wire[i : i + 1]))
    assert got == frames and dec.buffered == 0


def test_decoder_refuses_oversized_frame_from_the_header_alone() -> None:
    dec = FrameDecoder(max_size=1024)
    with pytest.raises(ProtocolError) as e:
        dec.feed(struct.pack(">I", 1025))
    assert e.value.code == ErrorCode.frame_too_large and e.value.fatal
    with pytest.raises(ProtocolError):
        dec.feed(b"more")


def test_truncated_frame_is_visible() -> None:
    dec = FrameDecoder()
    assert dec.feed(struct.pack(">I", 10) + b"abc") == []
    assert dec.buffered == 7


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.binary(max_size=64), max_size=8))
def test_arbitrary_bytes_raise_only_protocol_errors(chunks: list[bytes]) -> None:
    dec = FrameDecoder(max_size=4096)
    for c in chunks:
        try:
            payloads = dec.feed(c)
        except ProtocolError:
            return
        for p in payloads:
            for enc in (Encoding.json, Encoding.msgpack):
                with contextlib.suppress(ProtocolError):
                    codec.decode_client(p, enc)


@settings(max_examples=200)
@given(st.binary(max_size=256))
def test_arbitrary_payloads_raise_only_protocol_errors(payload: bytes) -> None:
    for enc in (Encoding.json, Encoding.msgpack):
        with contextlib.suppress(ProtocolError):
            codec.decode_client(payload, enc)
    with contextlib.suppress(ProtocolError):
        codec.decode_hello(payload)


# -- round trips of every message ----------------------------------------------------------------


def _models(union: object) -> list[type[BaseModel]]:
    return list(typing.get_args(typing.get_args(union)[0]))


CLIENT_MODELS = _models(messages.ClientMessage)
SERVER_MODELS = _models(messages.ServerMessage)
ALL_MODELS = list(dict.fromkeys(CLIENT_MODELS + SERVER_MODELS))


def test_every_topic_is_a_server_message() -> None:
    for t in TOPICS.values():
        assert t.model in ALL_MODELS


@pytest.mark.parametrize("model", ALL_MODELS, ids=lambda m: m.__name__)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_codec_round_trip(model: type[BaseModel], data: st.DataObject) -> None:
    msg = data.draw(model_strategy(model))
    for enc in (Encoding.json, Encoding.msgpack):
        payload = codec.encode(msg, enc)
        decoded = (
            codec.decode_server(payload, enc)
            if model in SERVER_MODELS
            else codec.decode_client(payload, enc)
        )
        assert _close(decoded.model_dump(), msg.model_dump()), (enc, msg)


def _close(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def test_ten_tool_tracking_frame_round_trips() -> None:
    tools = [
        TrackedTool(
            name=f"tool{i}",
            role="tool",
            child_frame="O_tool",
            visible=True,
            pose=Pose(position=(0.1 * i, 0.2, -1.5), orientation=(0, 0, 0, 1), frame="N"),
            rms_error_m=0.00025,
            status="ok",
        )
        for i in range(10)
    ]
    msg = TrackingMessage(seq=1, stamp=2.0, frame_number=77, tools=tools)
    for enc in Encoding:
        assert codec.decode_server(codec.encode(msg, enc), enc) == msg


def test_hand_joint_names_are_the_26_openxr_joints() -> None:
    assert len(HAND_JOINTS) == 26 and HAND_JOINTS[:2] == ("palm", "wrist")
    assert HAND_JOINTS[-1] == "little_tip"


# -- version ---------------------------------------------------------------------------------------


def test_version_negotiation() -> None:
    assert version.negotiate(f"1.{version.MINOR}") == (1, version.MINOR)
    assert version.negotiate("1.0") == (1, 0)
    assert version.negotiate("1.99") == (1, version.MINOR)
    for bad in ("2.0", "0.9", "1", "v1.0", "1.0.0", ""):
        with pytest.raises(ProtocolError) as e:
            version.negotiate(bad)
        assert e.value.code == ErrorCode.version_unsupported


def test_committed_schema_is_current() -> None:
    assert schema.SCHEMA_PATH.exists(), "run: python -m protocol.schema"
    assert schema.SCHEMA_PATH.read_text() == schema.render(), (
        "protocol/schema/v1.json is stale: run python -m protocol.schema and commit it"
    )
    doc = json.loads(schema.SCHEMA_PATH.read_text())
    assert doc["version"] == version.VERSION
    assert set(doc["topics"]) == set(TOPICS)
