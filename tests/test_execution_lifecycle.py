"""Plan lifecycle: the transition table walked, confirm rules, audit records, progress, ids.

Invariant of DESIGN's safety list checked here: the robot moves only along a plan that the
operator holding the control lease confirmed, and that was re-validated against the current
state at confirm time.
"""

from __future__ import annotations

import hashlib
import re
import struct
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from devices.iiwa.messages import Quality, SafetyState, SessionState
from devices.iiwa.trajectory import JointTrajectory
from server.execution import lifecycle as lc
from server.execution.config import ExecutionConfig
from server.execution.joint_move import plan_joint_move
from server.execution.lifecycle import (
    TRANSITIONS,
    Confirmed,
    Event,
    ForbiddenTransition,
    InvalidPlan,
    PlanLifecycle,
    PlanState,
    Refusal,
    RefusalCode,
    UnknownPlan,
    make_plan,
    plan_id,
)
from server.execution.supervisor import (
    Allow,
    AvatarSnapshot,
    Cause,
    DeviationSnapshot,
    FriSnapshot,
    LeaseSnapshot,
    Reason,
    SafetySupervisor,
    Stop,
    SupervisorInputs,
)

ROOT = Path(__file__).resolve().parent.parent
CFG = ExecutionConfig()
LIM = CFG.limits()
SESSION, CLIENT, GEN = "s-1", "hololens", 7
T0 = 500.0


def inputs(now: float, q: np.ndarray, **lease: object) -> SupervisorInputs:
    return SupervisorInputs(
        lease=replace(LeaseSnapshot(SESSION, True, GEN, now - 0.05), **lease),
        fri=FriSnapshot(
            now - 0.002,
            SessionState.COMMANDING_ACTIVE,
            Quality.EXCELLENT,
            SafetyState.NORMAL_OPERATION,
            q.copy(),
        ),
        patient_marker=now - 0.01,
        tool_marker=now - 0.01,
        deviation=DeviationSnapshot(now - 0.002, 0.0, None),
        avatar=AvatarSnapshot(now - 0.01),
    )


def move(goal: str = "park", start: np.ndarray | None = None) -> lc.Plan:
    q0 = CFG.pose("home") if start is None else start
    traj = plan_joint_move(q0, CFG.pose(goal), LIM, CFG.speed_factor)
    return make_plan("joint_move", traj, q0, label=goal)


def confirm(life: PlanLifecycle, pid: str, now: float, **kw: object) -> Confirmed | Refusal:
    args: dict = {
        "session": SESSION,
        "client": CLIENT,
        "lease_generation": GEN,
        "inputs": inputs(now, CFG.pose("home")),
        "now": now,
    } | kw
    return life.confirm(pid, **args)


# -- the table -------------------------------------------------------------------------------
def test_every_state_is_reachable_from_a_preview() -> None:
    seen, frontier = {lc.INITIAL}, [lc.INITIAL]
    while frontier:
        s = frontier.pop()
        for (a, _), b in TRANSITIONS.items():
            if a == s and b not in seen:
                seen.add(b)
                frontier.append(b)
    assert seen == set(PlanState)
    assert {
        PlanState.DONE,
        PlanState.STOPPED,
        PlanState.FAULTED,
        PlanState.SUPERSEDED,
        PlanState.REFUSED,
    } == lc.TERMINAL


def _drive(state: PlanState) -> tuple[PlanLifecycle, str, float]:
    """A lifecycle with one plan brought into ``state`` through the public API."""
    life = PlanLifecycle(CFG)
    plan = move()
    now = T0
    life.preview(plan, SESSION, CLIENT, now)
    pid = plan.plan_id
    if state is PlanState.SUPERSEDED:
        life.preview(move("home", CFG.pose("park")), SESSION, CLIENT, now)
    elif state is PlanState.REFUSED:
        r = confirm(life, pid, now, inputs=inputs(now, CFG.pose("home") + 0.1))
        assert isinstance(r, Refusal) and r.code is RefusalCode.START_MISMATCH
    elif state is not PlanState.PREVIEWED:
        assert isinstance(confirm(life, pid, now), Confirmed)
        if state is PlanState.FAULTED:
            life.fault(pid, now, Reason("follower_fault", "test"))
        elif state is not PlanState.CONFIRMED:
            life.start(pid, now)
            if state is PlanState.DONE:
                life.finish(pid, now + plan.trajectory.duration)
            elif state is PlanState.CORRECTING:
                life.settle(pid, now + plan.trajectory.duration)
            elif state is PlanState.STOPPED:
                life.stop(pid, now + 0.5, Reason("operator_stop", "test"))
    assert life.status(pid).state is state
    return life, pid, now


