"""The planning service: ``plan_request`` / ``edit_waypoint`` / ``cancel_plan`` -> a
``trajectory_preview`` whose plan goes through the execution service's lifecycle (protocol 1.8).

Nothing here moves the robot: a preview is submitted to the execution service
(``execution.submit``) with a re-validation coroutine; the lease holder's ``confirm_execute``
(protocol 1.5) runs it against the scene *now* (the operator's shapes, the patient's pose) in a
worker and refuses the confirm (refusal code ``scene``) on a collision.

Work split:

- On the event loop (cheap): validate, resolve the target pose in ``robot_base`` through the frame
  graph, read the measured joints, build the operator's shapes from the headset's latest sample.
  When the scene changed, its static description (``SceneSpec``) is built and written in a
  thread.
- In the host's worker pool (``ctx.pool``): the scene's collision model is built once per worker
  process: the spec is written once to a file in the data directory and each worker loads and
  registers it (``api.register_scene``) the first time a job names its key, so a request carries
  the key and the operator's shapes, never the mesh. Planning (``api.plan`` / ``api.edit``), the
  preview (``api.preview``) and the confirm-time re-check (``api.revalidate``) run there.
- Cancellation: a byte per job in a shared-memory block; the job's termination function reads
  it inline in the planner (no polling period). A newer request or ``cancel_plan`` sets it.

The operator's shapes (a planning aid, not safety-rated sensing): from the ``hmd`` service's latest
fresh sample (head and hands in ``W``) mapped into ``robot_base`` with the graph's
``robot_base <- W``: one sphere around the head (``head_radius_m``, ``head_offset_m`` behind the
eyes along ``H``'s +z), and per tracked hand a palm capsule (wrist to the middle finger's
proximal joint, ``palm_radius_m``) and one capsule per finger (proximal joint to tip, the joints'
radius plus ``hand_padding_m``). Each pair with the robot is padded by ``margins.operator``.
Without a fresh sample, or without ``robot_base <- W``, the plan has no operator shapes (the
preview says how many it used).

When the ``avatar`` service runs, the operator's shapes are its latest ones instead (head sphere,
torso, arm and hand capsules, margin included, in ``robot_base``; or its conservative volume for
two seconds after the headset's data went stale), and placement plans watch the avatar during
execution (``watch_avatar``: the execution service stops them when the operator comes too close
or enters the rest of the path). The hand capsules above are the fallback when it is off.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import itertools
import os
import pickle
import tempfile
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from multiprocessing import shared_memory
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from protocol.common import Pose
from protocol.errors import ErrorCode, ProtocolError
from protocol.planning import (
    CancelPlan,
    EditableWaypoint,
    EditWaypoint,
    ObstacleClearance,
    PlanCancelled,
    PlanRequest,
    PlanTimes,
    PoseArray,
    PreviewMotion,
    TrajectoryPreview,
)
from protocol.topics import PlanningMessage
from server import transforms as tf
from server.execution import Plan, Reason, make_plan
from server.frames import FrameError
from server.routing import Request, Rule
from server.services.base import Service, ServiceConfig, ServiceContext, ServiceStatus
from server.wire import matrix_of

if TYPE_CHECKING:
    from server.planning.placement import PlacementConfig, PlacementPlan
    from server.planning.scene_spec import Instrument, OperatorShape, SceneSpec
    from server.services.execution import ExecutionService

PLANNING_MINOR = 8  # the protocol family of this service
RETARGET_MINOR = 12  # from 1.12 the re-targeted plan's preview is sent unsolicited
Procedure = Literal["tms", "femoroplasty"]
FINGERS = ("thumb", "index", "middle", "ring", "little")
N_FLAGS = 64


# -- configuration ---------------------------------------------------------------------------
class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class MarginsConfig(_Strict):
    """Security margins per obstacle class, metres."""

    operator: float = Field(default=0.05, ge=0.0, le=0.5, description="operator's shapes")
    world: float = Field(default=0.01, ge=0.0, le=0.5, description="table and boxes")
    anatomy: float = Field(default=0.005, ge=0.0, le=0.5, description="the patient's anatomy")
    contact_tolerance: float = Field(
        default=0.003, ge=0.0, le=0.05, description="instrument may touch the anatomy this close"
    )


class BoxConfig(_Strict):
    """An environment box in ``robot_base`` (axis-aligned), metres."""

    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z][A-Za-z0-9_]*$")
    size: list[float] = Field(min_length=3, max_length=3, description="full sides x, y, z")
    centre: list[float] = Field(min_length=3, max_length=3)


class PlanningServiceConfig(ServiceConfig):
    """``[services.planning]``. Metres, radians, seconds."""

    planner: Literal["RRTConnect", "RRT", "AORRTC", "BITstar", "PRM", "RRTstar"] = Field(
        default="RRTConnect", description="OMPL planner of the transfer"
    )
    time_budget_s: float = Field(
        default=1.0, gt=0.0, le=60.0, description="planning (IK, path, simplification) budget"
    )
    speed_factor: float = Field(
        default=0.2, gt=0.0, le=1.0, description="fraction of the velocity/acceleration limits"
    )
    approach_offset_m: float = Field(
        default=0.05, gt=0.0, le=0.3, description="pre-placement pose back along the tool axis"
    )
    margins: MarginsConfig = Field(default_factory=MarginsConfig)
    procedure: Literal["auto", "tms", "femoroplasty"] = Field(
        default="auto", description="auto: the navigation service's, else tms"
    )
    anatomy_placement: Literal["auto", "frames", "scenario"] = Field(
        default="auto",
        description="frames: robot_base <- MRI from the graph; scenario: the built-in pose; "
        "auto: frames when it resolves, else (simulated only) the scenario",
    )
    scenario_meshes: Literal["builtin", "stand_in"] = Field(
        default="builtin", description="without navigation: the built-in meshes or primitives"
    )
    anatomy_tolerance_m: float = Field(
        default=0.002, gt=0.0, le=0.05, description="patient motion that rebuilds the scene"
    )
    table_top_m: float | None = Field(
        default=None, description="table top height in robot_base; default: the scenario's"
    )
    table_size_m: list[float] = Field(
        default_factory=lambda: [1.2, 0.7, 0.04], min_length=3, max_length=3
    )
    table_centre_xy_m: list[float] = Field(
        default_factory=lambda: [0.95, 0.0], min_length=2, max_length=2
    )
    boxes: list[BoxConfig] = Field(default_factory=list, max_length=16)
    head_radius_m: float = Field(default=0.12, gt=0.0, le=0.5)
    head_offset_m: float = Field(default=0.08, ge=0.0, le=0.3, description="behind the eyes")
    palm_radius_m: float = Field(default=0.045, gt=0.0, le=0.2)
    hand_padding_m: float = Field(default=0.01, ge=0.0, le=0.2)
    preview_period_s: float = Field(default=0.1, gt=0.0, le=1.0, description="preview samples")
    clearance_samples: int = Field(
        default=12, ge=2, le=200, description="instants the preview's clearances are computed at"
    )
    job_timeout_s: float = Field(
        default=30.0, gt=0.0, le=600.0, description="a job still running then is killed"
    )
    retarget: bool = Field(
        default=True,
        description="TMS: a head marker motion beyond the execution's patient motion tolerance "
        "during or after the approach stops the placement; a plan to the recomputed target is "
        "then previewed to the operator (nothing moves until it is confirmed)",
    )
    reference_window_s: float = Field(
        default=0.25, gt=0.0, le=2.0, description="patient marker readings averaged at plan time"
    )
    warm_up: bool = Field(
        default=True,
        description="at start, when there is a robot: start the pool, build the scene in every "
        "worker and plan once (else the first request pays it)",
    )


# -- cancellation flags ----------------------------------------------------------------------
class CancelFlags:
    """One byte per job slot in shared memory: the daemon sets it, the job's termination
    function reads it inline (the worker processes exist before this service: a
    ``multiprocessing.Event`` can only be handed to a process when it is spawned)."""

    def __init__(self, n: int = N_FLAGS) -> None:
        self._shm = shared_memory.SharedMemory(create=True, size=n)
        buf = self._shm.buf
        assert buf is not None
        self._buf = buf
        buf[:n] = bytes(n)
        self.name = self._shm.name
        self._n = n
        self._next = itertools.count()

    def take(self) -> CancelRef:
        i = next(self._next) % self._n
        self._buf[i] = 0
        return CancelRef(self.name, i)

    def set(self, ref: CancelRef) -> None:
        self._buf[ref.index] = 1

    def is_set(self, ref: CancelRef) -> bool:
        return bool(self._buf[ref.index])

    def close(self) -> None:
        self._buf.release()
        self._shm.close()
        with contextlib.suppress(FileNotFoundError):
            self._shm.unlink()


_opened: dict[str, shared_memory.SharedMemory] = {}  # in a worker: flags blocks by name


@dataclass(frozen=True)
class CancelRef:
    """Picklable: the flags block's name and this job's slot."""

    name: str
    index: int

    def __call__(self) -> bool:
        shm = _opened.get(self.name)
        if shm is None:
            shm = _opened[self.name] = shared_memory.SharedMemory(name=self.name)
        buf = shm.buf
        assert buf is not None
        return bool(buf[self.index])


# -- the worker side -------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneFile:
    """A scene registered under ``key`` in a worker, loaded from ``path`` the first time."""

    key: str
    path: str


_SLOT = "planning-service"
_worker_scene: str | None = None  # in a worker: the key of the scene registered as _SLOT


def _scene(ref: SceneFile) -> str:
    global _worker_scene
    from server.planning import api

    if _worker_scene != ref.key:
        with open(ref.path, "rb") as f:
            spec = pickle.load(f)
        api.register_scene(_SLOT, spec)  # replaces the previous scene: one per worker
        _worker_scene = ref.key
    return _SLOT


def warm_job(ref: SceneFile | None, hold_s: float) -> int:
    """Import the planning stack and register the scene (if there is one yet); take at least
    ``hold_s`` so that jobs submitted together land on different workers."""
    t0 = time.monotonic()
    import server.planning.api  # noqa: F401  (the planning stack: pinocchio, coal, OMPL, toppra)

    if ref is not None:
        _warm_plan(_scene(ref))
    time.sleep(max(0.0, hold_s - (time.monotonic() - t0)))
    return os.getpid()


def _warm_plan(ref: str) -> None:
    """One small plan: OMPL's and TOPP-RA's first calls cost about a second in a new process."""
    from server import transforms as tf_
    from server.planning import api
    from server.planning.errors import PlanningError
    from server.planning.robot import Kinematics
    from server.planning.scenarios import Q_HOME

    scene = api.scene_for(ref)
    inst = scene.spec.instrument
    T = Kinematics().fk(Q_HOME) @ (inst.T_flange_tcp if inst else np.eye(4))
    with contextlib.suppress(PlanningError):
        api.plan(ref, T @ tf_.translation(0.0, 0.0, -0.1), Q_HOME)


@dataclass(frozen=True, eq=False)
class PlanResult:
    plan: PlacementPlan
    preview: TrajectoryPreview  # plan_id and lease_generation filled on the loop
    seconds: float


def _pa(T: np.ndarray) -> PoseArray:
    p, q = tf.to_pos_quat(T)
    return PoseArray(p=(p[0], p[1], p[2]), q=(q[0], q[1], q[2], q[3]))


def _pose7(T: np.ndarray) -> np.ndarray:
    """Poses (..., 4, 4) -> (..., 7): position, then the quaternion [x, y, z, w]."""
    flat = T.reshape(-1, 4, 4)
    out = np.array([np.concatenate(tf.to_pos_quat(M)) for M in flat])
    return out.reshape(*T.shape[:-2], 7)


def _j7(q: Any) -> tuple[float, float, float, float, float, float, float]:
    v = [float(x) for x in q]
    return (v[0], v[1], v[2], v[3], v[4], v[5], v[6])


def _v3(p: Any) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))


def _result(
    ref: str,
    plan: PlacementPlan,
    operator: Sequence[OperatorShape],
    period: float,
    clearance_samples: int,
    procedure: Procedure,
    speed: float,
    t0: float,
) -> PlanResult:
    """The wire preview of ``plan``, built in the worker (the loop only fills in the id)."""
    from server.planning import api
    from server.planning.robot import Kinematics

    traj = plan.trajectory
    # clearances at no more than ``clearance_samples`` instants (a distance to a triangle mesh
    # costs tens of ms per configuration: 50-70 ms for the built-in femur), drawn every period
    pv = api.preview(ref, plan, operator, max(period, traj.duration / clearance_samples))
    scene = api.scene_for(ref, operator)
    inst = scene.spec.instrument
    T_flange_tcp = inst.T_flange_tcp if inst else np.eye(4)
    kin = Kinematics()
    times = np.unique(np.append(np.arange(0.0, traj.duration, period), traj.duration))
    qs = np.array([traj.sample(float(t))[0] for t in times])
    links = np.array([kin.link_poses(q) for q in qs])  # (n, 9, 4, 4)
    motion = PreviewMotion(
        t=times.tolist(),
        q=qs.tolist(),
        tcp=_pose7(links[:, -1] @ T_flange_tcp).tolist(),
        links=_pose7(links).tolist(),
    )
    waypoints = [
        EditableWaypoint(
            index=k, t=float(pv.waypoint_times[k]), q=_j7(q), tcp=_pa(kin.fk(q) @ T_flange_tcp)
        )
        for k, q in enumerate(plan.waypoints)
    ]
    clearances = [
        ObstacleClearance(
            obstacle=name,
            distance_m=float(c.distance),
            t=float(pv.clearance_times[name]),
            robot_part=c.robot_part[:64],
            point_robot=_v3(c.point_robot),
            point_obstacle=_v3(c.point_obstacle),
        )
        for name, c in sorted(pv.clearances.items())
    ]
    st = plan.times
    seconds = time.monotonic() - t0
    preview = TrajectoryPreview(
        plan_id="0",
        lease_generation=0,
        procedure=procedure,
        planner=plan.planner,
        duration_s=float(traj.duration),
        speed_factor=speed,
        start=_j7(traj.positions[0]),
        goal=_j7(traj.positions[-1]),
        target=_pa(plan.T_base_tcp),
        pre_placement=_pa(plan.T_base_pre),
        approach_offset_m=float(np.linalg.norm(plan.T_base_tcp[:3, 3] - plan.T_base_pre[:3, 3])),
        approach_start_s=float(plan.transfer.duration),
        motion=motion,
        waypoints=waypoints,
        clearances=clearances,
        replanned_segments=list(plan.replanned_segments),
        operator_shapes=len(operator),
        times=PlanTimes(
            ik_ms=st.ik * 1e3,
            plan_ms=st.plan * 1e3,
            approach_ms=st.approach * 1e3,
            timing_ms=st.timing * 1e3,
            check_ms=st.check * 1e3,
            total_ms=seconds * 1e3,
        ),
    )
    return PlanResult(plan, preview, seconds)


def plan_job(
    scene: SceneFile,
    T_base_tcp: np.ndarray,
    q_start: np.ndarray,
    operator: tuple[OperatorShape, ...],
    config: PlacementConfig,
    cancel: CancelRef,
    period: float,
    clearance_samples: int,
    procedure: Procedure,
) -> PlanResult:
    """Worker: the two-stage placement plan and its preview."""
    from server.planning import api

    t0 = time.monotonic()
    ref = _scene(scene)
    plan = api.plan(ref, T_base_tcp, q_start, operator, config, cancel=cancel)
    return _result(
        ref, plan, operator, period, clearance_samples, procedure, config.timing.speed_factor, t0
    )


def edit_job(
    scene: SceneFile,
    plan: PlacementPlan,
    k: int,
    q: np.ndarray | None,
    T_base_tcp: np.ndarray | None,
    operator: tuple[OperatorShape, ...],
    config: PlacementConfig,
    cancel: CancelRef,
    period: float,
    clearance_samples: int,
    procedure: Procedure,
) -> PlanResult:
    """Worker: ``plan`` with waypoint k moved, and its preview."""
    from server.planning import api

    t0 = time.monotonic()
    ref = _scene(scene)
    new = api.edit(ref, plan, k, q, T_base_tcp, operator, config, cancel=cancel)
    return _result(
        ref, new, operator, period, clearance_samples, procedure, config.timing.speed_factor, t0
    )


def correction_job(
    scene: SceneFile,
    T_base_tcp: np.ndarray,
    q_now: np.ndarray,
    operator: tuple[OperatorShape, ...],
    contact_within: float,
    speed_factor: float,
) -> Any:
    """Worker: a placement's correction move (``api.correction``)."""
    from server.planning import api

    return api.correction(_scene(scene), T_base_tcp, q_now, operator, contact_within, speed_factor)


