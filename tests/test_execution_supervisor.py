"""Safety supervisor: every input, every combination that must stop, budgets, latch, heartbeat.

The invariants of DESIGN's safety list that live here (tests named after them):
- loss of the operator's client, of the patient or tool marker, a drop of FRI quality, a
  tracking deviation beyond tolerance, or the operator entering the swept volume stops motion;
- stale data (older than its budget) is never used to move the robot.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from devices.iiwa.messages import Quality, SafetyState, SessionState
from server.execution.config import ExecutionConfig, InvalidConfig, UnknownPose
from server.execution.supervisor import (
    Allow,
    AvatarSnapshot,
    Cause,
    DeviationSnapshot,
    ExecutionSnapshot,
    FriSnapshot,
    Hold,
    LeaseSnapshot,
    PatientMotionSnapshot,
    SafetySupervisor,
    Stop,
    SupervisorInputs,
)

CFG = ExecutionConfig()
NOW = 1000.0
SESSION = "s-1"
EXEC = ExecutionSnapshot("abcdef0123456789", SESSION, 3, NOW - 5.0, watch_avatar=True)


def healthy(now: float = NOW, execution: ExecutionSnapshot | None = EXEC) -> SupervisorInputs:
    """Every input fresh (stamped a little before ``now``) and within tolerance."""
    return SupervisorInputs(
        lease=LeaseSnapshot(SESSION, True, 3, now - 0.1),
        execution=execution,
        fri=FriSnapshot(
            now - 0.004,
            SessionState.COMMANDING_ACTIVE,
            Quality.EXCELLENT,
            SafetyState.NORMAL_OPERATION,
            np.zeros(7),
        ),
        patient_marker=now - 0.016,
        tool_marker=now - 0.016,
        deviation=DeviationSnapshot(now - 0.004, 0.001, 0.0005),
        avatar=AvatarSnapshot(now - 0.03, False, False),
    )


Mutator = Callable[[SupervisorInputs], SupervisorInputs]


def _lease(**kw: object) -> Mutator:
    return lambda i: replace(i, lease=replace(i.lease, **kw))


def _fri(**kw: object) -> Mutator:
    return lambda i: replace(i, fri=replace(i.fri, **kw))


def _dev(**kw: object) -> Mutator:
    return lambda i: replace(i, deviation=replace(i.deviation, **kw))


def _av(**kw: object) -> Mutator:
    return lambda i: replace(i, avatar=replace(i.avatar, **kw))


def _top(**kw: object) -> Mutator:
    return lambda i: replace(i, **kw)


# every way each input can be lost or out of tolerance, with the cause it must be stopped for
LOST: dict[Cause, dict[str, Mutator]] = {
    Cause.LEASE: {
        "released": _lease(holder=None),
        "forced_by_other": _lease(holder="s-2", generation=4),
        "regranted": _lease(generation=4),
    },
    Cause.OPERATOR: {
        "disconnected": _lease(connected=False),
        "silent": _lease(last_seen=NOW - CFG.operator_budget - 0.01),
        "never_seen": _lease(last_seen=None),
        "future": _lease(last_seen=NOW + 1.0),
    },
    Cause.FRI_STATE: {
        "stale": _fri(stamp=NOW - CFG.fri_budget - 0.001),
        "never": _fri(stamp=None),
        "nan": _fri(stamp=math.nan),
        "future": _fri(stamp=NOW + CFG.future_tolerance + 0.01),
    },
    Cause.FRI_SESSION: {
        **{
            s.name: _fri(session_state=s)
            for s in SessionState
            if s is not SessionState.COMMANDING_ACTIVE
        },
        "unknown": _fri(session_state=None),
    },
    Cause.FRI_QUALITY: {
        "POOR": _fri(quality=Quality.POOR),
        "FAIR": _fri(quality=Quality.FAIR),
        "unknown": _fri(quality=None),
    },
    Cause.ROBOT_SAFETY: {
        **{
            s.name: _fri(safety_state=s)
            for s in SafetyState
            if s is not SafetyState.NORMAL_OPERATION
        },
        "unknown": _fri(safety_state=None),
    },
    Cause.PATIENT_MARKER: {
        "occluded": _top(patient_marker=NOW - CFG.patient_marker_budget - 0.01),
        "never": _top(patient_marker=None),
    },
    Cause.TOOL_MARKER: {
        "occluded": _top(tool_marker=NOW - CFG.tool_marker_budget - 0.01),
        "never": _top(tool_marker=None),
    },
    Cause.DEVIATION: {
        "stale": _dev(stamp=NOW - CFG.deviation_budget - 0.001),
        "missing": _dev(joint=None),
        "nan": _dev(joint=math.nan),
        "joint": _dev(joint=CFG.joint_deviation_tolerance * 1.5),
        "tool": _dev(tool=CFG.tool_deviation_tolerance * 1.5),
        "tool_nan": _dev(tool=math.nan),
    },
    Cause.AVATAR: {
        "stale": _av(stamp=NOW - CFG.avatar_budget - 0.01),
        "never": _av(stamp=None),
        "separation": _av(separation_violated=True),
        "swept_volume": _av(swept_volume_intrusion=True),
    },
}
CASES = [(cause, name, m) for cause, d in LOST.items() for name, m in d.items()]


# -- invalid inputs --------------------------------------------------------------------------
@pytest.mark.parametrize("now", [math.nan, math.inf, -math.inf])
def test_non_finite_now_is_our_misuse(now: float) -> None:
    with pytest.raises(ValueError, match="finite"):
        SafetySupervisor(CFG).step(healthy(), now)


@pytest.mark.parametrize(
    "kw",
    [
        {"fri_budget": 0.0},
        {"operator_budget": -1.0},
        {"patient_marker_budget": math.nan},
        {"decision_budget": math.inf},
        {"patient_motion_tolerance": 0.0},
        {"patient_rotation_tolerance": math.nan},
        {"future_tolerance": -0.1},
        {"speed_factor": 0.0},
        {"speed_factor": 1.5},
        {"position_margin": 4.0},
        {"velocity_scale": 1.2},
        {"named_poses": {"bad": (0.0,) * 6}},
        {"named_poses": {"bad": (0.0, 0.0, 0.0, 2.1, 0.0, 0.0, 0.0)}},  # A4 limit is 2.094
        {"named_poses": {"bad": (math.nan,) * 7}},
    ],
)
def test_config_that_cannot_be_safe_is_refused(kw: dict[str, object]) -> None:
    with pytest.raises(InvalidConfig):
        ExecutionConfig(**kw)  # type: ignore[arg-type]


def test_named_poses_lie_within_the_margined_limits() -> None:
    lim = CFG.limits()
    for name in ("home", "park"):
        q = CFG.pose(name)
        assert q.shape == (7,) and np.all(q >= lim.q_min) and np.all(q <= lim.q_max)
    with pytest.raises(UnknownPose, match="nope"):
        CFG.pose("nope")


# -- each input alone ------------------------------------------------------------------------
def test_all_inputs_healthy_allows_motion_and_the_heartbeat() -> None:
    sup = SafetySupervisor(CFG)
    assert sup.step(healthy(), NOW) == Allow()
    assert sup.heartbeat_allowed(NOW)
    assert "allow" in repr(sup)


def test_no_confirmed_execution_holds_and_sends_no_heartbeat() -> None:
    sup = SafetySupervisor(CFG)
    assert not sup.heartbeat_allowed(NOW)  # before any step
    d = sup.step(healthy(execution=None), NOW)
    assert isinstance(d, Hold) and d.reason.code == "no_execution"
    assert not sup.heartbeat_allowed(NOW)


@pytest.mark.parametrize(("cause", "name", "mutate"), CASES, ids=[f"{c}-{n}" for c, n, _ in CASES])
def test_each_lost_input_stops_with_its_cause(cause: Cause, name: str, mutate: Mutator) -> None:
    sup = SafetySupervisor(CFG)
    d = sup.step(mutate(healthy()), NOW)
    assert isinstance(d, Stop), (cause, name, d)
    causes = {d.cause} | {f.cause for f in d.others}
    assert causes == {cause}, (name, d)
    assert d.reason.code and d.reason.message and d.stamp == NOW and not d.latched
    assert not sup.heartbeat_allowed(NOW)


def test_loss_of_the_operators_client_stops_motion() -> None:
    for name in ("disconnected", "silent"):
        d = SafetySupervisor(CFG).step(LOST[Cause.OPERATOR][name](healthy()), NOW)
        assert isinstance(d, Stop) and d.cause is Cause.OPERATOR


def test_loss_of_the_patient_or_tool_marker_stops_motion() -> None:
    for cause in (Cause.PATIENT_MARKER, Cause.TOOL_MARKER):
        d = SafetySupervisor(CFG).step(LOST[cause]["occluded"](healthy()), NOW)
        assert isinstance(d, Stop) and d.cause is cause
        assert d.reason.code.endswith("marker_lost") and "budget" in d.reason.message


def test_a_drop_of_fri_quality_stops_motion() -> None:
    for q in (Quality.FAIR, Quality.POOR):
        d = SafetySupervisor(CFG).step(_fri(quality=q)(healthy()), NOW)
        assert isinstance(d, Stop) and d.cause is Cause.FRI_QUALITY and q.name in d.reason.message


def test_a_tracking_deviation_beyond_tolerance_stops_motion() -> None:
    tol = CFG.joint_deviation_tolerance
    assert isinstance(SafetySupervisor(CFG).step(_dev(joint=tol)(healthy()), NOW), Allow)
    d = SafetySupervisor(CFG).step(_dev(joint=tol + 1e-6)(healthy()), NOW)
    assert isinstance(d, Stop) and d.cause is Cause.DEVIATION and d.reason.code == "joint_deviation"


def test_the_operator_entering_the_swept_volume_stops_motion() -> None:
    d = SafetySupervisor(CFG).step(LOST[Cause.AVATAR]["swept_volume"](healthy()), NOW)
    assert isinstance(d, Stop) and d.reason.code == "swept_volume"


def test_an_unknown_safety_state_fails_closed() -> None:
    d = SafetySupervisor(CFG).step(_fri(safety_state=None)(healthy()), NOW)
    assert isinstance(d, Stop) and d.reason.code == "robot_safety_unknown"


def test_a_tool_deviation_that_is_not_computed_is_not_checked() -> None:
    assert isinstance(SafetySupervisor(CFG).step(_dev(tool=None)(healthy()), NOW), Allow)


def test_the_avatar_counts_only_for_plans_that_watch_it() -> None:
    ex = replace(EXEC, watch_avatar=False)
    for m in LOST[Cause.AVATAR].values():
        assert isinstance(SafetySupervisor(CFG).step(m(healthy(execution=ex)), NOW), Allow)


def test_a_patient_motion_beyond_tolerance_stops_a_plan_that_follows_the_patient() -> None:
    """A plan whose goal follows the patient (a TMS placement) stops when the patient marker
    has left its pose of the plan's making by more than the tolerance, in either figure."""
    ex = replace(EXEC, watch_patient=True)
    t, r = CFG.patient_motion_tolerance, CFG.patient_rotation_tolerance

    def step(pm: PatientMotionSnapshot, execution: ExecutionSnapshot = ex) -> object:
        inputs = replace(healthy(execution=execution), patient_motion=pm)
        return SafetySupervisor(CFG).step(inputs, NOW)

    for pm in (
        PatientMotionSnapshot(NOW - 0.016, t * 1.01, 0.0),
        PatientMotionSnapshot(NOW - 0.016, 0.0, r * 1.01),
        PatientMotionSnapshot(NOW - 0.016, math.nan, 0.0),  # fails closed
    ):
        d = step(pm)
        assert isinstance(d, Stop) and d.cause is Cause.PATIENT_MOTION and not d.others, pm
        assert d.reason.code == "patient_moved" and "recomputed" in d.reason.message
        assert "patient marker moved" in d.reason.message
    d = step(PatientMotionSnapshot(NOW - 0.016, t * 2, 0.0, at_target=True))
    assert isinstance(d, Stop) and "the target on the head moved" in d.reason.message
    for pm in (
        PatientMotionSnapshot(NOW - 0.016, t, r),  # at the tolerance
        PatientMotionSnapshot(NOW - 0.016, 0.0, None),
        PatientMotionSnapshot(),  # not measured: the marker's freshness is its own input
    ):
        assert isinstance(step(pm), Allow), pm
    # a plan that does not follow the patient ignores its motion
    assert isinstance(step(PatientMotionSnapshot(NOW, 1.0, 1.0), EXEC), Allow)


