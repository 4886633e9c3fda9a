"""A whole procedure from the stub (protocol 1.11): the workflow's steps, each played the way the
headset app and the operator would, with simulated measurements.

    final = await run_procedure(c, "tms", say=print)      # ends in step "done"

The daemon's workflow says which step comes next; at each the stub does what the operator
would do there, with the other stub helpers:

- the four calibrations with ``calibrate.py`` (simulated HMD readings, pivot poses, fiducials and
  surface points, the robot's poses confirmed one by one), or, with ``use_stored``, the stored
  result accepted (``workflow_advance``) when the daemon still holds a valid one;
- the target: the simulated clicker aimed at ``aim`` (an MRI point on the surface) and pressed,
  or, without ``aim``, ``set_target`` with ``target`` (a named target or landmark, or MRI
  coordinates);
- the instrument preview accepted; the plan requested (``planning.py``); the trajectory
  confirmed; the motion followed on the ``execution`` topic (``motion.py``) to its end.

Every step is printed with what the daemon asks the operator to do and the figures of its
result. Needs a simulated daemon (the ``sim`` topic) and the control lease.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from clients.unity_stub import calibrate, motion, planning
from clients.unity_stub.client import StubClient, StubError
from clients.unity_stub.scenarios import SCENARIOS, hmd_pose_message
from clients.unity_stub.unity import Vec3
from protocol.version import PACKED_HANDS_MINOR

#: default targets the simulated robot reaches in the default scene
DEFAULT_TARGET: dict[str, str | Sequence[float]] = {
    "tms": "DLPFC_F3",  # Fox et al. 2012, the EEG F3 site (left DLPFC)
    "femoroplasty": (0.025, -0.025, 0.045),  # on the femoral neck, anterior-lateral (MRI, m)
}


CONFIRM_TIMEOUT_S = 60.0
PLAN_SETTLE_S = 0.5


@dataclass
class Options:
    """How the stub plays each step (fewer samples: a faster, less accurate run)."""

    hmd_seconds: float = 4.0
    pivot_poses: int = 15
    surface_points: int = 40
    seed: int = 1
    use_stored: bool = False
    target: str | Sequence[float] | None = None  # None: DEFAULT_TARGET of the procedure
    aim: Sequence[float] | None = None  # an MRI surface point: target with the clicker
    step_timeout_s: float = 120.0


async def workflow(c: StubClient) -> dict[str, Any]:
    return await c.request({"type": "get_workflow"})


async def _until_step_leaves(c: StubClient, step: str, timeout: float) -> dict[str, Any]:
    """Poll the workflow until it is no longer at ``step``; its state."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while True:
        st = await workflow(c)
        if st["step"] != step:
            return st
        if loop.time() > end:
            raise TimeoutError(f"the workflow stayed at {step} for {timeout:g} s: {st['next']}")
        await asyncio.sleep(0.1)


def describe_result(r: dict[str, Any]) -> str:
    figs = ", ".join(f"{k} {v:.3g}" for k, v in sorted(r.get("figures", {}).items())[:6])
    rec = f" record {r['record']}" if r.get("record") is not None else ""
    plan = f" plan {r['plan_id']}" if r.get("plan_id") else ""
    detail = f" {r['detail']}" if r.get("detail") else ""
    return f"{r['step']}: {r['how']}{rec}{plan}{detail}" + (f" ({figs})" if figs else "")


#: the steps during which the operator stands in the scene, the headset streaming: the planner
#: plans around the operator's avatar, and the robot stops if the operator comes too close
IN_SCENE = ("target", "instrument_preview", "plan", "trajectory_preview", "confirm", "execute")


async def patient_in_w(c: StubClient) -> Vec3:
    """The patient's anatomy origin (MRI) in the headset's world W, from the simulated truth."""
    world = await calibrate.truth(c)
    T = world[("N", "W")].inv() @ world[("N", "O_head")] @ world[("O_head", "MRI")]
    return T.p