CALLS: dict[Event, Callable[[PlanLifecycle, str, float], object]] = {
    Event.START: lambda life, pid, now: life.start(pid, now),
    Event.SETTLE: lambda life, pid, now: life.settle(pid, now),
    Event.FINISH: lambda life, pid, now: life.finish(pid, now),
    Event.STOP: lambda life, pid, now: life.stop(pid, now, Reason("x", "x")),
    Event.FAULT: lambda life, pid, now: life.fault(pid, now, Reason("x", "x")),
}


@pytest.mark.parametrize("state", list(PlanState))
def test_every_forbidden_transition_is_refused_and_changes_nothing(state: PlanState) -> None:
    for event, call in CALLS.items():
        life, pid, now = _drive(state)
        before = life.status(pid)
        life.take_audit()
        if (state, event) in TRANSITIONS:
            call(life, pid, now + 1)
            assert life.status(pid).state is TRANSITIONS[(state, event)]
            assert [a.what for a in life.take_audit()] == [event]
        else:
            with pytest.raises(ForbiddenTransition, match=state.value):
                call(life, pid, now + 1)
            assert life.status(pid) == before and life.take_audit() == []
    # a newer preview supersedes only a previewed plan
    life, pid, now = _drive(state)
    life.preview(move("home", CFG.pose("park") + 0.001), SESSION, CLIENT, now + 1)
    assert life.status(pid).state is TRANSITIONS.get((state, Event.SUPERSEDE), state)
    # a confirm outside PREVIEWED is a refusal that leaves the plan as it is
    life, pid, now = _drive(state)
    if state is not PlanState.PREVIEWED:
        r = confirm(life, pid, now + 1)
        assert isinstance(r, Refusal) and life.status(pid).state is state
        assert r.code in (RefusalCode.WRONG_STATE, RefusalCode.NOT_LATEST)


def test_the_diagram_in_docs_is_generated_from_the_table() -> None:
    text = (ROOT / "docs" / "safety.md").read_text()
    block = re.search(r"```mermaid\n(.*?)```", text, re.S)
    assert block is not None and block.group(1).strip() == lc.mermaid()


# -- plan ids --------------------------------------------------------------------------------
def _independent_id(traj: JointTrajectory, q0: np.ndarray) -> str:
    """The documented canonical bytes, written out value by value with struct."""
    vel = traj.velocities
    data = b"ramsd-plan/1\0" + struct.pack("<II", len(traj.times), vel is not None)
    for arr in (traj.times, traj.positions, *(() if vel is None else (vel,)), q0):
        data += b"".join(struct.pack("<d", float(x) + 0.0) for x in np.ravel(arr))
    return hashlib.sha256(data).hexdigest()[:16]


def test_plan_ids_are_content_hashes_of_the_motion() -> None:
    rng = np.random.default_rng(30)
    q0 = rng.uniform(-1, 1, 7)
    traj = plan_joint_move(q0, rng.uniform(-1, 1, 7), LIM)
    pid = plan_id(traj, q0)
    assert re.fullmatch(r"[0-9a-f]{16}", pid)
    assert pid == _independent_id(traj, q0) == plan_id(traj, q0.copy())
    lin = JointTrajectory(traj.times, traj.positions)
    assert plan_id(lin, q0) == _independent_id(lin, q0) != pid  # velocities are content
    moved = traj.positions.copy()
    moved[3, 2] += 1e-12
    assert plan_id(JointTrajectory(traj.times, moved, traj.velocities), q0) != pid
    assert plan_id(JointTrajectory(traj.times * 1.001, traj.positions, traj.velocities), q0) != pid
    z = np.zeros(7)
    t0 = JointTrajectory(np.array([0.0, 1.0]), np.zeros((2, 7)))
    assert plan_id(t0, z) == plan_id(t0, -z)  # -0.0 and 0.0 are one motion


