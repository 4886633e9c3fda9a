"""The procedure workflow's service: the pure :class:`~server.workflow.Workflow` over the protocol.

Requests (protocol 1.11), from the lease holder: ``workflow_start`` {procedure},
``workflow_advance`` {step?}, ``workflow_back`` {step?}, ``workflow_abort`` {reason?}; from
anyone: ``get_workflow``. Each is answered with a ``workflow_state``; every change is published
on the reliable ``workflow`` topic.

The service advances the workflow by itself from the typed events the other services emit once,
when their result exists: ``CalibrationStored`` (calibration), ``TargetSet`` (navigation),
``PreviewReady``, ``ExecutionConfirmed``, ``ExecutionEnded`` (execution). It moves nothing
itself: the robot moves only through the execution service's confirm. An abort stops a motion
in progress through the execution service.

Every transition is written to the store's audit log with the session and client that caused it
(the operator's request, or the confirm, stop or result observed), and the workflow's state
(procedure, step, the completed steps with their results' store ids) to ``workflow_states``;
at the next start the last stored workflow, if it was not done or aborted, resumes at the first
step after its last completed calibration (what lived only in memory, the target and the plan,
is done again).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from pydantic import Field

from protocol.errors import ErrorCode, ProtocolError
from protocol.topics import Actor as WireActor
from protocol.topics import StepResult as WireStepResult
from protocol.topics import WorkflowMessage, WorkflowStatus
from protocol.workflow import (
    GetWorkflow,
    WorkflowAbort,
    WorkflowAdvance,
    WorkflowBack,
    WorkflowStart,
    WorkflowState,
)
from server.events import (
    CalibrationStored,
    ExecutionConfirmed,
    ExecutionEnded,
    PreviewReady,
    TargetSet,
)
from server.routing import Request, Rule
from server.services.base import Service, ServiceConfig, ServiceContext, ServiceStatus
from server.workflow import (
    CALIBRATION_OF,
    DAEMON,
    DURABLE,
    ORDER,
    Actor,
    InvalidSnapshot,
    InvalidTransition,
    Procedure,
    Step,
    StepResult,
    Stored,
    Transition,
    Workflow,
    WorkflowConfig,
)

if TYPE_CHECKING:
    from server.services.execution import ExecutionService

WORKFLOW_MINOR = 11  # the protocol family of these requests

#: where each calibration step's result is stored: (table, kind)
STORED_AS: dict[Step, tuple[str, str]] = {
    Step.HMD_CALIBRATION: ("calibrations", "hmd:H<-O_holo"),
    Step.CLICKER_CALIBRATION: ("calibrations", "pivot:clicker"),
    Step.PATIENT_REGISTRATION: ("registrations", "O_head<-MRI"),
    Step.ROBOT_REGISTRATION: ("registrations", "N<-robot_base"),
}
PLACEMENT = "placement"  # the plan kind of the planning service's previews


class WorkflowServiceConfig(ServiceConfig):
    """``[services.workflow]``: how long a stored calibration may be accepted, seconds."""

    hmd_max_age_s: float = Field(default=7 * 86400.0, gt=0.0, description="HMD calibration")
    clicker_max_age_s: float = Field(default=30 * 86400.0, gt=0.0, description="clicker pivot")
    patient_max_age_s: float = Field(
        default=4 * 3600.0, gt=0.0, description="patient registration (one session)"
    )
    robot_max_age_s: float = Field(default=7 * 86400.0, gt=0.0, description="hand-eye")
    resume: bool = Field(default=True, description="resume the last unfinished workflow at start")

    def core(self) -> WorkflowConfig:
        return WorkflowConfig(
            max_age_s={
                Step.HMD_CALIBRATION: self.hmd_max_age_s,
                Step.CLICKER_CALIBRATION: self.clicker_max_age_s,
                Step.PATIENT_REGISTRATION: self.patient_max_age_s,
                Step.ROBOT_REGISTRATION: self.robot_max_age_s,
            }
        )


def _actor(r: Request[Any]) -> Actor:
    return Actor(r.session.session_id, r.session.client)


class WorkflowService(Service):
    name = "workflow"
    Config = WorkflowServiceConfig

    def __init__(self, config: WorkflowServiceConfig | None = None) -> None:
        self.config = config or WorkflowServiceConfig()
        self._ctx: ServiceContext | None = None
        self.workflow: Workflow | None = None
        self.number = 0  # the current (or last) workflow's number in the store
        self._stored: Stored | None = None  # the current calibration step's stored result
        self._unsubscribe: list[Callable[[], None]] = []
        self._writes: set[asyncio.Task[None]] = set()
        self._write_lock = asyncio.Lock()
        self._restore_note = ""
        self._last_often = -1e9  # when a frequent change (a nudge) was last stored
        self.write_errors = 0

    def __repr__(self) -> str:
        return f"<WorkflowService #{self.number} {self.workflow!r}>"

    # -- life cycle ----------------------------------------------------------------------------
    async def start(self, ctx: ServiceContext) -> None:
        self._ctx = ctx
        since = WORKFLOW_MINOR
        ctx.register(WorkflowStart, self._on_start, Rule.lease_holder, since_minor=since)
        ctx.register(WorkflowAdvance, self._on_advance, Rule.lease_holder, since_minor=since)
        ctx.register(WorkflowBack, self._on_back, Rule.lease_holder, since_minor=since)
        ctx.register(WorkflowAbort, self._on_abort, Rule.lease_holder, since_minor=since)
        ctx.register(GetWorkflow, self._on_get, Rule.any, since_minor=since)
        ev = ctx.events
        self._unsubscribe = [
            ev.subscribe(CalibrationStored, self._on_calibration),
            ev.subscribe(TargetSet, self._on_target),
            ev.subscribe(PreviewReady, self._on_preview),
            ev.subscribe(ExecutionConfirmed, self._on_confirmed),
            ev.subscribe(ExecutionEnded, self._on_ended),
        ]
        if self.config.resume:
            await self._resume()

    async def stop(self) -> None:
        for undo in self._unsubscribe:
            undo()
        self._unsubscribe = []
        if self._writes:
            await asyncio.wait(list(self._writes), timeout=2.0)

    def status(self) -> ServiceStatus:
        counters = {"workflow": self.number, "write_errors": self.write_errors}
        wf = self.workflow
        if wf is None:
            detail = self._restore_note or "no procedure started"
            return ServiceStatus("idle", True, detail=detail, counters=counters)
        detail = f"{wf.procedure.value} #{self.number} at {wf.step.value} ({wf.state})"
        if self._restore_note:
            detail += f"; {self._restore_note}"
        return ServiceStatus(wf.step.value, True, detail=detail, counters=counters)

    # -- resuming after a restart --------------------------------------------------------------
    async def _resume(self) -> None:
        ctx = self._ctx
        assert ctx is not None
        last = await ctx.store.latest_workflow_state()
        if last is None:
            return
        self.number = last.workflow
        try:
            probe = Workflow.restore(last.data, ctx.clock(), config=self.config.core())
        except InvalidSnapshot as e:
            self._restore_note = f"workflow #{last.workflow} not resumed: {e.message}"
            ctx.log.warning("workflow: %s", self._restore_note)
            return
        if not probe.active:
            return  # done or aborted: nothing to resume
        exists: dict[Step, bool] = {}
        for r in last.data.get("results", []):
            step = Step(r["step"])
            if step in DURABLE and r.get("record") is not None:
                exists[step] = await self._record_exists(step, int(r["record"]))
        wf = Workflow.restore(last.data, ctx.clock(), exists=exists, config=self.config.core())
        self.workflow = wf
        self._restore_note = f"resumed after a restart at {wf.step.value}"
        ctx.log.info("workflow #%d %s: %s", self.number, wf.procedure.value, self._restore_note)
        self._changed()

    async def _record_exists(self, step: Step, record: int) -> bool:
        ctx = self._ctx
        assert ctx is not None
        table, kind = STORED_AS[step]
        if table == "calibrations":
            rec = await ctx.store.get_calibration(record)
        else:
            rec = await ctx.store.get_registration(record)
        return rec is not None and rec.kind == kind

    async def _stored_of(self, step: Step) -> Stored | None:
        """The newest stored result of a calibration step, with its age."""
        ctx = self._ctx
        assert ctx is not None
        if step not in STORED_AS:
            return None
        table, kind = STORED_AS[step]
        if table == "calibrations":
            rec = await ctx.store.latest_calibration(kind)
        else:
            rec = await ctx.store.latest_registration(kind)
        if rec is None:
            return None
        if step is Step.PATIENT_REGISTRATION:
            # a registration of another anatomy (the head's, for a femur) is never offered
            mesh = getattr(ctx.service("navigation"), "anatomy", None)
            if mesh is None or rec.meta.get("anatomy") != mesh.name:
                return None
        unix_now = getattr(ctx.clock, "unix_now", time.time)
        figures = {
            k: float(v)
            for k, v in rec.meta.items()
            if isinstance(v, int | float) and not isinstance(v, bool)
        }
        return Stored(rec.id, max(0.0, float(unix_now()) - rec.created), figures)

    # -- requests ------------------------------------------------------------------------------
    def _require(self) -> Workflow:
        if self.workflow is None:
            raise ProtocolError(
                ErrorCode.wrong_step, "no procedure is running: start one (workflow_start)"
            )
        return self.workflow

    def _services(self, procedure: Procedure) -> None:
        """The services a procedure needs, set up for it; else refused before anything changes."""
        ctx = self._ctx
        assert ctx is not None
        missing = [
            n for n in ("calibration", "navigation", "planning", "execution") if not ctx.service(n)
        ]
        if missing:
            raise ProtocolError(
                ErrorCode.unavailable,
                f"a procedure needs the {', '.join(missing)} service(s), which are off",
            )
        nav = ctx.service("navigation")
        have = getattr(nav, "procedure", None)
        if have != procedure.value:
            raise ProtocolError(
                ErrorCode.refused,
                f"navigation is set up for {have} (services.navigation.procedure): a "
                f"{procedure.value} procedure needs {procedure.value}",
            )

    async def _on_start(self, req: Request[WorkflowStart]) -> WorkflowState:
        ctx = self._ctx
        assert ctx is not None
        procedure = Procedure(req.msg.procedure)
        wf = self.workflow
        if wf is not None and wf.active:
            raise ProtocolError(
                ErrorCode.wrong_step,
                f"a {wf.procedure.value} procedure (workflow {self.number}) is at "
                f"{wf.step.value}: abort it first (workflow_abort)",
            )
        self._services(procedure)
        last = await ctx.store.latest_workflow_state()
        if self.workflow is not wf:  # another start won the race while we read the store
            raise ProtocolError(ErrorCode.busy, "another workflow_start is being served")
        self.number = max(self.number, last.workflow if last is not None else 0) + 1
        self.workflow = Workflow(procedure, _actor(req), ctx.clock(), self.config.core())
        self._restore_note = ""
        self._changed()
        await self._refresh_stored()
        return self._reply(req)

    async def _on_advance(self, req: Request[WorkflowAdvance]) -> WorkflowState:
        wf = self._require()
        step = None if req.msg.step is None else Step(req.msg.step)
        stored = await self._stored_of(wf.step) if wf.step in CALIBRATION_OF else None
        assert self._ctx is not None
        try:
            wf.advance(self._ctx.clock(), _actor(req), step=step, stored=stored)
        except InvalidTransition as e:
            raise ProtocolError(ErrorCode.wrong_step, e.message) from None
        self._changed()
        await self._refresh_stored()
        return self._reply(req)

    async def _on_back(self, req: Request[WorkflowBack]) -> WorkflowState:
        wf = self._require()
        step = None if req.msg.step is None else Step(req.msg.step)
        assert self._ctx is not None
        try:
            wf.back(self._ctx.clock(), _actor(req), step=step)
        except InvalidTransition as e:
            raise ProtocolError(ErrorCode.wrong_step, e.message) from None
        self._changed()
        await self._refresh_stored()
        return self._reply(req)

    def _on_abort(self, req: Request[WorkflowAbort]) -> WorkflowState:
        wf = self._require()
        ctx = self._ctx
        assert ctx is not None
        try:
            wf.abort(ctx.clock(), _actor(req), req.msg.reason)
        except InvalidTransition as e:
            raise ProtocolError(ErrorCode.wrong_step, e.message) from None
        execution = self._execution()
        if execution is not None and execution.lifecycle.active is not None:
            why = f"workflow {self.number} aborted" + (
                f": {req.msg.reason}" if req.msg.reason else ""
            )
            execution.stop_motion(why, req.session.client, req.session.session_id)
        self._changed()
        return self._reply(req)

    def _on_get(self, req: Request[GetWorkflow]) -> WorkflowState:
        return self._reply(req)

    def _execution(self) -> ExecutionService | None:
        from server.services.execution import ExecutionService

        assert self._ctx is not None
        svc = self._ctx.service("execution")
        return svc if isinstance(svc, ExecutionService) else None

    # -- what the other services did -----------------------------------------------------------
    def _observe(self, fn: Callable[[Workflow], Transition | None], often: bool = False) -> None:
        wf = self.workflow
        if wf is None or not wf.active:
            return
        if fn(wf) is not None:
            self._changed(often)
            if wf.step in CALIBRATION_OF or wf.step is Step.TARGET:
                self._spawn(self._refresh_stored())

    def _on_calibration(self, ev: CalibrationStored) -> None:
        by = Actor(ev.session, ev.client)
        figures = {"translation_mm": ev.translation_mm, "rotation_deg": ev.rotation_deg}
        figures.update(dict(ev.figures))
        self._observe(lambda wf: wf.calibrated(ev.procedure, ev.record, figures, ev.stamp, by))

    def _on_target(self, ev: TargetSet) -> None:
        what = ev.name or ev.how
        if ev.available and ev.point is not None:
            p = ev.point
            detail = f"target {what} at MRI ({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}) m"
            figures = {"x_m": p[0], "y_m": p[1], "z_m": p[2]}
        else:
            detail, figures = ev.reason or "the target was cleared", {}
        wf = self.workflow
        nudge = (
            ev.how == "nudge" and wf is not None and wf.step is Step.INSTRUMENT_PREVIEW
        )  # the joystick moves the target every 50 ms: stored and audited once a second
        self._observe(lambda wf: wf.target(ev.available, detail, figures, ev.stamp), nudge)

    def _on_preview(self, ev: PreviewReady) -> None:
        by = Actor(ev.session, ev.client)
        if ev.kind == PLACEMENT:
            figures = {"duration_s": ev.duration_s}
            self._observe(lambda wf: wf.previewed(ev.plan_id, ev.stamp, by, figures))
            return

        # another motion's preview supersedes the workflow's placement preview
        def superseded(wf: Workflow) -> Transition | None:
            if wf.plan_id is None or wf.step is Step.EXECUTE:
                return None
            why = f"by a {ev.kind} preview from {ev.client}"
            return wf.motion_ended(wf.plan_id, "superseded", "superseded", why, ev.stamp, by)

        self._observe(superseded)

    def _on_confirmed(self, ev: ExecutionConfirmed) -> None:
        by = Actor(ev.session, ev.client)
        self._observe(lambda wf: wf.confirmed(ev.plan_id, ev.stamp, by))

    def _on_ended(self, ev: ExecutionEnded) -> None:
        by = Actor(ev.session, ev.client) if ev.client else DAEMON
        self._observe(
            lambda wf: wf.motion_ended(ev.plan_id, ev.state, ev.code, ev.message, ev.stamp, by)
        )

    # -- after each change: the target already set, publish, persist, audit --------------------
    def _changed(self, often: bool = False) -> None:
        """Publish the change; store it and its audit records (``often``: a change that repeats
        many times a second, such as a nudged target, is stored at most once a second)."""
        wf = self.workflow
        assert wf is not None and self._ctx is not None
        if wf.step is Step.TARGET:
            self._adopt_target(wf)
        records = wf.take_audit()
        self._publish()
        now = self._ctx.clock()
        if often and now - self._last_often < 1.0:
            return
        self._last_often = now if often else -1e9
        snapshot = wf.snapshot()
        self._spawn(self._write(self.number, wf.procedure.value, wf.step.value, snapshot, records))

    def _adopt_target(self, wf: Workflow) -> None:
        """Entering the target step with a target already set (with its pose): that is the
        step's result, shown for acceptance at once."""
        assert self._ctx is not None
        nav = self._ctx.service("navigation")
        tg = getattr(nav, "targeting", None)
        t = getattr(tg, "target", None)
        if t is None or getattr(nav, "pose", None) is None:
            return
        p = [float(v) for v in t.point]
        detail = f"target {t.name or t.source} at MRI ({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}) m"
        figures = {"x_m": p[0], "y_m": p[1], "z_m": p[2]}
        wf.target(True, detail, figures, self._ctx.clock())

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._writes.add(task)
        task.add_done_callback(self._writes.discard)

    async def _refresh_stored(self) -> None:
        wf = self.workflow
        if wf is None or wf.step not in CALIBRATION_OF:
            self._stored = None
            return
        step = wf.step
        stored = await self._stored_of(step)
        if self.workflow is wf and wf.step is step:
            self._stored = stored
            self._publish()

    async def _write(
        self,
        number: int,
        procedure: str,
        step: str,
        snapshot: dict[str, Any],
        records: list[Transition],
    ) -> None:
        ctx = self._ctx
        assert ctx is not None
        async with self._write_lock:  # in the order of the changes
            try:
                for t in records:
                    await ctx.store.append_audit(
                        who=t.by.client or "ramsd",
                        session=t.by.session,
                        client=t.by.client,
                        what=f"workflow {number} {procedure} {t.event.value}",
                        result=t.after.value,
                        detail={
                            "before": t.before.value,
                            "after": t.after.value,
                            "detail": t.detail,
                            "result": None if t.result is None else _result_detail(t.result),
                        },
                    )
                await ctx.store.put_workflow_state(number, procedure, step, snapshot)
            except Exception:
                self.write_errors += 1
                ctx.log.exception("workflow: could not write its state or audit records")

    # -- output --------------------------------------------------------------------------------
    def _status(self) -> dict[str, Any]:
        wf = self.workflow
        if wf is None:
            return {"workflow": self.number, "steps": [s.value for s in ORDER]}
        stored = self._stored if wf.step in CALIBRATION_OF else None
        last = wf.last
        return {
            "workflow": self.number,
            "procedure": wf.procedure.value,
            "step": wf.step.value,
            "state": wf.state,
            "next": wf.next_hint(stored),
            "allowed": [e.value for e in wf.allowed()],
            "steps": [s.value for s in ORDER],
            "completed": [_wire_result(wf.results[s]) for s in ORDER if s in wf.results],
            "current": None if wf.current is None else _wire_result(wf.current),
            "plan_id": wf.plan_id,
            "started_by": _wire_actor(wf.started_by),
            "last_by": _wire_actor(wf.last_by),
            "event": "" if last is None else last.event.value,
            "detail": "" if last is None else last.detail,
        }

    def _publish(self) -> None:
        ctx = self._ctx
        assert ctx is not None
        ctx.publish(
            "workflow",
            WorkflowMessage(stamp=ctx.clock(), status=WorkflowStatus(**self._status())),
        )

    def _reply(self, req: Request[Any]) -> WorkflowState:
        return WorkflowState(reply_to=req.id, **self._status())


def _wire_actor(a: Actor) -> WireActor:
    return WireActor(session_id=a.session, client=a.client)


def _wire_result(r: StepResult) -> WireStepResult:
    return WireStepResult(
        step=r.step.value,
        how=r.how,
        record=r.record,
        plan_id=r.plan_id,
        detail=r.detail,
        figures={k: float(v) for k, v in r.figures.items()},
        by=_wire_actor(r.by),
    )


def _result_detail(r: StepResult) -> dict[str, Any]:
    return {
        "step": r.step.value,
        "how": r.how,
        "record": r.record,
        "plan_id": r.plan_id,
        "detail": r.detail,
        "figures": {k: float(v) for k, v in r.figures.items()},
    }