async def stand_in_scene(c: StubClient, patient: Vec3, rate_hz: float = 60.0) -> None:
    """Stream the standing operator (head and both hands, looking at the patient) until
    cancelled: what the headset sends while the operator plans and watches the robot."""
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    n = 0
    packed = c.minor >= PACKED_HANDS_MINOR
    while True:
        pose = SCENARIOS["standing"](loop.time() - t0, patient)
        await c.send(hmd_pose_message(pose, c.clock(), packed=packed))
        n += 1
        await asyncio.sleep(max(0.0, t0 + n / rate_hz - loop.time()))


async def _set_target(c: StubClient, procedure: str, opts: Options) -> None:
    if opts.aim is not None:
        await c.request(
            {"type": "sim_clicker", "aim": list(opts.aim), "standoff_m": 0.05}, timeout=10.0
        )
        await asyncio.sleep(0.3)  # the tracker and the ray see the clicker there
        await c.request({"type": "sim_clicker", "script": "press:0.15,idle:0.2"}, timeout=10.0)
        return
    t = opts.target if opts.target is not None else DEFAULT_TARGET[procedure]
    msg: dict[str, Any] = {"type": "set_target"}
    if isinstance(t, str):
        msg["name"] = t
    else:
        msg["mri"] = [float(v) for v in t]
    await c.request(msg, timeout=30.0)


async def _try_stored(c: StubClient, step: str) -> bool:
    try:
        await c.request({"type": "workflow_advance", "step": step})
    except StubError as e:
        if e.code != "wrong_step":
            raise
        return False
    return True


async def run_procedure(
    c: StubClient,
    procedure: str,
    *,
    options: Options | None = None,
    say: Callable[[str], None] = print,
    start: bool = True,
) -> dict[str, Any]:
    """Play ``procedure`` (tms | femoroplasty) to its end; the last workflow state. ``start``
    false: continue the workflow the daemon has (e.g. one resumed after a restart)."""
    opts = options or Options()
    await calibrate.ensure_lease(c)
    await c.subscribe("execution")
    if start:
        if opts.target is not None or opts.aim is not None:
            # a target already set would count at once when the workflow reaches that step
            await c.request({"type": "clear_target"}, timeout=30.0)
        st = await c.request({"type": "workflow_start", "procedure": procedure})
    else:
        st = await workflow(c)
    say(f"workflow {st['workflow']}: {st['procedure']}, {len(st['steps']) - 1} steps")
    preview: dict[str, Any] | None = None
    seen = 0
    headset: asyncio.Task[None] | None = None
    try:
        while st["step"] not in ("done", "aborted"):
            step = st["step"]
            if step in IN_SCENE and headset is None:
                headset = asyncio.ensure_future(stand_in_scene(c, await patient_in_w(c)))
                await asyncio.sleep(0.5)  # the daemon's avatar of the operator is fresh
            st, preview, seen = await _step(c, procedure, opts, say, st, preview, seen)
    finally:
        if headset is not None:
            headset.cancel()
            with contextlib.suppress(asyncio.CancelledError, ConnectionError):
                await headset
    say(f"[{st['step']}] {st['next']}")
    return st


