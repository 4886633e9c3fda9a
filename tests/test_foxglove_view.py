"""The Foxglove live view: messages, the served URDF and layout, and a ws-protocol client against a
running daemon.

The client below is written from the Foxglove WebSocket protocol, not with the SDK: JSON text
frames carry ``op`` (``serverInfo``, ``advertise``, ``status``; the client sends ``subscribe``
``{subscriptions: [{id, channelId}]}`` and ``fetchAsset`` ``{uri, requestId}``); binary frames
start with a one-byte opcode, integers little-endian: 0x01 message data = ``u32 subscription id,
u64 log time (ns), payload``; 0x04 fetch-asset response = ``u32 request id, u8 status (0 ok),
u32 error length, error, data``. A channel's payload is protobuf when it advertises
``encoding: protobuf``; its ``schema`` is then a base64 ``FileDescriptorSet`` and ``schemaName``
the message's full name, from which google.protobuf builds the decoder.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import itertools
import json
import socket
import struct
import time
import xml.etree.ElementTree as ET
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from pydantic import ValidationError

from server import transforms as tf
from server.frames import FrameGraph
from server.navigation.instruments import DrillInjector, Figure8Coil, instrument_mesh
from server.navigation.loaders import load_builtin
from server.services.foxglove import (
    LAYOUT_FILE,
    URDF_URI,
    FoxgloveConfig,
    FoxgloveService,
    QuatCache,
    SceneInputError,
    TcpTrace,
    capsules_entity,
    frame_transforms,
    instrument_scene,
    layout_json,
    line_entity,
    ray_entity,
    served_urdf,
    target_entity,
)
from tests import robot_rig as rig
from tests.conftest import MakeDaemon
from tests.robot_rig import SIMULATED
from tests.waiting import until

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
FOXGLOVE = {"services.foxglove.enabled": True, "services.foxglove.port": 0}


# -- a ws-protocol client ------------------------------------------------------------------------
def decoder(channel: dict[str, Any]) -> Any:
    """The protobuf message class of an advertised channel, from its FileDescriptorSet."""
    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


class WsClient:
    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.info: dict[str, Any] = {}
        self.channels: dict[str, dict[str, Any]] = {}  # by topic
        self.texts: list[dict[str, Any]] = []
        self._subs: dict[int, Any] = {}  # subscription id -> decoder
        self._topics: dict[int, str] = {}
        self._next = 1

    @classmethod
    @contextlib.asynccontextmanager
    async def connect(cls, port: int) -> AsyncIterator[WsClient]:
        async with websockets.connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=SUBPROTOCOLS,
            max_size=1 << 26,  # type: ignore[list-item]
        ) as ws:
            c = cls(ws)
            c.info = json.loads(await asyncio.wait_for(ws.recv(), 10.0))
            assert c.info["op"] == "serverInfo"
            yield c

    async def _text(self, data: str) -> None:
        msg = json.loads(data)
        self.texts.append(msg)
        if msg["op"] == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["topic"]] = ch

    async def recv(self) -> bytes | None:
        """The next frame: a binary frame's bytes, or None after handling a text frame (callers
        bound the wait)."""
        data = await self.ws.recv()
        if isinstance(data, str):
            await self._text(data)
            return None
        assert isinstance(data, bytes)
        return data

    async def wait_channels(self, *topics: str) -> None:
        async with asyncio.timeout(10.0):
            while not set(topics) <= set(self.channels):
                await self.recv()

    async def subscribe(self, topic: str) -> None:
        sid, self._next = self._next, self._next + 1
        self._subs[sid] = decoder(self.channels[topic])
        self._topics[sid] = topic
        sub = {"op": "subscribe", "subscriptions": [{"id": sid, "channelId": 0}]}
        sub["subscriptions"][0]["channelId"] = self.channels[topic]["id"]
        await self.ws.send(json.dumps(sub))

    async def message(
        self, topic: str, timeout: float = 10.0, where: Any = None, after_ns: int = 0
    ) -> Any:
        """The next decoded message on ``topic`` (logged after ``after_ns``, Unix ns, and that
        ``where(msg)`` accepts)."""
        async with asyncio.timeout(timeout):
            while True:
                data = await self.recv()
                if data is None or data[0] != 0x01:
                    continue
                sid, log_time = struct.unpack_from("<IQ", data, 1)
                if self._topics.get(sid) != topic or log_time <= after_ns:
                    continue
                assert abs(log_time / 1e9 - time.time()) < 60.0  # Unix ns
                msg = self._subs[sid].FromString(data[13:])
                if where is None or where(msg):
                    return msg

    async def fetch_asset(self, uri: str, request_id: int = 9) -> tuple[int, bytes]:
        await self.ws.send(json.dumps({"op": "fetchAsset", "uri": uri, "requestId": request_id}))
        async with asyncio.timeout(10.0):
            while True:
                data = await self.recv()
                if data is None or data[0] != 0x04:
                    continue
                rid, status, n = struct.unpack_from("<IBI", data, 1)
                if rid == request_id:
                    return status, data[10 + n :] if status == 0 else data[10 : 10 + n]


def _service(d: Any) -> FoxgloveService:
    s = d.services["foxglove"]
    assert isinstance(s, FoxgloveService)
    return s


def _unix_now() -> float:
    return time.time()


def _stamp(ts: Any) -> float:
    return float(ts.seconds) + ts.nanos * 1e-9


# -- invalid inputs ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "bad",
    [{"port": 70000}, {"rate_hz": 0.0}, {"rate_hz": 500.0}, {"anatomy": "brain"}, {"colour": 1}],
)
def test_bad_config_is_refused(bad: dict[str, Any]) -> None:
    with pytest.raises(ValidationError):
        FoxgloveConfig.model_validate(bad)


def test_defaults_are_off_on_the_loopback_at_the_foxglove_port() -> None:
    c = FoxgloveConfig()
    assert (c.enabled, c.host, c.port, c.rate_hz) == (False, "127.0.0.1", 8765, 30.0)


@pytest.mark.parametrize(
    ("make", "why"),
    [
        (lambda: line_entity("trajectory", [[0, 0, 0]], "N", 0.0, (1, 1, 1, 1)), "N >= 2"),
        (lambda: line_entity("trajectory", [[0, 0], [1, 1]], "N", 0.0, (1, 1, 1, 1)), "points"),
        (
            lambda: line_entity("tcp_path", [[0, 0, 0], [np.nan, 0, 0]], "N", 0.0, (1, 1, 1, 1)),
            "not finite",
        ),
        (lambda: ray_entity([0, 0, 0], [0, 0, 0], 0.3, "MRI", 0.0), "needs a direction"),
        (lambda: ray_entity([0, 0, 0], [0, 0, 1], -1.0, "MRI", 0.0), "positive"),
        (lambda: capsules_entity([([0, 0, 0], [0, 0, 1], 0.0)], "N", 0.0), "radius"),
        (lambda: capsules_entity([([0, 0, np.inf], [0, 0, 1], 0.1)], "N", 0.0), "not finite"),
        (lambda: target_entity(np.diag([2.0, 1, 1, 1]), "MRI", 0.0), "target"),
    ],
)
def test_a_hook_refuses_what_it_cannot_draw(make: Any, why: str) -> None:
    with pytest.raises(SceneInputError, match=why):
        make()


def test_a_tcp_trace_refuses_bad_bounds_and_positions() -> None:
    with pytest.raises(ValueError, match="at least 2"):
        TcpTrace(max_points=1)
    with pytest.raises(ValueError, match="min_step_m"):
        TcpTrace(min_step_m=-0.001)
    tr = TcpTrace("p")
    tr.add([0.1, 0.2, 0.3])
    for bad, why in (([np.nan, 0, 0], "not finite"), ([0, 0], "3 coordinates")):
        with pytest.raises(SceneInputError, match=why):
            tr.add(bad)
    assert len(tr) == 1 and tr.version == 1  # nothing changed


# -- synthetic ground truth ----------------------------------------------------------------------
def _decode(msg: Any) -> Any:
    """A message built with the SDK, decoded from its bytes with the advertised schema."""
    from foxglove.messages import FrameTransforms

    schema = FrameTransforms.get_schema()
    channel = {
        "encoding": "protobuf",
        "schemaEncoding": schema.encoding,
        "schemaName": schema.name,
        "schema": base64.b64encode(schema.data).decode(),
    }
    return decoder(channel).FromString(msg.encode())


def test_every_edge_is_sent_with_its_pose_and_stamp() -> None:
    rng = np.random.default_rng(15)
    g = FrameGraph(clock=lambda: 100.0)
    truth = {}
    for i in range(20):
        q = rng.normal(size=4)
        T = tf.from_pos_quat(rng.uniform(-2, 2, size=3), q / np.linalg.norm(q))
        parent, child = ("N" if i == 0 else f"F{i - 1}"), f"F{i}"
        static = i % 3 == 0
        g.set(parent, child, T, stamp=90.0 + i, static=static)
        truth[(parent, child)] = (T, static, 90.0 + i)
    cache = QuatCache()
    for _ in range(2):  # the second time from the cache: the same answer
        msg = _decode(frame_transforms(g.edges(), lambda s: s + 1e9, 100.0, True, cache))
        assert len(msg.transforms) == 21
        for t in msg.transforms[:20]:
            T, static, stamp = truth[(t.parent_frame_id, t.child_frame_id)]
            r, q = t.translation, t.rotation
            T_wire = tf.from_pos_quat([r.x, r.y, r.z], [q.x, q.y, q.z, q.w])
            assert np.allclose(T_wire, T, atol=1e-12)
            assert _stamp(t.timestamp) == pytest.approx(1e9 + (100.0 if static else stamp))
        root = msg.transforms[20]
        assert (root.parent_frame_id, root.child_frame_id) == ("robot_base", "iiwa_link_0")


def test_the_served_urdf_draws_every_capsule_under_prefixed_links() -> None:
    import pinocchio as pin

    root = ET.fromstring(served_urdf())
    links = [link.get("name") for link in root.iter("link")]
    assert links[0] == "iiwa_link_0" and links[-1] == "iiwa_flange"
    assert all(str(n).startswith("iiwa_") for n in links)
    joints = {j.get("name"): j for j in root.iter("joint")}
    assert [f"A{i}" for i in range(1, 8)] == [n for n in joints if n != "flange_joint"]
    for link in root.iter("link"):
        cols = link.findall("collision")
        assert len(link.findall("visual")) == 3 * len(cols)  # cylinder + two cap spheres each
    # cross-check: the served model has the original's kinematics (Pinocchio reads both)
    original = pin.buildModelFromXML(
        (
            Path(__file__).resolve().parents[1] / "devices/iiwa/description/lbr_iiwa7_r800.urdf"
        ).read_text()
    )
    served = pin.buildModelFromXML(served_urdf().decode())
    q = np.random.default_rng(3).uniform(-1, 1, original.nq)
    d1, d2 = original.createData(), served.createData()
    pin.framesForwardKinematics(original, d1, q)
    pin.framesForwardKinematics(served, d2, q)
    T1 = d1.oMf[original.getFrameId("flange")].homogeneous
    T2 = d2.oMf[served.getFrameId("iiwa_flange")].homogeneous
    assert np.allclose(T1, T2, atol=1e-12)
    # each cap sphere sits on its capsule's axis, half the straight length from the centre
    link1 = next(lk for lk in root.iter("link") if lk.get("name") == "iiwa_link_1")
    vis = link1.findall("visual")
    c = np.array([float(v) for v in vis[0].find("origin").get("xyz").split()])  # type: ignore[union-attr]
    ends = [np.array([float(v) for v in s.find("origin").get("xyz").split()]) for s in vis[1:]]  # type: ignore[union-attr]
    length = float(link1.find("collision/geometry/cylinder").get("length"))  # type: ignore[union-attr,arg-type]
    assert np.allclose((ends[0] + ends[1]) / 2, c, atol=1e-9)
    assert np.linalg.norm(ends[1] - ends[0]) == pytest.approx(length, abs=1e-9)


def test_capsules_and_the_target_are_placed_where_asked() -> None:
    rng = np.random.default_rng(7)
    a, b = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
    e = capsules_entity([(a, b, 0.05)], "N", 0.0)
    from foxglove.messages import SceneUpdate

    schema = SceneUpdate.get_schema()
    cls = decoder(
        {
            "encoding": "protobuf",
            "schemaEncoding": "protobuf",
            "schemaName": schema.name,
            "schema": base64.b64encode(schema.data).decode(),
        }
    )
    ent = cls.FromString(SceneUpdate(entities=[e]).encode()).entities[0]
    cyl = ent.cylinders[0]
    p, q = cyl.pose.position, cyl.pose.orientation
    T = tf.from_pos_quat([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])
    assert np.allclose(T[:3, 3], (a + b) / 2, atol=1e-12)
    axis = (b - a) / np.linalg.norm(b - a)
    assert np.allclose(T[:3, 2], axis, atol=1e-12)  # the cylinder's z axis runs a -> b
    assert cyl.size.z == pytest.approx(np.linalg.norm(b - a)) and cyl.size.x == pytest.approx(0.1)
    centres = [[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in ent.spheres]
    assert np.allclose(centres, [a, b], atol=1e-12)
    target = tf.translation(0.01, 0.02, 0.03) @ tf.rot_axis((1, 1, 0), 0.4)
    ent = cls.FromString(SceneUpdate(entities=[target_entity(target, "MRI", 0.0)]).encode())
    arrow = ent.entities[0].arrows[0]
    p, q = arrow.pose.position, arrow.pose.orientation
    Ta = tf.from_pos_quat([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])
    assert np.allclose(Ta[:3, 0], target[:3, 2], atol=1e-12)  # the arrow (+x) along target z
    assert np.allclose(Ta[:3, 3], target[:3, 3], atol=1e-12)


def _scene_class() -> Any:
    from foxglove.messages import SceneUpdate

    schema = SceneUpdate.get_schema()
    return decoder(
        {
            "encoding": "protobuf",
            "schemaEncoding": "protobuf",
            "schemaName": schema.name,
            "schema": base64.b64encode(schema.data).decode(),
        }
    )


def _pose_of(pose: Any) -> np.ndarray:
    p, q = pose.position, pose.orientation
    return tf.from_pos_quat([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])


def _transform_of(t: Any) -> np.ndarray:
    r, q = t.translation, t.rotation
    return tf.from_pos_quat([r.x, r.y, r.z], [q.x, q.y, q.z, q.w])


def _vertices(tri: Any) -> np.ndarray:
    return np.array([[p.x, p.y, p.z] for p in tri.points])


@pytest.mark.parametrize(
    "instrument",
    [
        Figure8Coil(T_flange_tcp=tf.translation(0.01, 0.0, 0.12) @ tf.rot_axis((0, 0, 1), 0.3)),
        DrillInjector(),
    ],
)
def test_the_instrument_is_drawn_on_the_flange_and_translucent_at_the_target(
    instrument: Any,
) -> None:
    cls = _scene_class()
    mounted, preview = (cls.FromString(b).entities[0] for b in instrument_scene(instrument, 0.0))
    mesh = instrument_mesh(instrument)
    assert (mounted.id, mounted.frame_id) == ("instrument", "flange")
    assert (preview.id, preview.frame_id) == ("instrument_preview", "instrument_target")
    for ent, T in ((mounted, instrument.T_flange_tcp), (preview, np.eye(4))):
        assert ent.frame_locked  # follows its frame on /tf (the flange moves; so does a target)
        (tri,) = ent.triangles
        assert np.allclose(_pose_of(tri.pose), T, atol=1e-12)
        assert np.allclose(_vertices(tri), mesh.vertices, atol=1e-12)  # metres, in tool_tcp
        assert list(tri.indices) == mesh.faces.reshape(-1).tolist()
        assert [(m.key, m.value) for m in ent.metadata] == [("instrument", instrument.name)]
    assert mounted.triangles[0].color.a == 1.0 and 0.0 < preview.triangles[0].color.a < 0.5
    if isinstance(instrument, Figure8Coil):  # the coil's 2 x 45 mm wings, 90 mm apart
        assert np.ptp(_vertices(preview.triangles[0])[:, 0]) == pytest.approx(0.18, abs=1e-9)


def test_a_tcp_trace_keeps_the_whole_path_within_its_bound() -> None:
    tr = TcpTrace("plan", max_points=10, min_step_m=0.001)
    assert tr.add([0.0, 0.0, 0.0]) and len(tr) == 1
    assert not tr.add([0.0005, 0.0, 0.0])  # within a millimetre of the last: at rest, dropped
    line = np.column_stack([np.linspace(0.0, 1.0, 101), np.zeros(101), np.zeros(101)])
    for p in line[1:]:
        assert tr.add(p)
        assert 2 <= len(tr) <= 10
    pts = tr.points
    assert np.allclose(pts[0], line[0]) and np.allclose(pts[-1], line[-1])  # ends kept
    assert np.all(np.diff(pts[:, 0]) > 0)  # in order, thinned, never reshuffled
    assert tr.version == 101 and "plan open points=" in repr(tr)


def test_the_saved_layout_is_the_generated_one() -> None:
    assert LAYOUT_FILE.read_text() == layout_json(), "rewrite it with layout_json()"
    saved = json.loads(LAYOUT_FILE.read_text())
    three_d = saved["configById"]["3D!ramsd"]
    assert three_d["followTf"] == three_d["fixedFrame"] == "N"
    assert three_d["scene"]["transforms"]["visible"] and "/scene" in three_d["topics"]
    urdf = three_d["layers"]["iiwa"]
    assert (urdf["layerId"], urdf["url"], urdf["jointStatesTopic"]) == (
        "foxglove.Urdf",
        URDF_URI,
        "/joint_states",
    )
    assert saved["configById"]["Log!ramsd"]["topicToRender"] == "/log"
    assert "RawMessages!ramsd" in saved["configById"]


# -- against a running daemon --------------------------------------------------------------------
async def test_a_foxglove_client_sees_frames_joints_urdf_and_health(
    make_daemon: MakeDaemon,
) -> None:
    d = await make_daemon(**SIMULATED, **FOXGLOVE, **{"services.foxglove.anatomy": "none"})
    fox = _service(d)
    iiwa: Any = d.devices["iiwa"]
    await until(lambda: d.frames.edge("N", "O_clicker") is not None, 15.0, "the clicker marker")
    await until(lambda: iiwa.latest() is not None, 15.0, "the robot's first state")
    async with WsClient.connect(fox.port) as c:
        assert c.ws.subprotocol == "foxglove.sdk.v1"  # the SDK's name for ws-protocol v1
        assert "assets" in c.info["capabilities"]
        await c.wait_channels("/tf", "/joint_states", "/scene", "/log")
        names = {t: c.channels[t]["schemaName"] for t in c.channels}
        assert names == {
            "/tf": "foxglove.FrameTransforms",
            "/joint_states": "foxglove.JointStates",
            "/scene": "foxglove.SceneUpdate",
            "/log": "foxglove.Log",
        }
        for topic in ("/tf", "/joint_states", "/log"):
            await c.subscribe(topic)

        def has_clicker(m: Any) -> bool:
            return any(t.child_frame_id == "O_clicker" for t in m.transforms)

        msg = await c.message("/tf", where=has_clicker)
        (t,) = [t for t in msg.transforms if t.child_frame_id == "O_clicker"]
        assert t.parent_frame_id == "N"
        r, q = t.translation, t.rotation
        T_wire = tf.from_pos_quat([r.x, r.y, r.z], [q.x, q.y, q.z, q.w])
        # the very sample of the frame graph with that stamp (the graph keeps 2 s of history)
        (sample,) = [
            s
            for s in d.frames.history("N", "O_clicker")
            if abs(fox._unix(s.stamp) - _stamp(t.timestamp)) < 1e-6
        ]
        assert np.allclose(T_wire, sample.T, atol=1e-9)
        assert abs(_stamp(t.timestamp) - _unix_now()) < 5.0
        # and the simulated truth within the tracker's noise: 0.25 mm RMS (0.5 mm when the
        # marker is partly hidden), so 3 mm is 6 of the worse case's RMS
        assert d.world is not None
        truth = {(p, c): T for p, c, T in d.world.truth_edges()}[("N", "O_clicker")]
        assert np.allclose(T_wire[:3, 3], truth[:3, 3], atol=3e-3)
        assert np.allclose(T_wire[:3, :3], truth[:3, :3], atol=0.02)
        assert any(t.child_frame_id == "iiwa_link_0" for t in msg.transforms)

        js = await c.message("/joint_states")
        assert [j.name for j in js.joints] == [f"A{i}" for i in range(1, 8)]
        # the robot holds still; the simulator adds 1e-6 rad (std) to each measured joint, so two
        # samples differ by 1.4e-6 rad (std): 1e-5 rad is over 7 standard deviations
        q_wire = [j.position for j in js.joints]
        assert np.allclose(q_wire, iiwa.latest().snapshot.q, atol=1e-5)
        assert np.allclose(q_wire, d.world.joint_positions(), atol=1e-5)  # the simulated truth

        status, urdf = await c.fetch_asset(URDF_URI)
        assert status == 0 and ET.fromstring(urdf).get("name") == "lbr_iiwa7_r800"
        status, err = await c.fetch_asset("package://ramsd/none.stl", request_id=10)
        assert status == 1 and err

        # health: one line per device on the first poll, then only on change
        seen: set[str] = set()
        async with asyncio.timeout(10.0):
            while not {"ndi", "iiwa"} <= seen:
                seen.add((await c.message("/log")).name)
        fox.health()
        n = fox.counters["logs"]
        fox.health()  # nothing changed since the call before: no line
        assert fox.counters["logs"] == n
        fox.alert("warning", "tracking_deviation", "TCP 3 mm off its plan")
        line = await c.message("/log", where=lambda m: m.name == "alert")
        assert line.message == "tracking_deviation: TCP 3 mm off its plan" and line.level == 3

        # a hook's entity arrives on /scene, and is sent again to a later subscriber
        await c.subscribe("/scene")
        await until(lambda: "/scene" in {t for _, t in fox._subs}, 5.0, "the subscription")
        path = np.random.default_rng(5).uniform(-0.5, 0.5, size=(12, 3))
        fox.show_trajectory(path)
        # (the view also draws what the pipelines hold, e.g. the clicker's ray: wait for this one)
        up = await c.message(
            "/scene", where=lambda m: any(e.id == "trajectory" for e in m.entities)
        )
        (ent,) = [e for e in up.entities if e.id == "trajectory"]
        assert ent.frame_id == "robot_base"
        pts = [[p.x, p.y, p.z] for p in ent.lines[0].points]
        assert np.allclose(pts, path, atol=1e-12)
        fox.clear("trajectory")
        up = await c.message(
            "/scene", where=lambda m: any(d.id == "trajectory" for d in m.deletions)
        )
    assert fox.counters["errors"] == 0 and fox.status().ok


async def test_a_port_in_use_is_a_service_fault_and_the_daemon_serves(
    make_daemon: MakeDaemon,
) -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        d = await make_daemon(**{"services.foxglove.enabled": True, "services.foxglove.port": port})
        assert "foxglove" not in d.services and d.service_faults["foxglove"]
        health = {h.name: h for h in d.service_health()}
        assert health["foxglove"].state == "unavailable" and not health["foxglove"].ok


async def test_a_client_with_the_old_name_only_is_refused(make_daemon: MakeDaemon) -> None:
    d = await make_daemon(**FOXGLOVE, **{"services.foxglove.anatomy": "none"})
    port = _service(d).port
    with pytest.raises(websockets.InvalidStatus) as e:
        async with websockets.connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=["foxglove.websocket.v1"],  # type: ignore[list-item]
        ):
            pass
    assert e.value.response.status_code == 400


async def test_garbage_is_refused_and_the_others_keep_streaming(make_daemon: MakeDaemon) -> None:
    d = await make_daemon(**{"devices.ndi.mode": "simulated"}, **FOXGLOVE)
    await until(lambda: d.frames.edge("N", "O_clicker") is not None, 15.0, "the clicker marker")
    port = _service(d).port
    async with WsClient.connect(port) as good:
        await good.wait_channels("/tf")
        await good.subscribe("/tf")
        await good.message("/tf")
        # a protocol message that is not JSON, an unknown binary opcode: a status error each
        async with WsClient.connect(port) as bad:
            await bad.ws.send("{not json")
            await bad.ws.send(b"\x07garbage")
            async with asyncio.timeout(5.0):
                while len([m for m in bad.texts if m["op"] == "status"]) < 2:
                    await bad.recv()
            errors = [m for m in bad.texts if m["op"] == "status"]
            assert all(m["level"] == 2 for m in errors)
        # bytes that are not WebSocket frames: the connection is closed
        r, w = await asyncio.open_connection("127.0.0.1", port)
        w.write(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n")
        w.write(b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n")
        w.write(b"Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n")
        await w.drain()
        head = await asyncio.wait_for(r.readuntil(b"\r\n\r\n"), 5.0)
        assert head.startswith(b"HTTP/1.1 101")
        w.write(b"\xff" * 64)  # an unmasked frame with a reserved opcode
        await w.drain()
        async with asyncio.timeout(5.0):  # closed: end of stream, or a reset
            with contextlib.suppress(ConnectionError):
                while await r.read(65536):
                    pass
        w.close()
        raw = socket.create_connection(("127.0.0.1", port))
        raw.settimeout(5.0)
        with contextlib.suppress(ConnectionError):  # closed: end of stream, or a reset
            raw.sendall(b"\x00\x01 not http at all\r\n\r\n")
            while raw.recv(65536):
                pass
        raw.close()
        # the first client still streams: a transform logged after all that arrives
        await good.message("/tf", after_ns=time.time_ns())
        assert repr(_service(d)).startswith(f"<FoxgloveService ws://127.0.0.1:{port} SERVING")


async def test_the_anatomy_arrives_as_one_triangle_list(make_daemon: MakeDaemon) -> None:
    d = await make_daemon(**FOXGLOVE)
    fox = _service(d)
    async with WsClient.connect(fox.port) as c:
        await c.wait_channels("/scene")
        await c.subscribe("/scene")
        up = await c.message("/scene", timeout=60.0, where=lambda m: bool(m.entities))
    ent = up.entities[0]
    assert (ent.id, ent.frame_id) == ("anatomy", "MRI")
    (tri,) = ent.triangles
    mesh = load_builtin("head")
    assert len(tri.points) == len(mesh.vertices) and len(tri.indices) == 3 * len(mesh.faces)
    head = np.array([[p.x, p.y, p.z] for p in tri.points[:100]])
    assert np.allclose(head, mesh.vertices[:100], atol=1e-12)  # metres, float64 on the wire
    assert np.array_equal(np.asarray(tri.indices[:300]), mesh.faces[:100].reshape(-1))


async def test_the_target_and_the_clicker_ray_follow_navigation(make_daemon: MakeDaemon) -> None:
    d = await make_daemon(
        **{"devices.ndi.mode": "simulated"}, **FOXGLOVE, **{"services.foxglove.anatomy": "none"}
    )
    fox = _service(d)
    nav: Any = d.services["navigation"]
    await until(lambda: nav.status().state == "ready", 30.0, "the anatomy")
    await until(lambda: nav.probe_ray() is not None, 15.0, "the clicker's ray")
    async with WsClient.connect(fox.port) as c:
        await c.wait_channels("/scene")
        await c.subscribe("/scene")

        def entity(name: str) -> Any:
            def has(m: Any) -> bool:
                return any(e.id == name for e in m.entities)

            return has

        up = await c.message("/scene", timeout=20.0, where=entity("clicker_ray"))
        (ray,) = [e for e in up.entities if e.id == "clicker_ray"]
        assert ray.frame_id == "MRI"
        origin, direction, _ = nav.probe_ray()  # a later reading: within the tracker noise
        (line,) = ray.lines
        a, b = ([q.x, q.y, q.z] for q in line.points)
        assert np.allclose(a, origin, atol=5e-3)
        assert np.allclose(
            np.subtract(b, a) / np.linalg.norm(np.subtract(b, a)), direction, atol=0.02
        )
        # a target set over the protocol appears where the frame graph has it
        from clients.unity_stub.client import StubClient

        async with StubClient(port=d.port, name="op", role="operator") as op:
            await op.request({"type": "set_target", "name": "M1_hand_left"})
        up = await c.message("/scene", timeout=20.0, where=entity("target"))
        (tg,) = [e for e in up.entities if e.id == "target"]
        T = d.frames.get("MRI", "instrument_target").T
        pos = tg.spheres[0].pose.position
        assert tg.frame_id == "MRI"
        assert np.allclose([pos.x, pos.y, pos.z], T[:3, 3], atol=1e-9)


def _has(name: str) -> Any:
    def has(m: Any) -> bool:
        return any(e.id == name for e in m.entities)

    return has


def _entity(up: Any, name: str) -> Any:
    (ent,) = [e for e in up.entities if e.id == name]
    return ent


async def test_the_instrument_rides_the_flange_and_its_preview_sits_at_the_target(
    make_daemon: MakeDaemon,
) -> None:
    d = await make_daemon(**FOXGLOVE, **{"services.foxglove.anatomy": "none"})
    fox = _service(d)
    nav: Any = d.services["navigation"]
    coil = nav.instrument
    await until(lambda: nav.status().state == "ready", 30.0, "the anatomy")
    async with WsClient.connect(fox.port) as c:
        await c.wait_channels("/scene", "/tf")
        await c.subscribe("/scene")
        await c.subscribe("/tf")
        up = await c.message("/scene", timeout=60.0, where=_has("instrument"))
        ent = _entity(up, "instrument")
        assert ent.frame_id == "flange" and ent.frame_locked
        (tri,) = ent.triangles
        mesh = instrument_mesh(coil)
        assert len(tri.points) == len(mesh.vertices) and len(tri.indices) == 3 * len(mesh.faces)
        assert np.allclose(_pose_of(tri.pose), coil.T_flange_tcp, atol=1e-12)
        # the mount is in the frame graph too: /tf carries flange <- tool_tcp
        msg = await c.message(
            "/tf", where=lambda m: any(t.child_frame_id == "tool_tcp" for t in m.transforms)
        )
        (t,) = [t for t in msg.transforms if t.child_frame_id == "tool_tcp"]
        assert t.parent_frame_id == "flange"
        assert np.allclose(_transform_of(t), coil.T_flange_tcp, atol=1e-12)
        # no target, no preview; a target set over the protocol brings it, in the target's
        # frame, which /tf carries where navigation put it
        assert "instrument_preview" not in fox._entities
        from clients.unity_stub.client import StubClient

        async with StubClient(port=d.port, name="op", role="operator") as op:
            await op.request({"type": "set_target", "name": "M1_hand_left"})
            up = await c.message("/scene", timeout=20.0, where=_has("instrument_preview"))
            pv = _entity(up, "instrument_preview")
            assert pv.frame_id == "instrument_target" and pv.frame_locked
            assert 0.0 < pv.triangles[0].color.a < 1.0 and len(pv.triangles[0].points) == len(
                mesh.vertices
            )
            msg = await c.message(
                "/tf",
                where=lambda m: any(t.child_frame_id == "instrument_target" for t in m.transforms),
            )
            (t,) = [t for t in msg.transforms if t.child_frame_id == "instrument_target"]
            T = d.frames.get("MRI", "instrument_target").T
            assert t.parent_frame_id == "MRI" and np.allclose(_transform_of(t), T, atol=1e-9)
            await op.request({"type": "clear_target"})
            await c.message(
                "/scene", where=lambda m: any(x.id == "instrument_preview" for x in m.deletions)
            )
        # a later subscriber gets the instrument again
        async with WsClient.connect(fox.port) as late:
            await late.wait_channels("/scene")
            await late.subscribe("/scene")
            up = await late.message("/scene", timeout=20.0, where=_has("instrument"))
            assert _entity(up, "instrument").frame_id == "flange"
    assert fox.counters["errors"] == 0


def _polyline_distance(p: np.ndarray, line: np.ndarray) -> float:
    """The distance from point ``p`` to the polyline through ``line`` (N, 3)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(
        np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0, 1
    )
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))


