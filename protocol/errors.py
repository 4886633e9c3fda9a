"""Typed error codes of protocol v1, and the one exception the protocol layer raises."""

from __future__ import annotations

from enum import StrEnum


class ErrorCode(StrEnum):
    """Every ``error`` message carries one of these. New codes are added, never renamed."""

    version_unsupported = "version_unsupported"  # different major, or unparseable version
    handshake_required = "handshake_required"  # first frame was not a valid hello
    handshake_timeout = "handshake_timeout"  # no hello within the timeout
    unauthorized = "unauthorized"  # wrong or missing token
    bad_frame = "bad_frame"  # framing broken: truncated, empty, undecodable payload
    frame_too_large = "frame_too_large"  # length prefix above the maximum
    invalid_payload = "invalid_payload"  # payload is not valid JSON (or msgpack)
    invalid_message = "invalid_message"  # fields missing or of the wrong type, or a bad value
    invalid_pose = "invalid_pose"  # NaN, infinity, or a quaternion far from unit
    unknown_type = "unknown_type"  # ``type`` names no message of the negotiated version
    unknown_topic = "unknown_topic"
    unknown_frame = "unknown_frame"  # frame graph has no such frame or no path
    forbidden = "forbidden"  # a viewer sent a state-changing request
    lease_held = "lease_held"  # another operator holds the control lease
    not_simulated = "not_simulated"  # ``sim`` topic in a daemon driving real hardware
    slow_consumer = "slow_consumer"  # client did not read its reliable messages in time
    shutting_down = "shutting_down"
    internal = "internal"  # a bug on our side; the connection stays up; ``ref`` is in the log
    server_busy = "server_busy"  # the daemon serves its maximum number of clients
    busy = "busy"  # too many requests of this client are still running
    refused = "refused"  # a motion request or confirm refused by the safety core, with the reason
    unavailable = "unavailable"  # the device the request needs is off or not running
    # 1.9: a calibration's samples cannot fix the result (too few, collinear, no rotation, all
    # outside the time tolerance); the message carries the figures that made it fail
    degenerate_input = "degenerate_input"
    # 1.11: a workflow request the current step does not allow (the message says what to do)
    wrong_step = "wrong_step"


class ProtocolError(Exception):
    """A violation of the wire contract. ``fatal`` errors close the connection after the reply."""

    def __init__(self, code: ErrorCode, message: str, *, fatal: bool = False) -> None:
        super().__init__(f"{code.value}: {message}")
        self.code = code
        self.message = message
        self.fatal = fatal