async def _step(
    c: StubClient,
    procedure: str,
    opts: Options,
    say: Callable[[str], None],
    st: dict[str, Any],
    preview: dict[str, Any] | None,
    seen: int,
) -> tuple[dict[str, Any], dict[str, Any] | None, int]:
    """Play the current step; the workflow's state once it has left it (or, after planning
    again for a preview that was not ours, as it is now)."""
    step = st["step"]
    say(f"[{step}] {st['next']}")
    if step in ("hmd_calibration", "clicker_calibration", "patient_registration") or (
        step == "robot_registration"
    ):
        if opts.use_stored and await _try_stored(c, step):
            say("  accepted the stored result")
        else:
            r = await _calibration(c, step, opts, say)
            say("  " + calibrate.describe(r).replace("\n", "\n  "))
    elif step == "target":
        await _set_target(c, procedure, opts)
    elif step == "instrument_preview":
        await c.request({"type": "workflow_advance", "step": step})
    elif step == "plan":
        await asyncio.sleep(PLAN_SETTLE_S)  # after a stop: the robot brakes to rest first
        preview = await planning.plan(c, target="navigation")
        say("  " + planning.describe_trajectory(preview).replace("\n", "\n  "))
    elif step in ("trajectory_preview", "confirm"):
        if preview is None or preview["plan_id"] != st.get("plan_id"):
            # not a preview of ours (another client's, or before a restart): plan again
            preview = await planning.plan(c, target="navigation")
            say("  " + planning.describe_trajectory(preview).replace("\n", "\n  "))
            return await workflow(c), preview, seen
        # the planner re-checks the plan against the scene now, in its worker processes
        # (a worker's first check loads the scene): longer than a joint move's confirm
        try:
            started = await c.request(
                {
                    "type": "confirm_execute",
                    "plan_id": preview["plan_id"],
                    "lease_generation": preview["lease_generation"],
                },
                timeout=CONFIRM_TIMEOUT_S,
            )
        except StubError as e:
            # refused by the re-check at confirm (e.g. the robot was still braking when it was
            # planned): the plan is refused and the workflow goes back to plan by itself
            if e.code != "refused" or (await workflow(c))["step"] != "plan":
                raise
            say(f"  confirm refused: {e.message}: planning again")
            return await workflow(c), None, seen
        say(f"  confirmed: executing {started['plan_id']} ({started['duration_s']:.2f} s)")
    elif step == "execute":
        final = await motion.follow(c, st["plan_id"], timeout=opts.step_timeout_s)
        say(f"  motion {final['state']}" + (f": {final['message']}" if final["code"] else ""))
        corr = final.get("correction")
        if corr and corr.get("residual_mm") is not None:
            say(
                f"  correction: {corr['steps']} move(s) of at most {corr['max_steps']}, residual "
                f"{corr['residual_mm']:.2f} mm / {corr['residual_deg']:.2f} deg (tracker)"
            )
    st = await _until_step_leaves(c, step, opts.step_timeout_s)
    for r in st["completed"][seen:]:
        say(f"  done {describe_result(r)}")
    return st, preview, len(st["completed"])


CALIBRATION_ATTEMPTS = 3


async def _calibration(
    c: StubClient, step: str, opts: Options, say: Callable[[str], None]
) -> dict[str, Any]:
    """One calibration run; again (up to 3 times in all) when the daemon refuses it for what a
    busy machine causes: too few HMD readings paired in time, a robot pose's motion stopped or
    its confirm refused (the robot state late by a few milliseconds)."""
    for attempt in range(1, CALIBRATION_ATTEMPTS + 1):
        try:
            return await _one_run(c, step, opts, attempt)
        except StubError as e:
            if attempt == CALIBRATION_ATTEMPTS or e.code not in ("degenerate_input", "refused"):
                raise
            say(f"  {e.code}: {e.message}: running it again")
            await asyncio.sleep(0.5)
    raise AssertionError("unreachable")


async def _one_run(c: StubClient, step: str, opts: Options, attempt: int) -> dict[str, Any]:
    if step == "hmd_calibration":
        seconds = opts.hmd_seconds * attempt  # more readings when too few were paired
        return await calibrate.calibrate_hmd(c, seconds=seconds, seed=opts.seed + 10 * attempt)
    if step == "clicker_calibration":
        return await calibrate.calibrate_pivot(c, poses=opts.pivot_poses, seed=opts.seed + 1)
    if step == "patient_registration":
        return await calibrate.register_patient(
            c, points=opts.surface_points, seed=opts.seed + 2, auto=True
        )
    return await calibrate.register_robot(c)