async def _drawn_paths(c: WsClient, follow: asyncio.Task[Any]) -> list[np.ndarray]:
    """Each ``tcp_path`` drawing received while ``follow`` runs, and after it until a second
    passes without one (the trace's last sample, taken as the plan ended, may be on its way)."""
    paths: list[np.ndarray] = []
    quiet = False
    while not follow.done() or not quiet:
        try:
            up = await c.message("/scene", timeout=1.0, where=_has("tcp_path"))
        except TimeoutError:
            quiet = follow.done()
            continue
        ent = _entity(up, "tcp_path")
        assert ent.frame_id == "robot_base"
        assert (round(ent.lines[0].color.r, 3), round(ent.lines[0].color.g, 3)) == (1.0, 0.5)
        paths.append(np.array([[p.x, p.y, p.z] for p in ent.lines[0].points]))
    return paths


def _planned_tcp(preview: dict[str, Any], T_mount: np.ndarray) -> np.ndarray:
    """The preview's waypoints through the robot's kinematics and the instrument's mount."""
    from devices.iiwa.model import forward_kinematics

    return np.array([(forward_kinematics(w["q"]) @ T_mount)[:3, 3] for w in preview["waypoints"]])


def _check_growing(paths: list[np.ndarray]) -> None:
    """Each drawing is the one before plus new points (or the same again: the entities are
    sent again when a subscriber's scene is complete)."""
    assert len({len(p) for p in paths}) >= 5, f"only {len(paths)} drawings of the path"
    for before, after in itertools.pairwise(paths):
        assert len(after) >= len(before)
        assert np.array_equal(after[: len(before)], before)


