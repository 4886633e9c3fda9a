"""One procedure's workflow as a state machine. One table, :data:`TRANSITIONS`, decides every step.

    wf = Workflow(Procedure.TMS, Actor("s1", "hl2"), now)
    wf.calibrated("hmd", record=3, figures={...}, now=now)    # observed: the step's result
    wf.advance(now, who, stored=Stored(record=2, age_s=600.0))  # the operator: accept / skip
    wf.target(True, "M1_hand_left", {...}, now)                # observed: a target with a pose
    wf.previewed("a1b2...", now, who)                          # observed: a placement preview
    wf.confirmed("a1b2...", now, who)                          # observed: its confirm
    wf.motion_ended("a1b2...", "done", "", "", now)            # observed: the motion ended
    for record in wf.take_audit():
        store.audit(record)

Pure and synchronous; ``now`` is an argument. Two kinds of input:

- **observations** (what the other pipelines did: a calibration stored, a target set, a preview
  produced, a confirm, a motion ended). One that does not apply to the current step is ignored
  (``None``): the operator may calibrate or plan outside a workflow too.
- **operator actions** (:meth:`Workflow.advance`, :meth:`Workflow.back`, :meth:`Workflow.abort`).
  One that does not apply raises :class:`InvalidTransition` with a sentence that says why and
  what to do instead; nothing changes.

Skip rule: a calibration step may be completed by accepting the result already stored
(``advance`` with ``stored``), if it is younger than that step's ``max_age_s``; otherwise the
operator runs the calibration and the stored result completes the step when it arrives.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum
from types import MappingProxyType
from typing import Any

from server.workflow.steps import (
    CALIBRATION_OF,
    DURABLE,
    FIRST,
    ORDER,
    STEP_OF_CALIBRATION,
    TERMINAL,
    Procedure,
    Step,
    hint,
    index,
)

SNAPSHOT_VERSION = 1


class Event(StrEnum):
    # observed
    CALIBRATED = "calibrated"  # the step's calibration was stored
    TARGET_SET = "target_set"  # a target with an instrument pose
    TARGET_LOST = "target_lost"  # the target was cleared, or it has no instrument pose
    PREVIEWED = "previewed"  # a placement preview (a new plan or an edit)
    CONFIRMED = "confirmed"  # the lease holder confirmed the current preview
    FINISHED = "finished"  # the confirmed motion reached its end
    PLAN_ENDED = "plan_ended"  # the plan was refused, stopped, faulted or superseded
    # the operator's
    START = "start"  # workflow_start (not in the table: it makes the workflow)
    ADVANCE = "advance"  # accept the current step's result, or the stored one (calibrations)
    BACK = "back"
    ABORT = "abort"
    RESTORE = "restore"  # resumed after a restart (not in the table)


OPERATOR: frozenset[Event] = frozenset({Event.ADVANCE, Event.BACK, Event.ABORT})

_CAL = tuple(CALIBRATION_OF)
_AFTER_TARGET = (Step.INSTRUMENT_PREVIEW, Step.PLAN, Step.TRAJECTORY_PREVIEW, Step.CONFIRM)


def _table() -> dict[tuple[Step, Event], Step]:
    t: dict[tuple[Step, Event], Step] = {}
    for k, s in enumerate(_CAL):
        nxt = ORDER[index(s) + 1]
        t[(s, Event.CALIBRATED)] = nxt
        t[(s, Event.ADVANCE)] = nxt  # the stored result, if still valid
        if k > 0:
            t[(s, Event.BACK)] = ORDER[index(s) - 1]
    t[(Step.TARGET, Event.TARGET_SET)] = Step.INSTRUMENT_PREVIEW
    t[(Step.TARGET, Event.BACK)] = Step.ROBOT_REGISTRATION
    for s in _AFTER_TARGET:  # a new target, or none: look at the instrument again
        t[(s, Event.TARGET_SET)] = Step.INSTRUMENT_PREVIEW
        t[(s, Event.TARGET_LOST)] = Step.TARGET
        t[(s, Event.PREVIEWED)] = Step.TRAJECTORY_PREVIEW
    t[(Step.INSTRUMENT_PREVIEW, Event.ADVANCE)] = Step.PLAN
    t[(Step.INSTRUMENT_PREVIEW, Event.BACK)] = Step.TARGET
    t[(Step.PLAN, Event.BACK)] = Step.INSTRUMENT_PREVIEW
    t[(Step.TRAJECTORY_PREVIEW, Event.ADVANCE)] = Step.CONFIRM
    t[(Step.TRAJECTORY_PREVIEW, Event.BACK)] = Step.PLAN
    t[(Step.CONFIRM, Event.BACK)] = Step.TRAJECTORY_PREVIEW
    for s in (Step.TRAJECTORY_PREVIEW, Step.CONFIRM):
        t[(s, Event.CONFIRMED)] = Step.EXECUTE
        t[(s, Event.PLAN_ENDED)] = Step.PLAN
    t[(Step.EXECUTE, Event.FINISHED)] = Step.DONE
    t[(Step.EXECUTE, Event.PLAN_ENDED)] = Step.PLAN  # stopped or faulted: plan again from here
    for s in ORDER:
        if s not in TERMINAL:
            t[(s, Event.ABORT)] = Step.ABORTED
    return t


TRANSITIONS: MappingProxyType[tuple[Step, Event], Step] = MappingProxyType(_table())


def mermaid() -> str:
    """The state diagram of docs/workflow.md, generated from the table (a test keeps them equal)."""
    lines = ["stateDiagram-v2", f"    [*] --> {FIRST.value}: workflow_start"]
    edges: dict[tuple[Step, Step], list[str]] = {}
    for (a, e), b in TRANSITIONS.items():
        if b is Step.ABORTED:
            continue
        edges.setdefault((a, b), []).append(e.value)
    for (a, b), evs in edges.items():
        lines.append(f"    {a.value} --> {b.value}: {' / '.join(evs)}")
    lines.append("    note right of aborted: abort, from every step but done")
    for s in sorted(TERMINAL, key=lambda s: s.value):
        lines.append(f"    {s.value} --> [*]")
    return "\n".join(lines)


# -- errors ----------------------------------------------------------------------------------
class WorkflowError(Exception):
    """The base of this module's errors: each carries a sentence for the operator."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class InvalidTransition(WorkflowError):
    """An operator action the current step does not allow; nothing changed."""

    def __init__(self, step: Step, event: Event, message: str) -> None:
        super().__init__(message)
        self.step, self.event = step, event


