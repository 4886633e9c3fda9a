"""Planning entry points for a worker process: plain picklable functions of plain data.

Every function takes the static scene, the operator's current shapes and plain arrays, and returns
frozen dataclasses (or raises a ``PlanningError``, which pickles). The static scene is either a
``SceneSpec``, whose collision model is built once per process and reused (keyed by the spec's
content: pickling and hashing it costs about 17 ms for the 340k-triangle scalp, and the request
carries the 12 MB mesh each time), or the key of a scene registered once in the worker with
``register_scene`` (e.g. from the pool's initializer): then a request carries only the key and
the operator's shapes, and a call pays only for resizing and moving them.

Cancellation: pass ``cancel``, a plain function returning True to stop (e.g. a
``multiprocessing.Event``'s ``is_set`` handed to the worker at pool start); it is evaluated
inline by the planner, never on a polling thread.
"""

from __future__ import annotations

import functools
import hashlib
import pickle
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from devices.iiwa.trajectory import JointTrajectory
from server.planning.approach import cartesian_approach
from server.planning.editing import edit_waypoint
from server.planning.errors import PlanningError
from server.planning.ik import IkConfig, IkSolution, solve_ik
from server.planning.placement import PlacementConfig, PlacementPlan, plan_placement
from server.planning.robot import Kinematics, planning_limits
from server.planning.scene import Clearance, CollisionScene
from server.planning.scene_spec import OperatorShape, SceneSpec
from server.planning.timing import TimingConfig, time_parameterize

Array = NDArray[np.float64]

_CACHE_SIZE = 4
_scenes: dict[str, CollisionScene] = {}


def _key(spec: SceneSpec) -> str:
    return hashlib.sha1(pickle.dumps(spec, protocol=5)).hexdigest()


_registered: dict[str, CollisionScene] = {}
SceneRef = SceneSpec | str


class UnknownScene(PlanningError):
    code = "unknown_scene"


def register_scene(key: str, spec: SceneSpec) -> None:
    """Build ``spec``'s collision model in this process and keep it under ``key`` (replacing any
    scene of that key): later calls may pass the key instead of the spec."""
    _registered[key] = CollisionScene(spec)


def scene_for(spec: SceneRef, operator: Sequence[OperatorShape] = ()) -> CollisionScene:
    """This process' collision model of ``spec`` (or of the registered key) with the operator's
    shapes set."""
    if isinstance(spec, str):
        if spec not in _registered:
            raise UnknownScene(f"no scene registered as {spec!r} in this process", key=spec)
        scene = _registered[spec]
    else:
        key = _key(spec)
        found = _scenes.get(key)
        if found is None:
            if len(_scenes) >= _CACHE_SIZE:
                _scenes.pop(next(iter(_scenes)))
            found = _scenes[key] = CollisionScene(spec)
        scene = found
    scene.set_operator(list(operator))
    scene.contact_allowed = False
    return scene


@functools.cache
def _kinematics() -> Kinematics:
    return Kinematics()


def plan(
    spec: SceneRef,
    T_base_tcp: ArrayLike,
    q_start: ArrayLike,
    operator: Sequence[OperatorShape] = (),
    config: PlacementConfig | None = None,
    position_margin: float = 0.02,
    cancel: Callable[[], bool] | None = None,
) -> PlacementPlan:
    """Two-stage placement plan to the instrument pose ``T_base_tcp`` (see placement.py)."""
    scene = scene_for(spec, operator)
    return plan_placement(
        scene,
        np.asarray(T_base_tcp, dtype=np.float64),
        np.asarray(q_start, dtype=np.float64),
        planning_limits(position_margin),
        config,
        _kinematics(),
        cancel,
    )


def edit(
    spec: SceneRef,
    plan_: PlacementPlan,
    k: int,
    q: ArrayLike | None = None,
    T_base_tcp: ArrayLike | None = None,
    operator: Sequence[OperatorShape] = (),
    config: PlacementConfig | None = None,
    position_margin: float = 0.02,
    cancel: Callable[[], bool] | None = None,
) -> PlacementPlan:
    """``plan_`` with waypoint k moved (see editing.py)."""
    scene = scene_for(spec, operator)
    return edit_waypoint(
        scene,
        plan_,
        k,
        planning_limits(position_margin),
        q,
        T_base_tcp,
        config,
        _kinematics(),
        cancel,
    )


def ik(
    spec: SceneRef,
    T_base_tcp: ArrayLike,
    q_current: ArrayLike,
    operator: Sequence[OperatorShape] = (),
    config: IkConfig | None = None,
    position_margin: float = 0.02,
) -> IkSolution:
    scene = scene_for(spec, operator)
    inst = scene.spec.instrument
    T_flange_tcp = inst.T_flange_tcp if inst else None
    return solve_ik(
        T_base_tcp,
        q_current,
        planning_limits(position_margin),
        scene,
        T_flange_tcp,
        _kinematics(),
        config,
    )


