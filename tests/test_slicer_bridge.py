"""The 3D Slicer bridge: OpenIGTLink framing and validation, and the bridge against pyigtl's client.

OpenIGTLink: a 58-byte big-endian header (version u16, type char[12], device name char[20],
timestamp u32 s + u32 fraction, body size u64, CRC-64 ECMA-182 of the body u64), then the body.
A TRANSFORM body is 12 big-endian float32: the rotation column by column, then the translation
in millimetres.
"""

from __future__ import annotations

import asyncio
import struct
import time
from typing import Any

import numpy as np
import pyigtl
import pytest
from pyigtl.messages import CRC64

from clients.unity_stub.client import StubClient, StubError
from server import transforms as tf
from server.igtl import (
    HEADER,
    IgtlDecoder,
    IgtlError,
    StatusMessage,
    from_igtl_matrix,
    polydata_message,
    status_message,
    transform_message,
)
from server.navigation.instruments import DrillInjector, Figure8Coil, coil_mesh
from server.navigation.loaders import load_builtin
from server.services.slicer import SlicerService
from tests.conftest import MakeDaemon
from tests.robot_rig import SIMULATED, robot_ready
from tests.waiting import until

SIM_TRACKER = {"devices.ndi.mode": "simulated", "services.slicer.enabled": True}


def frame(mtype: str, name: str, body: bytes, version: int = 1, crc: int | None = None) -> bytes:
    """An OpenIGTLink message written from the standard's header layout (independent of pyigtl)."""
    c = CRC64(body) if crc is None else crc
    return HEADER.pack(version, mtype.encode(), name.encode(), 1, 0, len(body), c) + body


def transform_body(R: np.ndarray, t_mm: np.ndarray) -> bytes:
    return struct.pack(">12f", *R[:, 0], *R[:, 1], *R[:, 2], *t_mm)


# -- the codec ------------------------------------------------------------------------------------
def test_a_transform_is_sent_in_millimetres_in_the_standard_layout() -> None:
    T = tf.translation(0.1, -0.2, 0.3) @ tf.rot_axis((0, 0, 1), 0.5)
    data = transform_message("ClickerToTracker", T, 1700000000.25)
    version, mtype, name, sec, frac, size, crc = HEADER.unpack_from(data)
    assert (version, mtype.rstrip(b"\0"), name.rstrip(b"\0")) == (
        1,
        b"TRANSFORM",
        b"ClickerToTracker",
    )
    assert sec == 1700000000 and abs(frac / 2**32 - 0.25) < 1e-6
    body = data[HEADER.size :]
    assert size == len(body) == 48 and crc == CRC64(body)
    v = struct.unpack(">12f", body)
    R = np.array(v[:9]).reshape(3, 3).T  # column by column
    assert np.allclose(R, T[:3, :3], atol=1e-6) and np.allclose(v[9:], [100.0, -200.0, 300.0])


def test_the_decoder_reads_messages_split_anywhere() -> None:
    R = tf.rot_axis((1, 0, 0), 0.3)[:3, :3]
    data = frame("TRANSFORM", "Target", transform_body(R, np.array([1.0, 2.0, 3.0])))
    data += status_message("ndi", 1, "", "tracking", 5.0)
    d = IgtlDecoder()
    got = [r for b in data for r in d.feed(bytes([b]))]
    assert [(r.message_type, r.device_name) for r in got] == [
        ("TRANSFORM", "Target"),
        ("STATUS", "ndi"),
    ]
    T = from_igtl_matrix(np.asarray(got[0].message.matrix))  # type: ignore[union-attr]
    assert np.allclose(T[:3, 3], [0.001, 0.002, 0.003]) and np.allclose(T[:3, :3], R, atol=1e-6)
    st = got[1].message
    assert isinstance(st, StatusMessage) and (st.code, st.status) == (1, "tracking")
    assert d.buffered == 0