def test_a_plan_must_start_where_its_trajectory_starts() -> None:
    traj = plan_joint_move(np.zeros(7), CFG.pose("park"), LIM)
    with pytest.raises(InvalidPlan, match="away"):
        make_plan("joint_move", traj, np.full(7, 0.01))
    with pytest.raises(InvalidPlan, match="finite"):
        make_plan("joint_move", traj, np.full(7, np.nan))


# -- confirm ---------------------------------------------------------------------------------
def test_the_robot_moves_only_along_a_plan_the_lease_holder_confirmed() -> None:
    """The whole path, with the audit record of every step."""
    life = PlanLifecycle(CFG)
    plan = move()
    st = life.preview(plan, SESSION, CLIENT, T0)
    assert st.state is PlanState.PREVIEWED and life.latest == plan.plan_id
    assert life.active is None and life.execution() is None
    r = confirm(life, plan.plan_id, T0 + 1)
    assert isinstance(r, Confirmed)
    ex = r.execution
    assert (ex.plan_id, ex.session, ex.lease_generation, ex.confirmed_at) == (
        plan.plan_id,
        SESSION,
        GEN,
        T0 + 1,
    )
    assert life.execution() == ex and life.active is not None
    life.start(plan.plan_id, T0 + 1.1)
    d = plan.trajectory.duration
    life.finish(plan.plan_id, T0 + 1.1 + d)
    assert life.active is None and life.status(plan.plan_id).state is PlanState.DONE
    audit = life.take_audit()
    assert [a.what for a in audit] == [Event.PREVIEW, Event.CONFIRM, Event.START, Event.FINISH]
    assert [a.state for a in audit] == [
        PlanState.PREVIEWED,
        PlanState.CONFIRMED,
        PlanState.EXECUTING,
        PlanState.DONE,
    ]
    assert all(
        (a.plan_id, a.session, a.client, a.revision) == (plan.plan_id, SESSION, CLIENT, 1)
        for a in audit
    )
    assert [a.stamp for a in audit] == [T0, T0 + 1, T0 + 1.1, T0 + 1.1 + d]
    assert life.take_audit() == []


AUTHORITY: dict[RefusalCode, dict[str, object]] = {
    RefusalCode.NOT_HOLDER: {"session": "s-2"},
    RefusalCode.STALE_GENERATION: {"lease_generation": GEN - 1},
}


@pytest.mark.parametrize("code", list(AUTHORITY))
def test_a_confirm_from_anyone_but_the_lease_holder_is_refused(code: RefusalCode) -> None:
    life = PlanLifecycle(CFG)
    plan = move()
    life.preview(plan, SESSION, CLIENT, T0)
    life.take_audit()
    r = confirm(life, plan.plan_id, T0 + 1, **AUTHORITY[code])
    assert isinstance(r, Refusal) and r.code is code and r.message
    assert life.status(plan.plan_id).state is PlanState.PREVIEWED  # the plan is untouched
    [a] = life.take_audit()
    assert (a.what, a.code, a.stamp) == (Event.REFUSE, code.value, T0 + 1)
    assert isinstance(confirm(life, plan.plan_id, T0 + 2), Confirmed)  # the holder still can


def test_a_lease_that_is_not_held_by_the_requester_refuses_even_with_the_right_generation() -> None:
    life = PlanLifecycle(CFG)
    plan = move()
    life.preview(plan, SESSION, CLIENT, T0)
    r = confirm(life, plan.plan_id, T0 + 1, inputs=inputs(T0 + 1, CFG.pose("home"), holder=None))
    assert isinstance(r, Refusal) and r.code is RefusalCode.NOT_HOLDER


