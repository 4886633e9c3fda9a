"""The navigation service over the protocol: a simulated daemon (tracker and clicker simulated),
driven as the headset app and an operator would drive it.

The truth comes from the simulated world: the anatomy lies on the table with a true
``O_head <- MRI``; the tracker reports the clicker and patient markers with 0.25 mm RMS position
noise (``devices.ndi.sim.noise_mm``), so a selected target's error against the true surface point
is measured and bounded from that noise.
"""

from __future__ import annotations

import asyncio
import hashlib
import math
import sys
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh

from clients.unity_stub import unity
from clients.unity_stub.client import StubClient, StubError, Subscription
from clients.unity_stub.mesh import MeshDownload
from server import transforms as tf
from server.app import Daemon
from server.config import load_config
from server.navigation.closest_point import closest_point
from server.navigation.instruments import Figure8Coil, coil_mesh
from server.services.navigation import SIMULATED_TRUTH, NavigationService, builtin_scene
from tests.conftest import DEVICES_OFF, RawPeer
from tests.waiting import until

pytestmark = pytest.mark.timeout(90)

SIMULATED = {
    "devices.ndi.mode": "simulated",
    "devices.clicker.mode": "simulated",
    "devices.iiwa.mode": "off",
    "devices.ndi.sim.seed": 11,
}
NOISE_M = 0.25e-3  # the simulated tracker's 3-D RMS position noise, per marker


async def _daemon(tmp_path: Path, **overrides: Any) -> Daemon:
    cfg = {"server.port": 0, "data_dir": str(tmp_path / "data"), **overrides}
    d = Daemon(load_config(None, cfg))
    await d.start()
    return d


@pytest.fixture
async def sim(tmp_path: Path) -> AsyncIterator[Daemon]:
    d = await _daemon(tmp_path, **SIMULATED)
    try:
        await until(lambda: d.frames.edge("N", "O_clicker") is not None, 20.0, "the clicker")
        yield d
    finally:
        await d.stop()


def nav(d: Daemon) -> NavigationService:
    svc = d.services["navigation"]
    assert isinstance(svc, NavigationService)
    return svc


