"""The safety core's service: the plan lifecycle and the supervisor, around the iiwa.

Nothing else moves the robot. This service alone sets the iiwa adapter's ``motion_authorised``
(the FRI process's heartbeat) to the supervisor's ``heartbeat_allowed``, and steps the supervisor
``step_hz`` times a second, and at once on every lease change or marker loss. On a ``Stop`` it
brakes the robot (``stop_motion``) and ends the plan; the decision latches until a new confirm.

Requests (protocol 1.5):

- ``move_to_joints`` (lease holder): a jerk-limited, time-optimal joint move from the measured
  joints to a configuration or a named pose, within the limits scaled by ``speed_factor``;
  answered with a ``plan_preview`` (waypoints with times and the flange path).
- ``confirm_execute`` (lease holder): the latest preview, under the lease generation it names,
  re-validated against the robot's state now; then executed.
- ``stop_motion`` (any client): brake to a stop now.

Human-aware execution (plans that watch the operator's avatar, e.g. placements): at confirm the
plan's swept path (its link capsules at samples every 2 cm of motion, ``operator_watch``) is built
in a thread; on every update of the ``avatar`` service, while such a plan runs, the avatar's
capsules in ``robot_base`` are checked against the links at the measured joints (the separation
distance) and against the rest of the path (the swept volume), in one watch thread (about 1 ms
per check on the development machine: off the event loop), latest-only. The result, with the
avatar's stamp, is the supervisor's ``AvatarSnapshot``; a violation stops the robot like any
other fault, stepped at once when the check returns.

Every preview, confirm, refusal, start, stop and fault is written to the store's audit log with the
session and client; the ``execution`` topic reports each state change and progress at
``progress_hz``.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from devices.iiwa.messages import Quality, SafetyState, SessionState
from protocol.errors import ErrorCode, ProtocolError
from protocol.execution import (
    ConfirmExecute,
    ExecutionStarted,
    MoveToJoints,
    PlanPreview,
    StopAck,
    StopMotion,
    Waypoint,
)
from protocol.messages import Alert
from protocol.topics import CorrectionMeasurement, CorrectionReport, ExecutionMessage
from server.events import (
    DeviceEvent,
    ExecutionConfirmed,
    ExecutionEnded,
    MarkerLost,
    PatientMovedAtTarget,
    PreviewReady,
)
from server.execution import (
    AuditRecord,
    Confirmed,
    DeviationSnapshot,
    ExecutionConfig,
    FriSnapshot,
    InvalidMove,
    LeaseSnapshot,
    Plan,
    PlanLifecycle,
    PlanState,
    Reason,
    SafetySupervisor,
    Stop,
    SupervisorInputs,
    UnknownPose,
    make_plan,
    plan_joint_move,
)
from server.execution.correction import (
    CorrectionConfig,
    CorrectionUnavailable,
    Measurement,
    PatientTarget,
    Verdict,
    corrected_goal,
    decide,
    head_motion,
    measure,
    window_mean,
)
from server.execution.lifecycle import Refusal, UnknownPlan
from server.execution.operator_watch import RobotCapsules, SweptPath, WatchResult, watch
from server.execution.supervisor import AvatarSnapshot, PatientMotionSnapshot
from server.lease import LeaseChanged
from server.routing import Request, Rule
from server.services.base import Service, ServiceConfig, ServiceContext, ServiceStatus

if TYPE_CHECKING:
    from devices.iiwa.trajectory import JointTrajectory
    from server.devices.iiwa import IiwaService
    from server.planning.robot import Kinematics
    from server.services.avatar import AvatarService, AvatarState


Revalidate = Callable[[Plan], Awaitable[Reason | None]]
"""A plan owner's check at confirm time: None if the plan is still safe, else why not."""


EXECUTION_MINOR = 5  # the protocol family of these requests
CORRECTION_MINOR = 12  # the execution topic's correction report, the re-target announcement

PlanMove = Callable[[np.ndarray, np.ndarray], Awaitable["JointTrajectory"]]
"""A plan owner's correction move: (measured joints, TCP goal in robot_base) -> a slow, straight,
collision-checked trajectory from those joints (raises with the reason when there is none)."""


@dataclass(frozen=True)
class CorrectionSpec:
    """How a placement is corrected after its trajectory: its goal relative to the patient and
    the owner's move planner; or, ``target`` None, why it cannot be (``unavailable``)."""

    target: PatientTarget | None
    plan_move: PlanMove | None = None
    unavailable: str = ""


class CorrectionServiceConfig(BaseModel):
    """``[services.execution.correction]``: the final tracker-based correction. mm, deg, s."""

    model_config = ConfigDict(extra="forbid", strict=True)
    enabled: bool = Field(
        default=True,
        description="after a placement to a navigation target: measure the instrument with the "
        "tracker and correct it (needs the tool and patient markers, flange <- O_tool and "
        "O_head <- MRI)",
    )
    tolerance_mm: float = Field(default=0.5, gt=0.0, le=10.0, description="on target below")
    tolerance_deg: float = Field(default=0.2, gt=0.0, le=5.0)
    bound_mm: float = Field(default=5.0, gt=0.0, le=20.0, description="above: stop, plan again")
    bound_deg: float = Field(default=2.0, gt=0.0, le=10.0)
    max_steps: int = Field(default=3, ge=0, le=10, description="correction moves at most")
    max_step_mm: float = Field(
        default=2.0, gt=0.0, le=10.0, description="one correction move goes at most this far"
    )
    max_step_deg: float = Field(default=1.0, gt=0.0, le=5.0, description="and turns this much")
    settle_s: float = Field(default=0.2, ge=0.0, le=5.0, description="rest before measuring")
    window_s: float = Field(default=0.5, gt=0.0, le=5.0, description="readings averaged")
    min_readings: int = Field(default=10, ge=3, le=10_000, description="per marker, in window")
    speed_factor: float = Field(default=0.05, gt=0.0, le=0.5, description="of the limits")
    move_timeout_s: float = Field(default=30.0, gt=0.0, le=300.0)

    @model_validator(mode="after")
    def _bounds_above_tolerances(self) -> CorrectionServiceConfig:
        if self.bound_mm <= self.tolerance_mm or self.bound_deg <= self.tolerance_deg:
            raise ValueError(
                "the correction's bound_mm/bound_deg must exceed tolerance_mm/tolerance_deg"
            )
        return self

    def core(self) -> CorrectionConfig:
        return CorrectionConfig(
            tolerance_m=self.tolerance_mm * 1e-3,
            tolerance_rad=math.radians(self.tolerance_deg),
            bound_m=self.bound_mm * 1e-3,
            bound_rad=math.radians(self.bound_deg),
            max_steps=self.max_steps,
            step_m=self.max_step_mm * 1e-3,
            step_rad=math.radians(self.max_step_deg),
        )