# -- budgets at their edges ------------------------------------------------------------------
BUDGETS: dict[str, tuple[Callable[[float], Mutator], float]] = {
    "operator": (lambda s: _lease(last_seen=s), CFG.operator_budget),
    "fri": (lambda s: _fri(stamp=s), CFG.fri_budget),
    "patient": (lambda s: _top(patient_marker=s), CFG.patient_marker_budget),
    "tool": (lambda s: _top(tool_marker=s), CFG.tool_marker_budget),
    "deviation": (lambda s: _dev(stamp=s), CFG.deviation_budget),
    "avatar": (lambda s: _av(stamp=s), CFG.avatar_budget),
}


@pytest.mark.parametrize("name", list(BUDGETS))
def test_stale_data_is_never_used_to_move_the_robot(name: str) -> None:
    """At its budget (less a nanosecond of rounding) an input is fresh; a microsecond older
    it is lost, and so is a stamp from the future beyond the tolerance."""
    at, budget = BUDGETS[name]
    assert isinstance(SafetySupervisor(CFG).step(at(NOW - budget + 1e-9)(healthy()), NOW), Allow)
    d = SafetySupervisor(CFG).step(at(NOW - budget - 1e-6)(healthy()), NOW)
    assert isinstance(d, Stop) and "budget" in d.reason.message
    ahead = SafetySupervisor(CFG).step(at(NOW + CFG.future_tolerance + 1e-6)(healthy()), NOW)
    assert isinstance(ahead, Stop) and "future" in ahead.reason.message


