"""The avatar service over the protocol (1.10): a streamed operator -> the ``avatar`` topic.

The daemon runs with the simulated robot and tracker; the stub client plays the headset with the
scripted operators of ``clients.unity_stub.scenarios`` (packed hands, as a headset sends them).
The shapes on the wire are checked against the pure core run on the same sample, in ``W`` and,
through the frame graph, in ``robot_base``.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from clients.unity_stub.scenarios import scenario
from protocol.messages import HmdPose
from protocol.topics import AvatarMessage
from server.app import Daemon
from server.avatar import BodyDimensions, avatar_from_hmd, conservative_volume
from server.frames import FrameError
from server.services.avatar import AvatarConfig, _hand
from server.wire import matrix_of
from tests import robot_rig as rig
from tests.test_planning_service_scene import scene_decoder

pytestmark = [pytest.mark.timeout(90)]


async def stream(
    op: Any, name: str, seconds: float, rate: float = 60.0, d: Daemon | None = None
) -> tuple[dict[str, Any], np.ndarray | None]:
    """Send ``seconds`` of a scripted operator at ``rate``; return the last message sent and
    (with ``d``) robot_base <- W as the graph had it then."""
    last: dict[str, Any] = {}
    T = None
    t0 = time.time()
    for msg in scenario(name, rate_hz=rate, duration_s=seconds, t0=t0, packed=True):
        msg = restamped(msg)  # the headset stamps its samples when it takes them
        await op.send(msg)
        last = msg
        await asyncio.sleep(1.0 / rate)
        if d is not None:
            with contextlib.suppress(FrameError):
                T = d.frames.get("robot_base", "W").T
    return last, T


def restamped(msg: dict[str, Any]) -> dict[str, Any]:
    now = time.time()
    return {**msg, "stamp": now, "head": {**msg["head"], "stamp": now}}


async def held(op: Any, msg: dict[str, Any], seconds: float, rate: float = 60.0) -> None:
    """The same pose sent for ``seconds``, with fresh stamps."""
    end = time.time() + seconds
    while time.time() < end:
        await op.send(restamped(msg))
        await asyncio.sleep(1.0 / rate)


def rigid_fit(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, float]:
    """T with q ~ T p (Kabsch) and the largest residual, metres."""
    cp, cq = p.mean(axis=0), q.mean(axis=0)
    U, _, Vt = np.linalg.svd((p - cp).T @ (q - cq))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, cq - R @ cp
    return T, float(np.max(np.linalg.norm((p @ R.T + T[:3, 3]) - q, axis=1)))


async def next_avatar(sub: Any, want_stale: bool, timeout: float = 5.0) -> dict[str, Any]:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while True:
        m = await sub.next(timeout=max(0.1, end - loop.time()))
        if m["stale"] == want_stale and (want_stale or m["shapes"]):
            return m


@pytest.mark.parametrize(
    "bad",
    [
        {"height_m": 0.5},
        {"height_m": "1.8"},
        {"margin_m": -0.01},
        {"margin_m": 0.8},
        {"stale_after_s": 0.0},
        {"separation_m": -0.1},
        {"separation_m": float("nan")},
        {"publish_hz": 0.0},
        {"heigth_m": 1.8},
    ],
)
def test_the_config_refuses_bad_values(bad: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        AvatarConfig.model_validate(bad)


def test_the_config_defaults_are_the_issues() -> None:
    c = AvatarConfig()
    assert (c.enabled, c.height_m, c.margin_m, c.stale_after_s) == (True, 1.75, 0.05, 0.2)
    assert 0.0 < c.separation_m <= 0.85  # at most the example protective distance


@pytest.mark.asyncio
async def test_the_avatar_topic_carries_the_shapes_then_the_conservative_volume(
    tmp_path: Path,
) -> None:
    fox = {"services.foxglove.enabled": True, "services.foxglove.port": 0}
    fox["services.foxglove.anatomy"] = "none"
    async with rig.simulated_daemon(tmp_path, **fox) as d, rig.operator(d.port) as op:
        sub = await op.subscribe("avatar")
        # before any headset sample: stale, no shapes
        m = await next_avatar(sub, want_stale=True)
        assert m["shapes"] == [] and "no headset sample" in m["reason"]
        # the headset's world W is linked to the robot through the tracked headset marker (the
        # calibration service's chain, seeded from the simulated truth)
        last, T_graph = await stream(op, "reach-in", 1.0, d=d)
        assert T_graph is not None
        m = await next_avatar(sub, want_stale=False)
        names = [s["name"] for s in m["shapes"]]
        assert names == [
            "head",
            "torso",
            "left_upper_arm",
            "left_forearm",
            "left_hand",
            "right_upper_arm",
            "right_forearm",
            "right_hand",
        ]
        assert m["base_frame"] and m["skeleton"] is not None and m["chest_yaw_source"] == "hands"
        assert (m["height_m"], m["margin_m"]) == (1.75, 0.05)
        # the newest sample's avatar by the pure core: the head and the measured hands do not
        # depend on the chest filter, so they match exactly; W -> robot_base by the frame graph
        # the operator holds still (the last pose, restamped): every avatar from then on has
        # that head and those hands
        hold = asyncio.ensure_future(held(op, last, 1.0))
        await asyncio.sleep(0.3)
        wire_msg = await next_avatar(sub, want_stale=False)
        assert wire_msg["base_frame"], "the avatar lost robot_base while the headset streamed"
        await hold
        m = AvatarMessage.model_validate(wire_msg)
        svc = d.services["avatar"]
        # the Foxglove view draws the same shapes in W (a capsule: a cylinder and two spheres)
        view: Any = d.services["foxglove"]
        view.follow_pipelines()
        drawn = scene_decoder().FromString(view._entities["avatar"]).entities[0]
        state = svc.state  # type: ignore[attr-defined]
        assert drawn.frame_id == "W" and len(drawn.spheres) == 2 * len(state.shapes)
        radii = sorted(round(s.size.x / 2, 9) for s in drawn.spheres)
        assert radii == sorted(round(s.radius, 9) for s in state.shapes for _ in (0, 1))
        msg = HmdPose.model_validate(last)
        core = avatar_from_hmd(
            matrix_of(msg.head),
            _hand(msg.left, "left"),
            _hand(msg.right, "right"),
            BodyDimensions.for_height(1.75, 0.05),
        )
        wire = {s.name: s for s in m.shapes}
        # the base points are the W points through one rigid robot_base <- W, the graph's at the
        # sample's time (the chain runs through the tracked headset marker; its rotation pairs
        # headset and tracker samples of different instants while the head moves, so only the
        # position is compared with the graph's value read during the stream)
        pts = np.array([p for s in m.shapes for p in s.points])
        pts_base = np.array([p for s in m.shapes for p in (s.points_base or [])])
        assert pts_base.shape == pts.shape
        T_base_W, residual = rigid_fit(pts, pts_base)
        assert residual < 1e-6
        np.testing.assert_allclose(T_base_W[:3, 3], T_graph[:3, 3], atol=0.01)
        for name in ("head", "left_hand", "right_hand"):
            ref = next(s for s in core.shapes if s.name == name)
            got = wire[name]
            assert got.radius == pytest.approx(ref.radius, abs=1e-9)
            np.testing.assert_allclose(got.points[0], ref.a, atol=1e-9)
            np.testing.assert_allclose(got.points[-1], ref.b, atol=1e-9)
            assert got.points_base is not None
            np.testing.assert_allclose(
                got.points_base[0], (T_base_W @ np.append(ref.a, 1.0))[:3], atol=1e-6
            )
        # the headset stops: within the budget the avatar becomes the conservative volume
        m = await next_avatar(sub, want_stale=True, timeout=3.0)
        assert len(m["shapes"]) == 1 and m["shapes"][0]["name"] == "conservative"
        assert "old" in m["reason"] and m.get("skeleton") is None and m["age_s"] >= 0.2
        vol = conservative_volume(matrix_of(msg.head), BodyDimensions.for_height(1.75, 0.05))
        cons = m["shapes"][0]
        assert cons["radius"] == pytest.approx(vol.radius, abs=1e-9)
        np.testing.assert_allclose(cons["points"], [vol.a, vol.b], atol=1e-9)
        # every shape the operator had lies inside the volume
        for s in core.shapes:
            for p in (s.a, s.b):
                axis = np.asarray(vol.b) - np.asarray(vol.a)
                u = axis / np.linalg.norm(axis)
                off = p - vol.a
                assert np.linalg.norm(off - (off @ u) * u) + s.radius <= vol.radius + 1e-9
        status = svc.status()  # type: ignore[attr-defined]
        assert status.state == "stale" and status.counters["computed"] >= 10
        assert status.counters["rejected"] == 0


def test_the_service_is_listed_after_the_hmd_and_before_execution() -> None:
    from server.services import SERVICES

    names = [s.name for s in SERVICES]
    assert names.index("hmd") < names.index("avatar") < names.index("execution")
    assert names.index("avatar") < names.index("planning")