def test_only_the_latest_preview_can_be_confirmed() -> None:
    life = PlanLifecycle(CFG)
    a, b = move("park"), move("home", CFG.pose("park"))
    life.preview(a, SESSION, CLIENT, T0)
    life.preview(b, SESSION, CLIENT, T0 + 1)
    assert life.status(a.plan_id).state is PlanState.SUPERSEDED
    r = confirm(life, a.plan_id, T0 + 2)
    assert isinstance(r, Refusal) and r.code is RefusalCode.NOT_LATEST
    assert r.figures["latest"] == b.plan_id
    r = confirm(life, "0123456789abcdef", T0 + 2)
    assert isinstance(r, Refusal) and r.code is RefusalCode.UNKNOWN_PLAN
    assert [x.what for x in life.take_audit()] == [
        Event.PREVIEW,
        Event.SUPERSEDE,
        Event.PREVIEW,
        Event.REFUSE,
        Event.REFUSE,
    ]


def test_a_second_plan_waits_until_the_active_one_ends() -> None:
    life = PlanLifecycle(CFG)
    a = move()
    life.preview(a, SESSION, CLIENT, T0)
    assert isinstance(confirm(life, a.plan_id, T0), Confirmed)
    life.start(a.plan_id, T0)
    b = move("home", CFG.pose("park"))
    life.preview(b, SESSION, CLIENT, T0 + 1)  # previewing during a motion is fine
    assert life.status(a.plan_id).state is PlanState.EXECUTING
    r = confirm(life, b.plan_id, T0 + 1, inputs=inputs(T0 + 1, CFG.pose("park")))
    assert isinstance(r, Refusal) and r.code is RefusalCode.BUSY
    with pytest.raises(lc.LifecycleError, match="executing"):
        life.preview(a, SESSION, CLIENT, T0 + 1)
    life.finish(a.plan_id, T0 + 5)
    r = confirm(life, b.plan_id, T0 + 6, inputs=inputs(T0 + 6, CFG.pose("park")))
    assert isinstance(r, Confirmed)


def test_the_start_configuration_is_revalidated_against_the_measured_one() -> None:
    life = PlanLifecycle(CFG)
    plan = move()
    life.preview(plan, SESSION, CLIENT, T0)
    q = CFG.pose("home")
    q[4] += CFG.start_tolerance * 1.5
    r = confirm(life, plan.plan_id, T0 + 1, inputs=inputs(T0 + 1, q))
    assert isinstance(r, Refusal) and r.code is RefusalCode.START_MISMATCH
    assert r.figures["joint"] == 5
    assert r.figures["deviation"] == pytest.approx(CFG.start_tolerance * 1.5)
    assert life.status(plan.plan_id).state is PlanState.REFUSED
    # within tolerance is accepted (a fresh preview of the same motion: revision 2)
    life.preview(plan, SESSION, CLIENT, T0 + 2)
    assert life.status(plan.plan_id).revision == 2
    q[4] = CFG.pose("home")[4] + CFG.start_tolerance * 0.5
    assert isinstance(confirm(life, plan.plan_id, T0 + 3, inputs=inputs(T0 + 3, q)), Confirmed)


def test_a_too_fast_trajectory_is_refused_at_confirm_with_the_joint_and_figure() -> None:
    life = PlanLifecycle(CFG)
    q0 = CFG.pose("home")
    q1 = q0.copy()
    q1[0] = 1.0
    ok = plan_joint_move(q0, q1, LIM, speed_factor=1.0)
    assert ok.velocities is not None
    fast = JointTrajectory(ok.times / 3, ok.positions, ok.velocities * 3)
    plan = make_plan("joint_move", fast, q0)
    life.preview(plan, SESSION, CLIENT, T0)
    r = confirm(life, plan.plan_id, T0 + 1)
    assert isinstance(r, Refusal) and r.code is RefusalCode.LIMITS
    assert r.figures["joint"] == 1 and r.figures["kind"] in ("velocity", "acceleration")
    assert r.figures["value"] > r.figures["limit"]  # type: ignore[operator]
    assert "A1" in r.message and life.status(plan.plan_id).state is PlanState.REFUSED