class InvalidSnapshot(WorkflowError):
    """A persisted workflow that cannot be restored (another version, a damaged record)."""


# -- values ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Actor:
    """Who caused a change: the session and the client's name (empty: the daemon itself)."""

    session: str = ""
    client: str = ""


DAEMON = Actor("", "ramsd")


@dataclass(frozen=True)
class Stored:
    """A stored calibration the operator may accept instead of a new run."""

    record: int
    age_s: float  # how long ago it was stored
    figures: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class StepResult:
    """What completed a step (or, for the current step, what it has so far)."""

    step: Step
    how: str  # "run", "stored", "accepted", "observed", "restored"
    record: int | None = None  # the store's row of a calibration or registration
    plan_id: str | None = None
    detail: str = ""
    figures: Mapping[str, float] = field(default_factory=dict)
    at: float = 0.0
    by: Actor = DAEMON


@dataclass(frozen=True)
class Transition:
    """One change of step (or of the current step's result), for the topic and the audit log."""

    event: Event
    before: Step
    after: Step
    by: Actor
    detail: str
    at: float
    result: StepResult | None = None


@dataclass(frozen=True)
class WorkflowConfig:
    """How long a stored calibration may be accepted instead of a new run, per step, seconds."""

    max_age_s: Mapping[Step, float] = field(
        default_factory=lambda: {
            Step.HMD_CALIBRATION: 7 * 86400.0,  # the headset on the same marker mount
            Step.CLICKER_CALIBRATION: 30 * 86400.0,  # a rigid tool: valid until it is bent
            Step.PATIENT_REGISTRATION: 4 * 3600.0,  # one session: the marker stays on the patient
            Step.ROBOT_REGISTRATION: 7 * 86400.0,  # until the tool or the tracker is moved
        }
    )