def _check_on_plan(path: np.ndarray, planned: np.ndarray) -> None:
    """Each point on the planned TCP path: the simulated robot lags its commands along the
    path, not across it (measured: 0.03 mm off the polyline through the waypoints)."""
    worst = max(_polyline_distance(p, planned) for p in path)
    assert worst < 5e-4, f"the executed path strays {worst * 1e3:.2f} mm from the plan"
    assert np.linalg.norm(path[0] - planned[0]) < 5e-4


@pytest.mark.timeout(150)
async def test_the_executed_tcp_path_grows_while_a_move_runs(tmp_path: Path) -> None:
    from clients.unity_stub import motion
    from devices.iiwa.model import forward_kinematics

    cfg = {**FOXGLOVE, "services.foxglove.anatomy": "none"}
    async with rig.simulated_daemon(tmp_path, **cfg) as d, rig.operator(d.port) as op:
        fox = _service(d)
        T_mount = d.services["navigation"].instrument.T_flange_tcp  # type: ignore[attr-defined]
        world: Any = d.world
        async with WsClient.connect(fox.port) as c:
            await c.wait_channels("/scene")
            await c.subscribe("/scene")
            await until(lambda: "/scene" in {t for _, t in fox._subs}, 5.0, "the subscription")
            preview = await motion.move_to(op, named="park")
            await op.subscribe("execution")
            await motion.confirm(op, preview)
            follow = asyncio.create_task(motion.follow(op, preview["plan_id"], timeout=60.0))
            paths = await _drawn_paths(c, follow)
            assert follow.result()["state"] == "done"
            q_end = await rig.at_rest(lambda: np.asarray(world.joint_positions()))
            # it grew while the robot moved, along the plan, and ends where the robot stopped
            _check_growing(paths)
            _check_on_plan(paths[-1], _planned_tcp(preview, T_mount))
            goal = (forward_kinematics(q_end) @ T_mount)[:3, 3]
            assert np.linalg.norm(paths[-1][-1] - goal) < 1e-3
            # it stays drawn after the move (a new subscriber gets it too) ...
            assert "tcp_path" in fox._entities
            # ... until a new plan is previewed: that plan's path is not this one
            back = await motion.move_to(op, joints=[0.0, 0.5, 0.0, -1.2, 0.0, 0.9, 0.0])
            await c.message(
                "/scene", timeout=20.0, where=lambda m: any(x.id == "tcp_path" for x in m.deletions)
            )
            assert "tcp_path" not in fox._entities
            # executing it draws its own path, from where the first one ended
            await motion.confirm(op, back)
            follow = asyncio.create_task(motion.follow(op, back["plan_id"], timeout=60.0))
            again = await _drawn_paths(c, follow)
            assert follow.result()["state"] == "done"
            _check_growing(again)
            _check_on_plan(again[-1], _planned_tcp(back, T_mount))
            assert np.linalg.norm(again[-1][0] - goal) < 1e-3
        assert fox.counters["errors"] == 0