def revalidate_job(
    scene: SceneFile, plan: PlacementPlan, operator: tuple[OperatorShape, ...]
) -> tuple[float, list[tuple[str, str]]] | None:
    """Worker: the first colliding sample's time and pairs against the scene now, or None."""
    from server.planning import api

    ref = _scene(scene)
    t = api.revalidate(ref, plan, operator)
    if t is None:
        return None
    traj = plan.trajectory
    q = traj.positions[int(np.argmin(np.abs(traj.times - t)))]
    scene_ = api.scene_for(ref, operator)
    return t, scene_.colliding_pairs(q)


# -- scene description (loop side, cheap) ---------------------------------------------------
def instrument_from_navigation(inst: Any) -> Instrument:
    """The planning shapes of navigation's instrument model (``Figure8Coil`` or
    ``DrillInjector``): boxes and cylinders enclosing its parts, built in its TCP frame (the
    frame of navigation's display meshes) and mounted with its ``T_flange_tcp``."""
    from server.planning.robot import segment_frame
    from server.planning.scene_spec import Instrument, Shape

    T_ft = np.asarray(inst.T_flange_tcp, dtype=np.float64)
    flange_in_tcp = tf.invert(T_ft)[:3, 3]

    def mounted(name: str, kind: Any, size: tuple[float, ...], T_tcp_shape: np.ndarray) -> Shape:
        return Shape(name, kind, size, T_ft @ T_tcp_shape)

    def rod(name: str, r: float, a: np.ndarray, b: np.ndarray) -> Shape:
        return mounted(name, "cylinder", (r, float(np.linalg.norm(b - a))), segment_frame(a, b))

    if hasattr(inst, "wing_outer_radius"):  # figure-8 coil: TCP at the winding plane's centre
        r, sep, h, shell = (
            inst.wing_outer_radius,
            inst.wing_separation,
            inst.casing_thickness,
            inst.shell_thickness,
        )
        top = shell - h  # the casing spans z in [shell - h, shell], bottom on the scalp side
        body = mounted(
            "coil_body", "box", (2 * r + sep, 2 * r, h), tf.translation(0.0, 0.0, top + h / 2)
        )
        start = 0.6 * r  # the handle leaves the casing along +y, flush with its bottom
        z_h = shell - inst.handle_radius
        handle = rod(
            "coil_handle",
            inst.handle_radius,
            np.array([0.0, start, z_h]),
            np.array([0.0, start + inst.handle_length, z_h]),
        )
        stem = rod("coil_stem", 0.03, np.array([0.0, 0.0, top]), flange_in_tcp)
        return Instrument("tms_coil", (stem, body, handle), T_ft)
    bit_end = np.array([0.0, 0.0, -inst.bit_length])  # the bit ahead of the body, tip at z = 0
    body_end = bit_end - np.array([0.0, 0.0, inst.body_length])
    bit = rod("drill_bit", inst.bit_radius, bit_end, np.zeros(3))
    body = rod("drill_body", inst.body_radius, body_end, bit_end)
    return Instrument("drill_injector", (body, bit), T_ft)


