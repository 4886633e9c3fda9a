"""The pure workflow state machine (``server/workflow``): its table walked whole, every operator
action a step does not allow refused with a typed error that changes nothing, the skip rule, the
hints per procedure, and the snapshot a restart resumes from."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import pytest

from server.workflow import (
    CALIBRATION_OF,
    OPERATOR,
    ORDER,
    TERMINAL,
    TRANSITIONS,
    Actor,
    Event,
    InvalidSnapshot,
    InvalidTransition,
    Procedure,
    Step,
    Stored,
    Workflow,
    mermaid,
)

OP = Actor("s1", "hl2")
FRESH = Stored(record=7, age_s=60.0, figures={"rms_mm": 0.4})


def calibrate_all(wf: Workflow) -> None:
    for k, proc in enumerate(("hmd", "pivot", "patient", "robot")):
        assert wf.calibrated(proc, 10 + k, {"translation_mm": 0.5}, 1.0 + k, OP) is not None


def walk_to(step: Step, procedure: Procedure = Procedure.TMS) -> Workflow:
    """A workflow brought to ``step`` the ordinary way (observations and accepts)."""
    wf = Workflow(procedure, OP, 0.0)
    drive: list[tuple[Step, Callable[[], object]]] = [
        (Step.HMD_CALIBRATION, lambda: wf.calibrated("hmd", 1, {}, 1.0, OP)),
        (Step.CLICKER_CALIBRATION, lambda: wf.calibrated("pivot", 2, {}, 2.0, OP)),
        (Step.PATIENT_REGISTRATION, lambda: wf.calibrated("patient", 3, {}, 3.0, OP)),
        (Step.ROBOT_REGISTRATION, lambda: wf.calibrated("robot", 4, {}, 4.0, OP)),
        (Step.TARGET, lambda: wf.target(True, "DLPFC_F3", {"x_m": 0.01}, 5.0)),
        (Step.INSTRUMENT_PREVIEW, lambda: wf.advance(6.0, OP)),
        (Step.PLAN, lambda: wf.previewed("p1", 7.0, OP)),
        (Step.TRAJECTORY_PREVIEW, lambda: wf.advance(8.0, OP)),
        (Step.CONFIRM, lambda: wf.confirmed("p1", 9.0, OP)),
        (Step.EXECUTE, lambda: wf.motion_ended("p1", "done", "", "", 10.0)),
    ]
    if step is Step.ABORTED:
        wf.abort(0.5, OP)
        return wf
    for at, act in drive:
        if wf.step is step:
            break
        assert wf.step is at
        assert act() is not None
    assert wf.step is step
    return wf


# -- the table ----------------------------------------------------------------------------------


def test_every_step_is_reachable_and_only_the_terminal_ones_have_no_way_out() -> None:
    reached = {ORDER[0]}
    frontier = [ORDER[0]]
    while frontier:
        s = frontier.pop()
        for (a, _), b in TRANSITIONS.items():
            if a is s and b not in reached:
                reached.add(b)
                frontier.append(b)
    assert reached == set(Step)
    for s in Step:
        leaves = [b for (a, _), b in TRANSITIONS.items() if a is s]
        assert (not leaves) == (s in TERMINAL), s
        if s not in TERMINAL:
            assert TRANSITIONS[(s, Event.ABORT)] is Step.ABORTED


def test_a_whole_tms_procedure_walks_the_steps_in_order_with_their_results() -> None:
    wf = walk_to(Step.DONE)
    assert wf.state == "done" and not wf.active
    done = [s for s in ORDER if s in wf.results]
    assert done == [s for s in ORDER if s is not Step.DONE]
    assert wf.results[Step.PATIENT_REGISTRATION].record == 3
    assert wf.results[Step.PATIENT_REGISTRATION].how == "run"
    assert wf.results[Step.TRAJECTORY_PREVIEW].how == "accepted"
    assert wf.results[Step.CONFIRM].by == OP and wf.results[Step.EXECUTE].plan_id == "p1"
    events = [t.event for t in wf.take_audit()]
    assert events[0] is Event.START and events[-1] is Event.FINISHED
    assert len(events) == 11 and wf.take_audit() == []  # taken once


@pytest.mark.parametrize("step", list(Step))
def test_every_operator_action_a_step_does_not_allow_is_typed_and_changes_nothing(
    step: Step,
) -> None:
    for event in sorted(OPERATOR, key=lambda e: e.value):
        wf = walk_to(step)
        before = (wf.snapshot(), wf.current, wf.plan_id, wf.step)
        wf.take_audit()
        allowed = (step, event) in TRANSITIONS
        if event is Event.ADVANCE and step in CALIBRATION_OF:
            allowed = False  # without a stored result: refused (the skip rule, below)
        if event is Event.ADVANCE and step is Step.PLAN:
            allowed = False
        act = {
            Event.ADVANCE: lambda w=wf: w.advance(20.0, OP),
            Event.BACK: lambda w=wf: w.back(20.0, OP),
            Event.ABORT: lambda w=wf: w.abort(20.0, OP),
        }[event]
        if allowed:
            act()
            assert wf.step is TRANSITIONS[(step, event)]
            continue
        with pytest.raises(InvalidTransition) as e:
            act()
        assert e.value.step is step and e.value.event is event
        assert len(e.value.message) > 30  # a sentence for the operator, not a code
        assert (wf.snapshot(), wf.current, wf.plan_id, wf.step) == before
        assert wf.take_audit() == []


def test_refusals_say_what_to_do() -> None:
    wf = walk_to(Step.HMD_CALIBRATION)
    with pytest.raises(InvalidTransition, match="first step"):
        wf.back(1.0, OP)
    with pytest.raises(InvalidTransition, match=r"no stored hmd result.*calibration_start hmd"):
        wf.advance(1.0, OP)
    with pytest.raises(InvalidTransition, match="at hmd_calibration, not target"):
        wf.advance(1.0, OP, step=Step.TARGET, stored=FRESH)
    wf = walk_to(Step.TARGET)
    with pytest.raises(InvalidTransition, match=r"completes by itself.*clicker"):
        wf.advance(1.0, OP)
    wf = walk_to(Step.EXECUTE)
    with pytest.raises(InvalidTransition, match="stop it first"):
        wf.back(1.0, OP)
    for end in (Step.DONE, Step.ABORTED):
        wf = walk_to(end)
        with pytest.raises(InvalidTransition, match="start a new one"):
            wf.abort(1.0, OP)


# -- the skip rule -------------------------------------------------------------------------------


def test_a_stored_calibration_younger_than_its_limit_may_be_accepted_instead_of_a_run() -> None:
    wf = Workflow(Procedure.TMS, OP, 0.0)
    wf.advance(1.0, OP, stored=FRESH)
    assert wf.step is Step.CLICKER_CALIBRATION
    r = wf.results[Step.HMD_CALIBRATION]
    assert (r.how, r.record, dict(r.figures)) == ("stored", 7, {"rms_mm": 0.4})
    wf.advance(2.0, OP, step=Step.CLICKER_CALIBRATION, stored=FRESH)
    # the patient registration is valid for one session (4 h by default): a day-old one is not
    old = Stored(record=9, age_s=86400.0)
    with pytest.raises(InvalidTransition, match=r"record 9\) is 24.0 h old, over the 4.0 h"):
        wf.advance(3.0, OP, stored=old)
    assert wf.step is Step.PATIENT_REGISTRATION
    assert "(the stored patient result (record 9) is 24.0 h old" in wf.next_hint(old)
    assert "record 7, 60 s old" in wf.next_hint(FRESH)
    assert "nothing stored to accept" in wf.next_hint(None)


# -- observations ------------------------------------------------------------------------------


def test_results_of_other_steps_or_other_plans_are_ignored() -> None:
    wf = walk_to(Step.HMD_CALIBRATION)
    assert wf.calibrated("robot", 5, {}, 1.0, OP) is None and wf.step is Step.HMD_CALIBRATION
    assert wf.target(True, "x", {}, 1.0) is None and wf.previewed("p", 1.0) is None
    wf = walk_to(Step.TRAJECTORY_PREVIEW)
    assert wf.confirmed("other", 1.0, OP) is None
    assert wf.motion_ended("other", "stopped", "x", "y", 1.0) is None
    wf = walk_to(Step.EXECUTE)
    assert wf.target(True, "moved", {}, 1.0) is None  # the motion goes on; the table says so
    assert wf.step is Step.EXECUTE


def test_a_new_target_a_stop_or_an_edit_takes_the_workflow_where_it_must_go() -> None:
    wf = walk_to(Step.TRAJECTORY_PREVIEW)
    wf.previewed("p2", 1.0, OP)  # an edit: the same step, the new plan
    assert wf.step is Step.TRAJECTORY_PREVIEW and wf.plan_id == "p2"
    wf.target(True, "nudged", {}, 2.0)
    assert wf.step is Step.INSTRUMENT_PREVIEW and wf.plan_id is None
    assert Step.PLAN not in wf.results and wf.current is not None
    wf.target(False, "no instrument pose for this target", {}, 3.0)
    assert wf.step is Step.TARGET and Step.TARGET not in wf.results
    wf = walk_to(Step.EXECUTE)
    wf.motion_ended("p1", "stopped", "stop_requested", "by hl2", 4.0)
    assert wf.step is Step.PLAN and wf.plan_id is None
    assert Step.CONFIRM not in wf.results and Step.INSTRUMENT_PREVIEW in wf.results
    # a plan request straight from the instrument preview accepts the pose
    wf = walk_to(Step.INSTRUMENT_PREVIEW)
    wf.previewed("p3", 5.0, OP)
    assert wf.step is Step.TRAJECTORY_PREVIEW
    assert wf.results[Step.INSTRUMENT_PREVIEW].how == "accepted"


def test_back_reopens_the_previous_step() -> None:
    wf = walk_to(Step.TARGET)
    wf.back(1.0, OP)
    assert wf.step is Step.ROBOT_REGISTRATION and Step.ROBOT_REGISTRATION not in wf.results
    wf.calibrated("robot", 44, {}, 2.0, OP)
    assert wf.step is Step.TARGET and wf.results[Step.ROBOT_REGISTRATION].record == 44
    wf = walk_to(Step.CONFIRM)
    wf.back(3.0, OP)
    assert wf.step is Step.TRAJECTORY_PREVIEW and wf.state == "ready" and wf.plan_id == "p1"


def test_hints_speak_of_the_procedures_anatomy_and_instrument() -> None:
    for proc, words in (
        (Procedure.TMS, ("head", "coil")),
        (Procedure.FEMOROPLASTY, ("femur", "drill")),
    ):
        texts = {s: walk_to(s, proc).next_hint() for s in ORDER}
        assert words[0] in texts[Step.PATIENT_REGISTRATION]
        assert words[1] in texts[Step.INSTRUMENT_PREVIEW] and words[1] in texts[Step.EXECUTE]
        assert "plan_request" in texts[Step.PLAN] and "confirm_execute" in texts[Step.CONFIRM]
        assert len(set(texts.values())) == len(texts)  # a different sentence per step


# -- persistence ---------------------------------------------------------------------------------


def test_a_restored_workflow_resumes_after_its_last_stored_calibration() -> None:
    wf = walk_to(Step.TRAJECTORY_PREVIEW)
    snap = wf.snapshot()
    back = Workflow.restore(snap, 100.0)
    assert back.step is Step.TARGET and back.plan_id is None
    assert [s for s in ORDER if s in back.results] == list(CALIBRATION_OF)
    assert all(r.how == "restored" for r in back.results.values())
    assert back.results[Step.PATIENT_REGISTRATION].record == 3
    assert back.take_audit()[0].event is Event.RESTORE
    # a record that is gone from the store: that step is done again, and those after it
    gone = {s: s is not Step.PATIENT_REGISTRATION for s in CALIBRATION_OF}
    back = Workflow.restore(snap, 100.0, exists=gone)
    assert back.step is Step.PATIENT_REGISTRATION
    assert [s for s in ORDER if s in back.results] == [
        Step.HMD_CALIBRATION,
        Step.CLICKER_CALIBRATION,
    ]
    # done stays done; damaged or foreign snapshots are refused with the reason
    assert not Workflow.restore(walk_to(Step.DONE).snapshot(), 1.0).active
    for bad, text in (
        ({**snap, "version": 99}, "version 99"),
        ({**snap, "step": "nowhere"}, "cannot be read"),
        ({k: v for k, v in snap.items() if k != "results"}, "KeyError"),
    ):
        with pytest.raises(InvalidSnapshot, match=text):
            Workflow.restore(bad, 1.0)


def test_the_diagram_in_docs_is_the_table() -> None:
    text = (Path(__file__).resolve().parent.parent / "docs" / "workflow.md").read_text()
    m = re.search(r"```mermaid\n(.*?)\n```", text, re.S)
    assert m is not None and m.group(1) == mermaid()
