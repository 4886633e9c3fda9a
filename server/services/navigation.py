"""Navigation: the clicker's probe ray on the anatomy, the target, the instrument pose, meshes.

The thin asyncio shell around ``server/navigation`` (pure). Protocol 1.7 (``protocol/navigation``).

- **Anatomy** (``[services.navigation] anatomy``): the built-in head (TMS) or femur
  (femoroplasty), or a user's mesh file (STL, OBJ, PLY, GIFTI, ``anatomy_units`` mm or m). A
  built-in is loaded, prepared and its Embree BVH built before the daemon serves (once per
  process: the result is cached), because building the BVH holds the GIL for 0.3-1 s. A user's
  mesh is loaded and prepared in the worker pool while the daemon serves, with its progress in
  ``status``; only its BVH is built afterwards, in a thread (the loop still pauses while Embree
  holds the GIL: about 0.3 s at most for 340k triangles, measured). A
  file that cannot be used leaves the service in ``fault`` with the loader's message, which names
  the file; the daemon keeps serving.
- **Simulated mode**: the service lays the same anatomy on the simulated world's table; until a
  patient registration replaces it, the calibration service seeds ``O_head <- MRI`` from the
  world's truth as a static edge with source ``simulated_truth`` (navigation says so in
  ``status`` and on the ``target`` topic). A daemon with real devices never does.
- **Work off the loop**: every change of the target (select, nudge, set, clear) and the pose
  computed for it run in one worker thread, in order (closest-point searches cost about 1 ms
  each on the head); joystick motion is applied every ``NUDGE_PERIOD_S``.
- **Targeting**, ``rate_hz`` times a second: the probe ray (tip and axis in ``O_clicker``: the
  frame graph's ``O_clicker <- clicker_tip`` edge when a pivot calibration set it, else the
  configured default, z forward) is mapped into ``MRI`` through the frame graph and cast against
  the anatomy whenever the tracker delivered a new clicker or patient pose. A clicker press
  (``ClickerSelect``) sets the target at the hit; the joystick (``ClickerNudge``) moves it along
  the surface; ``set_target`` / ``clear_target`` (operator) by name or MRI coordinates. The
  ``target`` topic carries the hover hit and the target, in ``MRI`` and in ``W`` when the overlay
  chain ``W <- MRI`` exists (else the reason).
- **Mount**: the instrument's TCP in the flange frame (``coil_tcp_in_flange_m`` or
  ``drill_tcp_in_flange_m``) is the static edge ``flange <- tool_tcp`` (source ``navigation``),
  so ``robot_base <- tool_tcp`` is the measured flange times the mount.
- **Instrument**: the TMS coil or drill TCP pose for the target (the pure calculators), kept in
  the frame graph as the static edge ``MRI <- instrument_target`` (source ``navigation``;
  removed with the target) and published on ``instrument_preview`` with
  ``robot_base <- tool_tcp`` when that path exists.
- **Meshes**: ``get_mesh`` (any client) answers ``mesh_info`` and streams ``mesh_chunk``
  messages on the session's bulk lane (``server/hub.py``): lowest priority, so pose streams are
  never delayed behind a mesh.

Other services (planning) read ``procedure``, ``instrument`` and ``anatomy`` (None while
loading).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import functools
import hashlib
import itertools
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import Field, field_validator

from devices.clicker.script import Script, ScriptError
from protocol.errors import ErrorCode, ProtocolError
from protocol.navigation import (
    NAVIGATION_MINOR,
    ClearTarget,
    GetMesh,
    HoverHit,
    InstrumentPreviewMessage,
    MeshChunk,
    MeshInfo,
    SetTarget,
    SimClicker,
    SimClickerAck,
    SurfaceSpot,
    TargetInfo,
    TargetMessage,
    TargetProposal,
    TargetState,
)
from server import transforms as tf
from server.events import ClickerNudge, ClickerSelect, TargetSet
from server.frames import FrameError
from server.navigation.errors import NavigationError
from server.navigation.femoroplasty import DrillPose, femoroplasty_pose
from server.navigation.instruments import DrillInjector, Figure8Coil, coil_mesh, drill_mesh
from server.navigation.loaders import load_builtin
from server.navigation.mesh import Mesh
from server.navigation.prepare import PreparedMesh, prepare_file, prepare_mesh
from server.navigation.raycast import NoHit, RayCaster, RayHit
from server.navigation.targeting import (
    Target,
    Targeting,
    joystick_velocity,
)
from server.navigation.targets import NAMED_TARGETS
from server.navigation.tms import CoilPose, tms_coil_pose
from server.routing import Request, Rule
from server.services.base import Service, ServiceConfig, ServiceContext, ServiceStatus
from server.wire import matrix_of, pose_of
from server.workers import report_progress

if TYPE_CHECKING:
    from server.devices.clicker import ClickerService

SIMULATED_TRUTH = "simulated_truth"
SOURCE = "navigation"
INSTRUMENT_FRAME = "instrument_target"
TCP_FRAME = "tool_tcp"  # the instrument's TCP, mounted on the flange (``flange <- tool_tcp``)
BUILTIN_BY_PROCEDURE = {"tms": "head", "femoroplasty": "femur"}
MESH_NAMES = ("head", "cortex", "femur", "anatomy", "instrument")
BULK_QUEUED = 2  # mesh chunks waiting per session at most (the producer waits for room)
NUDGE_DT_MAX_S = 0.1  # a nudge stands for at most this long (the clicker sends at 50 Hz)
NUDGE_DT_FIRST_S = 0.02
KEEPALIVE_S = 1.0  # the target topic goes out at least this often with nothing new
NUDGE_PERIOD_S = 0.05  # joystick motion is applied to the target at most this often
PREVIEW_PERIOD_S = 0.05  # instrument_preview at most this often (and on every new pose)


def _vec(values: list[float], what: str, unit: bool = False) -> list[float]:
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be 3 finite numbers")
    if unit and math.hypot(*values) < 1e-9:
        raise ValueError(f"{what} must not be zero")
    return values


class NavigationConfig(ServiceConfig):
    """``[services.navigation]``. Metres, degrees where named."""

    procedure: Literal["tms", "femoroplasty"] = Field(
        default="tms", description="tms (head, coil) or femoroplasty (femur, drill)"
    )
    anatomy: str = Field(
        default="",
        max_length=4096,
        description="'' = the procedure's built-in (head | femur); 'head', 'femur', or a mesh "
        "file path (.stl, .obj, .ply, .gii)",
    )
    anatomy_units: Literal["mm", "m"] = Field(default="mm", description="units of a user's file")
    rate_hz: float = Field(default=60.0, ge=1.0, le=500.0, description="ray casts and target topic")
    clicker_tip_m: list[float] = Field(
        default_factory=lambda: [0.0, 0.0, 0.16],
        description="probe tip in O_clicker (used until a pivot calibration sets the edge)",
    )
    clicker_axis: list[float] = Field(
        default_factory=lambda: [0.0, 0.0, 1.0], description="probe ray direction in O_clicker"
    )
    max_ray_m: float = Field(default=1.0, gt=0.0, le=10.0, description="ray length from the tip")
    handle_angle_deg: float = Field(
        default=45.0, ge=-180.0, le=180.0, description="coil handle from the posterior midline"
    )
    hair_m: float = Field(default=0.004, ge=0.0, le=0.05, description="hair between scalp, coil")
    coil_offset_m: float | None = Field(
        default=None, ge=0.0, le=0.1, description="coil centre above the scalp; None = shell+hair"
    )
    coil_shell_m: float = Field(default=0.004, ge=0.0, le=0.05, description="winding to casing")
    coil_tcp_in_flange_m: list[float] = Field(
        default_factory=lambda: [0.0, 0.0, 0.12], description="coil centre in the flange frame"
    )
    drill_standoff_m: float = Field(default=0.010, ge=0.0, le=0.2, description="tip before bone")
    drill_tcp_in_flange_m: list[float] = Field(
        default_factory=lambda: [0.0, 0.0, 0.28], description="bit tip in the flange frame"
    )
    mesh_chunk_bytes: int = Field(
        default=8192, ge=1024, le=1 << 20, description="bytes of mesh per mesh_chunk"
    )

    @field_validator("clicker_tip_m", "coil_tcp_in_flange_m", "drill_tcp_in_flange_m")
    @classmethod
    def _point(cls, v: list[float]) -> list[float]:
        return _vec(v, "a point")

    @field_validator("clicker_axis")
    @classmethod
    def _axis(cls, v: list[float]) -> list[float]:
        return _vec(v, "clicker_axis", unit=True)

    def builtin(self) -> str | None:
        """The built-in anatomy to use, or None for a user's file."""
        if self.anatomy == "":
            return BUILTIN_BY_PROCEDURE[self.procedure]
        return self.anatomy if self.anatomy in ("head", "femur") else None

    def instrument(self) -> Figure8Coil | DrillInjector:
        if self.procedure == "tms":
            return Figure8Coil(
                shell_thickness=self.coil_shell_m,
                T_flange_tcp=tf.translation(*self.coil_tcp_in_flange_m),
            )
        return DrillInjector(T_flange_tcp=tf.translation(*self.drill_tcp_in_flange_m))