def operator_shapes(
    sample: Any, T_base_W: np.ndarray, cfg: PlanningServiceConfig
) -> tuple[OperatorShape, ...]:
    """The operator's head sphere and hand capsules (see the module docstring), robot_base."""
    from server.planning.scene_spec import OperatorShape

    def base(p: Any) -> np.ndarray:
        return np.asarray(T_base_W[:3, :3] @ np.asarray(p, dtype=np.float64) + T_base_W[:3, 3])

    def capsule(a: np.ndarray, b: np.ndarray, r: float) -> OperatorShape:
        if np.linalg.norm(b - a) < 1e-4:
            return OperatorShape.sphere(a, r)
        return OperatorShape.capsule(a, b, r)

    out: list[OperatorShape] = []
    T_W_H = matrix_of(sample.head)
    centre = T_W_H[:3, :3] @ np.array([0.0, 0.0, cfg.head_offset_m]) + T_W_H[:3, 3]
    out.append(OperatorShape.sphere(base(centre), cfg.head_radius_m))
    for hand in (sample.left, sample.right):
        if hand is None:
            continue
        j = _hand_rows(hand)
        if "wrist" in j and "middle_proximal" in j:
            wrist, middle = base(j["wrist"][0]), base(j["middle_proximal"][0])
            out.append(capsule(wrist, middle, cfg.palm_radius_m))
        for finger in FINGERS:
            a = j.get(f"{finger}_proximal")
            b = j.get(f"{finger}_tip")
            if a is None or b is None:
                continue
            r = max(a[1], b[1]) + cfg.hand_padding_m
            out.append(capsule(base(a[0]), base(b[0]), r))
    return tuple(out)


