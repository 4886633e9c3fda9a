"""The ramsd wire contract, protocol v1: message models, framing, codec, errors, version."""

from protocol.codec import decode_client, decode_hello, decode_server, encode, encode_frame
from protocol.errors import ErrorCode, ProtocolError
from protocol.framing import DEFAULT_MAX_FRAME, FrameDecoder, frame
from protocol.version import MAJOR, MINOR, VERSION

__all__ = [
    "DEFAULT_MAX_FRAME",
    "MAJOR",
    "MINOR",
    "VERSION",
    "ErrorCode",
    "FrameDecoder",
    "ProtocolError",
    "decode_client",
    "decode_hello",
    "decode_server",
    "encode",
    "encode_frame",
    "frame",
]