# -- the anatomy: built-ins cached per process (the BVH build holds the GIL) --------------------
@dataclass(frozen=True)
class Scene:
    """What a ray is cast against and where targets snap."""

    prepared: PreparedMesh
    caster: RayCaster
    snap: PreparedMesh  # the cortex for the built-in head, else the ray surface
    source: str  # built-in name or the user's file
    template: bool  # MNI template coordinates (named targets mean something)


@functools.cache
def _builtin_prepared(name: str) -> PreparedMesh:
    return prepare_mesh(load_builtin(name))


@functools.cache
def builtin_scene(name: str) -> Scene:
    """The built-in head (with the cortex to snap to) or femur, ready to cast rays against."""
    pm = _builtin_prepared(name)
    snap = _builtin_prepared("cortex") if name == "head" else pm
    return Scene(pm, RayCaster(pm), snap, name, template=name == "head")


def prepare_user_mesh(path: str, units: Literal["mm", "m"]) -> PreparedMesh:
    """Worker-pool job: load, validate and prepare a user's mesh, reporting progress."""
    return prepare_file(path, units, report_progress)


def mesh_blob(mesh: Mesh, normals: np.ndarray) -> bytes:
    """The ``get_mesh`` blob: vertices, normals (float32) and faces (uint32), little-endian."""
    parts = (
        np.ascontiguousarray(mesh.vertices, dtype="<f4"),
        np.ascontiguousarray(normals, dtype="<f4"),
        np.ascontiguousarray(mesh.faces, dtype="<u4"),
    )
    return b"".join(p.tobytes() for p in parts)