@dataclass(frozen=True, eq=False)
class _Hold:
    """A done TMS placement: its instrument rests at the target; the head is watched."""

    plan_id: str
    session: str  # who confirmed it
    reference: np.ndarray  # N <- O_head when it reached the target
    point: np.ndarray | None = None  # the goal in O_head (its motion is measured), if known


@dataclass
class _Report:
    """A placement's correction as it goes (the wire's ``CorrectionReport``)."""

    state: str
    max_steps: int
    steps: int = 0
    measurements: list[tuple[int, float, float]] = field(default_factory=list)  # step, m, rad
    reason: str = ""
    final_q: np.ndarray | None = None  # where the last correction move ended
    patient: np.ndarray | None = None  # N <- O_head of the last measurement

    def wire(self) -> CorrectionReport:
        last = self.measurements[-1] if self.measurements else None
        return CorrectionReport(
            state=self.state,
            steps=self.steps,
            max_steps=self.max_steps,
            measurements=[
                CorrectionMeasurement(step=k, translation_mm=d * 1e3, rotation_deg=math.degrees(a))
                for k, d, a in self.measurements
            ],
            residual_mm=None if last is None else last[1] * 1e3,
            residual_deg=None if last is None else math.degrees(last[2]),
            reason=self.reason[:512],
        )


class ExecutionServiceConfig(ServiceConfig):
    """``[services.execution]``. Radians, seconds."""

    speed_factor: float = Field(
        default=0.2, gt=0.0, le=1.0, description="fraction of the margined limits for joint moves"
    )
    named_poses: dict[str, list[float]] = Field(
        default_factory=lambda: {k: list(v) for k, v in ExecutionConfig().named_poses.items()},
        description="name -> 7 joint positions in radians (home and park by default)",
    )
    fri_budget_s: float = Field(default=0.05, gt=0.0, le=1.0)
    operator_budget_s: float = Field(
        default=1.0, gt=0.0, le=30.0, description="the lease holder's silence that stops motion"
    )
    patient_marker_budget_s: float = Field(default=0.2, gt=0.0, le=5.0)
    tool_marker_budget_s: float = Field(default=0.2, gt=0.0, le=5.0)
    start_tolerance: float = Field(default=0.01, gt=0.0, le=0.5, description="rad")
    joint_deviation_tolerance: float = Field(default=0.05, gt=0.0, le=0.5, description="rad")
    step_hz: float = Field(default=200.0, ge=20.0, le=1000.0, description="supervisor steps")
    progress_hz: float = Field(default=10.0, gt=0.0, le=50.0)
    patient_motion_tolerance_mm: float = Field(
        default=2.0,
        gt=0.0,
        le=50.0,
        description="a plan whose goal follows the patient (TMS) stops when the patient marker "
        "moves more than this from its pose when planned",
    )
    patient_motion_tolerance_deg: float = Field(default=1.0, gt=0.0, le=30.0)
    patient_window_s: float = Field(
        default=0.1, gt=0.0, le=1.0, description="patient marker readings averaged for it"
    )
    correction: CorrectionServiceConfig = Field(default_factory=CorrectionServiceConfig)

    def core(self, command_period: float) -> ExecutionConfig:
        return ExecutionConfig(
            speed_factor=self.speed_factor,
            named_poses={k: tuple(v) for k, v in self.named_poses.items()},
            fri_budget=self.fri_budget_s,
            operator_budget=self.operator_budget_s,
            patient_marker_budget=self.patient_marker_budget_s,
            tool_marker_budget=self.tool_marker_budget_s,
            start_tolerance=self.start_tolerance,
            joint_deviation_tolerance=self.joint_deviation_tolerance,
            patient_motion_tolerance=self.patient_motion_tolerance_mm * 1e-3,
            patient_rotation_tolerance=math.radians(self.patient_motion_tolerance_deg),
            command_period=command_period,
        )


_ENDED = (PlanState.DONE, PlanState.STOPPED, PlanState.FAULTED)