def test_unknown_types_are_skipped_whole() -> None:
    d = IgtlDecoder()
    got = d.feed(frame("IMAGE", "MRI", b"\x07" * 300) + frame("STRING", "x", b"\x00\x03\x00\x02hi"))
    assert got[0].message is None and got[0].message_type == "IMAGE"
    assert got[1].message is not None and got[1].message.string == "hi"  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("data", "fatal", "why"),
    [
        (frame("TRANSFORM", "T", b"\0" * 48, crc=12345), True, "CRC-64"),
        (frame("TRANSFORM", "T", b"\0" * 48, version=7), True, "header version 7"),
        (HEADER.pack(1, b"POLYDATA", b"x", 0, 0, 2**40, 0), True, "exceeds"),
        (frame("TRANSFORM", "T", b"\0" * 40), False, "expected 48"),
        (frame("POINT", "P", b"\0" * 100), False, "multiple of 136"),
    ],
)
def test_bad_input_is_a_typed_error(data: bytes, fatal: bool, why: str) -> None:
    with pytest.raises(IgtlError, match=why) as e:
        IgtlDecoder().feed(data)
    assert e.value.fatal is fatal


@pytest.mark.parametrize(
    ("M", "why"),
    [
        (np.diag([2.0, 1.0, 1.0, 1.0]), "orthonormal"),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), "right-handed"),
        (np.full((4, 4), np.nan), "finite"),
    ],
)
def test_a_received_transform_must_be_rigid(M: np.ndarray, why: str) -> None:
    with pytest.raises(IgtlError, match=why):
        from_igtl_matrix(M)


def test_a_mesh_is_sent_as_polydata_in_millimetres() -> None:
    v = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.02, 0], [0, 0, 0.03]], dtype=float)
    f = np.array([[0, 1, 2], [0, 1, 3]])
    data = polydata_message("Anatomy", v, f, 10.0)
    body = data[HEADER.size :]
    counts = struct.unpack_from(">10I", body)
    assert counts[0] == 4 and counts[5] == 2 and counts[6] == 4 * 8  # points, polygons, bytes
    pts = np.frombuffer(body[40 : 40 + 48], dtype=">f4").reshape(4, 3)
    assert np.allclose(pts, v * 1000)
    cells = np.frombuffer(body[88 : 88 + 32], dtype=">u4").reshape(2, 4)
    assert cells.tolist() == [[3, 0, 1, 2], [3, 0, 1, 3]]


def _polydata_points(body: bytes) -> np.ndarray:
    """A POLYDATA body's points (mm), read from the standard's layout: ten big-endian u32
    counts (points, vertices, vertex bytes, lines, line bytes, polygons, polygon bytes, strips,
    strip bytes, attributes), then the points as big-endian float32 x, y, z."""
    n = struct.unpack_from(">I", body)[0]
    return np.frombuffer(body, dtype=">f4", count=3 * n, offset=40).reshape(n, 3).astype(float)


