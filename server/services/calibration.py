"""The calibration service: HMD calibration, clicker pivot, patient and robot registration.

The thin asyncio shell around ``server.calibration`` (protocol 1.9, ``protocol/calibration.py``).
The lease holder drives one run per procedure with ``calibration_start`` / ``_sample`` /
``_finish`` / ``_cancel``; every state change goes to the reliable ``calibration`` topic. A
finished run is solved in the worker pool, checked against the configured bounds (refused with
the reason), stored (``store.calibrations`` / ``store.registrations``), applied to the frame
graph, and reloaded at the next start. What each run writes:

- ``hmd``: ``H <- O_holo`` (static; the inverse of the paper's eq. 1 ``T_Oholo_H``), and from then
  on ``W <- N`` (eq. 2), re-evaluated for every new head pose ``W <- H`` with the tracker's
  ``N <- O_holo`` interpolated at the head pose's stamp; with the patient registration it gives
  ``W <- MRI``. The headset's ``hmd_marker`` readings are paired with the tracker's ``N <- O_holo``
  and ``N <- O_ref`` at the reading's stamp (the headset's clock mapped onto the daemon's);
  a reading the tracker history does not cover within ``hmd_time_tolerance_s`` is rejected.
- ``pivot``: ``O_clicker <- clicker_tip`` (static), the clicker tip navigation uses.
- ``patient``: ``O_head <- MRI`` (static, source ``registration``): fiducials digitised with the
  clicker tip, paired-point against the configured MRI fiducials, then ICP of the traced surface
  points against the anatomy (the navigation service's, else the built-in mesh).
- ``robot``: ``flange <- O_tool`` (hand-eye) and ``N <- robot_base`` (AX = YB), from robot poses
  this service proposes and moves to ONLY through the execution service's plan lifecycle (each
  previewed to the operator and confirmed with ``confirm_execute``).

In simulated mode, with nothing stored, the simulated truth seeds ``O_head <- MRI``,
``N <- robot_base`` and ``H <- O_holo`` (source ``simulated_truth``) until a run replaces them.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import Field

from protocol.calibration import (
    CalibrationCancel,
    CalibrationFinish,
    CalibrationMessage,
    CalibrationResult,
    CalibrationSample,
    CalibrationStart,
    CalibrationState,
    Fiducial,
    HmdMarker,
    Procedure,
    Result,
    RunState,
    RunStatus,
)
from protocol.errors import ErrorCode, ProtocolError
from protocol.execution import PlanPreview
from server import transforms as tf
from server.calibration import (
    CalibrationError,
    TooFewSamples,
    average_poses,
    calibrate_hmd,
    hand_eye_park_martin,
    pivot_calibration,
    pivot_calibration_ransac,
    pose_error,
    register_patient,
    robot_world_shah,
    world_from_tracker,
)
from server.calibration.surface import Surface
from server.events import CalibrationStored
from server.frames import FrameError
from server.routing import Request, Rule
from server.services.base import Service, ServiceConfig, ServiceContext, ServiceStatus
from server.wire import matrix_of, pose_of
from server.workers import PoolBusy, WorkerError, WorkerTimeout

if TYPE_CHECKING:
    from server.services.execution import ExecutionService

CALIBRATION_MINOR = 9  # protocol 1.9: this family
Vec = list[float]

# the built-in head's fiducials, MNI152 coordinates (converted from fsaverage's 10-20 positions)
HEAD_FIDUCIALS: dict[str, Vec] = {
    "nasion": [0.0002, 0.0874, -0.0348],
    "lpa": [-0.0824, -0.0289, -0.0385],
    "rpa": [0.0827, -0.0257, -0.0403],
    "cz": [0.0019, -0.0211, 0.1059],
}
M1_HAND_KNOB: Vec = [-0.037, -0.021, 0.058]  # MNI (-37, -21, 58) mm: where the TRE is predicted


class CalibrationConfig(ServiceConfig):
    """``[services.calibration]``. Metres, seconds, unless the name says mm or deg."""

    seed_simulated_truth: bool = Field(
        default=True, description="simulated mode: seed the edges from the truth until stored"
    )
    sample_max_age_s: float = Field(
        default=0.1, gt=0.0, le=5.0, description="tracker readings older than this are refused"
    )
    solve_timeout_s: float = Field(default=60.0, gt=0.0, le=600.0)
    # hmd
    hmd_method: Literal["paper", "positions"] = Field(
        default="paper", description="paper: eq. 1 averaged; positions: the marker origins only"
    )
    hmd_min_samples: int = Field(default=30, ge=10, le=100_000)
    hmd_time_tolerance_s: float = Field(
        default=0.02, gt=0.0, le=1.0, description="tracker reading to HMD stamp, at most"
    )
    hmd_pair_delay_s: float = Field(
        default=0.15, gt=0.0, le=2.0, description="wait this long for tracker readings to arrive"
    )
    hmd_max_error_mm: float = Field(
        default=15.0, gt=0.0, description="eq. 3 per-sample RMS, refused above"
    )
    hmd_max_error_deg: float = Field(
        default=3.0, gt=0.0, description="eq. 3 per-sample RMS, refused above"
    )
    world_ttl_s: float = Field(default=0.5, gt=0.0, le=10.0, description="W <- N (eq. 2) expiry")
    # pivot
    pivot_min_samples: int = Field(default=10, ge=3, le=100_000)
    auto_angle_deg: float = Field(
        default=5.0, gt=0.0, le=90.0, description="auto pivot: a new pose after this turn"
    )
    auto_distance_mm: float = Field(
        default=3.0, gt=0.0, le=100.0, description="auto pivot / surface: or after this move"
    )
    pivot_ransac: bool = Field(default=True, description="RANSAC over 3-pose models, then refit")
    pivot_max_rms_mm: float = Field(default=1.0, gt=0.0, description="refused above")
    clicker_tip_m: list[float] | None = Field(
        default=None,
        min_length=3,
        max_length=3,
        description="nominal tip in O_clicker (e.g. from its tool definition) until a pivot",
    )
    # patient
    fiducials: dict[str, list[float]] = Field(
        default_factory=lambda: {k: list(v) for k, v in HEAD_FIDUCIALS.items()},
        description="name -> position in MRI, metres (the built-in head's by default)",
    )
    anatomy: Literal["head", "femur"] = Field(
        default="head", description="built-in mesh for ICP when the navigation service is off"
    )
    fle_mm: float = Field(default=1.0, gt=0.0, le=20.0, description="fiducial localisation error")
    tre_target_m: list[float] = Field(
        default_factory=lambda: list(M1_HAND_KNOB),
        min_length=3,
        max_length=3,
        description="MRI point where the TRE is predicted",
    )
    surface_min_points: int = Field(default=30, ge=6, le=1_000_000)
    guide_points: int = Field(default=200, ge=0, le=5000, description="sent with a patient start")
    max_fre_mm: float = Field(default=3.0, gt=0.0)
    max_tre_mm: float = Field(default=4.0, gt=0.0)
    max_icp_rms_mm: float = Field(default=2.0, gt=0.0)
    max_icp_shift_mm: float = Field(
        default=5.0, gt=0.0, description="how far ICP may move the target from the fiducial fit"
    )
    min_inlier_fraction: float = Field(default=0.8, ge=0.0, le=1.0)
    # robot
    robot_poses: int = Field(default=8, ge=3, le=60, description="poses proposed per run")
    robot_speed_factor: float = Field(default=0.3, gt=0.0, le=1.0)
    robot_settle_s: float = Field(default=0.3, ge=0.0, le=10.0, description="at rest before")
    robot_spread_rad: list[float] = Field(
        default_factory=lambda: [0.2, 0.15, 0.2, 0.15, 0.5, 0.4, 0.6],
        min_length=7,
        max_length=7,
        description="half-range of each joint's offset from the start configuration",
    )
    robot_max_error_mm: float = Field(default=3.0, gt=0.0, description="AX = YB RMS, refused above")
    robot_max_error_deg: float = Field(default=1.0, gt=0.0)
    robot_base_in_tracker: list[float] | None = Field(
        default=None,
        min_length=16,
        max_length=16,
        description="configured N <- robot_base (4x4 row-major, metres) until registered",
    )
    patient_registration: list[float] | None = Field(
        default=None,
        min_length=16,
        max_length=16,
        description="configured O_head <- MRI (4x4 row-major, metres) until registered",
    )
    hmd_calibration: list[float] | None = Field(
        default=None,
        min_length=16,
        max_length=16,
        description="configured H <- O_holo (4x4 row-major, metres) until an HMD calibration",
    )


# -- the pool's jobs (module-level: pickled by name) -----------------------------------------------
@functools.cache
def _builtin_surface(name: str) -> tuple[Surface, np.ndarray]:
    from server.navigation.loaders import load_builtin

    mesh = load_builtin(name)
    return Surface.from_mesh(mesh.vertices, mesh.faces), mesh.vertices


_SURFACES: dict[str, Surface] = {}


def _surface(anatomy: str | tuple[str, np.ndarray, np.ndarray]) -> tuple[Surface, np.ndarray]:
    if isinstance(anatomy, str):
        return _builtin_surface(anatomy)
    key, vertices, faces = anatomy
    s = _SURFACES.get(key)
    if s is None:
        _SURFACES.clear()
        s = _SURFACES[key] = Surface.from_mesh(vertices, faces)
    return s, vertices


def guide_points_job(
    anatomy: str | tuple[str, np.ndarray, np.ndarray], count: int, seed: int
) -> np.ndarray:
    """``count`` anatomy vertices above the mesh's mid height (the region a hand can trace)."""
    _, v = _surface(anatomy)
    upper = v[v[:, 2] > np.median(v[:, 2])]
    rng = np.random.default_rng(seed)
    return upper[rng.choice(len(upper), size=min(count, len(upper)), replace=False)]