def _hand_rows(hand: Any) -> dict[str, tuple[Any, float]]:
    """Joint name -> (position, radius), from a hand's ``joints`` or (protocol 1.6 and later)
    whichever form its ``rows()`` reads."""
    rows = getattr(hand, "rows", None)
    if callable(rows):
        return {n: (p, float(r)) for n, (p, _q, r) in rows().items()}
    return {n: (j.position, float(j.radius)) for n, j in (hand.joints or {}).items()}


@dataclass
class _Scene:
    ref: SceneFile
    procedure: Procedure
    T_base_mri: np.ndarray | None  # where the anatomy was placed (None: scenario pose)
    source: str  # for status and errors
    anatomy_id: int


@dataclass
class _Job:
    request: str
    request_id: int
    session_id: str
    client: str
    cancel: CancelRef
    why: str = ""  # why it was cancelled


@dataclass(frozen=True, eq=False)
class _Goal:
    """A navigation target's placement: the goal in MRI, the instrument, and the patient
    marker's pose when it was planned (the mean of a short window of readings)."""

    T_MRI_goal: np.ndarray
    T_flange_tcp: np.ndarray
    T_N_patient: np.ndarray | None


@dataclass
class _Owned:
    """A preview this service made: its placement plan and the scene it was planned in."""

    plan: PlacementPlan
    scene: _Scene
    procedure: Procedure
    speed: float
    session_id: str
    client: str = ""
    goal: _Goal | None = None  # None: a plan to a pose, not to the navigation target


@dataclass
class _Counters:
    requests: int = 0
    previews: int = 0
    failed: int = 0
    cancelled: int = 0
    revalidations: int = 0
    revalidation_refusals: int = 0
    scenes: int = 0
    corrections: int = 0  # correction moves planned
    retargets: int = 0  # plans made by the daemon after the patient moved