async def sample_where(
    sub: Subscription, cond: Callable[[dict[str, Any]], bool], timeout: float = 5.0
) -> dict[str, Any]:
    """The first sample of ``sub`` that meets ``cond``."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while True:
        m = await sub.next(max(0.01, end - loop.time()))
        if cond(m):
            return m
        assert loop.time() < end, f"no matching {sub.topic} sample within {timeout} s: {m}"


# -- the simulated clicker sets a target: its error against the truth ------------------------------


async def test_scripted_clicker_point_press_nudge_sets_a_target_near_the_true_surface(
    sim: Daemon,
) -> None:
    d = sim
    head = builtin_scene("head").prepared
    aim = closest_point(head, np.array([-0.050, -0.020, 0.080])).point  # scalp over left M1
    async with StubClient(port=d.port, name="op", role="operator") as op:
        target = await op.subscribe("target")
        ack = await op.request({"type": "sim_clicker", "aim": aim.tolist(), "standoff_m": 0.06})
        true_hit = np.array(ack["true_hit"])
        assert np.linalg.norm(true_hit - aim) < 1e-6  # the true ray meets the surface at the aim
        hover = await sample_where(
            target,
            lambda m: (
                m["hover"]["hit"]
                and np.linalg.norm(np.array(m["hover"]["spot"]["point"]) - true_hit) < 0.01
            ),
        )
        assert hover["registration"] == SIMULATED_TRUTH and hover.get("target") is None
        assert hover["hover"]["distance_m"] == pytest.approx(0.06, abs=0.005)
        # press: the clicker's click selects the hit under the ray
        await op.request({"type": "sim_clicker", "script": "press:0.15,idle:0.2"})
        sel = await sample_where(target, lambda m: m.get("target") is not None)
        t = sel["target"]
        assert t["source"] == "ray" and t["surface"] == "head"
        p_sel = np.array(t["spot"]["point"])
        error = float(np.linalg.norm(p_sel - true_hit))
        # both markers' noise moves the ray: about 2 x 0.25 mm at the tip plus the tilt over the
        # 6 cm standoff; 3 mm is ten times the expected RMS error
        print(f"\nselection error against the true surface point: {error * 1e3:.3f} mm")
        assert error < 12 * NOISE_M
        # on the true surface: the selected point lies on the mesh placed in the world
        assert closest_point(head, p_sel).distance < 1e-9
        # nudge: the stick held right at 0.8 for 0.6 s, gain 5 mm/s at full deflection
        await op.request({"type": "sim_clicker", "script": "stick:0.6:0.8:0,idle:0.3"})
        moved = await sample_where(
            target, lambda m: (m.get("target") or {}).get("source") == "nudge"
        )
        await asyncio.sleep(1.0)  # the stick returns to the centre: the nudge ends
        last = await target.next()
        p_end = np.array(last["target"]["spot"]["point"])
        assert moved["target"]["surface"] == "head"
        step = float(np.linalg.norm(p_end - p_sel))
        print(f"nudged {step * 1e3:.2f} mm along the surface (expected 0.6 s x 4 mm/s = 2.4 mm)")
        assert 1.5e-3 < step < 3.5e-3
        assert closest_point(head, p_end).distance < 1e-6  # still on the surface
        assert nav(d).counters["selects"] == 1 and nav(d).counters["nudges"] > 10


# -- registration seed: simulated only -------------------------------------------------------------


async def test_simulated_mode_seeds_the_true_registration_and_says_so(sim: Daemon) -> None:
    d = sim
    assert d.world is not None
    e = d.frames.edge("O_head", "MRI")
    assert e is not None and e.source == SIMULATED_TRUTH and e.static
    np.testing.assert_allclose(e.T, d.world.T_O_head_MRI, atol=1e-12)
    st = nav(d).status()
    assert st.ok and "seeded from the simulated truth" in st.detail
    # the world lays the head on the table: its MRI origin at the head's place, face up
    T_N_MRI = d.world.T_N_MRI()
    np.testing.assert_allclose(
        tf.invert(d.world.T_N_room) @ T_N_MRI[:, 3], [0.0, 0.0, 0.95, 1.0], atol=1e-9
    )


async def test_a_real_mode_daemon_never_seeds_the_registration(tmp_path: Path) -> None:
    d = await _daemon(tmp_path, **DEVICES_OFF)
    try:
        assert d.world is None
        assert d.frames.edge("O_head", "MRI") is None and d.frames.edge("MRI", "O_head") is None
        st = nav(d).status()
        assert st.ok and "no patient registration" in st.detail
        async with StubClient(port=d.port, name="op", role="operator") as op:
            with pytest.raises(StubError) as e:
                await op.request({"type": "sim_clicker", "aim": [0.0, 0.0, 0.1]})
            assert e.value.code == "not_simulated"
            target = await op.subscribe("target")
            m = await target.next()
            assert m["registration"] == "" and not m["hover"]["hit"]
            assert "no probe ray" in m["hover"]["reason"] and "MRI" in m["hover"]["reason"]
    finally:
        await d.stop()


# -- targets by name and coordinates, W and the robot base, the instrument edge --------------------


async def test_named_and_mri_targets_with_overlay_and_robot_frames(sim: Daemon) -> None:
    d = sim
    assert d.world is not None
    # no robot registration yet (the calibration service's simulated seed taken away)
    assert d.frames.remove("N", "robot_base")
    async with StubClient(port=d.port, name="op", role="operator") as op:
        target = await op.subscribe("target")
        preview = await op.subscribe("instrument_preview")
        r = await op.request({"type": "set_target", "name": "M1_hand_left"})
        t = r["target"]
        assert t["source"] == "named" and t["surface"] == "cortex"
        assert t["requested"] == pytest.approx([-0.037, -0.021, 0.058])
        assert t["snap_distance_m"] < 0.006
        m = await sample_where(target, lambda m: m.get("target") is not None)
        assert not m["w_available"] and "W" in m["w_reason"]
        pv = await sample_where(preview, lambda m: m["available"])
        assert pv["procedure"] == "tms" and pv.get("tool_base") is None
        assert "robot_base" in pv["base_reason"]
        T_mri_tool = matrix_of_pose(pv["tool_mri"])
        edge = d.frames.edge("MRI", "instrument_target")
        assert edge is not None and edge.source == "navigation"
        np.testing.assert_allclose(edge.T, T_mri_tool, atol=1e-9)
        z = T_mri_tool[:3, 2]
        entry = np.array(pv["entry"])
        # the coil's centre sits offset (shell 4 mm + hair 4 mm) outside the entry, along -z
        np.testing.assert_allclose(T_mri_tool[:3, 3], entry - 0.008 * z, atol=1e-9)
        # the overlay chain and the robot base appear (as calibrations would set them)
        T_N_W = d.world.T_N_W
        d.frames.set("N", "W", T_N_W, source="test:hmd_calibration", static=True)
        d.frames.set("N", "robot_base", d.world.T_N_robot_base, source="test:hand_eye", static=True)
        r = await op.request({"type": "set_target", "mri": [0.03, -0.02, 0.06]})
        p = np.array(r["target"]["spot"]["point"])
        T_W_MRI = tf.invert(T_N_W) @ d.world.T_N_MRI()
        assert r["target"]["source"] == "mri"
        # through the tracked patient marker (0.25 mm RMS, tilted over about 0.15 m): 2 mm
        np.testing.assert_allclose(r["target"]["spot"]["point_w"], _apply(T_W_MRI, p), atol=2e-3)
        pv = await sample_where(
            preview, lambda m: m.get("tool_base") is not None and m["entry"][0] > 0.0
        )
        want = (
            tf.invert(d.world.T_N_robot_base) @ d.world.T_N_MRI() @ matrix_of_pose(pv["tool_mri"])
        )
        got = matrix_of_pose(pv["tool_base"])
        # the tracked patient marker's noise: 2 mm in position, half a degree in rotation
        np.testing.assert_allclose(got[:3, 3], want[:3, 3], atol=2e-3)
        assert rotation_angle(got[:3, :3].T @ want[:3, :3]) < math.radians(0.5)
        m = await sample_where(target, lambda m: m["w_available"])
        assert m["target"]["spot"]["point_w"] is not None
        r = await op.request({"type": "clear_target"})
        assert r.get("target") is None
        assert d.frames.edge("MRI", "instrument_target") is None
        pv = await sample_where(preview, lambda m: not m["available"])
        assert pv["reason"] == "no target"


def matrix_of_pose(p: dict[str, Any]) -> np.ndarray:
    return tf.from_pos_quat(p["position"], p["orientation"])


def rotation_angle(R: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0)))


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.asarray(T[:3, :3] @ p + T[:3, 3])


async def test_femoroplasty_targets_the_trochanter_and_the_world_holds_the_femur(
    tmp_path: Path,
) -> None:
    d = await _daemon(tmp_path, **SIMULATED, **{"services.navigation.procedure": "femoroplasty"})
    try:
        assert d.world is not None and d.world.anatomy == "femur"
        svc = nav(d)
        assert svc.anatomy is not None and svc.anatomy.name == "femur"
        async with StubClient(port=d.port, name="op", role="operator") as op:
            r = await op.request({"type": "set_target", "name": "greater_trochanter"})
            assert r["target"]["source"] == "landmark"
            with pytest.raises(StubError) as e:  # a template coordinate on a femur
                await op.request({"type": "set_target", "name": "M1_hand_left"})
            assert e.value.code == "invalid_message" and "template" in e.value.message
            preview = await op.subscribe("instrument_preview")
            pv = await sample_where(preview, lambda m: m["available"])
            assert pv["procedure"] == "femoroplasty" and pv["offset_m"] == pytest.approx(0.01)
            T = matrix_of_pose(pv["tool_mri"])
            inj = svc.anatomy.landmarks["injection_point"]
            entry = np.array(pv["entry"])
            # the drill axis passes through the entry and the injection point
            for q in (entry, inj):
                off = q - T[:3, 3]
                assert np.linalg.norm(off - (off @ T[:3, 2]) * T[:3, 2]) < 1e-9
    finally:
        await d.stop()


# -- hostile input changes nothing -----------------------------------------------------------------


async def test_hostile_requests_get_typed_errors_and_change_nothing(sim: Daemon) -> None:
    d = sim
    async with (
        StubClient(port=d.port, name="op", role="operator", encoding="msgpack") as op,
        StubClient(port=d.port, name="viewer") as viewer,
    ):
        await op.request({"type": "set_target", "name": "DLPFC_F3"})
        before = d.frames.edge("MRI", "instrument_target")
        assert before is not None
        for msg, code in (
            ({"type": "set_target", "mri": [math.nan, 0.0, 0.05]}, "invalid_message"),
            ({"type": "set_target", "mri": [0.0, math.inf, 0.05]}, "invalid_message"),
            ({"type": "set_target", "name": "nowhere"}, "invalid_message"),
            ({"type": "set_target", "name": "DLPFC_F3", "mri": [0, 0, 0.1]}, "invalid_message"),
            ({"type": "set_target"}, "invalid_message"),
            ({"type": "get_mesh", "mesh": "spleen"}, "invalid_message"),
            ({"type": "get_mesh", "mesh": "../etc/passwd"}, "invalid_message"),
            ({"type": "sim_clicker", "script": "dance:1"}, "invalid_message"),
            ({"type": "sim_clicker", "aim": [math.nan, 0, 0]}, "invalid_message"),
        ):
            with pytest.raises(StubError) as e:
                await op.request(msg)
            assert e.value.code == code, (msg, e.value.message)
            assert d.frames.edge("MRI", "instrument_target") == before
        with pytest.raises(StubError) as e:
            await viewer.request({"type": "set_target", "name": "DLPFC_BA9"})
        assert e.value.code == "forbidden"
        with pytest.raises(StubError) as e:
            await viewer.request({"type": "clear_target"})
        assert e.value.code == "forbidden"
        tg = nav(d).targeting
        assert tg is not None and tg.target is not None and tg.target.name == "DLPFC_F3"
        assert d.frames.edge("MRI", "instrument_target") == before
        info = await viewer.request({"type": "get_mesh", "mesh": "instrument"})  # any client
        assert info["frame"] == "tool_tcp"


async def test_a_client_of_an_older_minor_never_sees_navigation(sim: Daemon, raw: Any) -> None:
    p: RawPeer = await raw(sim.port)
    w = await p.hello(version="1.6", role="operator")
    assert w["version"] == "1.6"
    assert "target" not in w["topics"] and "instrument_preview" not in w["topics"]

    async def reply() -> dict[str, Any]:
        while (m := await p.recv())["type"] == "time_probe":  # 1.4 and later: clock probes
            pass
        return m

    await p.send({"type": "subscribe", "id": 1, "topic": "target"})
    assert (await reply())["code"] == "unknown_topic"
    for i, msg in enumerate(
        ({"type": "get_mesh", "mesh": "head"}, {"type": "set_target", "name": "DLPFC_F3"}), 2
    ):
        await p.send({**msg, "id": i})
        r = await reply()
        assert r["code"] == "unknown_type" and r["reply_to"] == i
    assert nav(sim).targeting is not None and nav(sim).targeting.target is None  # type: ignore[union-attr]


# -- meshes ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("encoding", ["json", "msgpack"])
async def test_get_mesh_chunks_reassemble_to_the_mesh(sim: Daemon, encoding: str) -> None:
    cortex = builtin_scene("head").snap.mesh
    async with StubClient(port=sim.port, name="hl2", encoding=encoding) as c:
        dl = MeshDownload(c)
        mesh = await dl.get("cortex", timeout=20.0)
    assert mesh.info["frame"] == "MRI" and mesh.info["units"] == "m"
    size = nav(sim).config.mesh_chunk_bytes
    assert mesh.info["chunk_bytes"] == size
    assert mesh.info["chunks"] == math.ceil(mesh.info["total_bytes"] / size) > 1
    np.testing.assert_array_equal(mesh.vertices, cortex.vertices.astype(np.float32))
    np.testing.assert_array_equal(mesh.faces, cortex.faces)
    n = np.linalg.norm(mesh.normals, axis=1)
    np.testing.assert_allclose(n, 1.0, atol=1e-6)
    assert hashlib.sha256(mesh.blob).hexdigest() == mesh.info["sha256"]


# -- a user's mesh: loaded in a worker with progress, or a fault naming the file ------------------


async def test_a_user_mesh_loads_in_a_worker_and_a_bad_one_is_a_clear_fault(
    tmp_path: Path,
) -> None:
    good = tmp_path / "phantom.stl"
    trimesh.creation.icosphere(subdivisions=4, radius=80.0).export(good)  # millimetres
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"solid nothing\nendsolid nothing\n")
    base = {**DEVICES_OFF, "workers.processes": 1}
    d = await _daemon(tmp_path, **base, **{"services.navigation.anatomy": str(good)})
    try:
        svc = nav(d)
        seen: set[str] = set()

        def ready() -> bool:
            seen.add(svc.status().state)
            return svc.status().state == "ready"

        await until(ready, 30.0, "the user's mesh to be prepared")
        assert "loading" in seen  # status said so while the worker prepared it
        assert svc.anatomy is not None and svc.anatomy.name == str(good)
        async with StubClient(port=d.port, name="op", role="operator") as op:
            r = await op.request({"type": "set_target", "mri": [0.0, 0.0, 0.2]})
            np.testing.assert_allclose(r["target"]["spot"]["point"], [0.0, 0.0, 0.08], atol=5e-4)
            assert r["target"]["surface"] == str(good)
            with pytest.raises(StubError) as e:
                await op.request({"type": "set_target", "name": "M1_hand_left"})
            assert e.value.code == "invalid_message"
    finally:
        await d.stop()
    d = await _daemon(tmp_path, **base, **{"services.navigation.anatomy": str(bad)})
    try:
        svc = nav(d)
        await until(lambda: svc.status().state == "fault", 30.0, "the bad mesh to be refused")
        st = svc.status()
        assert not st.ok and str(bad) in st.detail
        async with StubClient(port=d.port, name="op", role="operator") as op:
            assert (await op.ping())["type"] == "pong"  # the daemon keeps serving
            with pytest.raises(StubError) as e:
                await op.request({"type": "set_target", "mri": [0.0, 0.0, 0.1]})
            assert e.value.code == "unavailable" and str(bad) in e.value.message
    finally:
        await d.stop()


# -- the stub: its CLI and the Unity conversion ---------------------------------------------------


async def test_the_stub_cli_sets_a_target_and_writes_a_mesh(sim: Daemon, tmp_path: Path) -> None:
    out = tmp_path / "coil.obj"
    base = [sys.executable, "-m", "clients.unity_stub.cli", "--port", str(sim.port)]
    for args in (["target", "--name", "DLPFC_BA46"], ["mesh", "instrument", "--out", str(out)]):
        proc = await asyncio.create_subprocess_exec(*base, *args, stdout=asyncio.subprocess.PIPE)
        stdout, _ = await asyncio.wait_for(proc.communicate(), 30.0)
        assert proc.returncode == 0, stdout
    tg = nav(sim).targeting
    assert tg is not None and tg.target is not None and tg.target.name == "DLPFC_BA46"
    assert b"SHA-256 ok" in stdout
    loaded = trimesh.load(out, force="mesh", process=False)
    coil = nav(sim).instrument
    assert isinstance(coil, Figure8Coil)
    assert len(loaded.faces) == len(coil_mesh(coil).faces)
    assert loaded.is_winding_consistent and loaded.volume > 0  # counter-clockwise from outside


def test_unity_conversion_flips_z_and_the_winding_so_faces_stay_outward() -> None:
    box = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    box.apply_translation((0.05, -0.02, 0.4))
    v, n, tris = unity.wire_to_unity_mesh(
        [tuple(p) for p in box.vertices.tolist()],
        [tuple(p) for p in box.vertex_normals.tolist()],
        [tuple(f) for f in box.faces.tolist()],
    )
    V, N = np.array(v), np.array(n)
    T = np.array(tris).reshape(-1, 3)
    np.testing.assert_array_equal(V[:, 2], -box.vertices[:, 2])
    # Unity's front faces are clockwise in its left-handed frame: cross(b - a, c - a) points out,
    # the way its RecalculateNormals computes them
    face_n = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
    centre = V.mean(axis=0)
    assert np.all(np.einsum("ij,ij->i", face_n, V[T].mean(axis=1) - centre) > 0)
    assert np.all(np.einsum("ij,ij->i", face_n, N[T[:, 0]]) > 0)
