"""The paper's medical instrument placement experiment (10 trials per use case), in simulation.

Each trial is one whole procedure on a fresh ``ramsd`` with every device simulated, played over
the protocol by the stub client exactly as ``rams-stub procedure tms|femoroplasty`` plays it:
HMD calibration, clicker (pivot) calibration, patient registration (fiducials digitised with the
clicker tip, then traced surface points: ICP), robot registration (hand-eye and robot-world from
robot poses the daemon proposes and executes), the target, the instrument preview, the plan with
the operator's avatar in the scene, its confirmed execution and the final tracker-based
correction (the tool marker measured against the goal, corrected in bounded moves). Every
trial draws new tracker noise (a fresh simulator seed) and new fiducial and surface samples. At
rest, the instrument's pose is compared with the simulated truth (angle-axis rotation, Euclidean
translation, at the TCP):

- **placement** (the paper's figure: the placed instrument against the planned pose, both in the
  tracker's frame): the true TCP against the goal as the daemon holds it in the tracker's frame
  (``N <- O_head`` measured, ``O_head <- MRI`` registered, ``MRI <- instrument_target``); after
  the correction it holds the tool marker's hand-eye calibration error and the tracker's noise
  (the robot-base registration cancels);
- **total**: the true TCP against the target on the true anatomy (adds the patient
  registration's error, which no tracker measurement of the instrument can see);
- **corr** (correction): how far the correction moved the TCP from the plan's last joints
  (0 when the first measurement was within the correction's tolerance).

Printed beside the paper's TMS 1.88 +- 1.21 mm / 0.51 +- 0.51 deg and femoroplasty
1.48 +- 0.53 mm / 0.42 +- 0.31 deg, with the simulators' noise model, and a sensitivity table:
the tracker's noise x1, x2, x4 (fewer trials per row). Target: placement mean below 1 mm and
0.3 deg for both use cases.

    python bench/accuracy_placement.py [--quick] [--trials 10] [--sensitivity-trials 3]

``--quick``: one TMS and one femoroplasty trial with short captures, no sensitivity rows. Even
so it takes about a minute (two whole procedures, each with its robot registration and motion),
over the project's 30 s for a quick benchmark: a trial shorter than a procedure would not measure
the placement this experiment is about.
The last line of stdout is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import dataclasses
import json
import logging
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from clients.unity_stub import procedure  # noqa: E402
from clients.unity_stub.client import StubClient, StubError  # noqa: E402
from devices.iiwa.messages import SessionState  # noqa: E402
from devices.iiwa.simulator import SimConfig as IiwaSimConfig  # noqa: E402
from devices.ndi.simulator import SimConfig as NdiSimConfig  # noqa: E402
from server.app import Daemon  # noqa: E402
from server.calibration import pose_error  # noqa: E402
from server.config import load_config  # noqa: E402
from server.planning.robot import Kinematics  # noqa: E402

PAPER = {
    "tms": {"translation_mm": (1.88, 1.21), "rotation_deg": (0.51, 0.51)},
    "femoroplasty": {"translation_mm": (1.48, 0.53), "rotation_deg": (0.42, 0.31)},
}
TARGET = {"translation_mm": 1.0, "rotation_deg": 0.3}
USES = ("tms", "femoroplasty")


class Progress:
    """The procedure's lines as progress: each step's announcement (``[step] ...``, first line,
    shortened) with the seconds since the trial began; every line with ``--verbose``."""

    def __init__(self, verbose: bool) -> None:
        self.verbose = verbose
        self.t0 = time.monotonic()

    def __call__(self, line: str) -> None:
        if self.verbose or line.startswith("["):
            text = line if self.verbose else line.splitlines()[0][:72]
            print(f"    {time.monotonic() - self.t0:6.1f} s  {text}", flush=True)


FLE_MM = 1.0  # the stub's fiducial localisation error (rams-stub calibrate register --fle-mm)

FULL = procedure.Options(hmd_seconds=4.0, pivot_poses=15, surface_points=80)
QUICK = procedure.Options(hmd_seconds=2.0, pivot_poses=8, surface_points=40)
QUICK_CONFIG: dict[str, Any] = {
    "services.calibration.robot_poses": 4,
    "services.calibration.robot_settle_s": 0.1,
    "services.calibration.surface_min_points": 20,
    "services.calibration.pivot_min_samples": 8,
}


def measure(d: Daemon, plan_id: str) -> dict[str, float]:
    """The three errors of the instrument at rest (mm, deg), from the simulated truth."""
    w = d.world
    assert w is not None
    inst = d.services["navigation"].instrument  # type: ignore[attr-defined]
    T_flange_tcp = np.asarray(inst.T_flange_tcp)
    kin = Kinematics()
    plan = d.services["execution"].lifecycle.plan(plan_id)  # type: ignore[attr-defined]
    tool_base = kin.fk(w.joint_positions()) @ T_flange_tcp
    tool_N = w.T_N_robot_base @ tool_base  # where the instrument truly is, tracker frame
    goal_N = d.frames.get("N", "instrument_target").T  # the goal as the daemon holds it
    T_MRI_goal = d.frames.get("MRI", "instrument_target").T
    true_goal_N = w.T_N_MRI() @ T_MRI_goal
    planned = kin.fk(plan.trajectory.positions[-1]) @ T_flange_tcp
    out: dict[str, float] = {}
    for name, (A, B) in {
        "placement": (goal_N, tool_N),
        "total": (true_goal_N, tool_N),
        "corr": (planned, tool_base),
    }.items():
        e = pose_error(A, B)
        out[f"{name}_mm"] = float(e.translation[0]) * 1e3
        out[f"{name}_deg"] = math.degrees(float(e.rotation[0]))
    return out


async def at_rest(d: Daemon, timeout: float = 30.0) -> None:
    w = d.world
    assert w is not None
    last = np.asarray(w.joint_positions())
    still, end = 0, time.monotonic() + timeout
    while still < 10:
        await asyncio.sleep(0.02)
        now = np.asarray(w.joint_positions())
        still = still + 1 if np.max(np.abs(now - last)) < 1e-7 else 0
        last = now
        if time.monotonic() > end:
            raise TimeoutError("the robot did not come to rest")


async def until(ok: Any, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not ok():
        if time.monotonic() > end:
            raise TimeoutError(f"no {what} within {timeout:g} s")
        await asyncio.sleep(0.05)


def robot_ready(d: Daemon) -> bool:
    iiwa = d.devices.get("iiwa")
    latest = getattr(iiwa, "latest", None)
    st = latest() if callable(latest) else None
    return (
        st is not None
        and st.snapshot.session_state == SessionState.COMMANDING_ACTIVE
        and d.frames.edge("N", "O_head") is not None
        and d.frames.edge("N", "O_tool") is not None
    )


async def trial(
    use: str, seed: int, noise_x: float, quick: bool, data_dir: Path, verbose: bool = False
) -> dict[str, float]:
    cfg: dict[str, Any] = {
        "server.port": 0,
        "data_dir": str(data_dir),
        "devices.iiwa.mode": "simulated",
        "devices.ndi.mode": "simulated",
        "devices.clicker.mode": "off",  # the simulated clicker is moved over the protocol
        "devices.ndi.sim.seed": seed,
        "devices.ndi.sim.noise_mm": NdiSimConfig().noise_rms_m * 1e3 * noise_x,
        "services.navigation.procedure": use,
        **(QUICK_CONFIG if quick else {}),
    }
    d = Daemon(load_config(None, cfg))
    await d.start()
    try:
        await until(lambda: robot_ready(d), 60.0, "commanding robot with both markers tracked")
        opts = QUICK if quick else FULL
        opts = dataclasses.replace(opts, seed=seed)
        async with StubClient(port=d.port, name="bench", role="operator", keepalive_s=0.2) as op:
            st = await procedure.run_procedure(op, use, options=opts, say=Progress(verbose))
        if st["step"] != "done":
            raise RuntimeError(f"the {use} procedure ended at {st['step']}")
        await at_rest(d)
        return measure(d, str(d.services["workflow"].workflow.plan_id))  # type: ignore[attr-defined]
    finally:
        await d.stop()


class Recent(logging.Handler):
    """The daemon's last warnings, shown when a trial fails (the bench prints errors only)."""

    def __init__(self, keep: int = 12) -> None:
        super().__init__(logging.WARNING)
        self.lines: collections.deque[str] = collections.deque(maxlen=keep)

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(f"{record.levelname.lower()} {record.name}: {record.getMessage()}"[:300])