class PlanningService(Service):
    name = "planning"
    Config = PlanningServiceConfig

    def __init__(self, config: PlanningServiceConfig | None = None) -> None:
        self.config = config or PlanningServiceConfig()
        self._ctx: ServiceContext | None = None
        self._flags: CancelFlags | None = None
        self._scene: _Scene | None = None
        self._scene_lock = asyncio.Lock()
        self._scene_dir: str | None = None
        self._scene_ids = itertools.count(1)
        self._job: _Job | None = None
        self._owned: OrderedDict[str, _Owned] = OrderedDict()
        self._retired: list[_Scene] = []  # replaced scenes whose files may still be needed
        self._using: collections.Counter[str] = collections.Counter()  # scene file -> jobs
        self._warm: asyncio.Task[None] | None = None
        self.counters = _Counters()
        self.last_error = ""
        self.latest_preview: TrajectoryPreview | None = None  # the newest sent (for display)
        self._unsubscribe: list[Any] = []
        self._retarget: asyncio.Task[None] | None = None

    def __repr__(self) -> str:
        job = "" if self._job is None else f" job={self._job.request}#{self._job.request_id}"
        scene = "none" if self._scene is None else self._scene.ref.key
        return f"<PlanningService scene={scene}{job} previews={self.counters.previews}>"

    # -- life cycle ----------------------------------------------------------------------------
    async def start(self, ctx: ServiceContext) -> None:
        self._ctx = ctx
        self._flags = CancelFlags()
        self._scene_dir = tempfile.mkdtemp(prefix="planning-", dir=_ensure(ctx.data_dir))
        ctx.register(
            PlanRequest, self._on_plan_request, Rule.lease_holder, since_minor=PLANNING_MINOR
        )
        ctx.register(EditWaypoint, self._on_edit, Rule.lease_holder, since_minor=PLANNING_MINOR)
        ctx.register(CancelPlan, self._on_cancel, Rule.lease_holder, since_minor=PLANNING_MINOR)
        from server.events import ExecutionEnded, PatientMovedAtTarget

        self._unsubscribe = [
            ctx.events.subscribe(ExecutionEnded, self._on_ended),
            ctx.events.subscribe(PatientMovedAtTarget, self._on_moved_at_target),
        ]
        execution = ctx.service("execution")
        robot = execution is not None and execution.status().ok
        if self.config.warm_up and robot:  # without a robot nothing can be planned
            self._warm = asyncio.create_task(self._warm_up(), name="planning-warm-up")

    async def stop(self) -> None:
        for undo in self._unsubscribe:
            undo()
        self._unsubscribe = []
        if self._retarget is not None:
            self._retarget.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._retarget
        if self._warm is not None:
            self._warm.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._warm
        if self._job is not None and self._flags is not None:
            self._flags.set(self._job.cancel)
        if self._flags is not None:
            self._flags.close()
            self._flags = None
        if self._scene_dir is not None:
            for name in os.listdir(self._scene_dir):
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(self._scene_dir, name))
            with contextlib.suppress(OSError):
                os.rmdir(self._scene_dir)

    def status(self) -> ServiceStatus:
        counters = asdict(self.counters)
        if self._job is not None:
            detail = f"{self._job.request} #{self._job.request_id} of {self._job.client}"
            return ServiceStatus("planning", True, detail=detail, counters=counters)
        scene = "no scene yet" if self._scene is None else self._scene.source
        return ServiceStatus("idle", True, detail=scene, counters=counters)

    async def _warm_up(self) -> None:
        """Start the pool, and build the default scene in every worker before the first request."""
        ctx = self._ctx
        assert ctx is not None
        try:
            pool = await self._pool()
            ref: SceneFile | None = None
            try:
                ref = (await self._current_scene()).ref
            except ProtocolError as e:  # e.g. no registration yet: import the stack only
                ctx.log.info("planning: no scene to warm up yet (%s)", e.message)
            await asyncio.gather(
                *(self._pool_run(pool, warm_job, ref, 0.3, timeout=120.0) for _ in range(pool.size))
            )
        except Exception:
            ctx.log.exception("planning: warm-up failed; workers build the scene on first use")

    async def _pool(self) -> Any:
        ctx = self._ctx
        assert ctx is not None
        if ctx.start_pool is not None:
            return await ctx.start_pool()
        return ctx.pool

    # -- helpers -------------------------------------------------------------------------------
    def _execution(self) -> ExecutionService:
        from server.services.execution import ExecutionService

        assert self._ctx is not None
        svc = self._ctx.service("execution")
        if not isinstance(svc, ExecutionService):
            raise ProtocolError(ErrorCode.unavailable, "no execution service: nothing can move")
        return svc

    def _navigation(self) -> Any:
        assert self._ctx is not None
        return self._ctx.service("navigation")

    def _in_base(self, pose: Pose, what: str) -> np.ndarray:
        ctx = self._ctx
        assert ctx is not None
        try:
            T_base_frame = ctx.frames.get("robot_base", pose.frame).T
        except FrameError as e:
            raise ProtocolError(
                ErrorCode.unknown_frame, f"{what} in frame {pose.frame!r}: {e}"
            ) from None
        return np.asarray(T_base_frame @ matrix_of(pose))

    def _navigation_target(self) -> np.ndarray:
        ctx = self._ctx
        assert ctx is not None
        if ctx.frames.edge("MRI", "instrument_target") is None:
            why = "the navigation service is off" if self._navigation() is None else "none is set"
            raise ProtocolError(ErrorCode.refused, f"no navigation target: {why}")
        try:
            return np.asarray(ctx.frames.get("robot_base", "instrument_target").T)
        except FrameError as e:
            raise ProtocolError(
                ErrorCode.unavailable, f"the navigation target cannot be placed: {e}"
            ) from None

    def _procedure(self) -> Procedure:
        if self.config.procedure != "auto":
            return self.config.procedure
        nav = self._navigation()
        proc = getattr(nav, "procedure", None) if nav is not None else None
        return "femoroplasty" if proc == "femoroplasty" else "tms"

    def _T_base_mri(self, own_anatomy: bool = True) -> np.ndarray | None:
        """Where the anatomy is in robot_base; None: the built-in scenario's own pose (only for
        the planner's own meshes: navigation's anatomy is in MRI and must be registered)."""
        ctx = self._ctx
        assert ctx is not None
        mode = self.config.anatomy_placement
        if mode == "scenario" and own_anatomy:
            return None
        try:
            return np.asarray(ctx.frames.get("robot_base", "MRI").T)
        except FrameError as e:
            if mode == "auto" and ctx.world is not None and own_anatomy:
                return None  # simulated: the built-in scenario's pose
            raise ProtocolError(
                ErrorCode.unavailable,
                f"the patient's anatomy cannot be placed (no registration chain): {e}",
            ) from None

    def _avatar(self) -> Any:
        assert self._ctx is not None
        avatar = self._ctx.service("avatar")
        return avatar if callable(getattr(avatar, "planning_shapes", None)) else None

    def _operator(self) -> tuple[OperatorShape, ...]:
        ctx = self._ctx
        assert ctx is not None
        avatar = self._avatar()
        if avatar is not None:
            from server.planning.scene_spec import OperatorShape

            base = avatar.planning_shapes()
            return tuple(
                OperatorShape.sphere(s.a, s.radius)
                if s.kind == "sphere" or np.linalg.norm(s.b - s.a) < 1e-4
                else OperatorShape.capsule(s.a, s.b, s.radius)
                for s in base
            )
        hmd = ctx.service("hmd")
        latest = getattr(hmd, "latest_fresh", None)
        sample = latest() if callable(latest) else None
        if sample is None:
            return ()
        try:
            T_base_W = ctx.frames.get("robot_base", "W").T
        except FrameError:
            return ()
        return operator_shapes(sample, np.asarray(T_base_W), self.config)

    def _placement_config(self, speed: float) -> PlacementConfig:
        from server.planning.placement import PlacementConfig
        from server.planning.planner import PlannerConfig
        from server.planning.timing import TimingConfig

        c = self.config
        return PlacementConfig(
            approach_offset=c.approach_offset_m,
            planner=PlannerConfig(planner=c.planner, time_budget=c.time_budget_s),
            timing=TimingConfig(speed_factor=speed),
        )

    # -- the scene ---------------------------------------------------------------------------
    async def _current_scene(self) -> _Scene:
        """The registered scene, rebuilt when the procedure, the anatomy or its pose changed."""
        async with self._scene_lock:
            proc = self._procedure()
            nav = self._navigation()
            anatomy = getattr(nav, "anatomy", None) if nav is not None else None
            instrument = getattr(nav, "instrument", None) if nav is not None else None
            if nav is not None and anatomy is None:
                raise ProtocolError(ErrorCode.unavailable, "the navigation anatomy is loading")
            T = self._T_base_mri(own_anatomy=anatomy is None)
            anatomy_id = id(anatomy) if anatomy is not None else 0
            s = self._scene
            if (
                s is not None
                and s.procedure == proc
                and s.anatomy_id == anatomy_id
                and _same_pose(s.T_base_mri, T, self.config.anatomy_tolerance_m)
            ):
                return s
            key = f"{proc}-{next(self._scene_ids)}"
            assert self._scene_dir is not None
            path = os.path.join(self._scene_dir, f"{key}.pickle")
            # off the loop: loading the shipped meshes, validating and writing them
            source = await asyncio.to_thread(self._write_spec, path, proc, anatomy, instrument, T)
            old = self._scene
            self._scene = _Scene(SceneFile(key, path), proc, T, source, anatomy_id)
            self.counters.scenes += 1
            if old is not None:
                self._retired.append(old)
                self._reap_scenes()
            return self._scene

    async def _pool_run(self, pool: Any, fn: Any, *args: Any, timeout: float) -> Any:
        """``pool.run``, holding the scene files among ``args`` until the job is over (a worker
        that has not cached a scene reads its file: it must not be deleted under the job)."""
        refs = [a.path for a in args if isinstance(a, SceneFile)]
        self._using.update(refs)
        try:
            return await pool.run(fn, *args, timeout=timeout)
        finally:
            self._using.subtract(refs)
            self._reap_scenes()

    def _reap_scenes(self) -> None:
        """Delete the files of replaced scenes no running job and no kept preview needs."""
        kept = []
        for s in self._retired:
            if self._using[s.ref.path] > 0 or any(o.scene is s for o in self._owned.values()):
                kept.append(s)
                continue
            with contextlib.suppress(OSError):
                os.unlink(s.ref.path)
        self._retired = kept

    def _write_spec(
        self,
        path: str,
        proc: Procedure,
        anatomy: Any,
        instrument: Any,
        T_base_mri: np.ndarray | None,
    ) -> str:
        """In a thread: build the scene description, write it to ``path``; its description."""
        spec, source = self._spec(proc, anatomy, instrument, T_base_mri)
        _write_pickle(path, spec)
        return source

    def _spec(
        self, proc: Procedure, anatomy: Any, instrument: Any, T_base_mri: np.ndarray | None
    ) -> tuple[SceneSpec, str]:
        from server.planning import scenarios
        from server.planning.scene_spec import Margins, Mesh, SceneSpec, Shape

        c = self.config
        builtin = c.scenario_meshes == "builtin"
        if proc == "tms":
            base = scenarios.tms_spec(builtin=builtin)
        else:
            base = scenarios.femur_spec(builtin=builtin)
        mesh = base.anatomy
        assert mesh is not None and base.table is not None
        source = f"{proc}: built-in scenario {mesh.name} ({scenarios.anatomy_source(mesh.name)})"  # type: ignore[arg-type]
        if anatomy is not None:
            v = np.asarray(anatomy.vertices, dtype=np.float64)
            f = np.asarray(anatomy.faces, dtype=np.int64)
            T = np.eye(4) if T_base_mri is None else T_base_mri
            mesh = Mesh(str(anatomy.name)[:64], v, f, T)
            source = f"{proc}: navigation anatomy {anatomy.name!r}"
        elif T_base_mri is not None:
            loaded = _builtin_mri(mesh.name) if builtin else None
            if loaded is not None:
                mesh = Mesh(mesh.name, loaded[0], loaded[1], T_base_mri)
            else:  # a stand-in in its own frame, centred on the MRI origin
                mesh = Mesh(mesh.name, mesh.vertices, mesh.faces, T_base_mri)
            source += ", placed by robot_base <- MRI"
        inst = instrument_from_navigation(instrument) if instrument is not None else base.instrument
        top = c.table_top_m if c.table_top_m is not None else float(base.table.T[2, 3] + 0.02)
        sx, sy, sz = c.table_size_m
        table = Shape(
            "table",
            "box",
            (sx, sy, sz),
            tf.translation(c.table_centre_xy_m[0], c.table_centre_xy_m[1], top - sz / 2),
        )
        boxes = tuple(
            Shape(b.name, "box", tuple(b.size), tf.translation(*b.centre)) for b in c.boxes
        )
        m = c.margins
        spec = SceneSpec(
            instrument=inst,
            anatomy=mesh,
            anatomy_model=base.anatomy_model,
            table=table,
            boxes=boxes,
            margins=Margins(
                operator=m.operator,
                world=m.world,
                anatomy=m.anatomy,
                contact_tolerance=m.contact_tolerance,
            ),
            operator_capsules=12,
            operator_spheres=2,
        )
        return spec, source

    # -- jobs ----------------------------------------------------------------------------------
    def _begin(self, req: Request[Any]) -> _Job:
        s = req.session
        return self._begin_job(req.msg.type, req.id or 0, s.session_id, s.client)

    def _begin_job(self, request: str, request_id: int, session_id: str, client: str) -> _Job:
        assert self._flags is not None
        if self._job is not None:
            self._job.why = f"a newer {request} (request {request_id}) from {client} replaced it"
            self._flags.set(self._job.cancel)
        job = _Job(request, request_id, session_id, client, self._flags.take())
        self._job = job
        self._publish(job, "planning")
        return job

    def _publish(
        self, job: _Job, state: str, plan_id: str | None = None, code: str = "", message: str = ""
    ) -> None:
        ctx = self._ctx
        assert ctx is not None
        ctx.publish(
            "planning",
            PlanningMessage(
                stamp=ctx.clock(),
                request=job.request,
                request_id=job.request_id,
                session_id=job.session_id,
                client=job.client,
                state=state,
                plan_id=plan_id,
                code=code,
                message=message[:512],
            ),
        )

    async def _plan_to(
        self, T_base_tcp: np.ndarray, speed: float, begin: Callable[[], _Job]
    ) -> tuple[_Job, PlanResult, _Scene]:
        """A placement to ``T_base_tcp`` from the measured joints, around the operator's shapes
        now, in the worker pool; ``begin`` starts its job (replacing a running one) once the
        scene is current."""
        q0 = self._execution().measured_joints()
        scene = await self._current_scene()
        operator = self._operator()
        job = begin()
        result = await self._run(
            job,
            plan_job,
            scene.ref,
            T_base_tcp,
            q0,
            operator,
            self._placement_config(speed),
            job.cancel,
            self.config.preview_period_s,
            self.config.clearance_samples,
            scene.procedure,
        )
        return job, result, scene

    async def _run(self, job: _Job, fn: Any, *args: Any) -> PlanResult:
        """Run a planning job; typed failures become ``refused`` errors with the reason."""
        from server.planning.errors import PlanningCancelled, PlanningError

        ctx = self._ctx
        assert ctx is not None and self._flags is not None
        pool = await self._pool()
        try:
            result: PlanResult = await self._pool_run(
                pool, fn, *args, timeout=self.config.job_timeout_s
            )
            if self._flags is not None and self._flags.is_set(job.cancel):
                raise PlanningCancelled("cancelled after it finished")
        except PlanningCancelled:
            self.counters.cancelled += 1
            why = job.why or "cancelled"
            self._publish(job, "cancelled", code="cancelled", message=why)
            raise ProtocolError(ErrorCode.refused, f"cancelled: {why}") from None
        except PlanningError as e:
            self.counters.failed += 1
            text = _explain(e)
            self.last_error = text
            self._publish(job, "failed", code=e.code, message=text)
            raise ProtocolError(ErrorCode.refused, text) from None
        except ProtocolError:
            raise
        except Exception as e:
            self.counters.failed += 1
            text = f"planning failed: {type(e).__name__}: {e}"
            self.last_error = text
            self._publish(job, "failed", code="planning_failed", message=text)
            ctx.log.exception("planning: %s job failed", job.request)
            raise ProtocolError(ErrorCode.unavailable, text) from None
        finally:
            if self._job is job:
                self._job = None
        return result

    def _finish(
        self,
        reply_to: int | None,
        job: _Job,
        result: PlanResult,
        owned: _Owned,
        old: str | None,
        announce: Callable[[str], Reason] | None = None,
    ) -> TrajectoryPreview:
        """Submit the new plan to the lifecycle (superseding the previous preview) and reply."""
        from server.execution.correction import PatientTarget
        from server.services.execution import CorrectionSpec

        ctx = self._ctx
        assert ctx is not None
        execution = self._execution()
        traj = result.plan.trajectory
        goal = owned.goal
        follow = goal is not None and owned.procedure == "tms" and self.config.retarget
        plan = make_plan(
            "placement",
            traj,
            traj.positions[0],
            label=owned.procedure,
            watch_avatar=self._avatar() is not None,
            patient_reference=goal.T_N_patient if follow and goal is not None else None,
        )
        if goal is None:
            correction = CorrectionSpec(None, unavailable="the plan's goal is a pose, not a target")
        else:
            correction = CorrectionSpec(
                PatientTarget(goal.T_MRI_goal, goal.T_flange_tcp),
                functools.partial(self._correction_move, plan.plan_id),
            )
        execution.submit(
            plan,
            owned.session_id,
            owned.client,
            revalidate=functools.partial(self._revalidate, plan.plan_id),
            correction=correction,
            announce=None if announce is None else announce(plan.plan_id),
        )
        self._owned[plan.plan_id] = owned
        self._owned.move_to_end(plan.plan_id)
        while len(self._owned) > 16:
            self._owned.popitem(last=False)
        self._reap_scenes()
        self.counters.previews += 1
        self._publish(job, "previewed", plan_id=plan.plan_id)
        self.latest_preview = result.preview.model_copy(
            update={
                "plan_id": plan.plan_id,
                "lease_generation": ctx.lease.generation,
                "reply_to": reply_to,
                "supersedes": old,
            }
        )
        return self.latest_preview

    # -- requests ------------------------------------------------------------------------------
    async def _on_plan_request(self, req: Request[PlanRequest]) -> TrajectoryPreview:
        msg = req.msg
        self.counters.requests += 1
        if (msg.pose is None) == (msg.target is None):
            raise ProtocolError(
                ErrorCode.invalid_message, "give exactly one of 'pose' and 'target'"
            )
        execution = self._execution()
        active = execution.lifecycle.active
        if active is not None:
            raise ProtocolError(
                ErrorCode.refused,
                f"the robot is {active.state.value} plan {active.plan_id}: wait or stop it first",
            )
        T = self._in_base(msg.pose, "pose") if msg.pose is not None else self._navigation_target()
        goal = None if msg.pose is not None else self._goal()
        speed = msg.speed_factor or self.config.speed_factor
        job, result, scene = await self._plan_to(T, speed, lambda: self._begin(req))
        s = req.session
        owned = _Owned(result.plan, scene, scene.procedure, speed, s.session_id, s.client, goal)
        return self._finish(req.id, job, result, owned, None)

    async def _on_edit(self, req: Request[EditWaypoint]) -> TrajectoryPreview:
        msg = req.msg
        self.counters.requests += 1
        if (msg.joints is None) == (msg.pose is None):
            raise ProtocolError(
                ErrorCode.invalid_message, "give exactly one of 'joints' and 'pose'"
            )
        owned = self._owned.get(msg.plan_id)
        execution = self._execution()
        if owned is None:
            raise ProtocolError(
                ErrorCode.refused, f"plan {msg.plan_id} is not a placement preview of this daemon"
            )
        state = execution.plan_state(msg.plan_id)
        if state is None or state.value != "previewed" or execution.lifecycle.latest != msg.plan_id:
            now = "unknown" if state is None else state.value
            raise ProtocolError(
                ErrorCode.refused,
                f"plan {msg.plan_id} is {now}, not the latest preview: only that one can be edited",
            )
        last = owned.plan.waypoints.shape[0] - 1
        if msg.index > last:
            raise ProtocolError(
                ErrorCode.invalid_message,
                f"waypoint {msg.index} does not exist (editable: 1..{last})",
            )
        q = None if msg.joints is None else np.asarray(msg.joints, dtype=np.float64)
        T = None if msg.pose is None else self._in_base(msg.pose, "waypoint pose")
        operator = self._operator()
        job = self._begin(req)
        result = await self._run(
            job,
            edit_job,
            owned.scene.ref,
            owned.plan,
            msg.index,
            q,
            T,
            operator,
            self._placement_config(owned.speed),
            job.cancel,
            self.config.preview_period_s,
            self.config.clearance_samples,
            owned.procedure,
        )
        if execution.lifecycle.latest != msg.plan_id:
            raise ProtocolError(
                ErrorCode.refused, f"plan {msg.plan_id} was superseded while the edit was planned"
            )
        s = req.session
        new = _Owned(
            result.plan,
            owned.scene,
            owned.procedure,
            owned.speed,
            s.session_id,
            s.client,
            owned.goal,
        )
        return self._finish(req.id, job, result, new, msg.plan_id)

    def _on_cancel(self, req: Request[CancelPlan]) -> PlanCancelled:
        job = self._job
        if job is None or self._flags is None:
            return PlanCancelled(cancelled=None)
        job.why = f"cancel_plan from {req.session.client}"
        self._flags.set(job.cancel)
        return PlanCancelled(cancelled=job.request_id)

    # -- the placement's goal, its correction and the TMS re-target ------------------------------
    def _goal(self) -> _Goal | None:
        """The navigation target's goal in MRI, the instrument, the patient marker now."""
        ctx = self._ctx
        assert ctx is not None
        inst = getattr(self._navigation(), "instrument", None)
        e = ctx.frames.edge("MRI", "instrument_target")
        if e is None or inst is None:
            return None
        T_ft = np.asarray(inst.T_flange_tcp, dtype=np.float64).copy()
        return _Goal(np.asarray(e.T, dtype=np.float64).copy(), T_ft, self._patient_reference())

    def _patient_reference(self) -> np.ndarray | None:
        """N <- O_head: the mean of its readings of the last ``reference_window_s`` (outliers
        rejected), or the latest alone when there are fewer than three; None when unseen."""
        from server.calibration import CalibrationError, average_poses

        ctx = self._ctx
        assert ctx is not None
        e = ctx.frames.edge("N", "O_head")
        if e is None or ctx.clock() - e.stamp > 0.2:
            return None
        start = e.stamp - self.config.reference_window_s
        Ts = [x.T for x in ctx.frames.history("N", "O_head") if x.stamp >= start]
        if len(Ts) < 3:
            return np.asarray(e.T, dtype=np.float64).copy()
        try:
            return average_poses(np.array(Ts)).T
        except CalibrationError:
            return np.asarray(e.T, dtype=np.float64).copy()

    async def _correction_move(self, plan_id: str, q: np.ndarray, T_goal: np.ndarray) -> Any:
        """The execution service's correction move of ``plan_id`` (see ``api.correction``)."""
        from server.planning.errors import PlanningError

        owned = self._owned.get(plan_id)
        if owned is None:
            raise ProtocolError(ErrorCode.refused, f"plan {plan_id}'s scene is no longer kept")
        cfg = self._execution().config.correction
        # the whole move stays within one step of its goal, the start within the bound
        reach = max(cfg.bound_mm, cfg.max_step_mm) * 1e-3
        contact = reach + self.config.margins.contact_tolerance
        pool = await self._pool()
        try:
            traj = await self._pool_run(
                pool,
                correction_job,
                owned.scene.ref,
                T_goal,
                q,
                self._operator(),
                contact,
                cfg.speed_factor,
                timeout=self.config.job_timeout_s,
            )
        except PlanningError as e:
            raise ProtocolError(ErrorCode.refused, _explain(e)) from None
        self.counters.corrections += 1
        return traj

    def _on_ended(self, ev: Any) -> None:
        """A TMS placement stopped because the patient moved: plan to the recomputed target."""
        owned = self._owned.get(ev.plan_id)
        if ev.code != "patient_moved" or owned is None or owned.goal is None:
            return
        self._start_retarget(ev.plan_id, owned, ev.message, "during")

    def _on_moved_at_target(self, ev: Any) -> None:
        """The head moved after a TMS placement reached its target: plan to the new target."""
        owned = self._owned.get(ev.plan_id)
        if owned is None or owned.goal is None:
            return
        self._start_retarget(ev.plan_id, owned, ev.message, "after")

    def _start_retarget(self, plan_id: str, owned: _Owned, moved: str, when: str) -> None:
        if not self.config.retarget:
            return
        if self._retarget is not None and not self._retarget.done():
            self._retarget.cancel()
        self._retarget = asyncio.create_task(
            self._retarget_plan(plan_id, owned, moved, when), name="planning-retarget"
        )

    async def _retarget_plan(self, old: str, owned: _Owned, moved: str, when: str) -> None:
        """Once the robot is at rest: a new plan from where it stands to the goal the moved
        head gives (the target is in MRI), previewed and announced to the operator who
        confirmed plan ``old`` (the patient moved ``when`` it: during or after); nothing moves
        until that operator confirms it."""
        ctx = self._ctx
        assert ctx is not None and owned.goal is not None
        try:
            execution = self._execution()
            await _robot_at_rest(execution)
            holder = ctx.lease.holder
            if holder is None or holder.session_id != owned.session_id:
                ctx.log.info("planning: no re-target of %s: its operator lost the lease", old)
                return
            goal = _Goal(owned.goal.T_MRI_goal, owned.goal.T_flange_tcp, self._patient_reference())
            try:
                T = np.asarray(ctx.frames.get("robot_base", "MRI").T) @ goal.T_MRI_goal
            except FrameError as e:
                raise ProtocolError(
                    ErrorCode.unavailable, f"the target cannot be placed: {e}"
                ) from None
            job, result, scene = await self._plan_to(
                T,
                owned.speed,
                lambda: self._begin_job("plan_request", 0, owned.session_id, owned.client),
            )
        except asyncio.CancelledError:
            raise
        except Exception as e:
            text = e.message if isinstance(e, ProtocolError) else f"{type(e).__name__}: {e}"
            ctx.log.warning("planning: re-target of %s failed: %s", old, text)
            self._tell(
                "warning",
                "patient_moved",
                f"the patient moved {when} plan {old}; no plan to the recomputed target "
                f"({text}): plan again",
            )
            return
        self.counters.retargets += 1
        new = _Owned(
            result.plan, scene, scene.procedure, owned.speed, owned.session_id, owned.client, goal
        )

        def why(plan_id: str) -> Reason:
            return Reason(
                "patient_moved",
                f"the patient moved {when} plan {old} ({moved}); plan {plan_id} goes to the "
                f"recomputed target: preview it, and confirm it to move",
            )

        preview = self._finish(None, job, result, new, None, announce=why)
        self._tell("warning", "patient_moved", why(preview.plan_id).message, preview)

    def _tell(
        self, level: str, code: str, message: str, preview: TrajectoryPreview | None = None
    ) -> None:
        """An ``alert`` to the lease holder, and (1.12) the preview it names, unsolicited."""
        from protocol.messages import Alert

        ctx = self._ctx
        assert ctx is not None
        h = ctx.lease.holder
        if h is None or h.closing:
            return
        try:
            h.send(Alert(level=level, code=code, message=message[:1024], stamp=ctx.clock()))
            if preview is not None and h.minor >= RETARGET_MINOR:
                h.send(preview)
        except Exception:
            ctx.log.exception("planning: could not tell the operator")

    # -- confirm-time re-validation --------------------------------------------------------------
    async def _revalidate(self, plan_id: str, plan: Plan) -> Reason | None:
        """The execution service awaits this before accepting a confirm of ``plan_id``."""
        owned = self._owned.get(plan_id)
        if owned is None:
            return Reason("unknown_placement", f"plan {plan_id} is not known to the planner")
        self.counters.revalidations += 1
        scene = owned.scene
        try:
            T_now = self._T_base_mri(own_anatomy=scene.T_base_mri is None)
        except ProtocolError as e:
            return Reason("patient_unplaced", e.message)
        if not _same_pose(scene.T_base_mri, T_now, self.config.anatomy_tolerance_m):
            self.counters.revalidation_refusals += 1
            moved = _distance(scene.T_base_mri, T_now)
            return Reason(
                "patient_moved",
                f"the patient moved {moved * 1e3:.1f} mm since the preview: plan again",
            )
        operator = self._operator()
        pool = await self._pool()
        hit = await self._pool_run(
            pool, revalidate_job, scene.ref, owned.plan, operator, timeout=self.config.job_timeout_s
        )
        if hit is None:
            return None
        t, pairs = hit
        self.counters.revalidation_refusals += 1
        what = ", ".join(f"{a} with {b}" for a, b in pairs[:3]) or "an obstacle"
        avatar = self._avatar()
        state = getattr(avatar, "state", None)
        stale = f": {state.reason}" if state is not None and state.stale and operator else ""
        return Reason(
            "collision",
            f"the motion now collides at t = {t:.2f} s ({what}; {len(operator)} operator "
            f"shapes{stale})",
        )