def _polydata_triangles(body: bytes) -> np.ndarray:
    counts = struct.unpack_from(">10I", body)
    n_points, n_vertex_bytes, n_line_bytes, n_polys, n_poly_bytes = (
        counts[0],
        counts[2],
        counts[4],
        counts[5],
        counts[6],
    )
    offset = 40 + 12 * n_points + n_vertex_bytes + n_line_bytes
    cells = np.frombuffer(body, dtype=">u4", count=n_poly_bytes // 4, offset=offset)
    return cells.reshape(n_polys, 4).astype(np.int64)


# -- over TCP ------------------------------------------------------------------------------------
def _bridge(d: Any) -> SlicerService:
    s = d.services["slicer"]
    assert isinstance(s, SlicerService)
    return s


async def _tracking_bridge(make_daemon: MakeDaemon) -> tuple[Any, SlicerService]:
    """A daemon with the simulated tracker and the bridge (no mesh), the clicker in view."""
    d = await make_daemon(
        **SIM_TRACKER, **{"services.slicer.port": 0, "services.slicer.anatomy": "none"}
    )
    await until(lambda: d.frames.edge("N", "O_clicker") is not None, 10.0, "the clicker marker")
    return d, _bridge(d)


async def _wait_message(client: pyigtl.OpenIGTLinkClient, name: str) -> Any:
    return await asyncio.to_thread(client.wait_for_message, name, 10.0)


async def test_slicer_sees_the_tracked_tools_where_the_frame_graph_has_them(
    make_daemon: MakeDaemon,
) -> None:
    d, bridge = await _tracking_bridge(make_daemon)
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=bridge.port)
    try:
        target = tf.translation(0.012, -0.034, 0.056) @ tf.rot_axis((1, 2, 3), 0.7)
        d.frames.set("MRI", "instrument_target", target, static=True, source="test")
        msg = await _wait_message(client, "TargetToImage")
        assert msg is not None, "no TargetToImage from the bridge"
        M = np.asarray(msg.matrix)
        assert np.allclose(M[:3, :3], target[:3, :3], atol=1e-6)  # float32 on the wire
        assert np.allclose(M[:3, 3], [12.0, -34.0, 56.0], atol=1e-4)  # millimetres
        assert abs(msg.timestamp - time.time()) < 5.0  # Unix time on the wire
        tracked = await _wait_message(client, "ClickerToTracker")
        assert tracked is not None
        truth = d.frames.get("N", "O_clicker").T  # a later sample: within the tracker's noise
        assert np.allclose(np.asarray(tracked.matrix)[:3, 3], truth[:3, 3] * 1000, atol=3.0)
        reg = await _wait_message(client, "HeadToTracker")
        assert reg is not None
        # a target proposed from Slicer, in image coordinates (mm): recorded, nothing moves
        client.send_message(
            pyigtl.PointMessage(positions=[[10.0, -20.0, 30.0]], names=["M1"], device_name="Slicer")
        )
        await until(lambda: bridge.proposal is not None, 5.0, "the proposal")
        assert bridge.proposal is not None
        assert np.allclose(bridge.proposal.position, [0.010, -0.020, 0.030])
        assert "proposed by Slicer" in bridge.status().detail
        # a skewed transform is refused, the connection stays up and keeps streaming
        client.send_message(
            pyigtl.TransformMessage(np.diag([2.0, 1.0, 1.0, 1.0]), device_name="Bad")
        )
        await until(lambda: bridge.counters["refused"] >= 1, 5.0, "the refusal")
        before = bridge.counters["sent"]
        await until(lambda: bridge.counters["sent"] > before + 3, 5.0, "more transforms")
        assert np.allclose(bridge.proposal.position, [0.010, -0.020, 0.030])
    finally:
        client.stop()