def test_a_failed_scene_check_of_the_plan_owner_refuses_the_plan_with_its_reason() -> None:
    life = PlanLifecycle(CFG)
    plan = move()
    life.preview(plan, SESSION, CLIENT, T0)
    fault = Reason("collision", "link 4 is 3 mm from the operator's right forearm")
    r = confirm(life, plan.plan_id, T0 + 1, scene_fault=fault)
    assert isinstance(r, Refusal) and r.code is RefusalCode.SCENE
    assert r.message == fault.message and r.figures["cause"] == "collision"
    assert life.status(plan.plan_id).state is PlanState.REFUSED
    assert life.active is None


@pytest.mark.parametrize(
    ("what", "change"),
    [
        ("patient_marker_lost", lambda i: replace(i, patient_marker=None)),
        ("fri_stale", lambda i: replace(i, fri=replace(i.fri, stamp=i.fri.stamp - 1.0))),
        ("fri_quality", lambda i: replace(i, fri=replace(i.fri, quality=Quality.FAIR))),
        ("operator_disconnected", lambda i: replace(i, lease=replace(i.lease, connected=False))),
    ],
)
def test_stale_inputs_at_confirm_refuse_the_plan(what: str, change: Callable) -> None:
    life = PlanLifecycle(CFG)
    plan = move()
    life.preview(plan, SESSION, CLIENT, T0)
    r = confirm(life, plan.plan_id, T0 + 1, inputs=change(inputs(T0 + 1, CFG.pose("home"))))
    assert isinstance(r, Refusal) and r.code is RefusalCode.INPUTS_UNHEALTHY
    assert what in str(r.figures["codes"]).split(",")
    assert life.status(plan.plan_id).state is PlanState.REFUSED
    [*_, a] = life.take_audit()
    assert (a.what, a.state, a.code) == (Event.REFUSE, PlanState.REFUSED, "inputs_unhealthy")


def test_no_measured_joints_refuses() -> None:
    life = PlanLifecycle(CFG)
    plan = move()
    life.preview(plan, SESSION, CLIENT, T0)
    i = inputs(T0 + 1, CFG.pose("home"))
    r = confirm(life, plan.plan_id, T0 + 1, inputs=replace(i, fri=replace(i.fri, measured_q=None)))
    assert isinstance(r, Refusal) and r.code is RefusalCode.INPUTS_UNHEALTHY


# -- progress --------------------------------------------------------------------------------
def test_progress_reports_fraction_and_time_left_from_the_trajectory() -> None:
    life = PlanLifecycle(CFG)
    plan = move()
    d = plan.trajectory.duration
    life.preview(plan, SESSION, CLIENT, T0)
    p = life.progress(plan.plan_id, T0 + 10)
    assert (p.fraction, p.elapsed, p.time_left, p.duration) == (0.0, 0.0, d, d)
    confirm(life, plan.plan_id, T0)
    life.start(plan.plan_id, T0 + 1)
    p = life.progress(plan.plan_id, T0 + 1 + d / 4)
    assert p.fraction == pytest.approx(0.25) and p.time_left == pytest.approx(0.75 * d)
    assert life.progress(plan.plan_id, T0).fraction == 0.0  # before the start: clamped
    assert life.progress(plan.plan_id, T0 + 1 + 2 * d).fraction == 1.0
    life.stop(plan.plan_id, T0 + 1 + d / 2, Reason("operator_stop", "stopped by the operator"))
    p = life.progress(plan.plan_id, T0 + 100)
    assert p.state is PlanState.STOPPED and p.fraction == pytest.approx(0.5) and p.time_left == 0


def test_unknown_plans_are_our_misuse() -> None:
    life = PlanLifecycle(CFG)
    with pytest.raises(UnknownPlan):
        life.start("nope", T0)
    with pytest.raises(UnknownPlan):
        life.progress("nope", T0)