# -- small helpers ---------------------------------------------------------------------------
async def _robot_at_rest(execution: Any, timeout: float = 15.0) -> None:
    """Until the measured joints stop changing: 10 readings 20 ms apart within 1e-4 rad (the
    measurement noise is about 1e-6 rad; a braking robot moves more than that between them)."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    last, still = execution.measured_joints(), 0
    while still < 10:
        await asyncio.sleep(0.02)
        q = execution.measured_joints()
        still = still + 1 if float(np.max(np.abs(q - last))) < 1e-4 else 0
        last = q
        if loop.time() > end:
            raise ProtocolError(ErrorCode.refused, "the robot did not come to rest")


def _ensure(path: str) -> str:
    os.makedirs(path, exist_ok=True)
    return path


def _write_pickle(path: str, obj: object) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        pickle.dump(obj, f, protocol=5)
    os.replace(tmp, path)


def _builtin_mri(name: str) -> tuple[np.ndarray, np.ndarray] | None:
    """The navigation package's built-in mesh in its own (MRI) coordinates, if installed."""
    try:
        from server.navigation.loaders import load_builtin

        m = load_builtin(name)
    except Exception:
        return None
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _distance(a: np.ndarray | None, b: np.ndarray | None) -> float:
    if a is None or b is None:
        return 0.0 if a is None and b is None else float("inf")
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


def _same_pose(a: np.ndarray | None, b: np.ndarray | None, tol: float) -> bool:
    """Within ``tol`` metres and ``tol / 0.1 m`` radians (a point 10 cm away moves ``tol``)."""
    if a is None or b is None:
        return a is None and b is None
    dR = a[:3, :3].T @ b[:3, :3]
    angle = float(np.arccos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0)))
    return _distance(a, b) <= tol and angle <= tol / 0.1


def _explain(e: Exception) -> str:
    """The operator's sentence for a planning failure, code first."""
    code = getattr(e, "code", "planning_failed")
    lead = {
        "start_in_collision": "the robot's current configuration is in collision",
        "out_of_reach": "the pose is out of the robot's reach",
        "joint_limits": "the pose needs joints beyond their limits",
        "goal_in_collision": "every way of reaching the pose collides",
        "goal_unreachable": "the pose is unreachable",
        "timeout": "no collision-free path within the time budget",
        "approach_blocked": "the straight approach along the tool axis is blocked",
        "trajectory_failed": "the timed trajectory failed its checks",
        "edit_rejected": "the edit cannot be applied",
        "unknown_scene": "the planning scene is missing in the worker",
    }.get(code, "planning failed")
    return f"{code}: {lead}: {e}"