def patient_job(
    anatomy: str | tuple[str, np.ndarray, np.ndarray],
    fiducials_image: np.ndarray,
    fiducials_tracker: np.ndarray,
    surface_points: np.ndarray,
    fle_rms: float,
    target: np.ndarray,
) -> dict[str, Any]:
    surface, _ = _surface(anatomy)
    reg = register_patient(
        fiducials_image,
        fiducials_tracker,
        surface_points,
        surface,
        fle_rms=fle_rms,
        target_image=target,
    )
    return {
        "T_image_tracker": reg.T_image_tracker,
        "fre": reg.paired.fre,
        "fiducial_residuals": reg.paired.residuals,
        "predicted_tre": reg.predicted_tre,
        "icp_rms": reg.icp.rms,
        "icp_iterations": reg.icp.iterations,
        "icp_reason": str(reg.icp.reason),
        "inlier_fraction": reg.icp.inlier_fraction,
        "icp_shift": reg.icp_shift,
    }


def pivot_job(T: np.ndarray, ransac: bool) -> dict[str, Any]:
    r = pivot_calibration_ransac(T) if ransac else pivot_calibration(T)
    return {
        "tip": r.tip_in_tool,
        "pivot": r.pivot_in_tracker,
        "rms": r.rms,
        "inliers": int(r.inliers.sum()),
        "max_residual": float(r.residuals[r.inliers].max()),
    }


def hmd_job(a: np.ndarray, b: np.ndarray, c: np.ndarray, method: str) -> dict[str, Any]:
    r = calibrate_hmd(a, b, c, method=method)  # type: ignore[arg-type]
    from server.calibration import hmd_marker_error

    err = hmd_marker_error(a[r.inliers], b[r.inliers], c[r.inliers], r.T_Oholo_H)
    return {
        "T_Oholo_H": r.T_Oholo_H,
        "inliers": r.inlier_count,
        "translation_rms": r.translation_rms,
        "rotation_rms": r.rotation_rms,
        "translation_mean": float(err.translation.mean()),
        "translation_sd": float(err.translation.std()),
        "rotation_mean": float(err.rotation.mean()),
        "rotation_sd": float(err.rotation.std()),
    }


def robot_job(A: np.ndarray, B: np.ndarray) -> dict[str, Any]:
    rw = robot_world_shah(A, B)
    he = hand_eye_park_martin(A, B)
    d = pose_error(rw.X, he.X)
    return {
        "X": rw.X,
        "Y": rw.Y,
        "translation_rms": rw.translation_rms,
        "rotation_rms": rw.rotation_rms,
        "translation_max": float(rw.translation_residuals.max()),
        "rotation_max": float(rw.rotation_residuals.max()),
        "hand_eye_translation_gap": float(d.translation[0]),
        "hand_eye_rotation_gap": float(d.rotation[0]),
    }


# -- runs ---------------------------------------------------------------------------------------
@dataclass
class Run:
    procedure: Procedure
    number: int
    session_id: str
    client: str
    state: RunState = "collecting"
    auto: bool = False
    last_auto: tuple[float, np.ndarray] | None = None  # the tracker stamp and pose last taken
    rejected: int = 0
    reason: str = ""
    residual_mm: float | None = None
    # hmd: pending readings (daemon stamp, T_H_Oref) and the paired samples
    pending: deque[tuple[float, np.ndarray]] = field(default_factory=deque)
    paired: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    # pivot: T_N_Oclicker
    poses: list[np.ndarray] = field(default_factory=list)
    # patient: fiducials and surface points, in O_head
    fiducials: dict[str, np.ndarray] = field(default_factory=dict)
    surface: list[np.ndarray] = field(default_factory=list)
    guide: list[tuple[float, float, float]] = field(default_factory=list)
    # robot: proposed joint goals, the plan in flight, the samples (T_base_flange, T_N_Otool)
    goals: list[np.ndarray] = field(default_factory=list)
    index: int = 0
    plan_id: str | None = None
    watcher: asyncio.Task[None] | None = None
    robot_samples: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    def count(self) -> int:
        if self.procedure == "hmd":
            return len(self.paired)
        if self.procedure == "pivot":
            return len(self.poses)
        if self.procedure == "patient":
            return len(self.fiducials) + len(self.surface)
        return len(self.robot_samples)


