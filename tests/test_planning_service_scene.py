"""The planning service's scene over the protocol: the operator's hands at confirm time, and the
navigation service's target, anatomy and instrument (protocol 1.8, simulated daemon).

The calibrations that relate the headset's world ``W``, the tracker ``N``, the robot base and the
MRI are other services' results; these tests set those edges from the simulated world's truth
(``N <- robot_base``, ``N <- W``, ``O_head <- MRI``), as the calibration service would after a
perfect calibration.
"""

from __future__ import annotations

import base64
import contextlib
import re
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from foxglove.messages import SceneUpdate

from clients.unity_stub import motion, planning
from clients.unity_stub.client import StubError
from server import transforms as tf
from server.app import Daemon
from server.config import load_config
from server.navigation.instruments import Figure8Coil
from server.navigation.mesh import make_mesh
from server.planning.primitives import ellipsoid_mesh
from server.services.base import Service, ServiceContext, ServiceStatus
from server.services.execution import ExecutionService
from server.services.foxglove import FoxgloveConfig, FoxgloveService
from server.services.hmd import HmdService
from server.services.planning import PlanningService, PlanningServiceConfig
from tests import robot_rig as rig
from tests.test_foxglove_view import decoder
from tests.waiting import until

pytestmark = pytest.mark.timeout(120)


def sim_q(d: Daemon) -> np.ndarray:
    assert d.world is not None
    return np.asarray(d.world.joint_positions(), dtype=np.float64)


def pose_msg(T: np.ndarray, frame: str = "robot_base") -> dict[str, Any]:
    p, q = tf.to_pos_quat(T)
    return {"position": p, "orientation": q, "frame": frame}


def matrix(pa: dict[str, Any]) -> np.ndarray:
    return tf.from_pos_quat(pa["p"], pa["q"])


def scene_decoder() -> Any:
    """A protobuf class for ``foxglove.SceneUpdate`` from the schema the SDK advertises."""
    schema = SceneUpdate.get_schema()
    data = base64.b64encode(schema.data).decode()
    enc = {"encoding": "protobuf", "schemaEncoding": "protobuf"}
    return decoder({**enc, "schema": data, "schemaName": schema.name})


def calibrate_from_truth(d: Daemon, *, patient: bool = False) -> None:
    """The calibration service's results, exact: hand-eye, the headset's world, the patient."""
    w = d.world
    assert w is not None
    truth = "test: simulated truth"
    d.frames.set("N", "robot_base", w.T_N_robot_base, static=True, source=truth)
    d.frames.set("N", "W", w.T_N_W, static=True, source=truth)
    if patient:
        d.frames.set("O_head", "MRI", w.T_O_head_MRI, static=True, source=truth)


class NavigationStandIn(Service):
    """What the navigation service offers the planner (its own branch): the procedure, the
    instrument model, the anatomy in MRI, and the target edge ``MRI <- instrument_target``."""

    name = "navigation"

    def __init__(self, T_mri_target: np.ndarray) -> None:
        v, f = ellipsoid_mesh((0.095, 0.075, 0.11))
        self.procedure = "tms"
        self.instrument = Figure8Coil()
        self.anatomy = make_mesh(v, f.astype(np.int32), "stand-in head", frame="MRI")
        self.T = T_mri_target

    async def start(self, ctx: ServiceContext) -> None:
        ctx.frames.set("MRI", "instrument_target", self.T, static=True, source="navigation")

    def status(self) -> ServiceStatus:
        return ServiceStatus("ready", True)


@contextlib.asynccontextmanager
async def daemon_with(tmp_path: Path, *services: Service) -> AsyncIterator[Daemon]:
    cfg = {"server.port": 0, "data_dir": str(tmp_path / "data"), **rig.SIMULATED}
    d = Daemon(load_config(None, cfg), services=list(services))
    await d.start()
    try:
        await until(lambda: rig.robot_ready(d), 30.0, "the simulated robot to be commanding")
        yield d
    finally:
        await d.stop()


async def test_the_navigation_target_is_planned_with_navigations_anatomy_and_coil(
    tmp_path: Path,
) -> None:
    coil = Figure8Coil()
    # the head lies supine (MNI anterior up): on the forehead's top, the coil's winding plane its
    # shell thickness above the scalp, z down (along -y of MRI)
    T_mri_target = tf.translation(0.0, 0.075 + coil.shell_thickness, 0.0) @ tf.rot_axis(
        (1.0, 0.0, 0.0), np.pi / 2
    )
    nav = NavigationStandIn(T_mri_target)
    plan_svc = PlanningService(PlanningServiceConfig())
    fox = FoxgloveService(FoxgloveConfig(enabled=True, port=0, anatomy="none"))
    services = (HmdService(), ExecutionService(), nav, plan_svc, fox)
    async with daemon_with(tmp_path, *services) as d, rig.operator(d.port) as op:
        # without the registration chain the anatomy cannot be placed, nor the target
        with pytest.raises(StubError) as e:
            await planning.plan(op, target="navigation")
        assert e.value.code == "unavailable" and "cannot be placed" in e.value.message
        calibrate_from_truth(d, patient=True)
        preview = await planning.plan(op, target="navigation")
        # the chain runs through the tracked patient marker: equal within the tracker's noise
        T_base_target = d.frames.get("robot_base", "instrument_target").T
        np.testing.assert_allclose(matrix(preview["target"]), T_base_target, atol=5e-3)
        np.testing.assert_allclose(
            matrix(planning.samples(preview)[-1]["tcp"]), matrix(preview["target"]), atol=1e-6
        )
        assert preview["procedure"] == "tms"
        # the Foxglove view draws the preview's TCP path (what a /scene subscriber gets)
        fox.follow_pipelines()
        drawn = scene_decoder().FromString(fox._entities["trajectory"])  # type: ignore[attr-defined]
        (line,) = drawn.entities[0].lines
        tcp = np.array([s["tcp"]["p"] for s in planning.samples(preview)])
        np.testing.assert_allclose([[p.x, p.y, p.z] for p in line.points], tcp, atol=1e-12)
        anatomy = next(c for c in preview["clearances"] if c["obstacle"] == "anatomy")
        assert anatomy["distance_m"] < 0.01  # the coil ends on the scalp
        assert "navigation anatomy" in plan_svc.status().detail
        # the anatomy sits where the registration chain puts the MRI
        scene = plan_svc._scene  # type: ignore[attr-defined]
        assert scene is not None and scene.T_base_mri is not None
        np.testing.assert_allclose(scene.T_base_mri, d.frames.get("robot_base", "MRI").T, atol=5e-3)
        # the patient moves (beyond the tolerance) after the preview: the confirm is refused
        assert d.world is not None
        moved = d.world.T_O_head_MRI @ tf.translation(0.0, 0.0, 0.01)
        d.frames.set("O_head", "MRI", moved, static=True, source="test: moved")
        with pytest.raises(StubError) as e:
            await motion.confirm(op, preview)
        assert e.value.code == "refused"
        assert re.search(r"patient moved (9|10|11)\.\d mm", e.value.message), e.value.message