# -- every combination -----------------------------------------------------------------------
def test_every_combination_of_lost_inputs_stops_and_only_all_healthy_allows() -> None:
    """2^10 combinations of healthy/lost over the ten inputs, each lost input lost in one of
    its ways; one round per way index (round k loses each input in its way k modulo its
    count), so every way of every input meets every combination of the others. Allow
    exactly when all are healthy, otherwise a Stop whose causes are exactly the lost inputs
    (a released lease has no client to judge, so it hides the operator's own checks)."""
    causes = list(LOST)
    ways = {c: list(LOST[c].values()) for c in causes}
    n_allow = 0
    rounds = max(len(w) for w in ways.values())
    combos = itertools.product((False, True), repeat=len(causes))
    for k, flags in itertools.product(range(rounds), combos):
        inputs = healthy()
        lost = set()
        for cause, is_lost in zip(causes, flags, strict=True):
            if is_lost:
                way = ways[cause][k % len(ways[cause])]
                inputs = way(inputs)
                lost.add(cause)
        if inputs.lease.holder is None:
            lost.discard(Cause.OPERATOR)
        sup = SafetySupervisor(CFG)
        d = sup.step(inputs, NOW)
        if not lost:
            assert isinstance(d, Allow) and sup.heartbeat_allowed(NOW)
            n_allow += 1
        else:
            assert isinstance(d, Stop), (lost, d)
            assert {d.cause} | {f.cause for f in d.others} == lost
            assert not sup.heartbeat_allowed(NOW)
    assert n_allow == rounds