class CalibrationService(Service):
    name = "calibration"
    Config = CalibrationConfig

    def __init__(self, config: CalibrationConfig | None = None) -> None:
        self.config = config or CalibrationConfig()
        self._ctx: ServiceContext | None = None
        self.runs: dict[str, Run] = {}
        self._numbers = 0
        self.applied: dict[str, str] = {}  # edge -> where it came from ("stored #3", ...)
        self.T_Oholo_H: np.ndarray | None = None
        self._task: asyncio.Task[None] | None = None
        self._last_head_stamp: float | None = None
        self.counters: dict[str, int] = {
            "hmd_markers": 0,
            "hmd_unsynchronised": 0,
            "world_updates": 0,
            "world_misses": 0,
            "results": 0,
            "refusals": 0,
        }

    def __repr__(self) -> str:
        runs = ",".join(f"{p}:{r.state}" for p, r in self.runs.items()) or "idle"
        return f"<CalibrationService {runs} applied={sorted(self.applied)}>"

    # -- life cycle ----------------------------------------------------------------------------
    async def start(self, ctx: ServiceContext) -> None:
        self._ctx = ctx
        self._check_config()
        await self._reload()
        if ctx.world is not None and self.config.seed_simulated_truth:
            self._seed_from_truth()
        if "N <- robot_base" not in self.applied and self.config.robot_base_in_tracker:
            T = np.asarray(self.config.robot_base_in_tracker, dtype=np.float64).reshape(4, 4)
            ctx.frames.set("N", "robot_base", T, source="config", static=True)
            self.applied["N <- robot_base"] = "config"
        if "O_head <- MRI" not in self.applied and self.config.patient_registration:
            T = np.asarray(self.config.patient_registration, dtype=np.float64).reshape(4, 4)
            self._apply_patient(T, "config")
        if self.T_Oholo_H is None and self.config.hmd_calibration:
            T = np.asarray(self.config.hmd_calibration, dtype=np.float64).reshape(4, 4)
            self._apply_hmd(tf.invert(T), "config")
        ctx.register(
            CalibrationStart, self._on_start, Rule.lease_holder, since_minor=CALIBRATION_MINOR
        )
        ctx.register(
            CalibrationSample, self._on_sample, Rule.lease_holder, since_minor=CALIBRATION_MINOR
        )
        ctx.register(
            CalibrationFinish, self._on_finish, Rule.lease_holder, since_minor=CALIBRATION_MINOR
        )
        ctx.register(
            CalibrationCancel, self._on_cancel, Rule.lease_holder, since_minor=CALIBRATION_MINOR
        )
        ctx.register(
            HmdMarker, self._on_hmd_marker, Rule.lease_holder, since_minor=CALIBRATION_MINOR
        )
        self._task = asyncio.create_task(self._loop(), name="calibration")

    async def stop(self) -> None:
        for run in self.runs.values():
            if run.watcher is not None:
                run.watcher.cancel()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task

    def status(self) -> ServiceStatus:
        active = [f"{p} {r.state} ({r.count()} samples)" for p, r in self.runs.items()]
        applied = ", ".join(f"{k}: {v}" for k, v in sorted(self.applied.items()))
        detail = "; ".join(active) if active else "no run"
        return ServiceStatus(
            "collecting" if active else "idle",
            True,
            detail=f"{detail}; {applied or 'nothing calibrated'}",
            counters=dict(self.counters),
        )

    def _check_config(self) -> None:
        c = self.config
        for name, p in c.fiducials.items():
            if len(p) != 3 or not all(math.isfinite(v) for v in p):
                raise ValueError(f"services.calibration.fiducials.{name}: 3 finite metres needed")
        if len(c.fiducials) < 3:
            raise ValueError("services.calibration.fiducials: at least 3 are needed")
        for key in ("robot_base_in_tracker", "patient_registration", "hmd_calibration"):
            value = getattr(c, key)
            if value is not None:
                tf.validate(np.asarray(value, dtype=np.float64).reshape(4, 4), key)

    # -- stored results ------------------------------------------------------------------------
    async def _reload(self) -> None:
        ctx = self._ctx
        assert ctx is not None
        store = ctx.store
        rec = await store.latest_calibration("hmd:H<-O_holo")
        if rec is not None:
            X = np.asarray(rec.data["T_Oholo_H"], dtype=np.float64)
            self._apply_hmd(X, f"stored #{rec.id}")
        rec = await store.latest_calibration("pivot:clicker")
        if rec is not None:
            self._apply_tip(np.asarray(rec.data["tip_in_tool"]), f"stored #{rec.id}")
        rec = await store.latest_registration("O_head<-MRI")
        if rec is not None:
            self._apply_patient(np.asarray(rec.data["T_O_head_MRI"]), f"stored #{rec.id}")
        rec = await store.latest_calibration("hand_eye:flange<-O_tool")
        if rec is not None:
            T = np.asarray(rec.data["T_flange_O_tool"])
            ctx.frames.set("flange", "O_tool", T, source="calibration:robot", static=True)
            self.applied["flange <- O_tool"] = f"stored #{rec.id}"
        rec = await store.latest_registration("N<-robot_base")
        if rec is not None:
            T = np.asarray(rec.data["T_N_robot_base"])
            ctx.frames.set("N", "robot_base", T, source="calibration:robot", static=True)
            self.applied["N <- robot_base"] = f"stored #{rec.id}"
        if "pivot" not in self.applied and self.config.clicker_tip_m is not None:
            self._apply_tip(np.asarray(self.config.clicker_tip_m), "config")

    def _seed_from_truth(self) -> None:
        ctx = self._ctx
        assert ctx is not None and ctx.world is not None
        w = ctx.world
        if "O_head <- MRI" not in self.applied and ctx.frames.edge("O_head", "MRI") is None:
            ctx.frames.set("O_head", "MRI", w.T_O_head_MRI, source="simulated_truth", static=True)
            self.applied["O_head <- MRI"] = "simulated_truth"
        if "N <- robot_base" not in self.applied and ctx.frames.edge("N", "robot_base") is None:
            ctx.frames.set(
                "N", "robot_base", w.T_N_robot_base, source="simulated_truth", static=True
            )
            self.applied["N <- robot_base"] = "simulated_truth"
        if self.T_Oholo_H is None:
            self._apply_hmd(tf.invert(w.T_H_O_holo), "simulated_truth")

    def _apply_hmd(self, T_Oholo_H: np.ndarray, origin: str) -> None:
        assert self._ctx is not None
        self.T_Oholo_H = T_Oholo_H
        self._ctx.frames.set(
            "H", "O_holo", tf.invert(T_Oholo_H), source=f"calibration:{origin}", static=True
        )
        self._last_head_stamp = None
        self.applied["H <- O_holo"] = origin

    def _apply_tip(self, tip: np.ndarray, origin: str) -> None:
        assert self._ctx is not None
        T = tf.translation(float(tip[0]), float(tip[1]), float(tip[2]))
        self._ctx.frames.set("O_clicker", "clicker_tip", T, source=f"pivot:{origin}", static=True)
        self.applied["O_clicker <- clicker_tip"] = origin
        if origin != "config":
            self.applied["pivot"] = origin

    def _apply_patient(self, T_O_head_MRI: np.ndarray, origin: str) -> None:
        assert self._ctx is not None
        self._ctx.frames.set("O_head", "MRI", T_O_head_MRI, source="registration", static=True)
        self.applied["O_head <- MRI"] = origin

    # -- the loop: HMD pairing and eq. 2 -------------------------------------------------------
    async def _loop(self) -> None:
        ctx = self._ctx
        assert ctx is not None
        while True:
            await asyncio.sleep(1.0 / 60.0)
            try:
                run = self.runs.get("hmd")
                if run is not None and run.state == "collecting" and run.pending:
                    self._pair_pending(run, ctx.clock())
                self._update_world()
                for run in list(self.runs.values()):
                    if run.auto and run.state == "collecting":
                        self._auto_sample(run)
            except Exception:
                ctx.log.exception("calibration: the pairing step failed")

    def _auto_sample(self, run: Run) -> None:
        """Auto mode: take the tracker's newest clicker reading if the clicker moved enough
        (pivot: ``auto_angle_deg`` or ``auto_distance_mm``, as SlicerIGT's auto pivot admits a
        pose; surface: the tip moved ``auto_distance_mm``, once every fiducial is digitised)."""
        ctx = self._ctx
        assert ctx is not None
        e = ctx.frames.edge("N", "O_clicker")
        if e is None or (run.last_auto is not None and run.last_auto[0] == e.stamp):
            return
        if ctx.clock() - e.stamp > self.config.sample_max_age_s:
            return
        dist = self.config.auto_distance_mm * 1e-3
        if run.procedure == "pivot":
            T = np.asarray(e.T)
            if run.last_auto is not None:
                last = run.last_auto[1]
                moved = float(np.linalg.norm(T[:3, 3] - last[:3, 3]))
                turned = float(pose_error(last, T).rotation[0])
                if moved < dist and turned < math.radians(self.config.auto_angle_deg):
                    return
            run.last_auto = (e.stamp, T)
            run.poses.append(T)
            run.residual_mm, run.reason = self._pivot_progress(run)
        else:
            if any(n not in run.fiducials for n in self.config.fiducials):
                return
            try:
                tip = ctx.frames.get("O_head", "clicker_tip", max_age=self.config.sample_max_age_s)
            except FrameError:
                return
            p = tip.T[:3, 3].copy()
            if run.last_auto is not None and np.linalg.norm(p - run.last_auto[1][:3, 3]) < dist:
                return
            run.last_auto = (e.stamp, tip.T)
            run.surface.append(p)
        self._publish(run)

    def _tracker_at(self, child: str, at: float) -> np.ndarray:
        """``N <- child`` from the tracker's own readings at ``at`` (never via a calibration)."""
        ctx = self._ctx
        assert ctx is not None
        if ctx.frames.edge("N", child) is None:
            raise FrameError(f"the tracker does not see {child}")
        tol = self.config.hmd_time_tolerance_s
        return ctx.frames.get("N", child, at=at, max_age=tol, tolerance=tol).T

    def _pair_pending(self, run: Run, now: float) -> None:
        ctx = self._ctx
        assert ctx is not None
        covered = min(
            (e.stamp for e in (ctx.frames.edge("N", "O_holo"), ctx.frames.edge("N", "O_ref")) if e),
            default=-math.inf,
        )
        while run.pending:
            stamp, T_H_Oref = run.pending[0]
            if stamp > covered and now - stamp < self.config.hmd_pair_delay_s:
                break  # the tracker's readings of that instant may still arrive
            run.pending.popleft()
            try:
                a = self._tracker_at("O_holo", stamp)
                b = self._tracker_at("O_ref", stamp)
            except FrameError as e:
                run.rejected += 1
                run.reason = f"HMD reading at {stamp:.3f} s not paired: {e}"
                continue
            run.paired.append((a, b, T_H_Oref))
            n = len(run.paired)
            if n in (1, self.config.hmd_min_samples) or n % 30 == 0:
                self._publish(run)

    def _update_world(self) -> None:
        """Eq. 2: ``W <- N`` for the newest head pose, paired with the tracker at its stamp."""
        ctx = self._ctx
        assert ctx is not None
        X = self.T_Oholo_H
        head = ctx.frames.edge("W", "H")
        if X is None or head is None or head.stamp == self._last_head_stamp:
            return
        if ctx.frames.edge("N", "O_holo") is None:
            return
        try:
            T_N_Oholo = self._tracker_at("O_holo", head.stamp)
        except FrameError:
            if ctx.clock() - head.stamp > self.config.hmd_pair_delay_s:
                self._last_head_stamp = head.stamp
                self.counters["world_misses"] += 1
            return
        self._last_head_stamp = head.stamp
        T_W_N = world_from_tracker(head.T, X, T_N_Oholo)
        ctx.frames.set(
            "W", "N", T_W_N, stamp=head.stamp, source="calibration:eq2", ttl=self.config.world_ttl_s
        )
        self.counters["world_updates"] += 1

    # -- requests ------------------------------------------------------------------------------
    def _run(self, procedure: str) -> Run:
        run = self.runs.get(procedure)
        if run is None:
            raise ProtocolError(
                ErrorCode.invalid_message,
                f"no {procedure} run: send calibration_start with procedure {procedure!r} first",
            )
        return run

    async def _on_start(self, req: Request[CalibrationStart]) -> CalibrationState:
        ctx = self._ctx
        assert ctx is not None
        proc = req.msg.procedure
        if proc == "robot":
            self._execution()  # unavailable without the robot: refused before anything changes
        if proc == "patient":
            self._patient_prerequisites()
        old = self.runs.pop(proc, None)
        if old is not None:
            self._end(old, "cancelled", "replaced by a new run")
        self._numbers += 1
        run = Run(proc, self._numbers, req.session.session_id, req.session.client)
        run.auto = req.msg.auto and proc in ("pivot", "patient")
        if proc == "patient" and self.config.guide_points:
            pts = await self._job(
                guide_points_job, self._anatomy(), self.config.guide_points, run.number
            )
            run.guide = [_vec3(p) for p in pts]
        if proc == "robot":
            run.goals = self._propose_poses(run.number)
        self.runs[proc] = run
        self._publish(run)
        return self._state(run, req.id, guide=True)

    def _on_cancel(self, req: Request[CalibrationCancel]) -> CalibrationState:
        run = self._run(req.msg.procedure)
        self.runs.pop(run.procedure, None)
        self._end(run, "cancelled", f"cancelled by {req.session.client}")
        return self._state(run, req.id)

    async def _on_sample(self, req: Request[CalibrationSample]) -> CalibrationState | PlanPreview:
        msg = req.msg
        run = self._run(msg.procedure)
        if run.state == "solving":
            raise ProtocolError(ErrorCode.busy, f"the {run.procedure} run is being solved")
        if msg.fiducial is not None and run.procedure != "patient":
            raise ProtocolError(ErrorCode.invalid_message, "'fiducial' is for patient runs only")
        if run.procedure == "hmd":
            raise ProtocolError(
                ErrorCode.invalid_message,
                "an hmd run takes the headset's hmd_marker readings, not calibration_sample",
            )
        if run.procedure == "pivot":
            T = self._tracked("N", "O_clicker", "the clicker marker")
            run.poses.append(T)
            run.residual_mm, run.reason = self._pivot_progress(run)
        elif run.procedure == "patient":
            self._patient_sample(run, msg.fiducial)
        else:
            return self._robot_next(run, req)
        self._publish(run)
        return self._state(run, req.id)

    async def _on_finish(self, req: Request[CalibrationFinish]) -> CalibrationResult:
        run = self._run(req.msg.procedure)
        if run.state in ("solving", "moving"):
            raise ProtocolError(ErrorCode.busy, f"the {run.procedure} run is {run.state}")
        solve = {
            "hmd": self._finish_hmd,
            "pivot": self._finish_pivot,
            "patient": self._finish_patient,
            "robot": self._finish_robot,
        }[run.procedure]
        before = run.state
        run.state = "solving"
        self._publish(run)
        try:
            result = await solve(run)
        except ProtocolError as e:
            run.state = "refused" if e.code == ErrorCode.refused else before
            if before == "refused" and e.code != ErrorCode.refused:
                run.state = "collecting"
            run.reason = e.message
            self.counters["refusals"] += 1
            self._publish(run)
            await self._audit(req, run, e.code.value, e.message)
            raise
        except BaseException:
            run.state = "collecting"
            self._publish(run)
            raise
        self.runs.pop(run.procedure, None)
        run.state, run.reason = "done", ""
        self.counters["results"] += 1
        self._publish(run, result)
        assert self._ctx is not None
        self._ctx.events.emit(
            CalibrationStored(
                self._ctx.clock(),
                procedure=run.procedure,
                record=result.record,
                run=run.number,
                session=req.session.session_id,
                client=req.session.client,
                translation_mm=result.translation_mm,
                rotation_deg=result.rotation_deg,
                figures=tuple(sorted(result.figures.items())),
            )
        )
        await self._audit(req, run, "ok", f"record {result.record}")
        return CalibrationResult(reply_to=req.id, **result.model_dump())

    def _on_hmd_marker(self, req: Request[HmdMarker]) -> None:
        msg = req.msg
        if msg.pose.frame != "H":
            raise ProtocolError(
                ErrorCode.invalid_pose,
                f"hmd_marker pose must be in frame 'H', not {msg.pose.frame!r}",
            )
        if msg.marker != "O_ref":
            raise ProtocolError(
                ErrorCode.invalid_message, f"only the reference marker O_ref, not {msg.marker!r}"
            )
        self.counters["hmd_markers"] += 1
        run = self.runs.get("hmd")
        if run is None or run.state != "collecting":
            return  # readings outside a run are not kept
        mapped = req.session.daemon_time(msg.stamp)
        if mapped is None:
            self.counters["hmd_unsynchronised"] += 1
        stamp = req.stamp if mapped is None else min(req.stamp, mapped)
        if len(run.pending) >= 10_000:
            run.rejected += 1
            run.reason = "too many HMD readings wait for the tracker"
            return
        run.pending.append((stamp, matrix_of(msg.pose)))

    # -- procedures: sampling ------------------------------------------------------------------
    def _tracked(self, parent: str, child: str, what: str) -> np.ndarray:
        ctx = self._ctx
        assert ctx is not None
        try:
            return ctx.frames.get(parent, child, max_age=self.config.sample_max_age_s).T
        except FrameError as e:
            raise ProtocolError(ErrorCode.unavailable, f"cannot sample {what} now: {e}") from None

    def _pivot_progress(self, run: Run) -> tuple[float | None, str]:
        if len(run.poses) < 3:
            return None, ""
        try:
            r = pivot_calibration(np.stack(run.poses))  # closed form: well under 1 ms here
        except CalibrationError as e:
            return None, str(e)
        return r.rms * 1e3, ""

    def _patient_prerequisites(self) -> None:
        ctx = self._ctx
        assert ctx is not None
        if ctx.frames.edge("O_clicker", "clicker_tip") is None:
            raise ProtocolError(
                ErrorCode.refused,
                "the clicker tip is not calibrated: run a pivot calibration first "
                "(or configure services.calibration.clicker_tip_m)",
            )
        nav = ctx.service("navigation")
        if nav is not None and getattr(nav, "anatomy", None) is None:
            raise ProtocolError(
                ErrorCode.unavailable, "the navigation service is still loading the anatomy"
            )

    def _patient_sample(self, run: Run, fiducial: str | None) -> None:
        if fiducial is not None and fiducial not in self.config.fiducials:
            raise ProtocolError(
                ErrorCode.invalid_message,
                f"unknown fiducial {fiducial!r}; configured: {sorted(self.config.fiducials)}",
            )
        T = self._tracked("O_head", "clicker_tip", "the clicker tip against the patient marker")
        if fiducial is not None:
            run.fiducials[fiducial] = T[:3, 3].copy()
            run.last_auto = (-1.0, T)  # auto surface points start once the tip leaves it
        else:
            run.surface.append(T[:3, 3].copy())

    def _propose_poses(self, seed: int) -> list[np.ndarray]:
        """Joint goals about the measured start: wrist turns about several axes (hand-eye needs
        rotations about non-parallel axes), small shoulder and elbow offsets, within limits."""
        ex = self._execution()
        iiwa = ex._require_robot()
        st = iiwa.latest()  # proposals only: each move is planned from fresh joints when previewed
        if st is None:
            raise ProtocolError(ErrorCode.unavailable, "no robot state yet: cannot propose poses")
        q0 = np.asarray(st.snapshot.q, dtype=np.float64)
        lim = ex.core.limits()
        rng = np.random.default_rng(seed)
        spread = np.asarray(self.config.robot_spread_rad)
        goals = []
        for i in range(self.config.robot_poses):
            u = rng.uniform(-1.0, 1.0, 7)
            u[4 + i % 3] = math.copysign(1.0, u[4 + i % 3])  # one wrist joint at full spread
            goals.append(np.clip(q0 + u * spread, lim.q_min + 0.05, lim.q_max - 0.05))
        return goals

    def _execution(self) -> ExecutionService:
        ctx = self._ctx
        assert ctx is not None
        svc = ctx.service("execution")
        if svc is None:
            raise ProtocolError(
                ErrorCode.unavailable, "robot registration needs the execution service"
            )
        from server.services.execution import ExecutionService

        assert isinstance(svc, ExecutionService)
        return svc

    def _robot_next(self, run: Run, req: Request[CalibrationSample]) -> PlanPreview:
        if run.state == "moving" and run.plan_id is not None:
            ex = self._execution()
            state = ex.plan_state(run.plan_id)
            if state is not None and state.value in ("confirmed", "executing"):
                raise ProtocolError(
                    ErrorCode.busy, f"the motion to pose {run.index + 1} is running"
                )
        if run.index >= len(run.goals):
            raise ProtocolError(
                ErrorCode.invalid_message,
                f"all {len(run.goals)} poses are recorded: send calibration_finish",
            )
        ex = self._execution()
        plan, speed = ex.plan_joint_move(
            run.goals[run.index],
            self.config.robot_speed_factor,
            label=f"calibration {run.index + 1}",
        )
        ex.submit(plan, req.session.session_id, req.session.client)
        if run.watcher is not None:
            run.watcher.cancel()
        run.plan_id = plan.plan_id
        run.state = "moving"
        run.watcher = asyncio.create_task(self._watch(run, plan.plan_id), name="calibration-robot")
        self._publish(run)
        return ex._preview(plan, speed, req.id)

    async def _watch(self, run: Run, plan_id: str) -> None:
        """Wait for the operator's confirm and the motion; at rest, record one sample."""
        ctx = self._ctx
        assert ctx is not None
        ex = self._execution()
        while True:
            await asyncio.sleep(0.02)
            state = ex.plan_state(plan_id)
            if state is None or state.value in ("stopped", "faulted", "superseded", "refused"):
                if self.runs.get("robot") is run and run.plan_id == plan_id:
                    run.state = "collecting"
                    run.reason = (
                        f"the motion to pose {run.index + 1} ended {state}: nothing recorded"
                    )
                    self._publish(run)
                return
            if state.value == "done":
                break
        await asyncio.sleep(self.config.robot_settle_s)
        try:
            A, B = await self._robot_sample()
        except ProtocolError as e:
            run.state, run.reason = "collecting", e.message
            self._publish(run)
            return
        except Exception as e:  # never leave the operator waiting for a sample without a word
            ctx.log.exception("calibration: sampling robot pose %d failed", run.index + 1)
            run.state = "collecting"
            run.reason = f"pose {run.index + 1} was not recorded ({type(e).__name__}: {e})"
            self._publish(run)
            return
        run.robot_samples.append((A, B))
        run.index += 1
        run.state, run.reason, run.plan_id = "collecting", "", None
        self._publish(run)

    async def _robot_sample(self) -> tuple[np.ndarray, np.ndarray]:
        """``robot_base <- flange`` (FK of the measured joints) and the average of the tracker's
        ``N <- O_tool`` readings over a short window at rest."""
        ctx = self._ctx
        assert ctx is not None
        readings: dict[float, np.ndarray] = {}
        for _ in range(12):
            e = ctx.frames.edge("N", "O_tool")
            if e is not None and ctx.clock() - e.stamp <= self.config.sample_max_age_s:
                readings[e.stamp] = e.T
            await asyncio.sleep(1.0 / 60.0)
        if len(readings) < 3:
            raise ProtocolError(
                ErrorCode.unavailable, "the tracker does not see the tool marker at this pose"
            )
        A = self._tracked("robot_base", "flange", "the flange")
        try:
            B = average_poses(np.stack(list(readings.values()))).T
        except CalibrationError as e:  # the readings disagree (e.g. the marker at the edge)
            raise ProtocolError(
                ErrorCode.degenerate_input, f"the tool marker's readings at this pose: {e}"
            ) from None
        return A, B

    # -- procedures: solving -------------------------------------------------------------------
    async def _pool(self) -> Any:
        ctx = self._ctx
        assert ctx is not None and ctx.start_pool is not None
        return await ctx.start_pool()

    async def _job(self, fn: Any, *args: Any) -> Any:
        """``fn(*args)`` in the worker pool; the pool's failures as typed protocol errors."""
        pool = await self._pool()
        try:
            return await pool.run(fn, *args, timeout=self.config.solve_timeout_s)
        except PoolBusy:
            raise ProtocolError(ErrorCode.busy, "the worker pool is busy: retry") from None
        except WorkerTimeout as e:
            raise ProtocolError(ErrorCode.refused, f"the solve was abandoned: {e}") from None
        except WorkerError as e:
            raise ProtocolError(ErrorCode.unavailable, f"the solve failed: {e}") from None

    async def _solve(self, fn: Any, *args: Any) -> dict[str, Any]:
        try:
            out: dict[str, Any] = await self._job(fn, *args)
        except CalibrationError as e:
            figures = ", ".join(f"{k}={v:.4g}" for k, v in e.figures.items())
            raise ProtocolError(
                ErrorCode.degenerate_input, f"{e}{f' ({figures})' if figures else ''}"
            ) from None
        return out

    def _too_few(self, what: str, have: int, need: int) -> None:
        if have < need:
            e = TooFewSamples(f"{have} {what}, {need} needed", count=have, required=need)
            raise ProtocolError(ErrorCode.degenerate_input, f"{e} (count={have}, required={need})")

    async def _store(
        self, table: str, kind: str, data: dict[str, Any], meta: dict[str, Any]
    ) -> tuple[int, float]:
        ctx = self._ctx
        assert ctx is not None
        if table == "calibrations":
            rid = await ctx.store.put_calibration(kind, data, meta)
            rec = await ctx.store.latest_calibration(kind)
        else:
            rid = await ctx.store.put_registration(kind, data, meta)
            rec = await ctx.store.latest_registration(kind)
        return rid, rec.created if rec is not None else 0.0

    async def _finish_hmd(self, run: Run) -> Result:
        c = self.config
        if run.pending:
            self._pair_pending(run, math.inf)
        self._too_few("paired HMD samples", len(run.paired), c.hmd_min_samples)
        a, b, h = (np.stack(x) for x in zip(*run.paired, strict=True))
        r = await self._solve(hmd_job, a, b, h, c.hmd_method)
        t_mm, r_deg = r["translation_rms"] * 1e3, math.degrees(r["rotation_rms"])
        if t_mm > c.hmd_max_error_mm or r_deg > c.hmd_max_error_deg:
            raise ProtocolError(
                ErrorCode.refused,
                f"HMD calibration refused: eq. 3 error {t_mm:.2f} mm / {r_deg:.2f} deg RMS over "
                f"the bound {c.hmd_max_error_mm:g} mm / {c.hmd_max_error_deg:g} deg",
            )
        X = r["T_Oholo_H"]
        figures = {
            "translation_rms_mm": t_mm,
            "rotation_rms_deg": r_deg,
            "translation_mean_mm": r["translation_mean"] * 1e3,
            "translation_sd_mm": r["translation_sd"] * 1e3,
            "rotation_mean_deg": math.degrees(r["rotation_mean"]),
            "rotation_sd_deg": math.degrees(r["rotation_sd"]),
            "rejected_samples": float(run.rejected),
            # the estimate's own uncertainty: the per-sample spread over sqrt(inliers)
            "standard_error_mm": t_mm / math.sqrt(r["inliers"]),
            "standard_error_deg": r_deg / math.sqrt(r["inliers"]),
        }
        meta = {"samples": len(run.paired), "inliers": r["inliers"], "method": c.hmd_method}
        rid, created = await self._store(
            "calibrations", "hmd:H<-O_holo", {"T_Oholo_H": X}, {**meta, **figures}
        )
        self._apply_hmd(X, f"run {run.number} (#{rid})")
        return self._result(
            run, rid, created, len(run.paired), r["inliers"], tf.invert(X), "H", "O_holo", figures
        )

    async def _finish_pivot(self, run: Run) -> Result:
        c = self.config
        self._too_few("pivot poses", len(run.poses), c.pivot_min_samples)
        r = await self._solve(pivot_job, np.stack(run.poses), c.pivot_ransac)
        rms_mm = r["rms"] * 1e3
        if rms_mm > c.pivot_max_rms_mm:
            raise ProtocolError(
                ErrorCode.refused,
                f"pivot calibration refused: RMS {rms_mm:.2f} mm over the bound "
                f"{c.pivot_max_rms_mm:g} mm (did the tip slip?)",
            )
        tip = np.asarray(r["tip"])
        figures = {
            "rms_mm": rms_mm,
            "max_residual_mm": r["max_residual"] * 1e3,
            "tip_length_mm": float(np.linalg.norm(tip)) * 1e3,
        }
        meta = {"samples": len(run.poses), "inliers": r["inliers"], **figures}
        rid, created = await self._store(
            "calibrations",
            "pivot:clicker",
            {"tip_in_tool": tip, "pivot_in_tracker": np.asarray(r["pivot"])},
            meta,
        )
        self._apply_tip(tip, f"run {run.number} (#{rid})")
        T = tf.translation(float(tip[0]), float(tip[1]), float(tip[2]))
        figures["translation_mm"] = rms_mm
        return self._result(
            run, rid, created, len(run.poses), r["inliers"], T, "O_clicker", "clicker_tip", figures
        )

    async def _finish_patient(self, run: Run) -> Result:
        c = self.config
        names = [n for n in c.fiducials if n in run.fiducials]
        self._too_few("fiducials digitised", len(names), 3)
        img = np.array([c.fiducials[n] for n in names], dtype=np.float64)
        trk = np.stack([run.fiducials[n] for n in names])
        got, want = _off_line_rms(trk), _off_line_rms(img)
        if got < max(0.002, 0.25 * want):
            raise ProtocolError(
                ErrorCode.degenerate_input,
                f"the digitised fiducials are (nearly) collinear: {got * 1e3:.2f} mm RMS from "
                f"their best-fit line, the configured ones {want * 1e3:.1f} mm: touch each "
                f"fiducial where it is (off_line_rms={got:.4g}, configured={want:.4g})",
            )
        self._too_few("surface points", len(run.surface), c.surface_min_points)
        r = await self._solve(
            patient_job,
            self._anatomy(),
            img,
            trk,
            np.stack(run.surface),
            c.fle_mm * 1e-3,
            np.asarray(c.tre_target_m, dtype=np.float64),
        )
        figures = {
            "fre_mm": r["fre"] * 1e3,
            "predicted_tre_mm": r["predicted_tre"] * 1e3,
            "icp_rms_mm": r["icp_rms"] * 1e3,
            "icp_inlier_fraction": r["inlier_fraction"],
            "icp_iterations": float(r["icp_iterations"]),
            "icp_shift_mm": r["icp_shift"] * 1e3,
        }
        for name, e in zip(names, r["fiducial_residuals"], strict=True):
            figures[f"fiducial_{name}_mm"] = float(e) * 1e3
        problems = [
            f"{what} {v:.2f} {unit} over the bound {bound:g} {unit}"
            for what, v, bound, unit in (
                ("FRE", figures["fre_mm"], c.max_fre_mm, "mm"),
                ("predicted TRE", figures["predicted_tre_mm"], c.max_tre_mm, "mm"),
                ("ICP RMS", figures["icp_rms_mm"], c.max_icp_rms_mm, "mm"),
                ("ICP shift at the target", figures["icp_shift_mm"], c.max_icp_shift_mm, "mm"),
            )
            if v > bound
        ]
        if r["inlier_fraction"] < c.min_inlier_fraction:
            problems.append(
                f"ICP inlier fraction {r['inlier_fraction']:.2f} under the bound "
                f"{c.min_inlier_fraction:g}"
            )
        if problems:
            raise ProtocolError(
                ErrorCode.refused, "patient registration refused: " + "; ".join(problems)
            )
        T_O_head_MRI = tf.invert(np.asarray(r["T_image_tracker"]))
        anatomy = self._anatomy()
        meta = {
            "fiducials": names,
            "surface_points": len(run.surface),
            "anatomy": anatomy if isinstance(anatomy, str) else anatomy[0].split(":")[0],
            **figures,
        }
        rid, created = await self._store(
            "registrations", "O_head<-MRI", {"T_O_head_MRI": T_O_head_MRI}, meta
        )
        self._apply_patient(T_O_head_MRI, f"run {run.number} (#{rid})")
        run.reason = ""
        n = len(names) + len(run.surface)
        figures["translation_mm"] = figures["predicted_tre_mm"]
        return self._result(run, rid, created, n, n, T_O_head_MRI, "O_head", "MRI", figures)

    async def _finish_robot(self, run: Run) -> Result:
        c = self.config
        self._too_few("robot poses recorded", len(run.robot_samples), 3)
        A = np.stack([a for a, _ in run.robot_samples])
        B = np.stack([b for _, b in run.robot_samples])
        r = await self._solve(robot_job, A, B)
        t_mm, r_deg = r["translation_rms"] * 1e3, math.degrees(r["rotation_rms"])
        if t_mm > c.robot_max_error_mm or r_deg > c.robot_max_error_deg:
            raise ProtocolError(
                ErrorCode.refused,
                f"robot registration refused: AX = YB residual {t_mm:.2f} mm / {r_deg:.2f} deg "
                f"RMS over the bound {c.robot_max_error_mm:g} mm / {c.robot_max_error_deg:g} deg",
            )
        X, Y = np.asarray(r["X"]), np.asarray(r["Y"])
        T_N_base = tf.invert(Y)
        figures = {
            "translation_rms_mm": t_mm,
            "rotation_rms_deg": r_deg,
            "translation_max_mm": r["translation_max"] * 1e3,
            "rotation_max_deg": math.degrees(r["rotation_max"]),
            "hand_eye_gap_mm": r["hand_eye_translation_gap"] * 1e3,
            "hand_eye_gap_deg": math.degrees(r["hand_eye_rotation_gap"]),
        }
        n = len(run.robot_samples)
        meta = {"poses": n, **figures}
        rid, created = await self._store(
            "calibrations", "hand_eye:flange<-O_tool", {"T_flange_O_tool": X}, meta
        )
        rid2, created = await self._store(
            "registrations", "N<-robot_base", {"T_N_robot_base": T_N_base, "calibration": rid}, meta
        )
        ctx = self._ctx
        assert ctx is not None
        ctx.frames.set("flange", "O_tool", X, source="calibration:robot", static=True)
        ctx.frames.set("N", "robot_base", T_N_base, source="calibration:robot", static=True)
        self.applied["flange <- O_tool"] = f"run {run.number} (#{rid})"
        self.applied["N <- robot_base"] = f"run {run.number} (#{rid2})"
        return self._result(run, rid2, created, n, n, T_N_base, "N", "robot_base", figures)

    def _anatomy(self) -> str | tuple[str, np.ndarray, np.ndarray]:
        ctx = self._ctx
        assert ctx is not None
        nav = ctx.service("navigation")
        mesh = getattr(nav, "anatomy", None) if nav is not None else None
        if mesh is None:
            return self.config.anatomy
        return (f"{mesh.name}:{len(mesh.vertices)}:{id(mesh)}", mesh.vertices, mesh.faces)

    # -- output --------------------------------------------------------------------------------
    def _result(
        self,
        run: Run,
        record: int,
        created: float,
        samples: int,
        inliers: int,
        T: np.ndarray,
        parent: str,
        child: str,
        figures: dict[str, float],
    ) -> Result:
        assert self._ctx is not None
        t_mm = figures.get(
            "translation_mean_mm", figures.get("translation_rms_mm", figures.get("translation_mm"))
        )
        r_deg = figures.get("rotation_mean_deg", figures.get("rotation_rms_deg", 0.0))
        return Result(
            procedure=run.procedure,
            run=run.number,
            record=record,
            created=created,
            samples=samples,
            inliers=inliers,
            transform=pose_of(T, parent, self._ctx.clock()),
            child=child,
            figures={k: float(v) for k, v in figures.items() if k != "translation_mm"},
            translation_mm=float(t_mm or 0.0),
            rotation_deg=float(r_deg),
        )

    def _status(self, run: Run, guide: bool = False) -> dict[str, Any]:
        c = self.config
        needed = {
            "hmd": c.hmd_min_samples,
            "pivot": c.pivot_min_samples,
            "patient": len(c.fiducials) + c.surface_min_points,
            "robot": len(run.goals),
        }[run.procedure]
        out: dict[str, Any] = {
            "procedure": run.procedure,
            "run": run.number,
            "state": run.state,
            "samples": run.count(),
            "rejected": run.rejected,
            "needed": needed,
            "residual_mm": run.residual_mm,
            "next": self._next(run),
            "reason": run.reason,
        }
        if run.procedure == "patient":
            out["fiducials"] = [
                Fiducial(name=n, position=_vec3(p), digitised=n in run.fiducials)
                for n, p in c.fiducials.items()
            ]
            if guide:
                out["guide_points"] = run.guide
        if run.procedure == "robot":
            out["pose_index"] = run.index
            out["poses"] = len(run.goals)
            out["plan_id"] = run.plan_id
        return out

    def _next(self, run: Run) -> str:
        c = self.config
        if run.state in ("done", "cancelled"):
            return ""
        if run.state == "solving":
            return "wait: solving"
        if run.procedure == "hmd":
            n = len(run.paired)
            if n < c.hmd_min_samples:
                return (
                    f"look at the reference marker and move your head slowly "
                    f"({n}/{c.hmd_min_samples} samples)"
                )
            return "enough samples: keep moving for more, or finish"
        if run.procedure == "pivot":
            n = len(run.poses)
            if n < c.pivot_min_samples:
                how = "each new pose is recorded by itself" if run.auto else "one sample per pose"
                return (
                    "keep the clicker tip in the divot and tilt it about 20-30 deg in two "
                    f"directions, {how} ({n}/{c.pivot_min_samples})"
                )
            return "enough poses: add more, or finish"
        if run.procedure == "patient":
            missing = [n for n in c.fiducials if n not in run.fiducials]
            if missing:
                return f"touch the fiducial {missing[0]!r} with the clicker tip and sample it"
            k = len(run.surface)
            if k < c.surface_min_points:
                return f"trace the surface with the clicker tip ({k}/{c.surface_min_points} points)"
            return "enough surface points: add more, or finish"
        if run.state == "moving":
            return f"confirm the previewed motion to pose {run.index + 1}/{len(run.goals)}"
        if run.index < len(run.goals):
            return f"request the preview of pose {run.index + 1}/{len(run.goals)}"
        return "all poses recorded: finish"

    def _state(self, run: Run, reply_to: int | None, guide: bool = False) -> CalibrationState:
        return CalibrationState(reply_to=reply_to, **self._status(run, guide))

    def _publish(self, run: Run, result: Result | None = None) -> None:
        ctx = self._ctx
        assert ctx is not None
        ctx.publish(
            "calibration",
            CalibrationMessage(
                stamp=ctx.clock(),
                status=RunStatus(**self._status(run)),
                result=result,
                session_id=run.session_id,
            ),
        )

    def _end(self, run: Run, state: RunState, reason: str) -> None:
        if run.watcher is not None:
            run.watcher.cancel()
        run.state, run.reason = state, reason
        self._publish(run)

    async def _audit(self, req: Request[Any], run: Run, result: str, detail: str) -> None:
        ctx = self._ctx
        assert ctx is not None
        try:
            await ctx.store.append_audit(
                who=req.session.client,
                session=req.session.session_id,
                client=req.session.client,
                what=f"calibration {run.procedure} run {run.number}",
                result=result,
                detail={"message": detail, "samples": run.count()},
            )
        except Exception:
            ctx.log.exception("calibration: could not write the audit record")


def _off_line_rms(points: np.ndarray) -> float:
    """RMS distance of ``points`` (N, 3) from their best-fit line (principal axis)."""
    s = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return float(np.sqrt(np.sum(s[1:] ** 2) / len(points)))


def _vec3(p: Any) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))