RECENT = Recent()


async def attempt(
    use: str, seed: int, noise_x: float, quick: bool, data_dir: Path, verbose: bool = False
) -> dict[str, float] | str:
    """One trial's errors, or why it failed (a procedure that did not complete is a result of
    the experiment too: it is counted, not hidden)."""
    RECENT.lines.clear()
    try:
        return await trial(use, seed, noise_x, quick, data_dir, verbose)
    except (TimeoutError, RuntimeError, StubError) as e:
        why = f"{type(e).__name__}: {e}".strip()
        print(f"  trial failed ({use}, seed {seed}, tracker noise x{noise_x:g}): {why}")
        for line in RECENT.lines:
            print(f"    {line}")
        return why


def stats(rows: list[dict[str, float]], key: str) -> tuple[float, float]:
    if not rows:
        return math.nan, math.nan
    a = np.array([r[key] for r in rows])
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def fmt(ms: tuple[float, float], digits: int = 2) -> str:
    return f"{ms[0]:.{digits}f} +- {ms[1]:.{digits}f}"


async def run(args: argparse.Namespace) -> dict[str, Any]:
    trials = 1 if args.quick else args.trials
    results: dict[str, list[dict[str, float]]] = {u: [] for u in USES}
    failed: dict[str, list[str]] = {u: [] for u in USES}
    seed = 1000
    with tempfile.TemporaryDirectory(prefix="accuracy-placement-") as tmp:
        print(f"{'use':<14}{'trial':>6}{'placement mm':>14}{'deg':>8}{'total mm':>10}{'deg':>8}"
              f"{'corr mm':>10}{'deg':>8}{'s':>7}")  # fmt: skip
        for use in USES:
            for k in range(trials):
                seed += 1
                t0 = time.monotonic()
                r = await attempt(
                    use, seed, 1.0, args.quick, Path(tmp) / f"{use}-{k}", args.verbose
                )
                if isinstance(r, str):
                    failed[use].append(r)
                    continue
                results[use].append(r)
                print(f"{use:<14}{k + 1:>6}{r['placement_mm']:>14.3f}{r['placement_deg']:>8.3f}"
                      f"{r['total_mm']:>10.3f}{r['total_deg']:>8.3f}{r['corr_mm']:>10.3f}"
                      f"{r['corr_deg']:>8.3f}{time.monotonic() - t0:>7.1f}")  # fmt: skip
        sensitivity: list[dict[str, Any]] = []
        if not args.quick and args.sensitivity_trials > 0:
            for x in (2.0, 4.0):
                for use in USES:
                    rows: list[dict[str, float]] = []
                    lost: list[str] = []
                    for k in range(args.sensitivity_trials):
                        seed += 1
                        r = await attempt(use, seed, x, False, Path(tmp) / f"{use}-x{x:g}-{k}")
                        if isinstance(r, str):
                            lost.append(r)
                        else:
                            rows.append(r)
                    sensitivity.append({"use": use, "tracker_x": x, "rows": rows, "failed": lost})
                    print(f"  (sensitivity: {use} at tracker noise x{x:g} done)")
    return {"results": results, "failed": failed, "sensitivity": sensitivity, "trials": trials}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one short trial per use case")
    ap.add_argument("--trials", type=int, default=10, help="trials per use case")
    ap.add_argument("--sensitivity-trials", type=int, default=3, help="trials per noise row")
    ap.add_argument("--verbose", action="store_true", help="print every line of each procedure")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    logging.getLogger("ramsd").setLevel(logging.WARNING)
    logging.getLogger("ramsd").addHandler(RECENT)
    for h in logging.getLogger().handlers:  # the console still shows errors only
        h.setLevel(logging.ERROR)
    sys.stdout.reconfigure(line_buffering=True)  # type: ignore[union-attr]  # rows as they come
    nd = NdiSimConfig()
    print("Noise model (the simulators'):")
    print(f"  tracker: {nd.noise_rms_m * 1e3:.2f} mm RMS per marker position, rotation the same"
          f" levered over 0.1 m ({math.degrees(nd.noise_rms_m / 0.1):.3f} deg RMS)")  # fmt: skip
    print(f"  fiducials digitised with {FLE_MM:.1f} mm FLE; surface points traced with the"
          " calibrated clicker tip (the tracker's noise)")  # fmt: skip
    print(f"  robot: measured joints +- {IiwaSimConfig().position_noise:g} rad; the simulated"
          " controller follows the commanded joints exactly")  # fmt: skip
    print()
    t0 = time.monotonic()
    with contextlib.suppress(ImportError):
        import uvloop

        asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
    out = asyncio.run(run(args))
    res: dict[str, list[dict[str, float]]] = out["results"]
    failed: dict[str, list[str]] = out["failed"]
    print()
    done = ", ".join(f"{u} {len(res[u])}/{out['trials']}" for u in USES)
    print(f"Placement error over the completed trials ({done}; mean +- sd)")
    print(f"{'':<40}{'translation mm':>18}{'rotation deg':>18}")
    summary: dict[str, Any] = {}
    ok = True
    for use in USES:
        p = PAPER[use]
        t, r = stats(res[use], "placement_mm"), stats(res[use], "placement_deg")
        tt, tr = stats(res[use], "total_mm"), stats(res[use], "total_deg")
        print(f"{use + ': paper (Ai et al., measured)':<40}{fmt(p['translation_mm']):>18}"
              f"{fmt(p['rotation_deg']):>18}")  # fmt: skip
        print(f"{use + ': ours, placement':<40}{fmt(t, 3):>18}{fmt(r, 3):>18}")
        print(f"{use + ': ours, against the true anatomy':<40}{fmt(tt, 3):>18}{fmt(tr, 3):>18}")
        for why in failed[use]:
            print(f"{use + ': failed trial':<40}{why}")
        met = t[0] < TARGET["translation_mm"] and r[0] < TARGET["rotation_deg"]
        ok = ok and met and not failed[use]  # a failed procedure fails the experiment
        summary[use] = {
            "completed": len(res[use]),
            "failed": failed[use],
            "translation_mm": [round(t[0], 4), round(t[1], 4)],
            "rotation_deg": [round(r[0], 4), round(r[1], 4)],
            "total_translation_mm": [round(tt[0], 4), round(tt[1], 4)],
            "total_rotation_deg": [round(tr[0], 4), round(tr[1], 4)],
            "ratio": round(t[0] / p["translation_mm"][0], 4),  # ours / the paper's
        }
    print(f"target: placement mean below {TARGET['translation_mm']} mm and "
          f"{TARGET['rotation_deg']} deg, every trial completed -> "
          f"{'met' if ok else 'NOT met'}")  # fmt: skip
    sens = []
    if out["sensitivity"]:
        print()
        print("Sensitivity (placement, mean over the row's trials)")
        print(f"{'use':<14}{'tracker noise':>14}{'mm':>10}{'deg':>10}{'completed':>11}")
        base = {
            u: (stats(res[u], "placement_mm")[0], stats(res[u], "placement_deg")[0]) for u in USES
        }
        for u in USES:
            n = f"{len(res[u])}/{out['trials']}"
            print(f"{u:<14}{'x1':>14}{base[u][0]:>10.3f}{base[u][1]:>10.3f}{n:>11}")
        for row in out["sensitivity"]:
            m, g = stats(row["rows"], "placement_mm")[0], stats(row["rows"], "placement_deg")[0]
            n = f"{len(row['rows'])}/{len(row['rows']) + len(row['failed'])}"
            x = "x" + format(row["tracker_x"], "g")
            print(f"{row['use']:<14}{x:>14}{m:>10.3f}{g:>10.3f}{n:>11}")
            sens.append({"use": row["use"], "tracker_x": row["tracker_x"],
                         "translation_mm": round(m, 4), "rotation_deg": round(g, 4),
                         "completed": len(row["rows"]), "failed": row["failed"]})  # fmt: skip
    print(f"({time.monotonic() - t0:.0f} s)")
    print(
        json.dumps(
            {
                "bench": "accuracy_placement",
                "ok": bool(ok),
                "trials": out["trials"],
                **summary,
                "paper": PAPER,
                "sensitivity": sens,
                "noise": {"tracker_rms_mm": nd.noise_rms_m * 1e3, "fle_mm": FLE_MM},
                "budget": TARGET,
                "ratio": summary["tms"]["ratio"],
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