# -- the machine -----------------------------------------------------------------------------
class Workflow:
    """The steps of one procedure, from ``hmd_calibration`` to ``done`` (or ``aborted``)."""

    def __init__(
        self,
        procedure: Procedure,
        by: Actor,
        now: float,
        config: WorkflowConfig | None = None,
    ) -> None:
        self.procedure = Procedure(procedure)
        self.config = config or WorkflowConfig()
        self.started_by = by
        self.started_at = now
        self.step: Step = FIRST
        self.results: dict[Step, StepResult] = {}  # completed steps
        self.current: StepResult | None = None  # the current step's result so far, if any
        self.plan_id: str | None = None  # the placement preview or motion the workflow follows
        self.last_by: Actor = by
        self.updated_at = now
        self._audit: list[Transition] = []
        self.last: Transition | None = None  # the latest change
        self._record(Transition(Event.START, FIRST, FIRST, by, "started", now))

    def __repr__(self) -> str:
        return f"<Workflow {self.procedure.value} {self.step.value} done={len(self.results)}>"

    # -- queries -----------------------------------------------------------------------------
    @property
    def active(self) -> bool:
        return self.step not in TERMINAL

    @property
    def state(self) -> str:
        """The current step's state: ``waiting`` (for the operator or a result), ``ready`` (a
        result waits for the operator's acceptance), ``running`` (the robot moves), ``done``,
        ``aborted``."""
        if self.step is Step.DONE:
            return "done"
        if self.step is Step.ABORTED:
            return "aborted"
        if self.step is Step.EXECUTE:
            return "running"
        return "ready" if self.current is not None else "waiting"

    def next_hint(self, stored: Stored | None = None) -> str:
        """What the operator should do next (``stored``: the current calibration step's stored
        result, if there is one)."""
        text = hint(self.procedure, self.step)
        if self.step in CALIBRATION_OF:
            if stored is None:
                return text.split("; or accept")[0] + " (nothing stored to accept)"
            why = self._stale(stored)
            if why:
                return text.split("; or accept")[0] + f" ({why})"
            return f"{text}: record {stored.record}, {_age(stored.age_s)} old"
        return text

    def allowed(self) -> list[Event]:
        """The operator actions the current step allows (the stored result decides
        ``advance`` in a calibration step; this lists it when the table has it)."""
        return [
            e for e in (Event.ADVANCE, Event.BACK, Event.ABORT) if (self.step, e) in TRANSITIONS
        ]

    def take_audit(self) -> list[Transition]:
        """The transitions since the last call, oldest first (the service stores them)."""
        out, self._audit = self._audit, []
        return out

    # -- observations ------------------------------------------------------------------------
    def calibrated(
        self,
        procedure: str,
        record: int,
        figures: Mapping[str, float],
        now: float,
        by: Actor = DAEMON,
    ) -> Transition | None:
        """A calibration run of ``procedure`` (hmd, pivot, patient, robot) was stored."""
        step = STEP_OF_CALIBRATION.get(procedure)
        if step is not self.step:
            return None
        res = StepResult(step, "run", record=record, figures=dict(figures), at=now, by=by)
        return self._go(Event.CALIBRATED, by, now, f"{procedure} stored as record {record}", res)

    def target(
        self,
        available: bool,
        detail: str,
        figures: Mapping[str, float],
        now: float,
        by: Actor = DAEMON,
    ) -> Transition | None:
        """The navigation target changed: ``available`` if it has an instrument pose."""
        event = Event.TARGET_SET if available else Event.TARGET_LOST
        if (self.step, event) not in TRANSITIONS:
            return None
        if self.step is Step.TARGET and not available:
            return None
        res = StepResult(Step.TARGET, "observed", detail=detail, figures=dict(figures), at=now)
        for s in ORDER[index(Step.TARGET) :]:
            self.results.pop(s, None)
        self.plan_id = None
        if not available:
            return self._go(event, by, now, detail or "the target is gone", None)
        # the target step's result (again, after a new target), shown for acceptance
        self.results[Step.TARGET] = res
        shown = replace(res, step=Step.INSTRUMENT_PREVIEW)
        return self._go(event, by, now, detail, None, current=shown)

    def previewed(
        self,
        plan_id: str,
        now: float,
        by: Actor = DAEMON,
        figures: Mapping[str, float] | None = None,
    ) -> Transition | None:
        """A placement preview was produced (a ``plan_request`` or an ``edit_waypoint``)."""
        if (self.step, Event.PREVIEWED) not in TRANSITIONS:
            return None
        figs = dict(figures or {})
        if self.step is Step.INSTRUMENT_PREVIEW and self.current is not None:
            self.results[Step.INSTRUMENT_PREVIEW] = replace(self.current, how="accepted", by=by)
        self.results[Step.PLAN] = StepResult(
            Step.PLAN, "observed", plan_id=plan_id, figures=figs, at=now, by=by
        )
        self.results.pop(Step.TRAJECTORY_PREVIEW, None)
        self.plan_id = plan_id
        cur = StepResult(
            Step.TRAJECTORY_PREVIEW, "observed", plan_id=plan_id, figures=figs, at=now, by=by
        )
        return self._go(Event.PREVIEWED, by, now, f"plan {plan_id} previewed", None, current=cur)

    def confirmed(self, plan_id: str, now: float, by: Actor) -> Transition | None:
        """The lease holder confirmed ``plan_id``; the robot starts."""
        if (self.step, Event.CONFIRMED) not in TRANSITIONS or plan_id != self.plan_id:
            return None
        if self.step is Step.TRAJECTORY_PREVIEW and self.current is not None:
            self.results[Step.TRAJECTORY_PREVIEW] = replace(self.current, how="accepted", by=by)
        self.results[Step.CONFIRM] = StepResult(
            Step.CONFIRM, "observed", plan_id=plan_id, at=now, by=by
        )
        return self._go(Event.CONFIRMED, by, now, f"plan {plan_id} confirmed by {by.client}", None)

    def motion_ended(
        self, plan_id: str, state: str, code: str, message: str, now: float, by: Actor = DAEMON
    ) -> Transition | None:
        """The workflow's plan ended: ``done``, or ``stopped`` / ``faulted`` / ``refused`` /
        ``superseded`` (then it must be planned again)."""
        if plan_id != self.plan_id:
            return None
        event = Event.FINISHED if state == "done" else Event.PLAN_ENDED
        if (self.step, event) not in TRANSITIONS:
            return None
        why = f"plan {plan_id} {state}" + (f" ({code}: {message})" if code or message else "")
        if event is Event.FINISHED:
            res = StepResult(Step.EXECUTE, "observed", plan_id=plan_id, detail=why, at=now, by=by)
            self.results[Step.EXECUTE] = res
            return self._go(event, by, now, why, None)
        for s in (Step.PLAN, Step.TRAJECTORY_PREVIEW, Step.CONFIRM, Step.EXECUTE):
            self.results.pop(s, None)
        self.plan_id = None
        return self._go(event, by, now, why, None)

    # -- the operator's actions ----------------------------------------------------------------
    def advance(
        self, now: float, by: Actor, *, step: Step | None = None, stored: Stored | None = None
    ) -> Transition:
        """Accept the current step's result; in a calibration step, the ``stored`` one."""
        self._check(Event.ADVANCE, step)
        s = self.step
        if s in CALIBRATION_OF:
            name = CALIBRATION_OF[s]
            if stored is None:
                raise InvalidTransition(
                    s,
                    Event.ADVANCE,
                    f"{s.value}: there is no stored {name} result to accept; run it "
                    f"(calibration_start {name})",
                )
            why = self._stale(stored)
            if why:
                raise InvalidTransition(
                    s, Event.ADVANCE, f"{s.value}: {why}; run it again (calibration_start {name})"
                )
            res = StepResult(
                s, "stored", record=stored.record, figures=dict(stored.figures), at=now, by=by
            )
            detail = f"stored {name} record {stored.record} accepted ({_age(stored.age_s)} old)"
            return self._go(Event.ADVANCE, by, now, detail, res)
        if self.current is None:  # the table has ADVANCE only where a result is shown first
            raise InvalidTransition(
                s, Event.ADVANCE, f"{s.value}: nothing to accept yet: {self.next_hint()}"
            )
        res = replace(self.current, how="accepted", at=now, by=by)
        return self._go(Event.ADVANCE, by, now, f"{s.value} accepted", res)

    def back(self, now: float, by: Actor, *, step: Step | None = None) -> Transition:
        """Go back one step: it is open again (its earlier result is kept only in the audit log)."""
        self._check(Event.BACK, step)
        after = TRANSITIONS[(self.step, Event.BACK)]
        for s in ORDER[index(after) :]:
            self.results.pop(s, None)
        if index(after) <= index(Step.PLAN):
            self.plan_id = None
        keep = None
        if after is Step.INSTRUMENT_PREVIEW:
            tgt = self.results.get(Step.TARGET)
            keep = None if tgt is None else replace(tgt, step=Step.INSTRUMENT_PREVIEW)
        if after is Step.TRAJECTORY_PREVIEW and self.plan_id is not None:
            keep = StepResult(Step.TRAJECTORY_PREVIEW, "observed", plan_id=self.plan_id, at=now)
        return self._go(
            Event.BACK, by, now, f"back to {after.value}", None, after=after, current=keep
        )

    def abort(self, now: float, by: Actor, reason: str = "") -> Transition:
        self._check(Event.ABORT, None)
        detail = f"aborted by {by.client or 'the daemon'}" + (f": {reason}" if reason else "")
        return self._go(Event.ABORT, by, now, detail, None)

    # -- persistence -------------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        """The workflow as JSON types: procedure, step, and the completed steps' results."""
        return {
            "version": SNAPSHOT_VERSION,
            "procedure": self.procedure.value,
            "step": self.step.value,
            "started_by": {"session": self.started_by.session, "client": self.started_by.client},
            "results": [
                {
                    "step": r.step.value,
                    "how": r.how,
                    "record": r.record,
                    "plan_id": r.plan_id,
                    "detail": r.detail,
                    "figures": dict(r.figures),
                    "by": {"session": r.by.session, "client": r.by.client},
                }
                for r in (self.results[s] for s in ORDER if s in self.results)
            ],
        }

    @classmethod
    def restore(
        cls,
        snap: Mapping[str, Any],
        now: float,
        *,
        exists: Mapping[Step, bool] | None = None,
        config: WorkflowConfig | None = None,
    ) -> Workflow:
        """The workflow of ``snap`` resumed after a restart: the completed steps whose results
        live in the store (the calibrations, while ``exists[step]`` says their record is still
        there) are kept, in order, up to the first one missing; the workflow resumes at the
        next step. What lived only in the daemon's memory (the target, the plan, the motion)
        is gone, so those steps are done again."""
        try:
            if snap.get("version") != SNAPSHOT_VERSION:
                raise InvalidSnapshot(
                    f"workflow snapshot version {snap.get('version')!r}, this daemon reads "
                    f"{SNAPSHOT_VERSION}"
                )
            proc = Procedure(snap["procedure"])
            step = Step(snap["step"])
            sb = snap["started_by"]
            by = Actor(str(sb["session"]), str(sb["client"]))
            results: dict[Step, StepResult] = {}
            for r in snap["results"]:
                s = Step(r["step"])
                rb = r["by"]
                rec = r["record"]
                results[s] = StepResult(
                    s,
                    str(r["how"]),
                    record=None if rec is None else int(rec),
                    plan_id=r["plan_id"],
                    detail=str(r["detail"]),
                    figures={str(k): float(v) for k, v in r["figures"].items()},
                    at=now,
                    by=Actor(str(rb["session"]), str(rb["client"])),
                )
        except InvalidSnapshot:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise InvalidSnapshot(
                f"the stored workflow cannot be read: {type(e).__name__}: {e}"
            ) from None
        wf = cls(proc, by, now, config)
        wf._audit.clear()
        if step in TERMINAL:
            wf.step = step
            wf.results = results
            return wf
        kept: dict[Step, StepResult] = {}
        for s in ORDER:
            if s not in DURABLE or s not in results:
                break
            if exists is not None and not exists.get(s, False):
                break
            kept[s] = replace(results[s], how="restored")
        wf.results = kept
        wf.step = ORDER[len(kept)]
        dropped = [s.value for s in ORDER if s in results and s not in kept]
        detail = f"restored after a restart at {wf.step.value}" + (
            f" (done again: {', '.join(dropped)})" if dropped else ""
        )
        wf._record(Transition(Event.RESTORE, step, wf.step, DAEMON, detail, now))
        return wf

    # -- internals ---------------------------------------------------------------------------
    def _check(self, event: Event, step: Step | None) -> None:
        s = self.step
        if s in TERMINAL:
            raise InvalidTransition(
                s, event, f"the {self.procedure.value} procedure is {s.value}: start a new one"
            )
        if step is not None and step is not s:
            raise InvalidTransition(
                s,
                event,
                f"the workflow is at {s.value}, not {step.value}: nothing changed",
            )
        if (s, event) in TRANSITIONS:
            return
        if event is Event.BACK and s is FIRST:
            msg = f"{s.value} is the first step: there is nothing to go back to"
        elif event is Event.BACK and s is Step.EXECUTE:
            msg = "the robot is executing the plan: stop it first (stop_motion) or abort"
        elif event is Event.ADVANCE:
            msg = f"{s.value} completes by itself when its result arrives: {self.next_hint()}"
        else:
            msg = f"{event.value} is not allowed at {s.value}"
        raise InvalidTransition(s, event, msg)

    def _stale(self, stored: Stored) -> str:
        limit = self.config.max_age_s.get(self.step)
        name = CALIBRATION_OF.get(self.step, self.step.value)
        if limit is not None and stored.age_s > limit:
            return (
                f"the stored {name} result (record {stored.record}) is {_age(stored.age_s)} old, "
                f"over the {_age(limit)} it stays valid"
            )
        return ""

    def _go(
        self,
        event: Event,
        by: Actor,
        now: float,
        detail: str,
        result: StepResult | None,
        *,
        after: Step | None = None,
        current: StepResult | None = None,
    ) -> Transition:
        before = self.step
        to = after if after is not None else TRANSITIONS[(before, event)]
        if result is not None:
            self.results[result.step] = result
        self.step = to
        self.current = current
        self.last_by = by
        self.updated_at = now
        t = Transition(event, before, to, by, detail, now, result)
        self._record(t)
        return t

    def _record(self, t: Transition) -> None:
        self._audit.append(t)
        self.last = t


def _age(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    if seconds < 2 * 86400:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} days"