def correction(
    spec: SceneRef,
    T_base_tcp: ArrayLike,
    q_now: ArrayLike,
    operator: Sequence[OperatorShape] = (),
    contact_within: float = 0.01,
    speed_factor: float = 0.05,
    step: float = 0.0005,
    position_margin: float = 0.02,
) -> JointTrajectory:
    """A placement's correction move: from ``q_now`` straight (in Cartesian space, every
    ``step`` m collision-checked, the instrument allowed on the anatomy within
    ``contact_within`` m of the goal) to the TCP pose ``T_base_tcp``, timed at
    ``speed_factor`` of the limits, rest to rest. Raises the approach's ``ApproachBlocked``."""
    scene = scene_for(spec, operator)
    inst = scene.spec.instrument
    T_flange_tcp = inst.T_flange_tcp if inst else np.eye(4)
    T = np.asarray(T_base_tcp, dtype=np.float64) @ np.linalg.inv(T_flange_tcp)
    limits = planning_limits(position_margin)
    kin = _kinematics()
    q0 = np.asarray(q_now, dtype=np.float64)
    before = scene.contact_allowed
    try:
        path = cartesian_approach(
            scene, kin, q0, T, limits, step=step, contact_within=contact_within
        )
    finally:
        scene.contact_allowed = before
    return time_parameterize(path, limits, TimingConfig(speed_factor=speed_factor))


@dataclass(frozen=True, eq=False)
class Preview:
    """What the headset draws: samples of the trajectory with their times, the TCP path, every
    link's pose per sample (a ghost robot without kinematics), and the smallest clearance to each
    obstacle along the whole motion, with where and when it occurs."""

    times: Array  # (N,) s
    q: Array  # (N, 7) rad
    tcp: Array  # (N, 4, 4) T_base_tcp
    link_poses: Array  # (N, 9, 4, 4) T_base_link_0..7 and the flange
    clearances: dict[str, Clearance]
    clearance_times: dict[str, float]  # s, when each minimum occurs
    waypoint_times: Array  # (K,) s, when the motion passes each editable transfer waypoint


def preview(
    spec: SceneRef,
    plan_: PlacementPlan,
    operator: Sequence[OperatorShape] = (),
    period: float = 0.1,
) -> Preview:
    """Preview data of ``plan_``, sampled every ``period`` s (and at the end)."""
    scene = scene_for(spec, operator)
    kin = _kinematics()
    traj = plan_.trajectory
    times = np.unique(np.append(np.arange(0.0, traj.duration, period), traj.duration))
    q = np.array([traj.sample(float(t))[0] for t in times])
    inst = scene.spec.instrument
    T_flange_tcp = inst.T_flange_tcp if inst else np.eye(4)
    links = np.array([kin.link_poses(qi) for qi in q])
    tcp = links[:, -1] @ T_flange_tcp
    best: dict[str, Clearance] = {}
    when: dict[str, float] = {}
    for t, qi in zip(times, q, strict=True):
        for name, c in scene.clearances(qi).items():
            if name not in best or c.distance < best[name].distance:
                best[name], when[name] = c, float(t)
    # the timed samples pass through every waypoint (the spline interpolates them): nearest sample
    d = np.abs(plan_.transfer.positions[None, :, :] - plan_.waypoints[:, None, :]).max(axis=2)
    wp_times = plan_.transfer.times[np.argmin(d, axis=1)]
    return Preview(times, q, tcp, links, best, when, wp_times)


def revalidate(
    spec: SceneRef, plan_: PlacementPlan, operator: Sequence[OperatorShape] = ()
) -> float | None:
    """Re-validation at confirm time against the current scene (the operator's shapes now): the
    time of the first colliding sample of the plan's trajectory, or None when it is all free.
    The instrument may touch the anatomy only within the contact tolerance of the final pose."""
    scene = scene_for(spec, operator)
    kin = _kinematics()
    traj = plan_.trajectory
    t_approach = plan_.transfer.duration
    inst = scene.spec.instrument
    T_flange_tcp = inst.T_flange_tcp if inst else np.eye(4)
    tol = scene.spec.margins.contact_tolerance
    try:
        for t, q in zip(traj.times, traj.positions, strict=True):
            if t <= t_approach:
                scene.contact_allowed = False
            else:
                tcp = kin.fk(q) @ T_flange_tcp
                near = np.linalg.norm(tcp[:3, 3] - plan_.T_base_tcp[:3, 3]) <= tol + 1e-9
                scene.set_instrument_anatomy(None if near else 0.0)
            if not scene.is_valid(q):
                return float(t)
        return None
    finally:
        scene.contact_allowed = False