# -- the correction after a placement's trajectory ----------------------------------------
def _correcting() -> tuple[PlanLifecycle, lc.Plan, float]:
    """A plan home -> park, confirmed, executed to its end: ``correcting``."""
    life = PlanLifecycle(CFG)
    plan = move()
    life.preview(plan, SESSION, CLIENT, T0)
    assert isinstance(confirm(life, plan.plan_id, T0), Confirmed)
    life.start(plan.plan_id, T0)
    end = T0 + plan.trajectory.duration
    a = life.settle(plan.plan_id, end, "the tracker measures")
    assert (a.what, a.state) == (Event.SETTLE, PlanState.CORRECTING)
    return life, plan, end


def _nudge(q: np.ndarray, by: float = 0.002) -> JointTrajectory:
    """A small, slow move from ``q``, like a correction."""
    return plan_joint_move(q, q + by, LIM, 0.05)


def test_a_correction_move_is_covered_by_the_plans_confirm_within_its_steps() -> None:
    life, plan, now = _correcting()
    pid, park = plan.plan_id, CFG.pose("park")
    assert life.execution() is not None and life.execution().plan_id == pid  # type: ignore[union-attr]
    assert life.progress(pid, now + 100).fraction == 1.0  # the trajectory is over
    life.take_audit()
    for step in (1, 2):
        q = park + 0.002 * (step - 1)
        a = life.correct(
            pid, _nudge(q), step=step, max_steps=2, inputs=inputs(now, q), now=now, message="m"
        )
        assert not isinstance(a, Refusal), a
        assert (a.what, a.state, a.session, a.client) == (
            Event.CORRECT,
            PlanState.CORRECTING,
            SESSION,
            CLIENT,
        )
    # a third is beyond what the confirm covers: refused, the plan stays correcting
    q = park + 0.004
    r = life.correct(pid, _nudge(q), step=3, max_steps=2, inputs=inputs(now, q), now=now)
    assert isinstance(r, Refusal) and r.code is RefusalCode.CORRECTION_STEPS
    assert life.status(pid).state is PlanState.CORRECTING
    assert [x.what for x in life.take_audit()] == [Event.CORRECT, Event.CORRECT, Event.REFUSE]
    a = life.finish(pid, now + 5, Reason("on_target", "on target: 0.1 mm"))
    assert (a.state, a.code) == (PlanState.DONE, "on_target") and life.execution() is None


@pytest.mark.parametrize(
    ("name", "code"),
    [
        ("lease_lost", RefusalCode.INPUTS_UNHEALTHY),
        ("marker_lost", RefusalCode.INPUTS_UNHEALTHY),
        ("no_joints", RefusalCode.INPUTS_UNHEALTHY),
        ("elsewhere", RefusalCode.START_MISMATCH),
        ("too_fast", RefusalCode.LIMITS),
        ("step_zero", RefusalCode.CORRECTION_STEPS),
    ],
)
def test_a_correction_move_is_refused_unless_every_check_holds(
    name: str, code: RefusalCode
) -> None:
    life, plan, now = _correcting()
    park = CFG.pose("park")
    traj, step, ins = _nudge(park), 1, inputs(now, park)
    if name == "lease_lost":
        ins = inputs(now, park, holder="s-2", generation=GEN + 1)
    elif name == "marker_lost":
        ins = replace(ins, tool_marker=None)
    elif name == "no_joints":
        ins = replace(ins, fri=replace(ins.fri, measured_q=None))
    elif name == "elsewhere":
        ins = inputs(now, park + 0.05)
    elif name == "too_fast":
        traj = JointTrajectory(np.array([0.0, 0.001]), np.stack([park, park + 0.05]))
    elif name == "step_zero":
        step = 0
    r = life.correct(plan.plan_id, traj, step=step, max_steps=3, inputs=ins, now=now)
    assert isinstance(r, Refusal) and r.code is code, r
    assert r.audit.what is Event.REFUSE and r.audit.state is PlanState.CORRECTING
    assert life.status(plan.plan_id).state is PlanState.CORRECTING


