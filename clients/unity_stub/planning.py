"""Instrument placement planning from the stub (protocol 1.8), as the headset drives it.

    preview = await plan(c, pose={"position": [...], "orientation": [x, y, z, w],
                                  "frame": "robot_base"})    # or plan(c, target="navigation")
    print(describe_trajectory(preview))
    for s in samples(preview): ...                           # t, q, tcp and links of each instant
    edited = await edit(c, preview, 1, joints=[...])         # a new preview, a new plan id
    await motion.confirm(c, edited)                          # confirm_execute (protocol 1.5)
    await motion.follow(c, edited["plan_id"])

Planning runs in the daemon's worker processes; a newer ``plan_request`` or ``edit_waypoint``,
or ``cancel_plan``, cancels the one still running (its reply is an ``error``, code ``refused``,
message starting with ``cancelled``). The ``planning`` topic reports every job.
"""

from __future__ import annotations

import math
from typing import Any

from clients.unity_stub.client import StubClient

PLAN_TIMEOUT_S = 60.0


async def plan(
    c: StubClient,
    *,
    pose: dict[str, Any] | None = None,
    target: str | None = None,
    speed_factor: float | None = None,
    timeout: float = PLAN_TIMEOUT_S,
) -> dict[str, Any]:
    msg: dict[str, Any] = {"type": "plan_request"}
    if pose is not None:
        msg["pose"] = pose
    if target is not None:
        msg["target"] = target
    if speed_factor is not None:
        msg["speed_factor"] = speed_factor
    return await c.request(msg, timeout=timeout)


async def edit(
    c: StubClient,
    preview: dict[str, Any],
    index: int,
    *,
    joints: list[float] | None = None,
    pose: dict[str, Any] | None = None,
    timeout: float = PLAN_TIMEOUT_S,
) -> dict[str, Any]:
    msg: dict[str, Any] = {"type": "edit_waypoint", "plan_id": preview["plan_id"], "index": index}
    if joints is not None:
        msg["joints"] = joints
    if pose is not None:
        msg["pose"] = pose
    return await c.request(msg, timeout=timeout)


async def cancel(c: StubClient) -> dict[str, Any]:
    return await c.request({"type": "cancel_plan"})


def samples(p: dict[str, Any]) -> list[dict[str, Any]]:
    """The preview's motion, one dict per instant: ``t``, ``q``, ``tcp`` and ``links`` (poses as
    ``{"p": [x, y, z], "q": [x, y, z, w]}``). From 1.13 the daemon sends the motion as one list
    per quantity (``motion``, poses as seven numbers); before, as these objects (``samples``)."""
    if "samples" in p:
        out: list[dict[str, Any]] = p["samples"]
        return out
    m = p["motion"]

    def pose(v: list[float]) -> dict[str, Any]:
        return {"p": v[:3], "q": v[3:]}

    return [
        {"t": t, "q": q, "tcp": pose(tcp), "links": [pose(v) for v in links]}
        for t, q, tcp, links in zip(m["t"], m["q"], m["tcp"], m["links"], strict=True)
    ]


def describe_trajectory(p: dict[str, Any]) -> str:
    deg = [round(math.degrees(v), 1) for v in p["goal"]]
    lines = [
        f"plan {p['plan_id']}: {p['procedure']} placement to {deg} deg in {p['duration_s']:.2f} s "
        f"(approach from {p['approach_start_s']:.2f} s, speed factor {p['speed_factor']:g}, "
        f"planner {p['planner']}, {p['times']['total_ms']:.0f} ms)",
        f"  {len(p['waypoints'])} editable waypoints (1..{len(p['waypoints']) - 1}), "
        f"{len(samples(p))} samples, {p['operator_shapes']} operator shapes",
    ]
    for c in p["clearances"]:
        lines.append(
            f"  clearance to {c['obstacle']:<10} {1e3 * c['distance_m']:7.1f} mm "
            f"at t = {c['t']:.2f} s ({c['robot_part']})"
        )
    if p.get("supersedes"):
        lines.append(f"  replaces {p['supersedes']}; re-planned segments {p['replanned_segments']}")
    return "\n".join(lines)