@dataclass(frozen=True)
class Blob:
    data: bytes
    sha256: str
    frame: str
    vertices: int
    faces: int
    source: str


def _make_blob(mesh: Mesh, normals: np.ndarray | None) -> Blob:
    if normals is None:
        normals = prepare_mesh(mesh).vertex_normals
    data = mesh_blob(mesh, normals)
    return Blob(
        data,
        hashlib.sha256(data).hexdigest(),
        mesh.frame,
        len(mesh.vertices),
        len(mesh.faces),
        mesh.name,
    )


def _v3(p: Any) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.asarray(T[:3, :3] @ p + T[:3, 3])


class NavigationService(Service):
    name = "navigation"
    Config = NavigationConfig
    requires = ("clicker",)

    def __init__(self, config: NavigationConfig | None = None) -> None:
        self.config = config or NavigationConfig()
        self._ctx: ServiceContext | None = None
        self.procedure: str = self.config.procedure
        self.instrument: Figure8Coil | DrillInjector = self.config.instrument()
        self.scene: Scene | None = None
        self.targeting: Targeting | None = None
        self.pose: CoilPose | DrillPose | None = None
        self.pose_reason = "no target"
        self._state = "new"
        self._detail = ""
        self._tasks: set[asyncio.Task[Any]] = set()
        self._loop_task: asyncio.Task[None] | None = None
        self._unsubscribe: list[Any] = []
        self._seen: tuple[float, float] | None = None  # stamps behind the last cast
        self._hover_reason = "no ray cast yet"
        self._last_nudge: float | None = None
        self._nudge_step = np.zeros(3)  # tangent displacement not yet applied, metres
        self._nudge_job: asyncio.Future[Any] | None = None
        self._last_nudge_job = -math.inf
        self._last_preview = -math.inf
        self._pose_changed = True
        # every change of the target and its pose runs here, one at a time and in order, so the
        # event loop never waits on a closest-point search (about 1 ms each on the head)
        self._work = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="navigation")
        self._last_publish = -math.inf
        self._dirty = True
        self.proposal: TargetProposal | None = None  # from outside (Slicer), for the lease holder
        self._blobs: dict[str, Blob] = {}
        self._transfers = itertools.count(1)
        self.counters = {
            "casts": 0,
            "selects": 0,
            "select_misses": 0,
            "nudges": 0,
            "meshes_sent": 0,
            "chunks_sent": 0,
        }
        self.bvh_build_s = 0.0

    def __repr__(self) -> str:
        return f"<NavigationService {self.procedure} {self._state} {self.targeting!r}>"

    # -- what planning reads ------------------------------------------------------------------
    @property
    def anatomy(self) -> Mesh | None:
        return None if self.scene is None else self.scene.prepared.mesh

    # -- life cycle ----------------------------------------------------------------------------
    async def start(self, ctx: ServiceContext) -> None:
        self._ctx = ctx
        cfg = self.config
        ctx.register(SetTarget, self._on_set_target, Rule.operator, since_minor=NAVIGATION_MINOR)
        ctx.register(
            ClearTarget, self._on_clear_target, Rule.operator, since_minor=NAVIGATION_MINOR
        )
        ctx.register(GetMesh, self._on_get_mesh, Rule.any, since_minor=NAVIGATION_MINOR)
        ctx.register(SimClicker, self._on_sim_clicker, Rule.operator, since_minor=NAVIGATION_MINOR)
        # the instrument's mount (config): ``robot_base <- tool_tcp`` is the flange's measured pose
        # times it, for every viewer (the Slicer bridge's ToolTcpToImage, Foxglove's /tf)
        ctx.frames.set(
            "flange", TCP_FRAME, self.instrument.T_flange_tcp, source=SOURCE, static=True
        )
        builtin = cfg.builtin()
        if ctx.world is not None and builtin is not None:
            ctx.world.set_anatomy(builtin)
        if builtin is not None:
            self._state, self._detail = "loading", f"building the {builtin} BVH"
            t0 = time.perf_counter()
            self._use(builtin_scene(builtin))  # before serving: cached for the process
            ctx.log.info("navigation: %s ready in %.2f s", builtin, time.perf_counter() - t0)
        else:
            self._state, self._detail = "loading", f"{cfg.anatomy}: queued"
            self._spawn(self._load_user(cfg.anatomy))
        self._unsubscribe = [
            ctx.events.subscribe(ClickerSelect, self._on_select),
            ctx.events.subscribe(ClickerNudge, self._on_nudge),
        ]
        self._loop_task = asyncio.create_task(self._loop(), name="navigation")

    async def stop(self) -> None:
        for undo in self._unsubscribe:
            undo()
        self._unsubscribe = []
        tasks = [t for t in (self._loop_task, *self._tasks) if t is not None]
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._loop_task = None
        self._work.shutdown(wait=True, cancel_futures=True)
        if self._ctx is not None:
            self._ctx.frames.remove("MRI", INSTRUMENT_FRAME)
            self._ctx.frames.remove("flange", TCP_FRAME)

    def status(self) -> ServiceStatus:
        counters = dict(self.counters)
        if self._state != "ready":
            return ServiceStatus(self._state, self._state != "fault", detail=self._detail)
        assert self.scene is not None
        mesh = self.scene.prepared.mesh
        parts = [f"{self.procedure}: {mesh.name} ({len(mesh.faces):,} triangles)"]
        if mesh.warnings:
            parts.append("; ".join(mesh.warnings))
        tg = self.targeting.target if self.targeting is not None else None
        parts.append(f"target {tg.name or tg.source}" if tg is not None else "no target")
        reg = self._registration_source()
        if reg == SIMULATED_TRUTH:
            parts.append("O_head <- MRI seeded from the simulated truth (not a registration)")
        elif reg:
            parts.append(f"O_head <- MRI from {reg}")
        else:
            parts.append("no patient registration (O_head <- MRI)")
        return ServiceStatus(
            "ready", True, self.config.rate_hz, detail="; ".join(parts), counters=counters
        )

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # -- anatomy -------------------------------------------------------------------------------
    def _use(self, scene: Scene) -> None:
        self.scene = scene
        self.targeting = Targeting(scene.caster, scene.snap)
        self._seen = None
        self._state, self._detail = "ready", ""
        self._apply_pose(None, "no target", None)

    async def _load_user(self, path: str) -> None:
        ctx = self._ctx
        assert ctx is not None

        def progress(fraction: float, stage: str) -> None:
            self._detail = f"loading {path}: {fraction * 100:.0f} % ({stage})"

        try:
            pool = await ctx.start_pool() if ctx.start_pool is not None else ctx.pool
            self._detail = f"loading {path}: in a worker process"
            prepared: PreparedMesh = await pool.run(
                prepare_user_mesh, path, self.config.anatomy_units, progress=progress
            )
        except NavigationError as e:  # MeshError names the file
            self._state, self._detail = "fault", f"cannot use the anatomy: {e}"
            ctx.log.error("navigation: %s", self._detail)
            return
        except Exception as e:
            self._state, self._detail = "fault", f"loading {path} failed: {type(e).__name__}: {e}"
            ctx.log.error("navigation: %s", self._detail)
            return
        # The Embree build holds the GIL for most of its 0.5-1.5 s: in a thread the loop still
        # gets the GIL between its parts (measured: longest loop pause 0.3-0.6 s, 340k faces).
        self._detail = f"loading {path}: building the ray-casting BVH"
        t0 = time.perf_counter()
        try:
            caster = await asyncio.to_thread(RayCaster, prepared)
        except Exception as e:
            self._state, self._detail = "fault", f"{path}: no BVH: {type(e).__name__}: {e}"
            ctx.log.error("navigation: %s", self._detail)
            return
        self.bvh_build_s = time.perf_counter() - t0
        ctx.log.info(
            "navigation: %s ready (%d triangles); BVH built in %.0f ms",
            path,
            len(prepared.mesh.faces),
            self.bvh_build_s * 1e3,
        )
        for w in prepared.mesh.warnings:
            ctx.log.warning("navigation: %s: %s", path, w)
        self._use(Scene(prepared, caster, prepared, str(Path(path)), template=False))

    # -- registration ----------------------------------------------------------------------------
    def _registration_source(self) -> str:
        assert self._ctx is not None
        f = self._ctx.frames
        e = f.edge("O_head", "MRI") or f.edge("MRI", "O_head")
        return "" if e is None else e.source

    # -- the probe ray ---------------------------------------------------------------------------
    def probe_ray(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The probe ray now, for display: origin and unit direction in MRI and its length (to
        the hit, else ``max_ray_m``); None when there is none (not tracked, no registration)."""
        if self._ctx is None:
            return None
        probe = self._probe()
        if isinstance(probe, str):
            return None
        origin, direction, _ = probe
        hit = self.targeting.hit if self.targeting is not None else None
        length = hit.distance if isinstance(hit, RayHit) else self.config.max_ray_m
        return origin, direction, float(length)

    def _probe(self) -> tuple[np.ndarray, np.ndarray, tuple[float, float]] | str:
        """Origin and direction of the probe ray in MRI and the stamps behind it, or why not."""
        ctx = self._ctx
        assert ctx is not None
        f = ctx.frames
        try:
            if f.edge("O_clicker", "clicker_tip") is not None:  # a pivot calibration
                t = f.get("MRI", "clicker_tip")
                T, tip, axis = t.T, np.zeros(3), np.array([0.0, 0.0, 1.0])
            else:
                t = f.get("MRI", "O_clicker")
                T = t.T
                tip = np.array(self.config.clicker_tip_m)
                axis = np.array(self.config.clicker_axis)
        except FrameError as e:
            return f"no probe ray: {e}"
        head = f.edge("N", "O_head")
        clicker = f.edge("N", "O_clicker")
        stamps = (
            head.stamp if head is not None else t.stamp,
            clicker.stamp if clicker is not None else t.stamp,
        )
        return _apply(T, tip), T[:3, :3] @ (axis / np.linalg.norm(axis)), stamps

    def _cast(self, force: bool = False) -> None:
        tg = self.targeting
        if tg is None:
            return
        probe = self._probe()
        if isinstance(probe, str):  # published when the reason changes (and once a second)
            self._dirty |= probe != self._hover_reason or isinstance(tg.hit, RayHit)
            tg.hit, self._seen, self._hover_reason = NoHit(probe), None, probe
            return
        origin, direction, stamps = probe
        if not force and stamps == self._seen:
            return
        self._seen = stamps
        self.counters["casts"] += 1
        self._dirty = True
        try:
            hit = tg.caster.cast(origin, direction, max_distance=self.config.max_ray_m)
        except NavigationError as e:  # NaN, or the ray starts inside the anatomy
            hit = NoHit(str(e))
        tg.hit = hit
        self._hover_reason = hit.reason if isinstance(hit, NoHit) else ""

    # -- the loop ----------------------------------------------------------------------------------
    async def _loop(self) -> None:
        period = 1.0 / self.config.rate_hz
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            try:
                self._tick()
            except Exception:
                assert self._ctx is not None
                self._ctx.log.exception("navigation: tick failed")
            next_t += period
            now = loop.time()
            if next_t < now:
                next_t = now
            await asyncio.sleep(next_t - now)

    def _tick(self) -> None:
        ctx = self._ctx
        assert ctx is not None
        if self.targeting is None:
            return
        self._cast()
        now = ctx.clock()
        self._nudge_now(now)
        if self._dirty or now - self._last_publish >= KEEPALIVE_S:
            self._dirty = False
            self._last_publish = now
            self._publish(now)

    def _publish(self, now: float) -> None:
        ctx = self._ctx
        assert ctx is not None and self.scene is not None
        try:
            T_W_MRI: np.ndarray | None = ctx.frames.get("W", "MRI").T
            w_reason = ""
        except FrameError as e:
            T_W_MRI, w_reason = None, str(e)
        ctx.publish(
            "target",
            TargetMessage(
                stamp=now,
                anatomy=self.scene.prepared.mesh.name,
                hover=self._hover(T_W_MRI),
                target=self._target_info(T_W_MRI),
                w_available=T_W_MRI is not None,
                w_reason=w_reason,
                registration=self._registration_source(),
                proposal=self.proposal,
            ),
        )
        if self._pose_changed or now - self._last_preview >= PREVIEW_PERIOD_S:
            self._pose_changed = False
            self._last_preview = now
            ctx.publish("instrument_preview", self._preview(now))

    def _spot(
        self, p: np.ndarray, n: np.ndarray, triangle: int, T_W_MRI: np.ndarray | None
    ) -> SurfaceSpot:
        pw = nw = None
        if T_W_MRI is not None:
            pw, nw = _v3(_apply(T_W_MRI, p)), _v3(T_W_MRI[:3, :3] @ n)
        return SurfaceSpot(point=_v3(p), normal=_v3(n), triangle=triangle, point_w=pw, normal_w=nw)

    def _hover(self, T_W_MRI: np.ndarray | None) -> HoverHit:
        hit = self.targeting.hit if self.targeting is not None else None
        if not isinstance(hit, RayHit):
            return HoverHit(hit=False, reason=self._hover_reason or "no ray cast yet")
        return HoverHit(
            hit=True,
            distance_m=hit.distance,
            spot=self._spot(hit.point, hit.smooth_normal, hit.triangle, T_W_MRI),
        )

    def _target_info(self, T_W_MRI: np.ndarray | None) -> TargetInfo | None:
        t = self.targeting.target if self.targeting is not None else None
        if t is None:
            return None
        return TargetInfo(
            spot=self._spot(t.point, t.normal, t.triangle, T_W_MRI),
            surface=t.surface,
            source=t.source,
            name=t.name,
            requested=None if t.requested is None else _v3(t.requested),
            snap_distance_m=float(t.snap_distance),
        )

    # -- the instrument --------------------------------------------------------------------------
    def _compute_pose(
        self, t: Target | None
    ) -> tuple[CoilPose | DrillPose | None, str, np.ndarray | None]:
        """The instrument pose for target ``t`` (worker thread): pose, or why not, and its TCP."""
        if t is None or self.scene is None:
            return None, "no target", None
        cfg = self.config
        try:
            if isinstance(self.instrument, Figure8Coil):
                coil = tms_coil_pose(
                    self.scene.prepared,
                    t.point,
                    handle_angle=math.radians(cfg.handle_angle_deg),
                    offset=cfg.coil_offset_m,
                    coil=self.instrument,
                    hair=cfg.hair_m,
                )
                return coil, "", coil.T_mri_coil
            drill = femoroplasty_pose(self.scene.prepared, t.point, standoff=cfg.drill_standoff_m)
            return drill, "", drill.T_mri_tool
        except NavigationError as e:
            return None, f"no instrument pose for this target: {e}", None

    def _apply_pose(
        self, pose: CoilPose | DrillPose | None, reason: str, T: np.ndarray | None
    ) -> None:
        """On the loop: the new pose and the ``MRI <- instrument_target`` edge."""
        ctx = self._ctx
        assert ctx is not None
        self.pose, self.pose_reason = pose, reason
        self._dirty = self._pose_changed = True
        if T is None:
            ctx.frames.remove("MRI", INSTRUMENT_FRAME)
        else:
            ctx.frames.set("MRI", INSTRUMENT_FRAME, T, source=SOURCE, static=True)
        t = self.targeting.target if self.targeting is not None else None
        ctx.events.emit(
            TargetSet(
                ctx.clock(),
                available=T is not None,
                point=None if t is None else _v3(t.point),
                name="" if t is None else t.name or "",
                how="" if t is None else t.source,
                reason=reason,
            )
        )

    def _change(self, change: Any) -> asyncio.Future[Any]:
        """Run ``change()`` (a Targeting method) in the worker, then the pose for the target it
        leaves; the pose is applied on the loop. Resolves to what ``change`` returned."""
        tg = self.targeting
        assert tg is not None

        def job() -> tuple[Any, tuple[CoilPose | DrillPose | None, str, np.ndarray | None]]:
            out = change()
            return out, self._compute_pose(tg.target)

        loop = asyncio.get_running_loop()
        done: asyncio.Future[Any] = loop.create_future()

        def finished(f: concurrent.futures.Future[Any]) -> None:
            if done.cancelled():
                return
            exc = f.exception()
            if exc is not None:
                done.set_exception(exc)
                return
            out, pose = f.result()
            self._apply_pose(*pose)
            done.set_result(out)

        fut = self._work.submit(job)
        fut.add_done_callback(lambda f: loop.call_soon_threadsafe(finished, f))
        return done

    def _preview(self, now: float) -> InstrumentPreviewMessage:
        ctx = self._ctx
        assert ctx is not None
        base: dict[str, Any] = {
            "stamp": now,
            "procedure": self.procedure,
            "instrument": self.instrument.name,
        }
        pose = self.pose
        if pose is None:
            return InstrumentPreviewMessage(available=False, reason=self.pose_reason, **base)
        if isinstance(pose, CoilPose):
            T, depth, offset = pose.T_mri_coil, pose.depth, pose.offset
        else:
            T, depth, offset = pose.T_mri_tool, pose.depth, pose.standoff
        try:
            tb = ctx.frames.get("robot_base", INSTRUMENT_FRAME)
            tool_base, base_reason = pose_of(tb.T, "robot_base", now), ""
        except FrameError as e:
            tool_base, base_reason = None, str(e)
        return InstrumentPreviewMessage(
            available=True,
            tool_mri=pose_of(T, "MRI", now),
            tool_base=tool_base,
            base_reason=base_reason,
            entry=_v3(pose.entry),
            depth_m=float(depth),
            offset_m=float(offset),
            **base,
        )

    # -- clicker events --------------------------------------------------------------------------
    def _on_select(self, ev: ClickerSelect) -> None:
        tg = self.targeting
        if tg is None:
            return
        self._cast(force=True)  # the ray now, not at the last tick
        if not isinstance(tg.hit, RayHit):
            self.counters["select_misses"] += 1
            assert self._ctx is not None
            self._ctx.log.info("navigation: clicker press ignored: %s", self._hover_reason)
            return
        self.counters["selects"] += 1
        self._last_nudge = None
        self._nudge_step[:] = 0.0
        self._change(tg.select).add_done_callback(self._log_failure)

    def _log_failure(self, f: asyncio.Future[Any]) -> None:
        if not f.cancelled() and f.exception() is not None:
            assert self._ctx is not None
            self._ctx.log.info("navigation: target unchanged: %s", f.exception())

    def _view_up(self, normal: np.ndarray) -> np.ndarray:
        """Screen up for the joystick, in MRI: the headset's up when the overlay chain exists."""
        assert self._ctx is not None
        with contextlib.suppress(FrameError):
            up = self._ctx.frames.get("MRI", "H").T[:3, 1]  # OpenXR: +y up
            if np.linalg.norm(np.cross(up, normal)) > 0.1:
                return np.asarray(up)
        first = np.array([0.0, 0.0, 1.0]) if self.procedure == "tms" else np.array([0.0, 1.0, 0])
        if np.linalg.norm(np.cross(first, normal)) > 0.1:
            return first
        return np.array([0.0, 1.0, 0.0]) if self.procedure == "tms" else np.array([1.0, 0, 0])

    def _on_nudge(self, ev: ClickerNudge) -> None:
        tg = self.targeting
        if tg is None or tg.target is None:
            return
        vx, vy = ev.velocity_m_s
        last, self._last_nudge = self._last_nudge, ev.stamp
        if vx == 0.0 and vy == 0.0:
            self._last_nudge = None  # the stick is back in its dead zone
            return
        dt = NUDGE_DT_FIRST_S if last is None else min(max(ev.stamp - last, 0.0), NUDGE_DT_MAX_S)
        n = tg.target.normal
        try:
            v = joystick_velocity(n, self._view_up(n), vx, vy, 1.0)
        except NavigationError as e:
            assert self._ctx is not None
            self._ctx.log.info("navigation: nudge ignored: %s", e)
            return
        self.counters["nudges"] += 1
        self._nudge_step += v * dt  # applied by the tick, NUDGE_PERIOD_S at a time

    def _nudge_now(self, now: float) -> None:
        """Move the target by the joystick's displacement so far (one job at a time)."""
        tg = self.targeting
        busy = self._nudge_job is not None and not self._nudge_job.done()
        if tg is None or busy or now - self._last_nudge_job < NUDGE_PERIOD_S:
            return
        if not np.any(self._nudge_step):
            return
        step, self._nudge_step = self._nudge_step, np.zeros(3)
        self._last_nudge_job = now
        job = self._change(lambda: tg.nudge(step, 1.0) if tg.target is not None else None)
        job.add_done_callback(self._log_failure)
        self._nudge_job = job

    # -- requests ----------------------------------------------------------------------------------
    def _require_targeting(self) -> Targeting:
        if self.targeting is None:
            raise ProtocolError(
                ErrorCode.unavailable, f"navigation is {self._state}: {self._detail or 'no mesh'}"
            )
        return self.targeting

    def _state_reply(self, req: Request[Any]) -> TargetState:
        ctx = self._ctx
        assert ctx is not None
        T_W_MRI = ctx.frames.try_get("W", "MRI")
        return TargetState(
            reply_to=req.id, target=self._target_info(None if T_W_MRI is None else T_W_MRI.T)
        )

    def propose_target(self, point_mri: np.ndarray, source: str) -> None:
        """A target proposed from outside the headset (the 3D Slicer bridge): shown on the
        ``target`` topic; it becomes the target only by the lease holder's ``set_target`` with
        ``proposal`` (the request rules of the protocol, whatever the proposal's origin)."""
        ctx = self._ctx
        assert ctx is not None
        p = np.asarray(point_mri, dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"a proposed target must be 3 finite coordinates, not {p!r}")
        self.proposal = TargetProposal(point=_v3(p), source=source, stamp=ctx.clock())
        self._dirty = True

    async def _on_set_target(self, req: Request[SetTarget]) -> TargetState:
        tg = self._require_targeting()
        assert self.scene is not None
        msg = req.msg
        if (msg.name is not None) + (msg.mri is not None) + msg.proposal != 1:
            raise ProtocolError(
                ErrorCode.invalid_message, "give exactly one of 'name', 'mri' and 'proposal'"
            )
        change: Any
        accepted = self.proposal if msg.proposal else None
        if msg.proposal:
            if not req.session.has_lease:
                raise ProtocolError(
                    ErrorCode.lease_held,
                    "accepting a proposed target needs the control lease, held by "
                    f"{req.session.daemon.lease.describe_holder()}",
                )
            if accepted is None:
                raise ProtocolError(ErrorCode.invalid_message, "no target has been proposed")
            change = functools.partial(tg.set_mri, np.array(accepted.point))
        elif msg.mri is not None:
            point = np.array(msg.mri)
            change = functools.partial(tg.set_mri, point)
        elif msg.name is not None and msg.name in NAMED_TARGETS:
            if not self.scene.template:
                raise ProtocolError(
                    ErrorCode.invalid_message,
                    f"{msg.name!r} is a template (MNI) coordinate; the anatomy "
                    f"{self.scene.source} is not the template head",
                )
            change = functools.partial(tg.select_named, msg.name)
        else:
            assert msg.name is not None
            change = functools.partial(tg.select_landmark, msg.name)
        self._nudge_step[:] = 0.0
        try:
            await self._change(change)
        except NavigationError as e:
            known = list(NAMED_TARGETS) if self.scene.template else []
            known += list(self.scene.prepared.mesh.landmarks)
            raise ProtocolError(
                ErrorCode.invalid_message, f"{e}; targets here: {', '.join(known) or 'none'}"
            ) from None
        self._last_nudge = None
        if accepted is not None and self.proposal is accepted:
            self.proposal = None  # taken (a newer proposal stays pending)
            self._dirty = True
        return self._state_reply(req)

    async def _on_clear_target(self, req: Request[ClearTarget]) -> TargetState:
        tg = self._require_targeting()
        self._nudge_step[:] = 0.0
        await self._change(tg.clear)
        return self._state_reply(req)

    # -- meshes ------------------------------------------------------------------------------------
    async def _blob(self, name: str) -> Blob:
        blob = self._blobs.get(name)
        if blob is not None:
            return blob
        scene = self.scene
        if name == "instrument":
            m = coil_mesh(self.instrument) if isinstance(self.instrument, Figure8Coil) else None
            mesh = m if m is not None else drill_mesh(self.instrument)  # type: ignore[arg-type]
            blob = await asyncio.to_thread(_make_blob, mesh, None)
        elif name == "anatomy" or (scene is not None and scene.source == name):
            if scene is None:
                raise ProtocolError(
                    ErrorCode.unavailable,
                    f"the anatomy is not loaded: {self._state}: {self._detail}",
                )
            pm = scene.prepared
            blob = await asyncio.to_thread(_make_blob, pm.mesh, pm.vertex_normals)
        elif name in ("head", "cortex", "femur"):
            blob = await asyncio.to_thread(
                lambda: _make_blob(load_builtin(name), _builtin_prepared(name).vertex_normals)
            )
        else:
            raise ProtocolError(
                ErrorCode.invalid_message,
                f"no mesh {name!r}; meshes: {', '.join(MESH_NAMES)}",
            )
        self._blobs[name] = blob
        return blob

    async def _on_get_mesh(self, req: Request[GetMesh]) -> None:
        blob = await self._blob(req.msg.mesh)
        size = self.config.mesh_chunk_bytes
        count = max(1, math.ceil(len(blob.data) / size))
        transfer = next(self._transfers)
        req.session.send(
            MeshInfo(
                reply_to=req.id,
                transfer=transfer,
                mesh=req.msg.mesh,
                source=blob.source,
                frame=blob.frame,
                vertex_count=blob.vertices,
                face_count=blob.faces,
                total_bytes=len(blob.data),
                chunk_bytes=size,
                chunks=count,
                sha256=blob.sha256,
            )
        )
        self._spawn(self._stream(req, transfer, blob, size, count))
        self.counters["meshes_sent"] += 1

    async def _stream(
        self, req: Request[GetMesh], transfer: int, blob: Blob, size: int, count: int
    ) -> None:
        """The chunks, on the session's bulk lane, never more than BULK_QUEUED waiting."""
        session = req.session
        view = memoryview(blob.data)
        for i in range(count):
            await session.outbox.wait_bulk_room(BULK_QUEUED)
            if session.closing:
                return
            chunk = bytes(view[i * size : (i + 1) * size])
            session.send_bulk(
                MeshChunk(transfer=transfer, index=i, count=count, offset=i * size, data=chunk)
            )
            self.counters["chunks_sent"] += 1

    # -- the simulated clicker ---------------------------------------------------------------------
    async def _on_sim_clicker(self, req: Request[SimClicker]) -> SimClickerAck:
        ctx = self._ctx
        assert ctx is not None
        world = ctx.world
        if world is None:
            raise ProtocolError(ErrorCode.not_simulated, "sim_clicker needs simulated mode")
        msg = req.msg
        try:
            script = Script.parse(msg.script) if msg.script else None
        except ScriptError as e:
            raise ProtocolError(ErrorCode.invalid_message, f"script: {e}") from None
        clicker: ClickerService | None = None
        if script is not None:
            from server.devices.clicker import ClickerService

            dev = ctx.devices.get("clicker")
            if not isinstance(dev, ClickerService) or dev.config.mode != "simulated":
                raise ProtocolError(ErrorCode.unavailable, "no simulated clicker is running")
            clicker = dev
        true_hit = None
        scene = self.scene
        if msg.pose is not None:
            if msg.aim is not None:
                raise ProtocolError(ErrorCode.invalid_message, "sim_clicker: aim or pose, not both")
            if msg.pose.frame != "N":
                raise ProtocolError(
                    ErrorCode.invalid_pose,
                    f"the clicker pose must be in frame 'N', not {msg.pose.frame!r}",
                )
            world.set_clicker_pose(matrix_of(msg.pose))
        elif msg.aim is not None:
            if scene is None:
                raise ProtocolError(ErrorCode.unavailable, f"navigation is {self._state}")
            T_N_MRI = world.T_N_MRI()
            aim = np.array(msg.aim)
            from server.navigation.closest_point import closest_point

            n = closest_point(scene.prepared, aim).smooth_normal
            tip = aim + msg.standoff_m * n
            z = -n
            x = np.cross(np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.eye(3)[0], z)
            x /= np.linalg.norm(x)
            T_MRI_tip = tf.from_rotation_translation(np.column_stack([x, np.cross(z, x), z]), tip)
            world.set_clicker_pose(T_N_MRI @ T_MRI_tip @ tf.invert(world.T_O_clicker_tip))
        T_N_clicker = world.true_marker_pose("clicker")
        assert T_N_clicker is not None
        if scene is not None:
            T = tf.invert(world.T_N_MRI()) @ T_N_clicker @ world.T_O_clicker_tip
            with contextlib.suppress(NavigationError):  # a ray from inside hits nothing
                hit = scene.caster.cast(T[:3, 3], T[:3, 2], max_distance=self.config.max_ray_m)
                true_hit = _v3(hit.point) if isinstance(hit, RayHit) else None
        if clicker is not None and script is not None:
            await clicker.play_script(script)
        return SimClickerAck(
            reply_to=req.id,
            clicker=pose_of(T_N_clicker, "N", ctx.clock()),
            true_hit=true_hit,
            script=msg.script,
        )
