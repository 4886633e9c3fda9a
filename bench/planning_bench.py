"""Planning benchmark: IK + planning + time parameterization for a fixed suite of placements.

Suite (server/planning/scenarios.py): TMS coil placements on scalp targets spread over a head in
front of the robot, and femoroplasty drill placements on a femur on the table, each with the
operator standing at three positions (torso, head and arms as capsules and a sphere). Every
problem starts at the same home configuration and runs the whole two-stage pipeline (IK of the
final and pre-placement poses, OMPL RRTConnect transfer, straight Cartesian approach, TOPP-RA at
speed factor 0.2, dense re-check). Success = a plan within 1 s.

Peer: the same pipeline with every collision query answered by python-fcl from Python (Pinocchio
still places the shapes; one fcl call per pair, distance for padded pairs). ratio = peer median /
our median. Budget: 100 % success and a median (wall clock) under 50 ms; the median process CPU
time is printed too, for runs on a loaded machine. The anatomy model (triangle mesh vs
its convex hull) is measured too.

Event-loop lag: the whole suite planned again the way the daemon's planning service does it, from
an asyncio loop (uvloop when installed) through ``server.workers.WorkerPool(size=2)`` with the
service's own job (``server.services.planning.plan_job``: the scene registered once per worker
from a file, the plan, the preview with link poses and clearances, the wire model), two problems
at a time, while the loop samples the overshoot of ``asyncio.sleep(1 ms)`` (the measurement of
``bench/loop_lag_bench.py``). The operator's shapes are built before the measurement, as the
daemon has them ready (its avatar thread computes them), and the loop's start-up heap is frozen
out of the collector's way as ``ramsd`` freezes its own. Budget: lag p99 < 1 ms. For contrast,
a few of the same jobs in a thread of the loop (OMPL's solve() holds the GIL). The last stdout
line is one JSON object.

    python bench/planning_bench.py [--quick]
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import fcl
import numpy as np
import pinocchio as pin

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from loop_lag_bench import lag_while

from server.planning import scenarios as S
from server.planning.errors import PlanningError
from server.planning.placement import plan_placement
from server.planning.robot import Kinematics, joint_vector, planning_limits
from server.planning.scene import CollisionScene
from server.planning.scene_spec import OperatorShape, SceneSpec

BUDGET_MEDIAN_MS = 50.0
SUCCESS_WITHIN_S = 1.0
BUDGET_LAG_P99_MS = 1.0


class FclScene(CollisionScene):
    """The same scene, collision and distance queries through python-fcl pair by pair."""

    def __init__(self, spec: SceneSpec) -> None:
        super().__init__(spec)
        self._fcl = [self._to_fcl(o.geometry) for o in self.geom_model.geometryObjects]
        self._pairs = [(p.first, p.second) for p in self.geom_model.collisionPairs]

    def _to_fcl(self, g: object) -> fcl.CollisionObject:
        import coal

        if isinstance(g, coal.Capsule):
            geom = fcl.Capsule(g.radius, 2 * g.halfLength)
        elif isinstance(g, coal.Sphere):
            geom = fcl.Sphere(g.radius)
        elif isinstance(g, coal.Box):
            geom = fcl.Box(*(2 * np.asarray(g.halfSide)))
        elif isinstance(g, coal.Cylinder):
            geom = fcl.Cylinder(g.radius, 2 * g.halfLength)
        elif isinstance(g, coal.BVHModelBase):
            mesh = self.spec.anatomy
            assert mesh is not None
            geom = fcl.BVHModel()
            geom.beginModel(len(mesh.vertices), len(mesh.faces))
            geom.addSubModel(mesh.vertices, mesh.faces)
            geom.endModel()
        else:  # coal.Convex: the anatomy's (reduced) convex hull, the same points as ours
            from scipy.spatial import ConvexHull

            pts = np.asarray(g.points(), dtype=np.float64)  # type: ignore[attr-defined]
            hull = ConvexHull(pts)
            faces = np.column_stack([np.full(len(hull.simplices), 3), hull.simplices]).ravel()
            geom = fcl.Convex(pts, len(hull.simplices), faces.astype(np.int64))
        return fcl.CollisionObject(geom, fcl.Transform())

    def set_operator(self, shapes: list[OperatorShape] | tuple[OperatorShape, ...]) -> None:
        super().set_operator(shapes)
        if hasattr(self, "_fcl"):
            for gid, _ in self._operator_slots:
                self._fcl[gid] = self._to_fcl(self.geom_model.geometryObjects[gid].geometry)

    def _place(self, q: np.ndarray) -> None:
        pin.updateGeometryPlacements(self.model, self.data, self.geom_model, self.geom_data, q)
        for obj, M in zip(self._fcl, self.geom_data.oMg, strict=True):
            obj.setTransform(fcl.Transform(M.rotation, M.translation))

    def is_valid(self, q: np.ndarray) -> bool:
        self._place(q)
        active = self.geom_data.activeCollisionPairs
        for k, (a, b) in enumerate(self._pairs):
            if not active[k]:
                continue
            margin = self.geom_data.collisionRequests[k].security_margin
            oa, ob = self._fcl[a], self._fcl[b]
            if margin > 0:
                if fcl.distance(oa, ob, fcl.DistanceRequest(), fcl.DistanceResult()) < margin:
                    return False
            elif fcl.collide(oa, ob, fcl.CollisionRequest(), fcl.CollisionResult()):
                return False
        return True

    def in_collision(self, q: np.ndarray) -> bool:  # type: ignore[override]
        return not self.is_valid(joint_vector(q))

    def min_clearance(self, q: np.ndarray, anatomy: bool = True) -> float:  # type: ignore[override]
        self._place(joint_vector(q))
        active = self.geom_data.activeCollisionPairs
        best = float("inf")
        for k in self._obstacle_pairs if anatomy else self._primitive_pairs:
            if active[k]:
                a, b = self._pairs[k]
                d = fcl.distance(
                    self._fcl[a], self._fcl[b], fcl.DistanceRequest(), fcl.DistanceResult()
                )
                best = min(best, d)
        return best


def problems(quick: bool) -> list[tuple[str, str, np.ndarray, str]]:
    """(kind, target name, T_base_tcp, operator position); --quick: every 4th target direction."""
    stride = 4 if quick else 1
    tms, femur = S.tms_targets(stride=stride), S.femur_targets(stride=stride)
    out = []
    for pos in S.OPERATOR_POSITIONS:
        out += [("tms", t.name, t.T_base_tcp, pos) for t in tms]
        out += [("femur", t.name, t.T_base_tcp, pos) for t in femur]
    return out


def run(suite: list, scene_cls: type[CollisionScene], model: str | None = None) -> dict:
    """Plan every problem; ``model`` forces the anatomy model (default: the scenario's choice)."""
    lim = planning_limits()
    kin = Kinematics()
    scenes: dict[str, CollisionScene] = {}
    times, cpu, ok, fails = [], [], 0, []
    for kind, name, T, pos in suite:
        key = f"{kind}"
        if key not in scenes:
            make = S.tms_spec if kind == "tms" else S.femur_spec
            spec = make() if model is None else make(model)  # type: ignore[arg-type]
            scenes[key] = scene_cls(spec)
        scene = scenes[key]
        scene.set_operator(S.operator_at(pos))
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            plan_placement(scene, T, S.Q_HOME, lim, kin=kin)
            dt = time.perf_counter() - t0
            ok += dt <= SUCCESS_WITHIN_S
            if dt > SUCCESS_WITHIN_S:
                fails.append((kind, name, pos, f"took {dt:.2f} s"))
        except PlanningError as e:
            dt = time.perf_counter() - t0
            fails.append((kind, name, pos, f"{e.code}: {e}"[:100]))
        times.append(dt)
        cpu.append(time.process_time() - c0)
    t = np.array(times) * 1e3
    return {
        "n": len(suite),
        "success": ok / len(suite),
        "median_ms": float(np.median(t)),
        "p90_ms": float(np.percentile(t, 90)),
        "cpu_median_ms": float(np.median(cpu) * 1e3),
        "fails": fails,
    }


def check_cost(model: str, n: int = 3000) -> float:
    """µs per state-validity check on the TMS scene (operator on the left)."""
    scene = CollisionScene(S.tms_spec(model))  # type: ignore[arg-type]
    scene.set_operator(S.operator_at("left"))
    lim = planning_limits()
    Q = np.random.default_rng(0).uniform(lim.q_min, lim.q_max, size=(n, 7))
    t0 = time.perf_counter()
    for q in Q:
        scene.is_valid(q)
    return (time.perf_counter() - t0) / n * 1e6


async def loop_lag(suite: list, n_thread: int) -> dict[str, Any]:
    """Lag of the loop (ms) while the suite is planned through the worker pool by the planning
    service's job, two at a time; then ``n_thread`` of them in a thread of the loop."""
    import pickle
    from concurrent.futures import ThreadPoolExecutor

    from server.planning.placement import PlacementConfig
    from server.services import planning as svc
    from server.workers import WorkerPool

    tmp = Path(tempfile.mkdtemp(prefix="planning-bench-"))
    refs = {}
    for kind, make in (("tms", S.tms_spec), ("femur", S.femur_spec)):
        path = tmp / f"{kind}.pickle"
        path.write_bytes(pickle.dumps(make(), protocol=5))
        refs[kind] = svc.SceneFile(kind, str(path))
    flags = svc.CancelFlags()
    cfg = PlacementConfig()
    ordered = sorted(suite, key=lambda p: p[0] != "tms")  # one scene switch per worker
    operators = {pos: S.operator_at(pos) for pos in S.OPERATOR_POSITIONS}  # the avatar's, ready
    gc.collect()
    gc.freeze()  # as ramsd does once started (server/cli.py)
    out: dict[str, Any] = {"idle": await lag_while(None, 1.0)}
    pool = WorkerPool(size=2)
    await pool.start()
    try:
        first = ordered[0][0]
        await asyncio.gather(*(pool.run(svc.warm_job, refs[first], 0.3) for _ in range(2)))
        job_ms: list[float] = []
        failed: list[str] = []

        async def one(kind: str, name: str, T: np.ndarray, pos: str) -> None:
            t0 = time.perf_counter()
            try:
                await pool.run(
                    svc.plan_job,
                    refs[kind],
                    T,
                    S.Q_HOME,
                    operators[pos],
                    cfg,
                    flags.take(),
                    0.1,
                    12,
                    "tms" if kind == "tms" else "femoroplasty",
                )
            except PlanningError as e:
                failed.append(f"{kind} {name} {pos}: {e.code}")
            job_ms.append((time.perf_counter() - t0) * 1e3)

        async def all_in_pool() -> None:
            sem = asyncio.Semaphore(2)

            async def limited(p: tuple) -> None:
                async with sem:
                    await one(*p)

            await asyncio.gather(*(limited(p) for p in ordered))

        out["pool"] = await lag_while(all_in_pool, 0.0)
        out["job_ms"] = np.asarray(job_ms)
        out["failed"] = failed
    finally:
        await pool.close()
    loop = asyncio.get_running_loop()
    with ThreadPoolExecutor(1) as ex:

        async def in_thread() -> None:
            for kind, _, T, pos in ordered[:n_thread]:
                await loop.run_in_executor(
                    ex,
                    svc.plan_job,
                    refs[kind],
                    T,
                    S.Q_HOME,
                    operators[pos],
                    cfg,
                    flags.take(),
                    0.1,
                    12,
                    "tms" if kind == "tms" else "femoroplasty",
                )

        out["thread"] = await lag_while(in_thread, 0.0)
    flags.close()
    gc.unfreeze()  # objects freed at exit as usual (nanobind reports the ones that are not)
    for f in tmp.iterdir():
        f.unlink()
    tmp.rmdir()
    return out


def run_loop_lag(suite: list, n_thread: int) -> dict[str, Any]:
    try:
        import uvloop

        return uvloop.run(loop_lag(suite, n_thread))
    except ImportError:
        return asyncio.run(loop_lag(suite, n_thread))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a quarter of the targets (< 30 s)")
    args = ap.parse_args()
    suite = problems(args.quick)
    n_tms = sum(1 for p in suite if p[0] == "tms")
    print(f"anatomy: head {S.anatomy_source('head')}, femur {S.anatomy_source('femur')}")
    print(f"suite: {n_tms} TMS + {len(suite) - n_tms} femoroplasty problems (3 operator positions)")
    run(suite[:2], CollisionScene)  # warm-up: imports, OMPL and toppra first calls
    ours = run(suite, CollisionScene)
    tms_suite = [p for p in suite if p[0] == "tms"]
    femur_suite = [p for p in suite if p[0] == "femur"]
    n_cmp = 6 if args.quick else None  # the mesh/hull comparison on a few problems in --quick
    by_kind = {
        (k, m): run(sub[:n_cmp], CollisionScene, m)
        for k, sub in (("tms", tms_suite), ("femur", femur_suite))
        for m in ("mesh", "hull")
    }
    # --quick: the peer on a third of the TMS problems only (on a femur mesh python-fcl's padded
    # distance queries take seconds per problem)
    peer_suite = suite if not args.quick else tms_suite[::3]
    peer = run(peer_suite, FclScene)
    ours_same = run(peer_suite, CollisionScene) if args.quick else ours
    cost = {m: check_cost(m, 1000 if args.quick else 3000) for m in ("mesh", "hull")}
    lag = run_loop_lag(suite, 4 if args.quick else 12)
    lag_p99 = {k: float(np.percentile(lag[k], 99)) for k in ("idle", "pool", "thread")}

    rows = [
        (f"coal GeometryModel ({S.TMS_ANATOMY_MODEL}/{S.FEMUR_ANATOMY_MODEL})", ours),
        *((f"  {k}, anatomy {m}", r) for (k, m), r in by_kind.items()),
        (f"python-fcl peer ({len(peer_suite)} problems)", peer),
    ]
    print(f"{'checker':<34} {'n':>4} {'success':>8} {'median ms':>10} {'p90 ms':>8} {'cpu ms':>7}")
    for name, r in rows:
        n, succ, med, p90, c = r["n"], r["success"], r["median_ms"], r["p90_ms"], r["cpu_median_ms"]
        print(f"{name:<34} {n:>4} {succ:>8.1%} {med:>10.1f} {p90:>8.1f} {c:>7.1f}")
    print(f"state check: mesh {cost['mesh']:.1f} µs, hull {cost['hull']:.1f} µs (TMS scene)")
    for f in ours["fails"][:10]:
        print("  fail:", *f)
    jm = lag["job_ms"]
    print(
        f"event-loop lag, sleep(1 ms) overshoot while {len(jm)} plans ran through the worker pool "
        f"(service job, 2 at a time; job round trip median {np.median(jm):.1f} ms, "
        f"{len(lag['failed'])} failed):"
    )
    print(f"  {'phase':<22} {'samples':>8} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}")
    phases = (("idle", "idle loop"), ("pool", "worker pool"), ("thread", "thread (contrast)"))
    for k, label in phases:
        a = lag[k]
        print(
            f"  {label:<22} {len(a):>8} {np.percentile(a, 50):>8.3f} {lag_p99[k]:>8.3f} "
            f"{a.max():>8.3f}"
        )
    for f in lag["failed"][:5]:
        print("  fail (pool):", f)
    ratio = peer["median_ms"] / ours_same["median_ms"]
    ok = (
        ours["success"] == 1.0
        and ours["median_ms"] < BUDGET_MEDIAN_MS
        and lag_p99["pool"] < BUDGET_LAG_P99_MS
    )
    print(
        json.dumps(
            {
                "bench": "planning_bench",
                "ok": bool(ok),
                "quick": args.quick,
                "problems": ours["n"],
                "success": ours["success"],
                "median_ms": round(ours["median_ms"], 2),
                "p90_ms": round(ours["p90_ms"], 2),
                "cpu_median_ms": round(ours["cpu_median_ms"], 2),
                **{f"{k}_{m}_median_ms": round(r["median_ms"], 2) for (k, m), r in by_kind.items()},
                "check_us_mesh": round(cost["mesh"], 2),
                "check_us_hull": round(cost["hull"], 2),
                "peer": "python-fcl",
                "peer_success": peer["success"],
                "peer_median_ms": round(peer["median_ms"], 2),
                "loop_lag_p99_ms": round(lag_p99["pool"], 3),
                "loop_lag_idle_p99_ms": round(lag_p99["idle"], 3),
                "loop_lag_thread_p99_ms": round(lag_p99["thread"], 3),
                "pool_jobs": len(lag["job_ms"]),
                "pool_job_median_ms": round(float(np.median(lag["job_ms"])), 2),
                "budget": {
                    "success": 1.0,
                    "median_ms": BUDGET_MEDIAN_MS,
                    "loop_lag_p99_ms": BUDGET_LAG_P99_MS,
                },
                "ratio": round(ratio, 2),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
