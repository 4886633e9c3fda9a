"""Protocol version. Same major required; minors are backwards compatible.

Each message family that lands bumps the minor. A peer that speaks a lower minor gets answers in
that minor: the server then neither offers nor sends families newer than it.
"""

from __future__ import annotations

import re

from protocol.errors import ErrorCode, ProtocolError

MAJOR = 1
FAMILIES: dict[int, str] = {
    0: "core: handshake, lease, subscriptions, status, frames, hmd, sim",
    1: "tracking (NDI tool poses)",
    2: "robot_state (KUKA iiwa over FRI)",
    3: "clicker (hand-held pointer events)",
    4: "clock (server time probes answered by the client: its clock offset)",
    5: "execution (move_to_joints, plan_preview, confirm_execute, stop_motion, execution topic)",
    6: "packed hands (hmd_pose and the hmd topic: 26 joints as base64 float32)",
    7: "navigation (target and instrument_preview topics, set_target, clear_target, get_mesh "
    "on the bulk lane, sim_clicker)",
    8: "planning (plan_request, trajectory_preview, edit_waypoint, cancel_plan, planning topic)",
    9: "calibration (calibration_start/sample/finish/cancel, hmd_marker, calibration topic)",
    10: "avatar (the operator's collision shapes on the avatar topic)",
    11: "workflow (workflow_start/advance/back/abort, get_workflow, workflow_state, workflow "
    "topic, error code wrong_step)",
    12: "correction (the execution topic's correction report of a placement; on a TMS head "
    "motion, the re-targeted plan's trajectory_preview sent unsolicited to the lease holder)",
    13: "compact preview (trajectory_preview's motion: one list per quantity instead of one "
    "object per sample; older sessions still get samples)",
}
MINOR = max(FAMILIES)
PACKED_HANDS_MINOR = 6  # from 1.6, hands may be sent packed (and are forwarded as they came)
VERSION = f"{MAJOR}.{MINOR}"
SUPPORTED = [VERSION]

_VERSION_RE = re.compile(r"^(\d{1,4})\.(\d{1,4})$")


def parse(version: str) -> tuple[int, int]:
    m = _VERSION_RE.match(version)
    if m is None:
        raise ProtocolError(
            ErrorCode.version_unsupported,
            f"version must be 'MAJOR.MINOR', got {version!r}",
            fatal=True,
        )
    return int(m.group(1)), int(m.group(2))


def negotiate(client_version: str) -> tuple[int, int]:
    """The version both sides speak: same major, the lower minor."""
    major, minor = parse(client_version)
    if major != MAJOR:
        raise ProtocolError(
            ErrorCode.version_unsupported,
            f"this server speaks protocol {VERSION}; client asked for {client_version}",
            fatal=True,
        )
    return MAJOR, min(minor, MINOR)