# -- latch and heartbeat ---------------------------------------------------------------------
def test_a_stop_latches_until_a_new_confirm() -> None:
    sup = SafetySupervisor(CFG)
    first = sup.step(_top(patient_marker=None)(healthy()), NOW)
    assert isinstance(first, Stop)
    again = sup.step(healthy(NOW + 0.1), NOW + 0.1)  # the marker is back: still stopped
    assert isinstance(again, Stop) and again.latched and again.reason == first.reason
    assert again.stamp == NOW and sup.latched == first
    assert not sup.heartbeat_allowed(NOW + 0.1)
    idle = sup.step(healthy(NOW + 0.2, execution=None), NOW + 0.2)
    assert isinstance(idle, Stop) and idle.latched  # no execution does not clear it either
    new = replace(EXEC, confirmed_at=NOW + 0.3)
    assert isinstance(sup.step(healthy(NOW + 0.3, execution=new), NOW + 0.3), Allow)
    assert sup.latched is None and sup.stops == 1 and sup.steps == 4


def test_heartbeat_needs_a_recent_step_with_inputs_still_fresh() -> None:
    sup = SafetySupervisor(CFG)
    inputs = _dev(stamp=NOW)(_fri(stamp=NOW)(healthy()))
    assert isinstance(sup.step(inputs, NOW), Allow)
    db = CFG.decision_budget
    assert sup.heartbeat_allowed(NOW + db - 1e-9)
    assert not sup.heartbeat_allowed(NOW + db + 1e-6)  # the supervisor was not stepped
    assert not sup.heartbeat_allowed(NOW - 1e-3)  # a clock that went backwards
    # stamped 4 ms before the step, the FRI state goes stale before the decision does
    assert isinstance(sup.step(healthy(), NOW), Allow)
    late = NOW - 0.004 + CFG.fri_budget + 1e-6
    assert late < NOW + db
    assert sup.heartbeat_allowed(late - 2e-6)
    assert not sup.heartbeat_allowed(late)