def test_only_a_plan_in_correction_can_be_corrected() -> None:
    life = PlanLifecycle(CFG)
    plan = move()
    life.preview(plan, SESSION, CLIENT, T0)
    home = CFG.pose("home")

    def attempt(pid: str) -> object:
        return life.correct(pid, _nudge(home), step=1, max_steps=3, inputs=inputs(T0, home), now=T0)

    r = attempt(plan.plan_id)  # previewed
    assert isinstance(r, Refusal) and r.code is RefusalCode.WRONG_STATE
    assert isinstance(confirm(life, plan.plan_id, T0), Confirmed)
    life.start(plan.plan_id, T0)
    r = attempt(plan.plan_id)  # executing its trajectory
    assert isinstance(r, Refusal) and r.code is RefusalCode.WRONG_STATE
    assert life.status(plan.plan_id).state is PlanState.EXECUTING
    r = attempt("nope")
    assert isinstance(r, Refusal) and r.code is RefusalCode.UNKNOWN_PLAN


def test_a_stop_during_the_correction_ends_the_plan() -> None:
    life, plan, now = _correcting()
    a = life.stop(plan.plan_id, now + 1, Reason("patient_moved", "the head moved"))
    assert a.state is PlanState.STOPPED and life.execution() is None


# -- with the supervisor ---------------------------------------------------------------------
def test_losing_the_lease_during_execution_stops_motion_until_a_new_confirm() -> None:
    """Lifecycle and supervisor together, as the service drives them."""
    life, sup = PlanLifecycle(CFG), SafetySupervisor(CFG)
    plan = move()
    life.preview(plan, SESSION, CLIENT, T0)
    assert isinstance(confirm(life, plan.plan_id, T0), Confirmed)
    life.start(plan.plan_id, T0)
    now = T0 + 0.5
    ok = replace(inputs(now, CFG.pose("home")), execution=life.execution())
    assert isinstance(sup.step(ok, now), Allow) and sup.heartbeat_allowed(now)
    forced = replace(ok, lease=LeaseSnapshot("s-2", True, GEN + 1, now))
    d = sup.step(forced, now + 0.01)
    assert isinstance(d, Stop) and d.cause is Cause.LEASE and not sup.heartbeat_allowed(now)
    audit = life.stop(plan.plan_id, now + 0.01, d.reason)
    assert (audit.what, audit.code, audit.state) == (Event.STOP, "lease_changed", PlanState.STOPPED)
    assert life.execution() is None
    # the old holder comes back: the stop holds until a new plan is confirmed by the new one
    assert isinstance(sup.step(replace(ok, execution=None), now + 0.1), Stop)
    nxt = move("home", CFG.pose("park"))
    life.preview(nxt, "s-2", "stub", now + 0.2)
    i2 = inputs(now + 0.3, CFG.pose("park"), holder="s-2", generation=GEN + 1)
    r = life.confirm(
        nxt.plan_id,
        session="s-2",
        client="stub",
        lease_generation=GEN + 1,
        inputs=i2,
        now=now + 0.3,
    )
    assert isinstance(r, Confirmed)
    assert isinstance(sup.step(replace(i2, execution=life.execution()), now + 0.3), Allow)


def test_ended_plans_are_dropped_oldest_first_beyond_the_record_limit() -> None:
    life = PlanLifecycle(CFG, max_records=3)
    ids = []
    for k in range(6):
        q0 = CFG.pose("home") + 0.01 * k
        plan = make_plan("joint_move", plan_joint_move(q0, CFG.pose("park"), LIM), q0)
        life.preview(plan, SESSION, CLIENT, T0 + k)
        ids.append(plan.plan_id)
    # five superseded and the latest: the newest three records are kept
    for pid in ids[:3]:
        with pytest.raises(UnknownPlan):
            life.status(pid)
    assert [life.status(p).state for p in ids[3:]] == [PlanState.SUPERSEDED] * 2 + [
        PlanState.PREVIEWED
    ]
    assert life.latest == ids[-1]
    with pytest.raises(ValueError, match="max_records"):
        PlanLifecycle(CFG, max_records=1)