class ExecutionService(Service):
    name = "execution"
    Config = ExecutionServiceConfig
    requires = ("iiwa",)

    def __init__(self, config: ExecutionServiceConfig | None = None) -> None:
        self.config = config or ExecutionServiceConfig()
        self._ctx: ServiceContext | None = None
        self._iiwa: IiwaService | None = None
        self.core = self.config.core(command_period=0.005)
        self.supervisor = SafetySupervisor(self.core)
        self.lifecycle = PlanLifecycle(self.core)
        self._task: asyncio.Task[None] | None = None
        self._writes: set[asyncio.Task[None]] = set()
        self._executing: str | None = None  # plan id handed to the FRI process
        self._exec_request: int | None = None  # its request id in the FRI process
        self._last_progress = -math.inf
        self._unsubscribe: list[Any] = []
        self._revalidate: dict[str, Revalidate] = {}
        self.stops = 0
        self.audit_errors = 0
        # the operator watch (plans with watch_avatar)
        self._avatar: AvatarService | None = None
        self._kin: Kinematics | None = None
        self._robot: RobotCapsules | None = None
        self._paths: dict[str, SweptPath] = {}  # the confirmed (or confirming) plan's path
        self._watch: tuple[str, WatchResult | None, bool] | None = None  # plan, result, located
        self._watch_thread: ThreadPoolExecutor | None = None  # checks run here, off the loop
        self._watch_busy = False
        self._watch_pending = False
        self.watch_checks = 0
        self.watch_us: list[float] = []  # the last 256 check times (thread CPU), microseconds
        # the final correction (placements) and the patient watch (plans that follow the patient)
        self.correction = self.config.correction.core()
        self._corrections: dict[str, CorrectionSpec] = {}
        self.reports: dict[str, _Report] = {}  # plan id -> its correction (the last 16 plans)
        self._correcting: asyncio.Task[None] | None = None
        self._move_done: asyncio.Future[str] | None = None
        self._patient: tuple[str, float, PatientMotionSnapshot] | None = None  # key, stamp, it
        self._hold: _Hold | None = None  # a done TMS placement whose head is still watched

    def __repr__(self) -> str:
        return f"<ExecutionService {self.supervisor!r} executing={self._executing}>"

    # -- life cycle ----------------------------------------------------------------------------
    async def start(self, ctx: ServiceContext) -> None:
        self._ctx = ctx
        iiwa = ctx.devices.get("iiwa")
        since = EXECUTION_MINOR
        ctx.register(MoveToJoints, self._on_move_to_joints, Rule.lease_holder, since_minor=since)
        ctx.register(ConfirmExecute, self._on_confirm, Rule.lease_holder, since_minor=since)
        ctx.register(StopMotion, self._on_stop, Rule.any, since_minor=since)
        if iiwa is None:
            return  # requests are refused with the reason; status says so
        from server.devices.iiwa import IiwaService

        if not isinstance(iiwa, IiwaService):
            raise TypeError(f"the iiwa device is a {type(iiwa).__name__}, not an IiwaService")
        self._iiwa = iiwa
        period = iiwa.config.send_period_ms / 1000.0
        self.core = self.config.core(command_period=period)
        avatar = ctx.service("avatar")
        if avatar is not None:
            from server.services.avatar import AvatarService

            assert isinstance(avatar, AvatarService)
            self._avatar = avatar
            # one budget: the avatar turns stale exactly when the supervisor calls it lost
            self.core = replace(self.core, avatar_budget=avatar.config.stale_after_s)
        self.supervisor = SafetySupervisor(self.core)
        self.lifecycle = PlanLifecycle(self.core)
        iiwa.motion_authorised = self.supervisor.heartbeat_allowed
        self._unsubscribe = [
            ctx.events.subscribe(LeaseChanged, self._on_lease),
            ctx.events.subscribe(MarkerLost, self._on_urgent),
        ]
        if self._avatar is not None:
            self._watch_thread = ThreadPoolExecutor(1, thread_name_prefix="operator-watch")
            self._unsubscribe.append(self._avatar.add_listener(self._on_avatar))
        self._task = asyncio.create_task(self._loop(), name="execution")

    async def stop(self) -> None:
        if self._iiwa is not None:
            if self._executing is not None:
                self._end(self._executing, "stop", Reason("shutdown", "the daemon is stopping"))
            self._iiwa.motion_authorised = _never
        for undo in self._unsubscribe:
            undo()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._writes:
            await asyncio.wait(list(self._writes), timeout=2.0)
        if self._watch_thread is not None:
            self._watch_thread.shutdown(wait=False, cancel_futures=True)
            self._watch_thread = None

    def status(self) -> ServiceStatus:
        if self._iiwa is None:
            return ServiceStatus("unavailable", False, detail="no robot: devices.iiwa is off")
        d = self.supervisor.last
        counters = {
            "stops": self.stops,
            "audit_errors": self.audit_errors,
            "operator_checks": self.watch_checks,
            "corrections": sum(r.steps for r in self.reports.values()),
        }
        if self._executing is not None:
            r = self.reports.get(self._executing)
            what = "" if r is None else f" ({r.state}: {r.reason})"
            return ServiceStatus(
                "executing", True, detail=f"{self._executing}{what}", counters=counters
            )
        if isinstance(d, Stop):
            return ServiceStatus("stopped", True, detail=d.reason.message, counters=counters)
        last = next(reversed(self.reports.values()), None)
        detail = "no motion" if last is None else f"no motion; last correction: {last.reason}"
        return ServiceStatus("idle", True, detail=detail, counters=counters)

    # -- inputs --------------------------------------------------------------------------------
    def inputs(self, now: float) -> SupervisorInputs:
        """The supervisor's snapshot of everything a motion depends on, at ``now``."""
        ctx = self._ctx
        assert ctx is not None
        lease = ctx.lease
        h = lease.holder
        lease_snap = LeaseSnapshot(
            holder=h.session_id if h else None,
            connected=h is not None and not h.closing,
            generation=lease.generation,
            last_seen=h.last_rx if h else None,
        )
        active = self.lifecycle.execution()
        fri = FriSnapshot()
        deviation = DeviationSnapshot()
        st = self._iiwa.latest() if self._iiwa is not None else None
        if st is not None:
            s = st.snapshot
            # the measurement stamp as seen from ``now`` (taken before this call): its age at
            # the read is at least its age at ``now``, so a thread switch between the two can
            # only age the state, never stamp it in the future
            stamp = min(st.stamp, now - st.age)
            fri = FriSnapshot(
                stamp=stamp,
                session_state=_enum(SessionState, s.session_state),
                quality=_enum(Quality, s.quality),
                safety_state=None if s.safety_state is None else _enum(SafetyState, s.safety_state),
                measured_q=np.asarray(s.q, dtype=np.float64),
            )
            dev = 0.0 if s.commanded_q is None else float(np.max(np.abs(s.commanded_q - s.q)))
            deviation = DeviationSnapshot(stamp=stamp, joint=dev)
        return SupervisorInputs(
            lease=lease_snap,
            execution=active,
            fri=fri,
            patient_marker=_edge_stamp(ctx, "O_head"),
            tool_marker=_edge_stamp(ctx, "O_tool"),
            deviation=deviation,
            avatar=self._avatar_snapshot(None if active is None else active.plan_id),
            patient_motion=self._patient_motion(None if active is None else active.plan_id, now),
        )

    def _patient_motion(self, plan_id: str | None, now: float) -> PatientMotionSnapshot:
        """The patient marker against ``plan_id``'s reference (see :meth:`_head_motion`)."""
        if plan_id is None:
            return PatientMotionSnapshot()
        try:
            ref = self.lifecycle.plan(plan_id).patient_reference
        except UnknownPlan:
            return PatientMotionSnapshot()
        if ref is None:
            return PatientMotionSnapshot()
        return self._head_motion(plan_id, ref, now, self._goal_point(plan_id))

    def _goal_point(self, plan_id: str) -> np.ndarray | None:
        """The goal of a placement to the navigation target in the patient marker's frame
        (``O_head <- MRI`` times the goal in MRI); None without the registration."""
        spec = self._corrections.get(plan_id)
        ctx = self._ctx
        if spec is None or spec.target is None or ctx is None:
            return None
        reg = _static(ctx, "O_head", "MRI")
        return None if reg is None else (reg @ spec.target.T_MRI_goal)[:3, 3].copy()

    def _head_motion(
        self, key: str, ref: np.ndarray, now: float, point: np.ndarray | None = None
    ) -> PatientMotionSnapshot:
        """The patient marker against ``ref``: the mean of its readings of the last
        ``patient_window_s`` (fresh within the marker's budget), at most once a reading. The
        translation is that of ``point`` (in the marker's frame: the goal, which moves further
        than the marker when the head turns) when given, else of the marker itself."""
        ctx = self._ctx
        e = None if ctx is None else ctx.frames.edge("N", "O_head")
        if e is None or ctx is None:
            return PatientMotionSnapshot()
        cached = self._patient
        if cached is not None and cached[0] == key and cached[1] == e.stamp:
            return cached[2]
        start = max(e.stamp - self.config.patient_window_s, now - self.core.patient_marker_budget)
        Ts = [x.T for x in ctx.frames.history("N", "O_head") if x.stamp >= start]
        if not Ts:
            return PatientMotionSnapshot()
        from server.calibration import average_poses

        mean = average_poses(np.array(Ts), reject_k=None).T
        d, a = head_motion(ref, mean, point)
        snap = PatientMotionSnapshot(
            stamp=e.stamp, translation=d, rotation=a, at_target=point is not None
        )
        self._patient = (key, e.stamp, snap)
        return snap

    # -- the patient after a TMS placement --------------------------------------------------------
    def _watch_hold(self, now: float) -> None:
        """The instrument rests at the target of a done TMS placement: when the patient marker
        leaves its pose of the placement's end by more than the patient motion tolerance, tell
        the bus (the planning service re-targets; nothing moves without a new confirm)."""
        hold, ctx = self._hold, self._ctx
        if hold is None or ctx is None:
            return
        h = ctx.lease.holder
        if h is None or h.session_id != hold.session:
            self._hold = None  # its operator no longer holds the lease: nobody to ask
            ctx.log.info("execution: no more head watch after %s: the lease changed", hold.plan_id)
            return
        snap = self._head_motion(f"hold-{hold.plan_id}", hold.reference, now, hold.point)
        if snap.translation is None:
            return
        c = self.core
        rot = 0.0 if snap.rotation is None else snap.rotation
        if snap.translation <= c.patient_motion_tolerance and rot <= c.patient_rotation_tolerance:
            return
        self._hold = None
        where = "the target on the head" if snap.at_target else "the patient marker"
        message = (
            f"{where} moved {snap.translation * 1e3:.1f} mm / {math.degrees(rot):.2f} "
            f"deg since plan {hold.plan_id} reached its target (tolerance "
            f"{c.patient_motion_tolerance * 1e3:.1f} mm / "
            f"{math.degrees(c.patient_rotation_tolerance):.1f} deg): the target is recomputed"
        )
        ctx.log.warning("execution: %s", message)
        self._spawn(
            ctx.store.append_audit(
                who="ramsd",
                session=hold.session,
                client="",
                what=f"patient moved at target plan {hold.plan_id}",
                result="patient_moved",
                detail={
                    "translation_mm": snap.translation * 1e3,
                    "rotation_deg": math.degrees(rot),
                    "message": message,
                },
            )
        )
        ctx.events.emit(
            PatientMovedAtTarget(
                now,
                plan_id=hold.plan_id,
                session=hold.session,
                message=message,
                translation=snap.translation,
                rotation=rot,
            )
        )

    # -- the operator watch --------------------------------------------------------------------
    def _avatar_snapshot(self, plan_id: str | None = None) -> AvatarSnapshot:
        """The avatar's stamp and the last watch result for the executing (or ``plan_id``)."""
        if self._avatar is None:
            return AvatarSnapshot()
        state = self._avatar.state
        plan_id = plan_id or self._executing
        w = self._watch
        if w is None or plan_id is None or w[0] != plan_id:
            return AvatarSnapshot(stamp=state.stamp)
        _, result, located = w
        if result is None:
            return AvatarSnapshot(stamp=state.stamp, located=located)
        return AvatarSnapshot(
            stamp=state.stamp,
            separation_violated=result.separation_violated,
            swept_volume_intrusion=result.intrusion,
            located=located,
            swept_detail=result.swept_message(),
            separation_detail=result.separation_message(self._separation()),
        )

    def _separation(self) -> float:
        return 0.0 if self._avatar is None else self._avatar.config.separation_m

    def _robot_capsules(self) -> RobotCapsules:
        if self._robot is None:
            from server.planning.robot import LINK_CAPSULES

            self._robot = RobotCapsules.of(
                [(int(c.link.split("_")[1]), c.a, c.b, c.radius, c.link) for c in LINK_CAPSULES]
            )
        return self._robot

    def _thread_kinematics(self) -> Kinematics:
        """The watch thread's own forward kinematics (one ``pin.Data`` per thread)."""
        if self._kin is None:
            from server.planning.robot import Kinematics

            self._kin = Kinematics()
        return self._kin

    def build_path(self, plan: Plan, step: float = 0.02) -> SweptPath:
        """The plan's swept path (forward kinematics per trajectory sample). Watch thread."""
        kin = self._thread_kinematics()
        traj = plan.trajectory
        poses = np.array([kin.link_poses(q) for q in traj.positions])
        return SweptPath.build(traj.times, poses, self._robot_capsules(), step)

    def _check_job(
        self,
        plan_id: str,
        path: SweptPath,
        shapes: tuple[Any, ...] | None,
        q: np.ndarray,
        t: float,
    ) -> tuple[str, WatchResult | None, bool, float]:
        """The watch of ``plan_id`` at ``t`` s along it (watch thread): (plan, result, located,
        CPU seconds). No shapes: None means no W <- robot_base (fails closed), empty no headset
        sample yet (the supervisor already calls the avatar lost)."""
        if not shapes:
            return plan_id, None, shapes is not None, 0.0
        from server.avatar import CapsuleSet

        t0 = time.thread_time()
        now = self._robot_capsules().place(self._thread_kinematics().link_poses(q))
        result = watch(CapsuleSet.from_shapes(shapes), now, path, t, self._separation())
        return plan_id, result, True, time.thread_time() - t0

    def _check_args(
        self, plan_id: str, t: float
    ) -> tuple[str, SweptPath, tuple[Any, ...] | None, np.ndarray, float] | None:
        """What a check of ``plan_id`` needs, read now on the loop (None: nothing to check)."""
        path = self._paths.get(plan_id)
        st = self._iiwa.latest() if self._iiwa is not None else None
        if path is None or st is None or self._avatar is None:
            return None
        shapes = self._avatar.state.shapes_base
        return plan_id, path, shapes, np.asarray(st.snapshot.q, dtype=np.float64).copy(), t

    def _apply_check(self, out: tuple[str, WatchResult | None, bool, float]) -> None:
        plan_id, result, located, cpu = out
        self._watch = (plan_id, result, located)
        if result is not None:
            self.watch_checks += 1
            self.watch_us.append(cpu * 1e6)
            del self.watch_us[:-256]

    def _on_avatar(self, state: AvatarState) -> None:
        """A new avatar during a watching plan: check it in the watch thread (latest-only)."""
        if self._executing is None or self._executing not in self._paths:
            return
        if self._watch_busy:
            self._watch_pending = True
            return
        self._submit_check()

    def _submit_check(self) -> None:
        ctx, plan_id = self._ctx, self._executing
        assert ctx is not None
        self._watch_pending = False
        if plan_id is None or self._watch_thread is None:
            return
        p = self.lifecycle.progress(plan_id, ctx.clock())
        # the robot may trail its planned pace: keep a tenth of a second behind in the path
        t = max(0.0, self.lifecycle.plan(plan_id).trajectory.duration - p.time_left - 0.1)
        args = self._check_args(plan_id, t)
        if args is None:
            return
        self._watch_busy = True
        fut = asyncio.get_running_loop().run_in_executor(self._watch_thread, self._check_job, *args)
        fut.add_done_callback(self._on_check_done)

    def _on_check_done(self, fut: asyncio.Future[Any]) -> None:
        self._watch_busy = False
        ctx = self._ctx
        if ctx is None or fut.cancelled():
            return
        try:
            out = fut.result()
        except Exception:  # fail closed: the plan cannot be watched, so it stops
            ctx.log.exception("execution: the operator watch failed; braking")
            if self._executing is not None:
                self._watch = (self._executing, None, False)
        else:
            if out[0] == self._executing:
                self._apply_check(out)
        self._step()
        if self._watch_pending:
            self._submit_check()

    # -- the supervisor loop -------------------------------------------------------------------
    async def _loop(self) -> None:
        period = 1.0 / self.config.step_hz
        while True:
            try:
                self._step()
            except Exception:
                assert self._ctx is not None
                self._ctx.log.exception("execution: supervisor step failed; braking")
                if self._iiwa is not None:
                    self._iiwa.stop_motion("the safety supervisor failed")
            await asyncio.sleep(period)

    def _on_urgent(self, ev: DeviceEvent) -> None:
        self._step()

    def _on_lease(self, ev: LeaseChanged) -> None:
        """A lease change stops the motion its old holder confirmed; say why precisely."""
        ex = self.lifecycle.execution()
        if self._executing is not None and ex is not None and ev.previous == ex.session:
            why = {
                "disconnected": ("operator_disconnected", "the lease holder's client disconnected"),
                "forced": ("lease_forced", f"the control lease was taken by {ev.holder_client}"),
                "released": ("lease_released", "the lease holder released the control lease"),
            }.get(ev.reason)
            if why is not None:
                self._end(self._executing, "stop", Reason(*why))
        self._step()

    def _step(self) -> None:
        ctx = self._ctx
        assert ctx is not None
        now = ctx.clock()
        decision = self.supervisor.step(self.inputs(now), now)
        plan = self._executing
        if plan is None:
            self._watch_hold(now)
            return
        if isinstance(decision, Stop):
            self._end(plan, "stop", decision.reason)
            return
        st = self._iiwa.latest() if self._iiwa is not None else None
        req = self._exec_request
        if st is not None and req is not None and st.snapshot.request_id == req:
            follower = str(st.snapshot.follower)
            if follower == "done":
                self._exec_request = None
                if self._move_done is not None:  # a correction move reached its goal
                    if not self._move_done.done():
                        self._move_done.set_result("done")
                elif plan in self._corrections:
                    self._begin_correction(plan, now)
                else:
                    self._end(plan, "finish", None)
                return
            if follower == "fault":
                self._end(plan, "fault", Reason("follower_fault", "the FRI follower faulted"))
                return
        if now - self._last_progress >= 1.0 / self.config.progress_hz:
            self._last_progress = now
            self._publish_progress(plan, now)

    def _end(
        self, plan_id: str, how: str, reason: Reason | None, by: tuple[str, str] = ("", "")
    ) -> None:
        """Finish, stop or fault the executing plan; brake unless it finished."""
        ctx = self._ctx
        assert ctx is not None
        now = ctx.clock()
        self._executing = None
        self._exec_request = None
        task, self._correcting = self._correcting, None
        if task is not None and task is not asyncio.current_task():
            task.cancel()  # a stop during the correction ends it
        if self._move_done is not None and not self._move_done.done():
            self._move_done.cancel()
        self._move_done = None
        if how == "finish":
            self.lifecycle.finish(plan_id, now, reason)
            self._hold_at_target(plan_id)
        else:
            assert reason is not None
            r = self.reports.get(plan_id)
            if r is not None and r.state in ("measuring", "correcting"):
                r.state, r.reason = "stopped", f"stopped during the correction: {reason.message}"
            if self._iiwa is not None:
                self._iiwa.stop_motion(reason.message)
            self.stops += 1
            if how == "fault":
                self.lifecycle.fault(plan_id, now, reason)
            else:
                self.lifecycle.stop(plan_id, now, reason)
            ctx.log.warning("execution %s: %s (%s)", how, reason.message, plan_id)
        self._flush_audit()
        self._publish_progress(plan_id, now, reason)
        self._emit_ended(plan_id, reason, by)
        self._corrections.pop(plan_id, None)

    def _emit_ended(
        self, plan_id: str, reason: Reason | None, by: tuple[str, str] = ("", "")
    ) -> None:
        """Tell the bus a plan ended (done, stopped, faulted, refused): once per end."""
        assert self._ctx is not None
        st = self.lifecycle.status(plan_id)
        self._ctx.events.emit(
            ExecutionEnded(
                self._ctx.clock(),
                plan_id=plan_id,
                kind=st.kind,
                state=st.state.value,
                code="" if reason is None else reason.code,
                message="" if reason is None else reason.message,
                session=by[0],
                client=by[1],
            )
        )

    # -- the final correction ------------------------------------------------------------------
    def _begin_correction(self, plan_id: str, now: float) -> None:
        """The placement's trajectory ended: correct it (or say why not) before it is done."""
        spec = self._corrections[plan_id]
        cfg = self.config.correction
        why = spec.unavailable
        if not cfg.enabled:
            why = "the correction is off (services.execution.correction.enabled)"
        elif spec.target is None and not why:
            why = "the plan's goal is not a navigation target"
        if why or spec.target is None:
            self.reports[plan_id] = _Report("unavailable", cfg.max_steps, reason=why)
            self._keep_reports()
            self._end(plan_id, "finish", Reason("correction_unavailable", f"no correction: {why}"))
            return
        report = _Report("measuring", cfg.max_steps, reason="the tracker measures the instrument")
        self.reports[plan_id] = report
        self._keep_reports()
        self.lifecycle.settle(plan_id, now, "the trajectory ended: the tracker measures")
        self._flush_audit()
        self._publish_progress(plan_id, now)
        self._correcting = asyncio.create_task(
            self._correct(plan_id, spec.target, spec, report), name=f"correction-{plan_id}"
        )

    def _hold_at_target(self, plan_id: str) -> None:
        """A placement whose goal follows the patient ended done: keep watching the head, from
        the pose the last correction measured the goal with (else the plan's reference)."""
        try:
            plan = self.lifecycle.plan(plan_id)
            st = self.lifecycle.status(plan_id)
        except UnknownPlan:
            return
        if plan.patient_reference is None or st.state is not PlanState.DONE:
            return
        r = self.reports.get(plan_id)
        ref = plan.patient_reference if r is None or r.patient is None else r.patient
        point = self._goal_point(plan_id)
        self._hold = _Hold(plan_id, st.session, np.array(ref, dtype=np.float64), point)

    def _keep_reports(self) -> None:
        while len(self.reports) > 16:
            self.reports.pop(next(iter(self.reports)))

    def _active(self, plan_id: str) -> bool:
        return self._executing == plan_id and self.plan_state(plan_id) is PlanState.CORRECTING

    async def _correct(
        self, plan_id: str, target: PatientTarget, spec: CorrectionSpec, report: _Report
    ) -> None:
        """Measure, decide, move; at most ``max_steps`` moves, each through the lifecycle's
        ``correct`` (the plan's confirm covers them) and the supervisor, like every motion."""
        ctx, iiwa = self._ctx, self._iiwa
        assert ctx is not None and iiwa is not None
        cfg = self.config.correction
        try:
            while True:
                m = await self._measure_at_rest(plan_id, target)
                if not self._active(plan_id):
                    return
                if isinstance(m, str):
                    report.state, report.reason = "unavailable", m
                    code = "correction_unavailable"
                    self._end(plan_id, "finish", Reason(code, f"no correction: {m}"))
                    return
                report.measurements.append((report.steps, m.translation, m.rotation))
                report.patient = m.patient_marker
                d = decide(m, report.steps, self.correction)
                report.reason = d.message
                self._audit_note(plan_id, "measure", d.code, d.message, m)
                if d.verdict is Verdict.ON_TARGET:
                    report.state = "on_target"
                    self._end(plan_id, "finish", Reason(d.code, d.message))
                    return
                if d.verdict is Verdict.EXHAUSTED:
                    report.state = "residual"
                    self._end(plan_id, "finish", Reason(d.code, d.message))
                    return
                if d.verdict is Verdict.OUT_OF_BOUNDS:
                    report.state = "out_of_bounds"
                    self._alert("warning", d.code, d.message)
                    self._end(plan_id, "stop", Reason(d.code, d.message))
                    return
                # correct: from the measured joints, in the robot's own TCP frame
                st = iiwa.latest()
                if st is None:
                    raise RuntimeError("no robot state")
                from devices.iiwa.model import forward_kinematics

                q = np.asarray(st.snapshot.q, dtype=np.float64).copy()
                T_now = forward_kinematics(q) @ target.T_flange_tcp
                goal = corrected_goal(T_now, m, self.correction)
                report.state = "correcting"
                self._publish_progress(plan_id, ctx.clock())
                assert spec.plan_move is not None
                try:
                    traj = await spec.plan_move(q, goal)
                except Exception as e:
                    text = getattr(e, "message", None) or f"{type(e).__name__}: {e}"
                    why = f"no correction move to the measured goal ({m.describe()} away): {text}"
                    report.state, report.reason = "failed", why
                    self._alert("warning", "correction_failed", why)
                    self._end(plan_id, "stop", Reason("correction_failed", f"{why}: plan again"))
                    return
                if not self._active(plan_id):
                    return
                now = ctx.clock()
                step = report.steps + 1
                result = self.lifecycle.correct(
                    plan_id,
                    traj,
                    step=step,
                    max_steps=cfg.max_steps,
                    inputs=self.inputs(now),
                    now=now,
                    message=f"{d.message}; a {traj.duration:.2f} s move",
                )
                self._flush_audit()
                if isinstance(result, Refusal):
                    report.state, report.reason = "failed", result.message
                    self._end(plan_id, "stop", Reason(result.code.value, result.message))
                    return
                self._step()  # the supervisor's decision now, before the move is handed over
                self._move_done = asyncio.get_running_loop().create_future()
                started = await iiwa.execute(traj)
                self._exec_request = started.request_id
                report.steps = step
                self._publish_progress(plan_id, ctx.clock())
                await asyncio.wait_for(asyncio.shield(self._move_done), cfg.move_timeout_s)
                self._move_done = None
                report.final_q = np.asarray(traj.positions[-1], dtype=np.float64).copy()
                report.state = "measuring"
                if not self._active(plan_id):
                    return
        except asyncio.CancelledError:
            raise
        except Exception as e:
            ctx.log.exception("execution: the correction of %s failed", plan_id)
            if self._active(plan_id):
                report.state, report.reason = "failed", f"{type(e).__name__}: {e}"
                self._end(plan_id, "fault", Reason("correction_failed", report.reason))

    async def _measure_at_rest(self, plan_id: str, target: PatientTarget) -> Measurement | str:
        """The tracker's measurement over one window with the robot at rest (a window in which
        the joints moved is measured again, twice at most); a string says why there is none."""
        ctx, iiwa = self._ctx, self._iiwa
        assert ctx is not None and iiwa is not None
        cfg = self.config.correction
        await asyncio.sleep(cfg.settle_s)
        for _ in range(3):
            st0 = iiwa.latest()
            start = ctx.clock()
            await asyncio.sleep(cfg.window_s)
            end = ctx.clock()
            st1 = iiwa.latest()
            if not self._active(plan_id):
                return "the plan ended"
            if st0 is None or st1 is None:
                return "no robot state"
            if float(np.max(np.abs(np.asarray(st1.snapshot.q) - st0.snapshot.q))) > 1e-4:
                continue  # still settling
            try:
                return self._measure(target, start, end)
            except CorrectionUnavailable as e:
                return str(e)
        return "the robot did not come to rest"

    def _measure(self, target: PatientTarget, start: float, end: float) -> Measurement:
        ctx = self._ctx
        assert ctx is not None
        X = _static(ctx, "flange", "O_tool")
        if X is None:
            raise CorrectionUnavailable("no hand-eye calibration (flange <- O_tool)")
        reg = _static(ctx, "O_head", "MRI")
        if reg is None:
            raise CorrectionUnavailable("no patient registration (O_head <- MRI)")
        n = self.config.correction.min_readings
        tool = window_mean(_readings(ctx, "O_tool"), start, end, n, "tool marker")
        head = window_mean(_readings(ctx, "O_head"), start, end, n, "patient marker")
        return measure(tool.T, X, head.T, reg, target, tool.inlier_count, head.inlier_count)

    def _audit_note(self, plan_id: str, what: str, code: str, message: str, m: Measurement) -> None:
        """A measurement of the correction in the audit log, with its figures."""
        ctx = self._ctx
        assert ctx is not None
        try:
            st = self.lifecycle.status(plan_id)
        except UnknownPlan:
            return
        self._flush_audit()  # the lifecycle's records first
        detail = {
            "translation_mm": m.translation * 1e3,
            "rotation_deg": math.degrees(m.rotation),
            "tool_readings": m.readings,
            "patient_readings": m.patient_readings,
            "message": message,
            "state": st.state.value,
        }
        self._spawn(
            ctx.store.append_audit(
                who="ramsd",
                session="",
                client="",
                what=f"correction {what} plan {plan_id}",
                result=code,
                detail=detail,
            )
        )

    def _spawn(self, coro: Awaitable[Any]) -> None:
        async def run() -> None:
            try:
                await coro
            except Exception:
                self.audit_errors += 1
                assert self._ctx is not None
                self._ctx.log.exception("execution: could not write the audit record")

        task = asyncio.get_running_loop().create_task(run())
        self._writes.add(task)
        task.add_done_callback(self._writes.discard)

    def _alert(self, level: str, code: str, message: str) -> None:
        """An ``alert`` to the lease holder (the operator who confirmed)."""
        assert self._ctx is not None
        h = self._ctx.lease.holder
        if h is None or h.closing:
            return
        try:
            h.send(Alert(level=level, code=code, message=message[:1024], stamp=self._ctx.clock()))
        except Exception:
            self._ctx.log.exception("execution: could not send the alert")

    # -- requests ------------------------------------------------------------------------------
    def _require_robot(self) -> IiwaService:
        if self._iiwa is None:
            raise ProtocolError(ErrorCode.unavailable, "no robot: devices.iiwa is off")
        return self._iiwa

    def _on_move_to_joints(self, req: Request[MoveToJoints]) -> PlanPreview:
        msg = req.msg
        if (msg.joints is None) == (msg.named is None):
            raise ProtocolError(
                ErrorCode.invalid_message, "give exactly one of 'joints' and 'named'"
            )
        try:
            goal = self.core.pose(msg.named) if msg.named else np.asarray(msg.joints, dtype=float)
        except UnknownPose as e:
            raise ProtocolError(ErrorCode.invalid_message, str(e.args[0])) from None
        plan, speed = self.plan_joint_move(goal, msg.speed_factor, label=msg.named or "joints")
        self.submit(plan, req.session.session_id, req.session.client)
        return self._preview(plan, speed, req.id)

    # -- the API of other services (planning, calibration) -------------------------------------
    def measured_joints(self) -> np.ndarray:
        """The robot's measured joints, fresh within the FRI budget, or ``refused``."""
        iiwa = self._require_robot()
        assert self._ctx is not None
        st = iiwa.latest()
        if st is None or self._ctx.clock() - st.stamp > self.core.fri_budget:
            raise ProtocolError(ErrorCode.refused, "no fresh robot state: cannot plan from it")
        return np.asarray(st.snapshot.q, dtype=np.float64)

    def plan_joint_move(
        self, goal: np.ndarray, speed_factor: float | None = None, *, label: str = "joints"
    ) -> tuple[Plan, float]:
        """A jerk-limited joint move from the measured joints to ``goal`` (not yet previewed)."""
        q0 = self.measured_joints()
        speed = speed_factor or self.core.speed_factor
        try:
            traj = plan_joint_move(
                q0,
                goal,
                self.core.limits(),
                speed,
                self.core.sample_period,
                jerk_ramp=self.core.jerk_ramp,
            )
        except InvalidMove as e:
            raise ProtocolError(ErrorCode.refused, str(e)) from None
        return make_plan("joint_move", traj, q0, label=label), speed

    def submit(
        self,
        plan: Plan,
        session_id: str,
        client: str,
        revalidate: Revalidate | None = None,
        correction: CorrectionSpec | None = None,
        announce: Reason | None = None,
    ) -> None:
        """Make ``plan`` the latest preview for ``session_id``; nothing moves until its confirm.

        ``revalidate`` (the plan owner's check against the world at confirm time, e.g. collision
        with the operator's shapes now) is awaited before the lifecycle's own checks; a Reason it
        returns refuses the confirm. ``correction``: the plan is a placement whose trajectory is
        followed by the tracker-based correction (its confirm covers the bounded correction
        moves). ``announce``: why the daemon made this preview by itself (e.g. a re-target),
        sent with its first ``execution`` sample."""
        assert self._ctx is not None
        now = self._ctx.clock()
        self._hold = None  # a new preview: the operator moves on from the last placement
        self.lifecycle.preview(plan, session_id, client, now)
        self._revalidate = {plan.plan_id: revalidate} if revalidate is not None else {}
        keep = {k: v for k, v in self._corrections.items() if k == self._executing}
        self._corrections = {**keep, **({plan.plan_id: correction} if correction else {})}
        self._flush_audit()
        self._publish_progress(plan.plan_id, now, announce)
        self._ctx.events.emit(
            PreviewReady(
                now,
                plan_id=plan.plan_id,
                kind=plan.kind,
                session=session_id,
                client=client,
                duration_s=float(plan.trajectory.duration),
            )
        )

    def plan_state(self, plan_id: str) -> PlanState | None:
        try:
            return self.lifecycle.status(plan_id).state
        except UnknownPlan:
            return None

    def _preview(self, plan: Plan, speed: float, reply_to: int | None) -> PlanPreview:
        from devices.iiwa.model import forward_kinematics

        assert self._ctx is not None
        traj = plan.trajectory
        pos = traj.positions
        return PlanPreview(
            reply_to=reply_to,
            plan_id=plan.plan_id,
            kind="joint_move",
            lease_generation=self._ctx.lease.generation,
            duration_s=float(traj.duration),
            speed_factor=speed,
            start=_joints(pos[0]),
            goal=_joints(pos[-1]),
            waypoints=[
                Waypoint(t=float(t), q=_joints(q)) for t, q in zip(traj.times, pos, strict=True)
            ],
            flange_path=[_vec3(forward_kinematics(q)[:3, 3]) for q in pos],
        )

    async def _on_confirm(self, req: Request[ConfirmExecute]) -> ExecutionStarted:
        iiwa = self._require_robot()
        ctx = self._ctx
        assert ctx is not None
        msg = req.msg
        check = self._revalidate.get(msg.plan_id)
        scene_fault = None
        if check is not None and self.lifecycle.latest == msg.plan_id:
            try:
                scene_fault = await check(self.lifecycle.plan(msg.plan_id))
            except Exception as e:  # a check that cannot run refuses: fail closed
                ctx.log.exception("execution: re-validation of %s failed", msg.plan_id)
                scene_fault = Reason("revalidation_failed", f"{type(e).__name__}: {e}")
        await self._prepare_watch(msg.plan_id)  # the operator now, just before the decision
        now = ctx.clock()
        inputs = replace(
            self.inputs(now),
            avatar=self._avatar_snapshot(msg.plan_id),
            patient_motion=self._patient_motion(msg.plan_id, now),
        )
        result = self.lifecycle.confirm(
            msg.plan_id,
            session=req.session.session_id,
            client=req.session.client,
            lease_generation=msg.lease_generation,
            inputs=inputs,
            now=now,
            scene_fault=scene_fault,
        )
        self._flush_audit()
        if not isinstance(result, Confirmed):
            why = Reason(result.code.value, result.message)
            self._publish_progress(msg.plan_id, now, why)
            if self.plan_state(msg.plan_id) is PlanState.REFUSED:  # failed re-validation
                self._emit_ended(msg.plan_id, why)
            raise ProtocolError(ErrorCode.refused, f"{result.code.value}: {result.message}")
        plan = self.lifecycle.plan(msg.plan_id)
        self._step()  # the supervisor now sees the confirmed execution: Allow, heartbeat on
        try:
            started = await iiwa.execute(plan.trajectory)
        except Exception as e:
            reason = Reason("execute_failed", f"{type(e).__name__}: {e}")
            self.lifecycle.fault(msg.plan_id, ctx.clock(), reason)
            self._flush_audit()
            self._publish_progress(msg.plan_id, ctx.clock(), reason)
            self._emit_ended(msg.plan_id, reason)
            raise ProtocolError(ErrorCode.refused, f"the robot did not start: {e}") from None
        self.lifecycle.start(msg.plan_id, ctx.clock())
        self._executing = msg.plan_id
        self._exec_request = started.request_id
        self._flush_audit()
        self._publish_progress(msg.plan_id, ctx.clock())
        ctx.events.emit(
            ExecutionConfirmed(
                ctx.clock(),
                plan_id=msg.plan_id,
                kind=plan.kind,
                session=req.session.session_id,
                client=req.session.client,
            )
        )
        return ExecutionStarted(plan_id=msg.plan_id, duration_s=started.duration)

    async def _prepare_watch(self, plan_id: str) -> None:
        """For a plan that watches the avatar: its swept path, and the check at its start (the
        lifecycle's confirm then sees the operator inside the path, or too close, and refuses)."""
        if self._avatar is None or self.lifecycle.latest != plan_id:
            return
        try:
            plan = self.lifecycle.plan(plan_id)
        except UnknownPlan:
            return
        if not plan.watch_avatar:
            return
        loop = asyncio.get_running_loop()
        if plan_id not in self._paths:
            path = await loop.run_in_executor(self._watch_thread, self.build_path, plan)
            keep = {k: v for k, v in self._paths.items() if k == self._executing}
            self._paths = {**keep, plan_id: path}
        args = self._check_args(plan_id, 0.0)
        if args is None:
            self._watch = (plan_id, None, True)
            return
        self._apply_check(await loop.run_in_executor(self._watch_thread, self._check_job, *args))

    def _on_stop(self, req: Request[StopMotion]) -> StopAck:
        why = req.msg.reason or "stop requested"
        return StopAck(stopped=self.stop_motion(why, req.session.client, req.session.session_id))

    def stop_motion(self, why: str, by: str, session: str = "") -> str | None:
        """Brake to a stop now (any caller: a stop is always allowed); the plan it stopped."""
        plan = self._executing
        reason = Reason("stop_requested", f"{why} (by {by})")
        if plan is not None:
            self._end(plan, "stop", reason, (session, by))
        elif self._iiwa is not None:
            self._iiwa.stop_motion(reason.message)
        return plan

    # -- output --------------------------------------------------------------------------------
    def _publish_progress(self, plan_id: str, now: float, reason: Reason | None = None) -> None:
        ctx = self._ctx
        assert ctx is not None
        try:
            p = self.lifecycle.progress(plan_id, now)
        except UnknownPlan:  # a confirm naming a plan that was never previewed: refused
            state, fraction, left = "refused", 0.0, 0.0
        else:
            state, fraction, left = p.state.value, p.fraction, p.time_left
            if p.state is PlanState.CORRECTING:  # on the wire: executing, with its report
                state = PlanState.EXECUTING.value
        report = self.reports.get(plan_id)
        ctx.publish(
            "execution",
            ExecutionMessage(
                stamp=now,
                plan_id=plan_id,
                state=state,
                fraction=min(1.0, max(0.0, fraction)),
                time_left_s=max(0.0, left),
                code="" if reason is None else reason.code,
                message="" if reason is None else reason.message,
                correction=None if report is None else report.wire(),
            ),
        )

    def _flush_audit(self) -> None:
        ctx = self._ctx
        assert ctx is not None
        for rec in self.lifecycle.take_audit():
            task = asyncio.get_running_loop().create_task(self._write_audit(rec))
            self._writes.add(task)
            task.add_done_callback(self._writes.discard)

    async def _write_audit(self, rec: AuditRecord) -> None:
        ctx = self._ctx
        assert ctx is not None
        try:
            await ctx.store.append_audit(
                who=rec.client,
                session=rec.session,
                client=rec.client,
                what=f"{rec.what.value} plan {rec.plan_id}",
                result=rec.code,
                detail={
                    "state": rec.state.value,
                    "reason": rec.reason,
                    "revision": rec.revision,
                    "stamp": rec.stamp,
                },
            )
        except Exception:
            self.audit_errors += 1
            ctx.log.exception("execution: could not write the audit record")


def _never(now: float) -> bool:
    return False


def _enum(kind: Any, value: int) -> Any:
    try:
        return kind(value)
    except ValueError:
        return None  # an unknown value fails closed in the supervisor


def _static(ctx: ServiceContext, parent: str, child: str) -> np.ndarray | None:
    """A calibration edge itself (never a path through the tracker or the robot)."""
    e = ctx.frames.edge(parent, child)
    if e is not None:
        return np.asarray(e.T)
    e = ctx.frames.edge(child, parent)
    if e is not None:
        from server import transforms as tf

        return tf.invert(e.T)
    return None


def _readings(ctx: ServiceContext, marker: str) -> list[tuple[float, np.ndarray]]:
    return [(e.stamp, np.asarray(e.T)) for e in ctx.frames.history("N", marker)]


def _edge_stamp(ctx: ServiceContext, marker: str) -> float | None:
    e = ctx.frames.edge("N", marker)
    return None if e is None else e.stamp


def _joints(q: Any) -> tuple[float, float, float, float, float, float, float]:
    v = [float(x) for x in q]
    return (v[0], v[1], v[2], v[3], v[4], v[5], v[6])


def _vec3(p: Any) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))
