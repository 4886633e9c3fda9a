"""The safety supervisor: a snapshot of every input a motion depends on in, a decision out.

    supervisor = SafetySupervisor(config)
    decision = supervisor.step(inputs, now)     # Allow() | Hold(reason) | Stop(reason, cause)
    if supervisor.heartbeat_allowed(now):       # the only gate of the FRI process's heartbeat
        fri.heartbeat()

Pure and synchronous: no clock of its own (``now`` is an argument, seconds on the daemon's one
time base, like every stamp in the inputs), no I/O. The service builds a
:class:`SupervisorInputs` from the lease, the lifecycle's active execution, the FRI state, the
tracker and (later) the avatar, steps the supervisor on every update, and acts on the decision:
on the first ``Stop`` it brakes the robot and stops the plan; while not ``Allow`` it sends no
heartbeat.

Rules (docs/safety.md says why):

- No confirmed execution: ``Hold`` (nothing may move).
- During an execution every check of :func:`assess` must pass, or the decision is ``Stop`` with
  the first failing input as its cause (the others are kept in ``Stop.others``): the lease is
  held by the session that confirmed, under the generation of the confirm, and its client is
  connected and was heard within its budget; the FRI state is fresh by its measurement stamp,
  ``COMMANDING_ACTIVE``, of at least the configured quality, with the robot's safety state
  reported and ``NORMAL_OPERATION`` (unknown fails closed); the patient and tool markers were
  seen within their budgets; the tracking deviation is fresh and within tolerance; for a plan
  that watches the operator's avatar, the avatar is fresh and neither the separation distance
  nor the swept volume is violated.
- An input with no stamp, a non-finite stamp, a stamp older than its budget, or a stamp further
  in the future than ``future_tolerance`` counts as lost.
- A ``Stop`` latches: every later step returns it again (``latched=True``) until an execution
  with a new confirm appears in the inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from devices.iiwa.messages import Quality, SafetyState, SessionState
from server.execution.config import ExecutionConfig

Array = NDArray[np.float64]


class Cause(StrEnum):
    """The input whose failure stopped the motion."""

    LEASE = "lease"  # nobody holds the lease, or not the session/generation that confirmed
    OPERATOR = "operator"  # the lease holder's client disconnected or went silent
    FRI_STATE = "fri_state"  # no FRI state within its budget
    FRI_SESSION = "fri_session"  # the FRI session is not COMMANDING_ACTIVE
    FRI_QUALITY = "fri_quality"  # connection quality below the minimum
    ROBOT_SAFETY = "robot_safety"  # a safety stop, or the safety state not reported
    PATIENT_MARKER = "patient_marker"
    TOOL_MARKER = "tool_marker"
    DEVIATION = "deviation"  # tracking deviation stale or beyond tolerance
    AVATAR = "avatar"  # operator avatar stale, separation or swept-volume violated
    PATIENT_MOTION = "patient_motion"  # the patient marker left its pose of the plan's making


@dataclass(frozen=True)
class Reason:
    code: str  # machine code, e.g. "fri_stale"
    message: str  # one sentence for the operator, with the figures


# -- inputs ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class LeaseSnapshot:
    holder: str | None = None  # session id of the lease holder; None: nobody holds it
    connected: bool = False  # the holder's client connection is open
    generation: int = 0  # bumped on every grant, release and forced take
    last_seen: float | None = None  # stamp of the holder's last frame (keepalives count)


@dataclass(frozen=True)
class ExecutionSnapshot:
    """The confirmed plan being executed, as the lifecycle knows it."""

    plan_id: str
    session: str  # the session whose confirm was accepted
    lease_generation: int  # the lease generation that confirm was accepted under
    confirmed_at: float  # stamp of the accepted confirm
    watch_avatar: bool = False  # the plan also depends on the operator's avatar
    watch_patient: bool = False  # the plan's goal follows the patient marker (TMS re-target)


@dataclass(frozen=True)
class PatientMotionSnapshot:
    """How far the patient marker is from its pose when the plan was made (a short mean of the
    latest readings against the plan's reference); None: not measured (no fresh reading)."""

    stamp: float | None = None
    translation: float | None = None  # m, of the plan's goal on the head (else of the marker)
    rotation: float | None = None  # rad
    at_target: bool = False  # ``translation`` is the goal's (not the marker's)


@dataclass(frozen=True, eq=False)
class FriSnapshot:
    stamp: float | None = None  # measurement stamp of the state, on the daemon's time base
    session_state: SessionState | None = None
    quality: Quality | None = None
    safety_state: SafetyState | None = None  # None: not reported, which fails closed
    measured_q: Array | None = None  # (7,) rad, measured with ``stamp``


@dataclass(frozen=True)
class DeviationSnapshot:
    stamp: float | None = None
    joint: float | None = None  # rad, max over joints of |commanded - measured|
    tool: float | None = None  # m, tracked tool vs kinematics; None: not computed, not checked


@dataclass(frozen=True)
class AvatarSnapshot:
    stamp: float | None = None  # the newest operator head/hand sample
    separation_violated: bool = False  # closer than the protective separation distance
    swept_volume_intrusion: bool = False  # inside the plan's swept volume
    located: bool = True  # False: the avatar cannot be placed in robot_base (no frame chain)
    swept_detail: str = ""  # the figures of an intrusion, for the operator
    separation_detail: str = ""  # the figures of a separation violation


@dataclass(frozen=True)
class SupervisorInputs:
    lease: LeaseSnapshot = field(default_factory=LeaseSnapshot)
    execution: ExecutionSnapshot | None = None
    fri: FriSnapshot = field(default_factory=FriSnapshot)
    patient_marker: float | None = None  # stamp of the last frame in which it was seen
    tool_marker: float | None = None
    deviation: DeviationSnapshot = field(default_factory=DeviationSnapshot)
    avatar: AvatarSnapshot = field(default_factory=AvatarSnapshot)
    patient_motion: PatientMotionSnapshot = field(default_factory=PatientMotionSnapshot)


# -- decisions -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Fault:
    cause: Cause
    reason: Reason


@dataclass(frozen=True)
class Allow:
    """Motion along the confirmed plan may continue; the heartbeat may be sent."""

    code: str = "allow"


@dataclass(frozen=True)
class Hold:
    """Nothing may move, and nothing is wrong (e.g. no confirmed plan)."""

    reason: Reason


@dataclass(frozen=True)
class Stop:
    """Brake to a stop now; stays until a new confirm."""

    reason: Reason
    cause: Cause
    others: tuple[Fault, ...] = ()  # every other failing check at that step
    stamp: float = math.nan  # when the stop was decided
    latched: bool = False  # True when repeated from an earlier step


Decision = Allow | Hold | Stop


NO_EXECUTION = Reason("no_execution", "no confirmed plan: the robot holds its position")


# -- the checks ------------------------------------------------------------------------------
def _age(stamp: float | None, now: float, budget: float, future: float) -> tuple[bool, str]:
    """(lost, how) for a stamp against its budget."""
    if stamp is None:
        return True, "none received"
    if not math.isfinite(stamp):
        return True, f"stamped {stamp}"
    age = now - stamp
    if age > budget:
        return True, f"{age:.3f} s old (budget {budget:.3f} s)"
    if -age > future:
        return True, f"stamped {-age:.3f} s in the future (tolerance {future:.3f} s)"
    return False, ""


def assess(inputs: SupervisorInputs, config: ExecutionConfig, now: float) -> tuple[Fault, ...]:
    """Every failing check at ``now``, in priority order (empty: all healthy).

    With ``inputs.execution`` None the lease is only required to be held by a connected, live
    client (no session or generation to compare with); the lifecycle uses that at confirm time.
    """
    c, out = config, []
    fut = c.future_tolerance

    def fail(cause: Cause, code: str, message: str) -> None:
        out.append(Fault(cause, Reason(code, message)))

    # lease and operator
    lease, ex = inputs.lease, inputs.execution
    if lease.holder is None:
        fail(Cause.LEASE, "lease_lost", "nobody holds the control lease")
    elif ex is not None and (lease.holder != ex.session or lease.generation != ex.lease_generation):
        fail(
            Cause.LEASE,
            "lease_changed",
            f"the control lease moved (holder {lease.holder}, generation {lease.generation}) "
            f"since the plan was confirmed by {ex.session} under generation {ex.lease_generation}",
        )
    if lease.holder is not None:
        if not lease.connected:
            fail(Cause.OPERATOR, "operator_disconnected", "the lease holder's client disconnected")
        else:
            lost, how = _age(lease.last_seen, now, c.operator_budget, fut)
            if lost:
                fail(Cause.OPERATOR, "operator_silent", f"the lease holder's last frame: {how}")
    # FRI: robot safety first (the controller's own verdict), then freshness, session, quality
    fri = inputs.fri
    if fri.safety_state is None:
        fail(Cause.ROBOT_SAFETY, "robot_safety_unknown", "the robot reports no safety state")
    elif fri.safety_state is not SafetyState.NORMAL_OPERATION:
        fail(Cause.ROBOT_SAFETY, "robot_safety_stop", f"the robot reports {fri.safety_state.name}")
    lost, how = _age(fri.stamp, now, c.fri_budget, fut)
    if lost:
        fail(Cause.FRI_STATE, "fri_stale", f"the robot state: {how}")
    if fri.session_state is not SessionState.COMMANDING_ACTIVE:
        name = "unknown" if fri.session_state is None else fri.session_state.name
        fail(Cause.FRI_SESSION, "fri_not_commanding", f"the FRI session is {name}")
    if fri.quality is None or fri.quality < c.min_quality:
        name = "unknown" if fri.quality is None else fri.quality.name
        fail(
            Cause.FRI_QUALITY,
            "fri_quality",
            f"FRI connection quality is {name} (needs {c.min_quality.name})",
        )
    # tracking deviation
    dev = inputs.deviation
    lost, how = _age(dev.stamp, now, c.deviation_budget, fut)
    if lost or dev.joint is None or not math.isfinite(dev.joint):
        fail(
            Cause.DEVIATION, "deviation_stale", f"the tracking deviation: {how or 'none received'}"
        )
    else:
        if dev.joint > c.joint_deviation_tolerance:
            fail(
                Cause.DEVIATION,
                "joint_deviation",
                f"commanded and measured joints differ by {dev.joint:.4f} rad "
                f"(tolerance {c.joint_deviation_tolerance:.4f})",
            )
        if dev.tool is not None and not (dev.tool <= c.tool_deviation_tolerance):
            fail(
                Cause.DEVIATION,
                "tool_deviation",
                f"the tracked tool is {dev.tool * 1000:.1f} mm from where the robot puts it "
                f"(tolerance {c.tool_deviation_tolerance * 1000:.1f} mm)",
            )
    # tracker markers
    for cause, stamp, budget, what in (
        (Cause.PATIENT_MARKER, inputs.patient_marker, c.patient_marker_budget, "patient"),
        (Cause.TOOL_MARKER, inputs.tool_marker, c.tool_marker_budget, "tool"),
    ):
        lost, how = _age(stamp, now, budget, fut)
        if lost:
            fail(cause, f"{what}_marker_lost", f"the {what} marker, last seen: {how}")
    # operator avatar, for plans that depend on it
    if ex is not None and ex.watch_avatar:
        av = inputs.avatar
        lost, how = _age(av.stamp, now, c.avatar_budget, fut)
        if lost:
            fail(Cause.AVATAR, "avatar_lost", f"the operator's head/hand tracking: {how}")
        elif not av.located:
            fail(
                Cause.AVATAR,
                "avatar_unplaced",
                "the operator's avatar cannot be placed beside the robot (no W <- robot_base)",
            )
        if av.swept_volume_intrusion:
            fail(
                Cause.AVATAR,
                "swept_volume",
                av.swept_detail or "the operator is inside the robot's swept volume",
            )
        if av.separation_violated:
            fail(
                Cause.AVATAR,
                "separation",
                av.separation_detail or "the operator is closer than the separation distance",
            )
    # the patient, for plans whose goal follows the patient marker
    pm = inputs.patient_motion
    if ex is not None and ex.watch_patient and pm.translation is not None:
        rot = pm.rotation if pm.rotation is not None else 0.0
        if not (
            pm.translation <= c.patient_motion_tolerance and rot <= c.patient_rotation_tolerance
        ):
            fail(
                Cause.PATIENT_MOTION,
                "patient_moved",
                f"{'the target on the head' if pm.at_target else 'the patient marker'} moved "
                f"{pm.translation * 1e3:.1f} mm / "
                f"{math.degrees(rot):.2f} deg since the plan was made (tolerance "
                f"{c.patient_motion_tolerance * 1e3:.1f} mm / "
                f"{math.degrees(c.patient_rotation_tolerance):.1f} deg): the target is recomputed",
            )
    return tuple(out)


def _identity(ex: ExecutionSnapshot) -> tuple[str, str, int, float]:
    return (ex.plan_id, ex.session, ex.lease_generation, ex.confirmed_at)


class SafetySupervisor:
    """Stateful only in its latch and its last step (for :meth:`heartbeat_allowed`)."""

    def __init__(self, config: ExecutionConfig | None = None) -> None:
        self.config = config or ExecutionConfig()
        self._latched: Stop | None = None
        self._latched_for: tuple[str, str, int, float] | None = None
        self._last: Decision = Hold(NO_EXECUTION)
        self._last_inputs: SupervisorInputs | None = None
        self._last_now = -math.inf
        self.steps = 0
        self.stops = 0

    def __repr__(self) -> str:
        d = self._last
        what = (
            "allow"
            if isinstance(d, Allow)
            else f"hold {d.reason.code}"
            if isinstance(d, Hold)
            else f"stop {d.reason.code}{' latched' if d.latched else ''}"
        )
        return f"<SafetySupervisor {what} steps={self.steps} stops={self.stops}>"

    @property
    def last(self) -> Decision:
        return self._last

    @property
    def latched(self) -> Stop | None:
        """The stop in force, if any (cleared only by a new confirm)."""
        return self._latched

    def step(self, inputs: SupervisorInputs, now: float) -> Decision:
        """The decision for ``inputs`` at ``now`` (daemon time base, s)."""
        if not math.isfinite(now):
            raise ValueError(f"now must be finite, got {now}")
        ex = inputs.execution
        if self._latched is not None and ex is not None and _identity(ex) != self._latched_for:
            self._latched = self._latched_for = None  # a new confirm clears the latch
        decision: Decision
        if self._latched is not None:
            decision = replace(self._latched, latched=True)
        elif ex is None:
            decision = Hold(NO_EXECUTION)
        else:
            faults = assess(inputs, self.config, now)
            if faults:
                first = faults[0]
                decision = Stop(first.reason, first.cause, faults[1:], stamp=now)
                self._latched, self._latched_for = decision, _identity(ex)
                self.stops += 1
            else:
                decision = Allow()
        self._last, self._last_inputs, self._last_now = decision, inputs, now
        self.steps += 1
        return decision

    def heartbeat_allowed(self, now: float) -> bool:
        """True only if the last step allowed motion, was taken within ``decision_budget`` of
        ``now``, and its inputs are still healthy at ``now`` (budgets age between steps)."""
        if not isinstance(self._last, Allow) or self._last_inputs is None:
            return False
        if not 0.0 <= now - self._last_now <= self.config.decision_budget:
            return False
        return not assess(self._last_inputs, self.config, now)