async def _read_messages(
    port: int, until_types: set[str], timeout: float = 20.0, names: frozenset[str] = frozenset()
) -> list[Any]:
    """Messages from a fresh connection until each type (and each device name) has come."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    dec = IgtlDecoder()
    got: list[Any] = []
    try:
        async with asyncio.timeout(timeout):
            while (
                not until_types <= {r.message_type for r in got}
                or ("STATUS" in until_types and not any(r.device_name == "ndi" for r in got))
                or not names <= {r.device_name for r in got}
            ):
                data = await reader.read(1 << 20)
                assert data, "the bridge closed the connection"
                got.extend(dec.feed(data))
    finally:
        writer.close()
    return got


async def test_slicer_gets_the_anatomy_once_and_device_status(make_daemon: MakeDaemon) -> None:
    d = await make_daemon(**SIM_TRACKER, **{"services.slicer.port": 0})
    bridge = _bridge(d)
    got = await _read_messages(bridge.port, {"POLYDATA", "STATUS"}, timeout=60.0)
    # the anatomy once (the instrument's POLYDATA, under its own name, may come after it)
    meshes = [r for r in got if r.message_type == "POLYDATA" and r.device_name == "Anatomy"]
    assert len(meshes) == 1 and got.index(meshes[0]) == min(
        i for i, r in enumerate(got) if r.message_type == "POLYDATA"
    )
    counts = struct.unpack_from(">10I", meshes[0].body)
    mesh = load_builtin("head")
    assert (counts[0], counts[5]) == (len(mesh.vertices), len(mesh.faces))
    pts = np.frombuffer(meshes[0].body, dtype=">f4", count=30, offset=40).reshape(10, 3)
    assert np.allclose(pts, mesh.vertices[:10] * 1000, atol=1e-3)  # mm, float32
    ndi = [r.message for r in got if r.message_type == "STATUS" and r.device_name == "ndi"]
    assert ndi and ndi[0].code in (1, 13) and ndi[0].error_name


async def test_the_anatomy_follows_the_navigation_procedure(make_daemon: MakeDaemon) -> None:
    femur = {"services.navigation.procedure": "femoroplasty", "services.slicer.port": 0}
    d = await make_daemon(**{"services.slicer.enabled": True}, **femur)
    got = await _read_messages(
        _bridge(d).port, {"POLYDATA"}, timeout=60.0, names=frozenset({"Anatomy", "Instrument"})
    )
    (mesh_msg,) = [r for r in got if r.message_type == "POLYDATA" and r.device_name == "Anatomy"]
    counts = struct.unpack_from(">10I", mesh_msg.body)
    mesh = load_builtin("femur")  # what navigation loaded for femoroplasty, not the head
    assert (counts[0], counts[5]) == (len(mesh.vertices), len(mesh.faces))
    # and the instrument is the femoroplasty drill: a bit and a body along z (mm), no wings
    (inst,) = [r for r in got if r.message_type == "POLYDATA" and r.device_name == "Instrument"]
    drill = DrillInjector()
    pts = _polydata_points(inst.body)
    length_mm = 1000 * (drill.bit_length + drill.body_length)
    assert pts[:, 2].min() == pytest.approx(-length_mm, abs=0.01)
    assert pts[:, 2].max() == pytest.approx(0.0, abs=0.01)  # the bit's tip is the TCP
    assert np.ptp(pts[:, 0]) == pytest.approx(2000 * drill.body_radius, abs=0.01)


async def test_a_peer_sending_garbage_is_closed_and_the_others_keep_streaming(
    make_daemon: MakeDaemon,
) -> None:
    _, bridge = await _tracking_bridge(make_daemon)
    r_bad, w_bad = await asyncio.open_connection("127.0.0.1", bridge.port)
    w_bad.write(frame("TRANSFORM", "T", b"\0" * 48, crc=1))  # a checksum that does not match
    async with asyncio.timeout(10.0):
        rest = b""
        while True:
            chunk = await r_bad.read(65536)
            if not chunk:
                break
            rest += chunk
    statuses = [r for r in IgtlDecoder().feed(rest) if r.message_type == "STATUS"]
    assert any("CRC" in r.message.status for r in statuses)  # told why, then closed
    got = await _read_messages(bridge.port, {"TRANSFORM"})
    assert any(r.device_name == "ClickerToTracker" for r in got)
    assert bridge.counters["refused"] >= 1


async def test_a_point_from_slicer_becomes_the_target_only_by_the_lease_holder(
    make_daemon: MakeDaemon,
) -> None:
    d, bridge = await _tracking_bridge(make_daemon)
    nav = d.services["navigation"]
    await until(lambda: nav.status().state == "ready", 30.0, "the anatomy")  # type: ignore[attr-defined]
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=bridge.port)
    try:
        async with (
            StubClient(port=d.port, name="op", role="operator") as op,
            StubClient(port=d.port, name="other", role="operator") as other,
        ):
            targets = await op.subscribe("target")
            # a point on the scalp's top in image coordinates (mm); the head mesh's own vertex
            head = load_builtin("head")
            top = head.vertices[int(np.argmax(head.vertices[:, 2]))]
            client.send_message(
                pyigtl.PointMessage(positions=[list(top * 1000.0)], device_name="Fiducial")
            )
            m = await targets.next(timeout=10.0)
            while m.get("proposal") is None:
                m = await targets.next(timeout=10.0)
            assert m["proposal"]["source"] == "slicer:Fiducial"
            np.testing.assert_allclose(m["proposal"]["point"], top, atol=1e-6)
            assert m.get("target") is None  # nothing is set by the proposal itself
            accept = {"type": "set_target", "proposal": True}
            # not without the lease (the first operator got it at connect), not two ways at once
            await op.request({"type": "release_lease"})
            with pytest.raises(StubError) as e:
                await op.request(accept)
            assert e.value.code == "lease_held" and "nobody" in e.value.message
            await other.request({"type": "take_lease"})
            with pytest.raises(StubError) as e:
                await op.request(accept)
            assert e.value.code == "lease_held" and "other" in e.value.message
            await other.request({"type": "release_lease"})
            await op.request({"type": "take_lease"})
            with pytest.raises(StubError) as e:
                await op.request({**accept, "mri": [0.0, 0.0, 0.1]})
            assert e.value.code == "invalid_message"
            assert nav.targeting.target is None  # type: ignore[attr-defined]
            r = await op.request(accept)
            # the proposed point, snapped as an MRI target is (on the template head: the cortex)
            assert r["target"]["source"] == "mri" and r["target"]["surface"] == "cortex"
            np.testing.assert_allclose(r["target"]["requested"], top, atol=1e-6)
            # taken: gone from the topic, and cannot be accepted twice
            m = await targets.next(timeout=10.0)
            while m.get("proposal") is not None:
                m = await targets.next(timeout=10.0)
            with pytest.raises(StubError) as e:
                await op.request(accept)
            assert e.value.code == "invalid_message" and "no target" in e.value.message
    finally:
        client.stop()


async def test_slicer_gets_the_instrument_beside_the_anatomy_and_the_robots_tcp(
    make_daemon: MakeDaemon,
) -> None:
    d = await make_daemon(
        **SIMULATED,
        **{
            "services.slicer.enabled": True,
            "services.slicer.port": 0,
            "services.slicer.anatomy": "none",
        },
    )
    await until(lambda: robot_ready(d), 30.0, "the simulated robot and the markers")
    bridge = _bridge(d)
    nav: Any = d.services["navigation"]
    coil = nav.instrument
    assert isinstance(coil, Figure8Coil)
    # the mesh: POLYDATA "Instrument", in its TCP frame, millimetres. pyigtl's client skips
    # POLYDATA (its PolyDataMessage cannot unpack one), so it is read by the layout here
    got = await _read_messages(bridge.port, {"POLYDATA"}, timeout=60.0)
    (msg,) = [r for r in got if r.message_type == "POLYDATA"]
    assert msg.device_name == "Instrument"
    pts, cells = _polydata_points(msg.body), _polydata_triangles(msg.body)
    mesh = coil_mesh(coil)
    assert pts.shape == mesh.vertices.shape and len(cells) == len(mesh.faces)
    assert np.all(cells[:, 0] == 3) and cells[:, 1:].max() < len(pts)
    # two wings side by side: 2 x 45 mm radius + 90 mm between their centres = 180 mm across
    across = 2 * coil.wing_outer_radius + coil.wing_separation
    assert np.ptp(pts[:, 0]) == pytest.approx(1000 * across, abs=0.01)
    assert 100.0 < np.ptp(pts[:, 0]) < 200.0  # mm: a figure-8 coil is 0.1-0.2 m across
    assert pts[:, 2].max() == pytest.approx(1000 * coil.shell_thickness, abs=0.01)  # the bottom
    # the robot's TCP: the measured flange times the coil's mount, on the robot and in the image
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=bridge.port)
    try:
        on_robot = await _wait_message(client, "ToolTcpToRobotBase")
        in_image = await _wait_message(client, "ToolTcpToImage")
        assert on_robot is not None and in_image is not None
        M = np.asarray(on_robot.matrix)
        T = d.frames.get("robot_base", "flange").T @ coil.T_flange_tcp  # the robot holds still
        assert np.allclose(M[:3, :3], T[:3, :3], atol=1e-5)
        assert np.allclose(M[:3, 3], 1000 * T[:3, 3], atol=0.01)
        assert d.world is not None  # and where the simulated robot's tool really is
        truth = {(p, c): X for p, c, X in d.world.truth_edges()}
        T_true = truth[("robot_base", "flange")] @ truth[("flange", "tool_tcp")]
        assert np.allclose(M[:3, 3], 1000 * T_true[:3, 3], atol=0.1)
        # in the image: through the tracker (the head marker's noise, a later sample), 3 mm
        T_img = d.frames.get("MRI", "tool_tcp").T
        assert np.allclose(np.asarray(in_image.matrix)[:3, 3], 1000 * T_img[:3, 3], atol=3.0)
    finally:
        client.stop()
