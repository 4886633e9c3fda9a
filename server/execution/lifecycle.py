"""The plan lifecycle shared by every motion: preview -> confirm -> execute -> done | stopped |
faulted, plus superseded and refused. One table, :data:`TRANSITIONS`, decides every state.

    life = PlanLifecycle(config)
    status = life.preview(make_plan("joint_move", traj, q_start), session, client, now)
    result = life.confirm(status.plan_id, session=..., client=..., lease_generation=...,
                          inputs=supervisor_inputs, now=now)   # Confirmed | Refusal
    life.start(plan_id, now)       # the FRI process accepted the trajectory
    life.finish(plan_id, now)      # ... or life.stop(plan_id, now, reason) / life.fault(...)
    for record in life.take_audit():
        store.audit(record)        # every preview, confirm, refusal, start, stop and fault

Pure and synchronous; ``now`` is an argument. A plan id is the content hash of the motion
(:func:`plan_id`): the same waypoints, times and start configuration always give the same id,
so a confirm names exactly the motion that was previewed.

Confirm rules, in order (the first that fails is the refusal):

1. authority (the plan is left as it is): the plan is known, it is the latest preview, it is
   still ``previewed``, no other plan is confirmed or executing, the requester's session holds
   the lease and the generation it names is the lease's current one;
2. re-validation against the current state (the plan becomes ``refused``; preview again):
   every input a motion depends on is healthy (:func:`server.execution.supervisor.assess`);
   the plan starts within ``start_tolerance`` of the measured joints; the trajectory, streamed
   at the command period, stays within the margined position, velocity and acceleration limits
   (:func:`server.execution.trajectory_check.check_trajectory`).
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, replace
from enum import StrEnum
from types import MappingProxyType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from devices.iiwa.limits import N_JOINTS, JointLimits
from devices.iiwa.trajectory import JointTrajectory
from server.execution.config import ExecutionConfig
from server.execution.supervisor import ExecutionSnapshot, Reason, SupervisorInputs, assess
from server.execution.trajectory_check import check_trajectory

Array = NDArray[np.float64]

PLAN_ID_HEX = 16  # hex digits kept of the sha256 (64 bits)
_HASH_TAG = b"ramsd-plan/1\0"


class PlanState(StrEnum):
    PREVIEWED = "previewed"
    CONFIRMED = "confirmed"
    EXECUTING = "executing"
    CORRECTING = "correcting"  # the trajectory ended: the tracker-based correction runs
    DONE = "done"
    STOPPED = "stopped"
    FAULTED = "faulted"
    SUPERSEDED = "superseded"
    REFUSED = "refused"


class Event(StrEnum):
    PREVIEW = "preview"
    CONFIRM = "confirm"
    REFUSE = "refuse"
    SUPERSEDE = "supersede"
    START = "start"
    SETTLE = "settle"  # the trajectory ended and the correction begins (instead of finish)
    CORRECT = "correct"  # one bounded correction move, covered by the plan's confirm
    FINISH = "finish"
    STOP = "stop"
    FAULT = "fault"


INITIAL = PlanState.PREVIEWED  # the state a preview creates

TRANSITIONS: dict[tuple[PlanState, Event], PlanState] = {
    (PlanState.PREVIEWED, Event.CONFIRM): PlanState.CONFIRMED,
    (PlanState.PREVIEWED, Event.REFUSE): PlanState.REFUSED,  # failed re-validation
    (PlanState.PREVIEWED, Event.SUPERSEDE): PlanState.SUPERSEDED,  # a newer preview
    (PlanState.CONFIRMED, Event.START): PlanState.EXECUTING,
    (PlanState.CONFIRMED, Event.STOP): PlanState.STOPPED,  # stopped before it moved
    (PlanState.CONFIRMED, Event.FAULT): PlanState.FAULTED,
    (PlanState.EXECUTING, Event.FINISH): PlanState.DONE,
    (PlanState.EXECUTING, Event.STOP): PlanState.STOPPED,
    (PlanState.EXECUTING, Event.FAULT): PlanState.FAULTED,
    (PlanState.EXECUTING, Event.SETTLE): PlanState.CORRECTING,
    (PlanState.CORRECTING, Event.CORRECT): PlanState.CORRECTING,
    (PlanState.CORRECTING, Event.FINISH): PlanState.DONE,
    (PlanState.CORRECTING, Event.STOP): PlanState.STOPPED,
    (PlanState.CORRECTING, Event.FAULT): PlanState.FAULTED,
}

TERMINAL: frozenset[PlanState] = frozenset(
    s for s in PlanState if not any(a == s for a, _ in TRANSITIONS)
)
ACTIVE: frozenset[PlanState] = frozenset(
    {PlanState.CONFIRMED, PlanState.EXECUTING, PlanState.CORRECTING}
)


def mermaid() -> str:
    """The state diagram of docs/safety.md, generated from the table (a test keeps them equal)."""
    lines = ["stateDiagram-v2", f"    [*] --> {INITIAL.value}: {Event.PREVIEW.value}"]
    for (a, e), b in TRANSITIONS.items():
        lines.append(f"    {a.value} --> {b.value}: {e.value}")
    for s in sorted(TERMINAL, key=lambda s: list(PlanState).index(s)):
        lines.append(f"    {s.value} --> [*]")
    return "\n".join(lines)


# -- errors ----------------------------------------------------------------------------------
class LifecycleError(Exception):
    """Our own misuse of the lifecycle (the service's bug, not the client's)."""


class ForbiddenTransition(LifecycleError):
    def __init__(self, plan_id: str, state: PlanState, event: Event) -> None:
        super().__init__(f"plan {plan_id} is {state.value}: {event.value} is not allowed")
        self.plan_id, self.state, self.event = plan_id, state, event


class UnknownPlan(LifecycleError, KeyError):
    pass


class InvalidPlan(ValueError):
    """A plan whose trajectory and start configuration do not agree."""


# -- plans -----------------------------------------------------------------------------------
def plan_id(trajectory: JointTrajectory, q_start: ArrayLike) -> str:
    """sha256 over the canonical bytes of the motion, truncated to :data:`PLAN_ID_HEX` hex.

    Canonical bytes: a version tag, the waypoint count and whether velocities are given (two
    little-endian u32), then as little-endian float64: the times, the waypoint positions (row
    by row), the waypoint velocities if given, and the start configuration. ``-0.0`` is
    written as ``0.0`` so equal motions hash equally.
    """
    q0 = np.asarray(q_start, dtype=np.float64).reshape(N_JOINTS)
    parts = [trajectory.times, trajectory.positions]
    if trajectory.velocities is not None:
        parts.append(trajectory.velocities)
    parts.append(q0)
    h = hashlib.sha256(_HASH_TAG)
    h.update(struct.pack("<II", trajectory.times.shape[0], trajectory.velocities is not None))
    for a in parts:
        h.update((np.ascontiguousarray(a, dtype="<f8") + 0.0).tobytes())
    return h.hexdigest()[:PLAN_ID_HEX]


@dataclass(frozen=True, eq=False)
class Plan:
    plan_id: str
    kind: str  # e.g. "joint_move" (the protocol's PlanPreview.kind)
    trajectory: JointTrajectory
    q_start: Array  # (7,) rad, the configuration the plan was built from
    watch_avatar: bool = False  # the supervisor also watches the operator's avatar
    label: str = ""  # for the operator, e.g. "park"
    patient_reference: Array | None = None  # N <- O_head when planned: the supervisor stops
    # the plan when the patient marker leaves it by more than the patient motion tolerance


def make_plan(
    kind: str,
    trajectory: JointTrajectory,
    q_start: ArrayLike,
    *,
    watch_avatar: bool = False,
    label: str = "",
    patient_reference: ArrayLike | None = None,
) -> Plan:
    """A plan with its content-hash id; the trajectory must start at ``q_start``."""
    q0 = np.asarray(q_start, dtype=np.float64)
    if q0.shape != (N_JOINTS,) or not np.all(np.isfinite(q0)):
        raise InvalidPlan(f"q_start must be 7 finite values, got {q0.tolist()}")
    gap = float(np.max(np.abs(trajectory.positions[0] - q0)))
    if gap > 1e-9:
        raise InvalidPlan(f"the trajectory starts {gap:.3e} rad away from q_start")
    ref = None
    if patient_reference is not None:
        ref = np.array(patient_reference, dtype=np.float64)
        if ref.shape != (4, 4) or not np.all(np.isfinite(ref)):
            raise InvalidPlan("patient_reference must be a finite 4x4 transform")
    pid = plan_id(trajectory, q0)
    return Plan(pid, kind, trajectory, q0.copy(), watch_avatar, label, ref)


# -- results ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class AuditRecord:
    """One line of the audit log: what happened to which plan, for whom, why, when."""

    what: Event
    plan_id: str
    revision: int  # 1 for the first preview of this id, +1 per later preview of the same id
    session: str
    client: str
    state: PlanState  # the plan's state after the event
    code: str  # machine code: "ok", a refusal code, a stop reason code
    reason: str  # sentence for the operator ("" when there is nothing to say)
    stamp: float


class RefusalCode(StrEnum):
    UNKNOWN_PLAN = "unknown_plan"
    NOT_LATEST = "not_latest"
    WRONG_STATE = "wrong_state"
    BUSY = "busy"
    NOT_HOLDER = "not_lease_holder"
    STALE_GENERATION = "stale_lease_generation"
    INPUTS_UNHEALTHY = "inputs_unhealthy"
    START_MISMATCH = "start_mismatch"
    LIMITS = "limits"
    SCENE = "scene"  # the owner's re-validation (e.g. collision against the scene now) failed
    CORRECTION_STEPS = "correction_steps"  # more correction moves than the confirm covers


#: refusals after which the plan is ``refused`` (it failed re-validation); the others leave it
REVALIDATION: frozenset[RefusalCode] = frozenset(
    {
        RefusalCode.INPUTS_UNHEALTHY,
        RefusalCode.START_MISMATCH,
        RefusalCode.LIMITS,
        RefusalCode.SCENE,
    }
)


@dataclass(frozen=True)
class Refusal:
    code: RefusalCode
    message: str
    figures: Mapping[str, float | int | str]
    audit: AuditRecord


@dataclass(frozen=True)
class Confirmed:
    plan_id: str
    execution: ExecutionSnapshot  # what the supervisor watches from now on
    audit: AuditRecord


@dataclass(frozen=True)
class PlanStatus:
    plan_id: str
    revision: int
    kind: str
    label: str
    state: PlanState
    duration: float
    previewed_at: float
    confirmed_at: float | None
    started_at: float | None
    ended_at: float | None
    code: str  # of the last event
    reason: str
    session: str = ""  # who previewed it, then who confirmed it


@dataclass(frozen=True)
class Progress:
    plan_id: str
    state: PlanState
    fraction: float  # of the trajectory's duration, in [0, 1]
    elapsed: float  # s of trajectory time covered
    time_left: float  # s until the end, at the planned pace (0 once ended)
    duration: float


@dataclass
class _Record:
    plan: Plan
    revision: int
    state: PlanState
    session: str  # who previewed, then who confirmed
    client: str
    previewed_at: float
    confirmed_at: float | None = None
    lease_generation: int | None = None
    started_at: float | None = None
    ended_at: float | None = None
    code: str = "ok"
    reason: str = ""

    def status(self) -> PlanStatus:
        p = self.plan
        return PlanStatus(
            p.plan_id,
            self.revision,
            p.kind,
            p.label,
            self.state,
            p.trajectory.duration,
            self.previewed_at,
            self.confirmed_at,
            self.started_at,
            self.ended_at,
            self.code,
            self.reason,
            self.session,
        )


class PlanLifecycle:
    """The plans previewed since the daemon started, and the one active (if any).

    Ended plans are kept for queries up to ``max_records`` records, oldest dropped first (the
    store's audit log keeps the history); the latest preview and the active plan are never
    dropped.
    """

    def __init__(
        self,
        config: ExecutionConfig | None = None,
        limits: JointLimits | None = None,
        max_records: int = 256,
    ) -> None:
        if max_records < 2:
            raise ValueError(f"max_records must be >= 2, got {max_records}")
        self.config = config or ExecutionConfig()
        self.limits = self.config.limits(limits)
        self.max_records = max_records
        self._plans: dict[str, _Record] = {}
        self._latest: str | None = None
        self._active: str | None = None
        self._audit: list[AuditRecord] = []

    def __repr__(self) -> str:
        act = "" if self._active is None else f" active={self._active}"
        return f"<PlanLifecycle plans={len(self._plans)} latest={self._latest}{act}>"

    # -- queries -----------------------------------------------------------------------------
    def status(self, plan_id: str) -> PlanStatus:
        return self._get(plan_id).status()

    def plan(self, plan_id: str) -> Plan:
        return self._get(plan_id).plan

    @property
    def latest(self) -> str | None:
        """The id of the newest preview (confirmable only while ``previewed``)."""
        return self._latest

    @property
    def active(self) -> PlanStatus | None:
        """The confirmed or executing plan, if any."""
        return None if self._active is None else self._plans[self._active].status()

    def execution(self) -> ExecutionSnapshot | None:
        """The active plan as the supervisor's input."""
        if self._active is None:
            return None
        r = self._plans[self._active]
        assert r.confirmed_at is not None and r.lease_generation is not None
        return ExecutionSnapshot(
            r.plan.plan_id,
            r.session,
            r.lease_generation,
            r.confirmed_at,
            r.plan.watch_avatar,
            r.plan.patient_reference is not None,
        )

    def progress(self, plan_id: str, now: float) -> Progress:
        """Fraction and time left from the trajectory and ``now`` (at the planned pace)."""
        r = self._get(plan_id)
        d = r.plan.trajectory.duration
        if r.state in (PlanState.DONE, PlanState.CORRECTING):
            elapsed = d
        elif r.started_at is None:
            elapsed = 0.0
        else:
            until = now if r.ended_at is None else r.ended_at
            elapsed = min(max(until - r.started_at, 0.0), d)
        fraction = 1.0 if d <= 0 else elapsed / d
        left = 0.0 if r.state in TERMINAL else d - elapsed
        return Progress(plan_id, r.state, fraction, elapsed, left, d)

    def take_audit(self) -> list[AuditRecord]:
        """The audit records since the last call, oldest first (the service stores them)."""
        out, self._audit = self._audit, []
        return out

    # -- transitions -------------------------------------------------------------------------
    def preview(self, plan: Plan, session: str, client: str, now: float) -> PlanStatus:
        """Record a preview; it becomes the latest and supersedes the previous preview."""
        old = self._plans.get(plan.plan_id)
        if old is not None and old.state in ACTIVE:
            raise LifecycleError(f"plan {plan.plan_id} is {old.state.value}: cannot preview it")
        prev = None if self._latest is None else self._plans[self._latest]
        if prev is not None and prev.state is PlanState.PREVIEWED and prev is not old:
            self._apply(prev, Event.SUPERSEDE, now, "superseded", f"superseded by {plan.plan_id}")
        if old is not None and old.state is PlanState.PREVIEWED:
            rec = old  # the same motion previewed again: one record, audited again
            rec.session, rec.client, rec.previewed_at = session, client, now
        else:
            rev = 1 if old is None else old.revision + 1
            rec = _Record(plan, rev, INITIAL, session, client, now)
            self._plans.pop(plan.plan_id, None)  # re-inserted as the newest
            self._plans[plan.plan_id] = rec
            self._prune()
        self._latest = plan.plan_id
        label = f" ({plan.label})" if plan.label else ""
        self._record(
            rec, Event.PREVIEW, now, "ok", f"{plan.kind}{label}, {plan.trajectory.duration:.2f} s"
        )
        return rec.status()

    def confirm(
        self,
        plan_id: str,
        *,
        session: str,
        client: str,
        lease_generation: int,
        inputs: SupervisorInputs,
        now: float,
        scene_fault: Reason | None = None,
    ) -> Confirmed | Refusal:
        """Accept or refuse a confirm (see the module docstring for the rules).

        ``scene_fault``: the result of the plan owner's own re-validation against the world now
        (the planner's collision check with the operator's current shapes); None if it passed or
        the plan has none. It refuses the plan like the other re-validation checks."""
        rec = self._plans.get(plan_id)

        def refuse(code: RefusalCode, message: str, **figures: float | int | str) -> Refusal:
            audit = AuditRecord(
                Event.REFUSE,
                plan_id,
                0 if rec is None else rec.revision,
                session,
                client,
                PlanState.REFUSED if rec is None else rec.state,
                code.value,
                message,
                now,
            )
            if rec is not None and code in REVALIDATION:
                rec.session, rec.client = session, client
                audit = self._apply(rec, Event.REFUSE, now, code.value, message)
            else:
                self._audit.append(audit)
            return Refusal(code, message, MappingProxyType(dict(figures)), audit)

        # 1. authority
        if rec is None:
            return refuse(RefusalCode.UNKNOWN_PLAN, f"no plan {plan_id} was previewed")
        if plan_id != self._latest:
            return refuse(
                RefusalCode.NOT_LATEST,
                f"plan {plan_id} is not the latest preview ({self._latest})",
                latest=self._latest or "",
            )
        if rec.state is not PlanState.PREVIEWED:
            return refuse(
                RefusalCode.WRONG_STATE, f"plan {plan_id} is {rec.state.value}", state=rec.state
            )
        if self._active is not None:
            return refuse(
                RefusalCode.BUSY, f"plan {self._active} is still active", active=self._active
            )
        lease = inputs.lease
        if lease.holder != session:
            return refuse(
                RefusalCode.NOT_HOLDER,
                "only the session holding the control lease may confirm",
                holder=lease.holder or "",
            )
        if lease_generation != lease.generation:
            return refuse(
                RefusalCode.STALE_GENERATION,
                f"the confirm names lease generation {lease_generation}, the lease is at "
                f"{lease.generation}",
                given=lease_generation,
                current=lease.generation,
            )
        # 2. re-validation against the current state
        ex = ExecutionSnapshot(
            plan_id,
            session,
            lease_generation,
            now,
            rec.plan.watch_avatar,
            rec.plan.patient_reference is not None,
        )
        faults = assess(replace(inputs, execution=ex), self.config, now)
        if faults:
            return refuse(
                RefusalCode.INPUTS_UNHEALTHY,
                "; ".join(f.reason.message for f in faults),
                causes=",".join(f.cause.value for f in faults),
                codes=",".join(f.reason.code for f in faults),
            )
        mq = inputs.fri.measured_q
        measured = None if mq is None else np.asarray(mq, dtype=np.float64).reshape(-1)
        if measured is None or measured.shape != (N_JOINTS,) or not np.all(np.isfinite(measured)):
            return refuse(RefusalCode.INPUTS_UNHEALTHY, "no measured joint position")
        gap = np.abs(rec.plan.q_start - measured)
        j = int(np.argmax(gap))
        if gap[j] > self.config.start_tolerance:
            return refuse(
                RefusalCode.START_MISMATCH,
                f"the plan starts {gap[j]:.4f} rad from the robot at A{j + 1} "
                f"(tolerance {self.config.start_tolerance:.4f} rad): preview again",
                joint=j + 1,
                deviation=float(gap[j]),
                tolerance=self.config.start_tolerance,
            )
        v = check_trajectory(rec.plan.trajectory, self.limits, self.config.command_period)
        if v is not None:
            return refuse(
                RefusalCode.LIMITS,
                v.message,
                kind=v.kind,
                joint=v.joint + 1,
                time=v.time,
                value=v.value,
                limit=v.limit,
                peak=v.peak,
            )
        if scene_fault is not None:
            return refuse(RefusalCode.SCENE, scene_fault.message, cause=scene_fault.code)
        rec.session, rec.client = session, client
        rec.confirmed_at, rec.lease_generation = now, lease_generation
        audit = self._apply(
            rec, Event.CONFIRM, now, "ok", f"under lease generation {lease_generation}"
        )
        self._active = plan_id
        return Confirmed(plan_id, ex, audit)

    def start(self, plan_id: str, now: float) -> AuditRecord:
        """The trajectory was handed to the robot."""
        rec = self._get(plan_id)
        audit = self._apply(rec, Event.START, now, "ok", "")
        rec.started_at = now
        return audit

    def finish(self, plan_id: str, now: float, reason: Reason | None = None) -> AuditRecord:
        """The robot reached the end of the trajectory (or its correction ended: ``reason``
        says how, e.g. ``on_target`` with the residual the tracker measures)."""
        return self._end(plan_id, Event.FINISH, now, reason or Reason("ok", "reached the goal"))

    def settle(self, plan_id: str, now: float, message: str = "") -> AuditRecord:
        """The trajectory ended; the plan stays active while its correction runs."""
        return self._apply(self._get(plan_id), Event.SETTLE, now, "ok", message)

    def correct(
        self,
        plan_id: str,
        trajectory: JointTrajectory,
        *,
        step: int,
        max_steps: int,
        inputs: SupervisorInputs,
        now: float,
        message: str = "",
    ) -> AuditRecord | Refusal:
        """Accept or refuse correction move ``step`` of ``max_steps`` of a plan in correction.

        The plan's confirm covers it when: the plan is the active one and ``correcting``; the
        step is within ``max_steps``; every input is healthy for the plan's execution (its lease
        holder and generation included: :func:`assess` with the plan's execution snapshot); the
        move starts within ``start_tolerance`` of the measured joints and stays within the
        margined limits. A refusal leaves the plan ``correcting`` (the caller ends it)."""
        rec = self._plans.get(plan_id)

        def refuse(code: RefusalCode, text: str) -> Refusal:
            audit = AuditRecord(
                Event.REFUSE,
                plan_id,
                0 if rec is None else rec.revision,
                "" if rec is None else rec.session,
                "" if rec is None else rec.client,
                PlanState.REFUSED if rec is None else rec.state,
                code.value,
                text,
                now,
            )
            self._audit.append(audit)
            return Refusal(code, text, MappingProxyType({"step": step}), audit)

        if rec is None:
            return refuse(RefusalCode.UNKNOWN_PLAN, f"no plan {plan_id} was previewed")
        if rec.state is not PlanState.CORRECTING or self._active != plan_id:
            return refuse(RefusalCode.WRONG_STATE, f"plan {plan_id} is {rec.state.value}")
        if not 1 <= step <= max_steps:
            return refuse(
                RefusalCode.CORRECTION_STEPS,
                f"correction step {step} is beyond the {max_steps} the confirm covers",
            )
        ex = self.execution()
        faults = assess(replace(inputs, execution=ex), self.config, now)
        if faults:
            return refuse(RefusalCode.INPUTS_UNHEALTHY, "; ".join(f.reason.message for f in faults))
        mq = inputs.fri.measured_q
        measured = None if mq is None else np.asarray(mq, dtype=np.float64).reshape(-1)
        if measured is None or measured.shape != (N_JOINTS,) or not np.all(np.isfinite(measured)):
            return refuse(RefusalCode.INPUTS_UNHEALTHY, "no measured joint position")
        gap = float(np.max(np.abs(trajectory.positions[0] - measured)))
        if gap > self.config.start_tolerance:
            return refuse(
                RefusalCode.START_MISMATCH,
                f"the correction starts {gap:.4f} rad from the robot "
                f"(tolerance {self.config.start_tolerance:.4f} rad)",
            )
        v = check_trajectory(trajectory, self.limits, self.config.command_period)
        if v is not None:
            return refuse(RefusalCode.LIMITS, v.message)
        return self._apply(rec, Event.CORRECT, now, "ok", message)

    def stop(self, plan_id: str, now: float, reason: Reason) -> AuditRecord:
        """Motion was stopped (supervisor stop, operator stop, shutdown) before the end."""
        return self._end(plan_id, Event.STOP, now, reason)

    def fault(self, plan_id: str, now: float, reason: Reason) -> AuditRecord:
        """The robot side failed (follower fault, FRI process error)."""
        return self._end(plan_id, Event.FAULT, now, reason)

    # -- internals ---------------------------------------------------------------------------
    def _get(self, plan_id: str) -> _Record:
        try:
            return self._plans[plan_id]
        except KeyError:
            raise UnknownPlan(plan_id) from None

    def _prune(self) -> None:
        excess = len(self._plans) - self.max_records
        if excess <= 0:
            return
        old = [
            pid
            for pid, r in self._plans.items()
            if r.state in TERMINAL and pid != self._latest and pid != self._active
        ]
        for pid in old[:excess]:
            del self._plans[pid]

    def _end(self, plan_id: str, event: Event, now: float, reason: Reason) -> AuditRecord:
        rec = self._get(plan_id)
        audit = self._apply(rec, event, now, reason.code, reason.message)
        rec.ended_at = now
        return audit

    def _apply(self, rec: _Record, event: Event, now: float, code: str, reason: str) -> AuditRecord:
        if not math.isfinite(now):
            raise ValueError(f"now must be finite, got {now}")
        nxt = TRANSITIONS.get((rec.state, event))
        if nxt is None:
            raise ForbiddenTransition(rec.plan.plan_id, rec.state, event)
        rec.state = nxt
        if nxt in TERMINAL and self._active == rec.plan.plan_id:
            self._active = None
        return self._record(rec, event, now, code, reason)

    def _record(
        self, rec: _Record, event: Event, now: float, code: str, reason: str
    ) -> AuditRecord:
        rec.code, rec.reason = code, reason
        audit = AuditRecord(
            event,
            rec.plan.plan_id,
            rec.revision,
            rec.session,
            rec.client,
            rec.state,
            code,
            reason,
            now,
        )
        self._audit.append(audit)
        return audit
