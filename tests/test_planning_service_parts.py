"""The planning service's parts without a daemon: the operator's shapes from a headset sample, the
navigation instrument's planning shapes, the configuration, and the cancel flags across a real
worker process."""

from __future__ import annotations

import asyncio
import pickle
import time
from pathlib import Path

import coal
import numpy as np
import pytest
from pydantic import ValidationError

from protocol.messages import HmdPose
from server import transforms as tf
from server.navigation.instruments import DrillInjector, Figure8Coil, coil_mesh, drill_mesh
from server.planning.errors import PlanningCancelled
from server.planning.placement import PlacementConfig
from server.planning.robot import Kinematics
from server.planning.scene import coal_shape
from server.planning.scene_spec import SceneSpec, Shape
from server.services.planning import (
    CancelFlags,
    CancelRef,
    PlanningServiceConfig,
    SceneFile,
    instrument_from_navigation,
    operator_shapes,
    plan_job,
)
from server.workers import WorkerPool, report_progress

# -- invalid inputs ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        {"planner": "KPIECE1"},  # refused by the planner (no motion validator from Python)
        {"time_budget_s": 0.0},
        {"speed_factor": 1.5},
        {"approach_offset_m": -0.05},
        {"margins": {"operator": -0.01}},
        {"margins": {"operatr": 0.05}},
        {"table_size_m": [1.0, 0.5]},
        {"boxes": [{"name": "cart", "size": [0.5, 0.5], "centre": [0.0, 0.8, 0.4]}]},
        {"boxes": [{"name": "9cart", "size": [0.5, 0.5, 0.5], "centre": [0.0, 0.8, 0.4]}]},
        {"procedure": "spine"},
        {"clearance_samples": 1},
        {"unknown": 1},
    ],
)
def test_the_config_refuses_bad_values(bad: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        PlanningServiceConfig.model_validate(bad)


def test_the_config_defaults_are_the_issues() -> None:
    c = PlanningServiceConfig()
    assert (c.planner, c.time_budget_s, c.speed_factor, c.approach_offset_m) == (
        "RRTConnect",
        1.0,
        0.2,
        0.05,
    )
    assert (c.margins.operator, c.margins.world, c.margins.anatomy) == (0.05, 0.01, 0.005)


# -- synthetic ground truth: the operator's shapes -----------------------------------------------


def _hmd(rng: np.random.Generator, joints: dict[str, np.ndarray], T_W_H: np.ndarray) -> HmdPose:
    p, q = tf.to_pos_quat(T_W_H)
    ident = [0.0, 0.0, 0.0, 1.0]
    hand = {
        "joints": {
            n: {"position": [float(v) for v in x], "orientation": ident, "radius": 0.008}
            for n, x in joints.items()
        }
    }
    return HmdPose.model_validate(
        {
            "stamp": 1.0,
            "head": {"position": p, "orientation": q, "frame": "W"},
            "right": hand,
        }
    )


def test_operator_shapes_are_the_head_and_hand_joints_mapped_into_robot_base() -> None:
    rng = np.random.default_rng(13)
    cfg = PlanningServiceConfig()
    for _ in range(20):
        # exact inputs: no noise, so the shapes match to float precision (1e-9 m)
        T_base_W = tf.rot_axis(rng.normal(size=3).tolist(), rng.uniform(-3, 3))
        T_base_W[:3, 3] = rng.uniform(-2, 2, 3)
        T_W_H = tf.rot_axis(rng.normal(size=3).tolist(), rng.uniform(-3, 3))
        T_W_H[:3, 3] = rng.uniform(-1, 1, 3)
        names = ["wrist", "middle_proximal", "index_proximal", "index_tip", "thumb_proximal"]
        joints = {n: rng.uniform(-1, 1, 3) for n in names}  # thumb_tip missing: no thumb
        shapes = operator_shapes(_hmd(rng, joints, T_W_H), T_base_W, cfg)
        assert len(shapes) == 3  # head, palm, index
        head, palm, index = shapes

        def base(p: np.ndarray, T: np.ndarray = T_base_W) -> np.ndarray:
            return (T @ np.append(p, 1.0))[:3]

        centre = base((T_W_H @ np.array([0.0, 0.0, cfg.head_offset_m, 1.0]))[:3])
        np.testing.assert_allclose(head.T_base_shape[:3, 3], centre, atol=1e-9)
        assert (head.radius, head.length) == (cfg.head_radius_m, 0.0)
        for shape, (a, b), r in (
            (palm, ("wrist", "middle_proximal"), cfg.palm_radius_m),
            (index, ("index_proximal", "index_tip"), 0.008 + cfg.hand_padding_m),
        ):
            pa, pb = base(joints[a]), base(joints[b])
            np.testing.assert_allclose(shape.T_base_shape[:3, 3], (pa + pb) / 2, atol=1e-9)
            np.testing.assert_allclose(shape.T_base_shape[:3, 2] * shape.length, pb - pa, atol=1e-9)
            assert shape.radius == pytest.approx(r)


# -- cross-check: navigation's display meshes lie inside the planning shapes ---------------------


@pytest.mark.parametrize(
    "model, mesh",
    [
        (Figure8Coil(), coil_mesh),
        (
            Figure8Coil(
                T_flange_tcp=tf.translation(0.01, -0.02, 0.15) @ tf.rot_axis((0, 0, 1), 0.7)
            ),
            coil_mesh,
        ),
        (DrillInjector(), drill_mesh),
    ],
)
def test_the_planning_shapes_enclose_navigations_instrument_mesh(
    model: object, mesh: object
) -> None:
    """Every vertex of navigation's own display mesh (TCP frame), mounted on the flange, is
    inside (within 0.5 mm, the meshes' polygon approximation) one of the planning shapes: the
    shapes, checked by coal's distance to a point sphere, cover the instrument."""
    inst = instrument_from_navigation(model)
    np.testing.assert_allclose(inst.T_flange_tcp, model.T_flange_tcp, atol=0)  # type: ignore[attr-defined]
    m = mesh(model)  # type: ignore[operator]
    pts = (inst.T_flange_tcp @ np.c_[m.vertices, np.ones(len(m.vertices))].T).T[:, :3]
    point = coal.Sphere(1e-6)
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    for p in pts:
        best = np.inf
        for s in inst.shapes:
            res.clear()
            Tp = coal.Transform3s(np.eye(3), p)
            Ts = coal.Transform3s(s.T[:3, :3], s.T[:3, 3])
            best = min(best, coal.distance(coal_shape(s), Ts, point, Tp, req, res))
        assert best <= 5e-4, (p, best)


# -- the cancel flags, read by a real worker process ---------------------------------------------


def wait_for_flag(ref: CancelRef, timeout: float) -> int:
    """In a worker: spin on the flag as the planner's termination condition does; tell the daemon
    once it spins; the number of readings that found it clear (-1: it never came)."""
    clear = 0
    end = time.monotonic() + timeout
    while not ref():
        clear += 1
        if clear == 1:
            report_progress(0.0, "spinning")
        if time.monotonic() > end:
            return -1
    return clear


async def test_a_flag_set_by_the_daemon_is_seen_inline_by_the_worker() -> None:
    flags = CancelFlags(4)
    try:
        async with WorkerPool(size=1) as pool:
            for _ in range(6):  # slots are reused: each take() clears its byte
                ref = flags.take()
                assert not flags.is_set(ref) and not ref()
                spinning = asyncio.Event()
                job = asyncio.ensure_future(
                    pool.run(wait_for_flag, ref, 20.0, progress=lambda f, t, e=spinning: e.set())
                )
                await asyncio.wait_for(spinning.wait(), 20.0)
                assert not job.done()
                flags.set(ref)
                clear = await asyncio.wait_for(job, 10.0)
                assert clear >= 1  # it read the flag clear, then saw it set: no restart, no kill
            assert pool.status()["restarts"] == 0
    finally:
        flags.close()


def test_a_set_flag_stops_the_planner_inside_plan_job(tmp_path: Path) -> None:
    """The job's termination function reaches OMPL: with the flag set, a transfer that needs the
    planner (a wall between start and goal) ends in the planner's own ``PlanningCancelled``; with
    it clear, the same job plans around the wall."""
    wall = Shape("wall", "box", (0.04, 0.5, 0.5), tf.translation(0.65, 0.0, 0.45))
    path = tmp_path / "walled.pickle"
    path.write_bytes(pickle.dumps(SceneSpec(boxes=(wall,)), protocol=5))
    ref = SceneFile("walled", str(path))
    q_left = np.array([1.2, 0.9, 0.0, -0.8, 0.0, 0.6, 0.0])
    q_right = np.array([-1.2, 0.9, 0.0, -0.8, 0.0, 0.6, 0.0])
    T_goal = Kinematics().fk(q_right)
    flags = CancelFlags(2)
    try:
        cancel = flags.take()
        flags.set(cancel)
        args = (T_goal, q_left, (), PlacementConfig(), cancel, 0.1, 4, "tms")
        with pytest.raises(PlanningCancelled) as e:
            plan_job(ref, *args)
        assert "after it finished" not in str(e.value)
        clear = flags.take()
        result = plan_job(ref, T_goal, q_left, (), PlacementConfig(), clear, 0.1, 4, "tms")
        assert result.plan.planner != "direct"  # the wall made OMPL plan
        np.testing.assert_allclose(result.plan.trajectory.positions[0], q_left, atol=1e-12)
    finally:
        flags.close()


async def test_a_replaced_scene_file_stays_until_the_jobs_using_it_end(tmp_path: Path) -> None:
    """A worker that has not cached a scene reads its file: replacing the scene while a job
    is queued or running must not delete the file under it."""
    from server.services.planning import PlanningService, _Scene

    svc = PlanningService()
    old = tmp_path / "tms-1.pickle"
    old.write_bytes(b"scene")
    scene = _Scene(SceneFile("tms-1", str(old)), "tms", None, "test", 0)
    started, release = asyncio.Event(), asyncio.Event()

    class Pool:
        async def run(self, fn: object, *args: object, timeout: float) -> bool:
            started.set()
            await release.wait()
            return Path(args[0].path).exists()  # type: ignore[attr-defined]

    job = asyncio.create_task(svc._pool_run(Pool(), print, scene.ref, timeout=1.0))
    await started.wait()
    svc._retired.append(scene)  # the scene is replaced while the job runs
    svc._reap_scenes()
    assert old.exists()
    release.set()
    assert await job is True  # the job still had its file
    assert not old.exists()  # and it went once no job or kept preview needed it
