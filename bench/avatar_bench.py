"""Avatar benchmark: the per-sample cost of the operator's avatar and of its separation check.

At the headset's rate (60 Hz) the daemon turns each sample (head pose, two hands of 26 joints,
packed as on the wire: decoded and validated as one block by ``hand_rows``) into the avatar
(``avatar_from_hmd``, the chest-yaw filter carried over), expresses it in ``robot_base``
(``transform``) and measures its separation from the robot's eight link capsules
(``minimum_separation``, 8 x 8 pairs). Per sample: median and p99 microseconds of each step
and of their sum. The peer of the separation is python-fcl (``fcl.distance`` per pair, robot
objects built once, the avatar's eight capsules rebuilt per sample since their lengths change);
its distances are compared with ours. A second case re-checks a remaining trajectory: the avatar
against the link capsules at 100 robot states (8 x 800 pairs) in one vectorised call, beside
python-fcl's 6400 calls.

Operator motion: head swaying and turning, wrists on slow circles in front of the chest, open
synthetic hands (seeded). Robot: the iiwa's link capsules (``server.planning.robot``) at random
joint vectors; its base 0.9 m in front of the operator.

Budget: p99 of avatar + transform + separation < 1000 us per sample (the event loop's longest
callback), timed by the thread's CPU time so that other processes on a shared machine inflate
it less (``--wall`` times by the wall clock; the wall-clock total is printed beside).
``ratio`` = python-fcl median / our median for the 8 x 8 separation (how many times faster).
The last stdout line is one JSON object.

Two sections measure what the daemon runs per sample (same clock):

- **service step**: the avatar service's ``compute`` on an ``hmd_pose`` message as the wire
  delivers it (validated ``HmdPose``, packed hands decoded from base64, avatar, transform), the
  work its thread does per headset sample;
- **operator watch**: the execution service's check per avatar update during a placement: the
  robot's link capsules at the measured joints by forward kinematics, then ``watch`` (separation
  8 x 8 and the swept path of the remaining trajectory, 8 x 8M pairs) for a 4 s straight joint
  move kept every 2 cm, at its start (the whole path) and halfway.

    python bench/avatar_bench.py [--quick] [--wall]
"""

from __future__ import annotations

import argparse
import binascii
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol.common import pack_hand
from server import transforms as tf
from server.avatar import (
    HAND_JOINTS,
    Avatar,
    BodyDimensions,
    CapsuleSet,
    HandJoints,
    avatar_from_hmd,
    hand_rows,
    minimum_separation,
    pairwise_distances,
    transform,
)
from server.planning.robot import LINK_CAPSULES, Kinematics, planning_limits

BUDGET_P99_US = 1000.0
RATE = 60.0
UP = np.array([0.0, 1.0, 0.0])


def hand(rng: np.random.Generator, wrist: np.ndarray, along: np.ndarray) -> str:
    """An open hand, packed as on the wire (base64 of 26 x 8 float32)."""
    f = along / np.linalg.norm(along)
    side = np.cross(f, UP)
    side /= np.linalg.norm(side)
    out: dict[str, Any] = {}
    for k, name in enumerate(HAND_JOINTS):
        axial = 0.0 if name == "wrist" else 0.07 if name == "palm" else 0.02 + 0.16 * (k % 5) / 4
        lateral = 0.0 if k < 2 else 0.02 * ((k - 2) // 5 - 2)
        p = wrist + axial * f + lateral * side + rng.normal(0.0, 0.002, 3)
        q = rng.normal(size=4)
        out[name] = (tuple(p), tuple(q / np.linalg.norm(q)), 0.01)
    return pack_hand(out)


def unpacked(packed: str, side: str) -> HandJoints | None:
    """What the hmd service would do with a packed hand: decode the block, validate it once."""
    rows = np.frombuffer(binascii.a2b_base64(packed), dtype="<f4").reshape(len(HAND_JOINTS), 8)
    return hand_rows(rows, side)


def operator_samples(rng: np.random.Generator, n: int) -> list[tuple[np.ndarray, str, str]]:
    samples = []
    for i in range(n):
        t = i / RATE
        yaw = 0.4 * math.sin(0.3 * t)
        R = tf.rot_axis([0, 1, 0], yaw) @ tf.rot_axis([1, 0, 0], -0.3 + 0.1 * math.sin(0.7 * t))
        T = R.copy()
        T[:3, 3] = (0.03 * math.sin(0.5 * t), 1.65, 0.02 * math.cos(0.4 * t))
        c, s = math.cos(1.1 * t), math.sin(1.1 * t)
        wl = np.array([-0.22 + 0.08 * c, 1.15 + 0.08 * s, -0.35])
        wr = np.array([0.22 + 0.08 * s, 1.15 + 0.08 * c, -0.38])
        samples.append(
            (
                T,
                hand(rng, wl, np.array([0.0, 0.0, -1.0])),
                hand(rng, wr, np.array([0.0, 0.0, -1.0])),
            )
        )
    return samples


def robot_capsules(kin: Kinematics, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    poses = kin.link_poses(q)
    a, b, r = [], [], []
    for cap in LINK_CAPSULES:
        T = poses[int(cap.link.split("_")[1])]
        a.append(T[:3, :3] @ np.asarray(cap.a) + T[:3, 3])
        b.append(T[:3, :3] @ np.asarray(cap.b) + T[:3, 3])
        r.append(cap.radius)
    return np.array(a), np.array(b), np.array(r)


def stats(us: list[float]) -> dict[str, float]:
    a = np.asarray(us)
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99))}


def fcl_objects(a: np.ndarray, b: np.ndarray, r: np.ndarray) -> list[Any]:
    import fcl
    from scipy.spatial.transform import Rotation

    objs = []
    for pa, pb, rad in zip(a, b, r, strict=True):
        d = pb - pa
        L = float(np.linalg.norm(d))
        if L < 1e-12:
            objs.append(fcl.CollisionObject(fcl.Sphere(rad), fcl.Transform(np.eye(3), pa)))
            continue
        R = Rotation.align_vectors([d / L], [[0.0, 0.0, 1.0]])[0].as_matrix()
        objs.append(fcl.CollisionObject(fcl.Capsule(rad, L), fcl.Transform(R, 0.5 * (pa + pb))))
    return objs


def fcl_min(human: list[Any], robot: list[Any]) -> tuple[float, np.ndarray]:
    import fcl

    req = fcl.DistanceRequest()
    d = np.empty((len(human), len(robot)))
    for i, h in enumerate(human):
        for j, o in enumerate(robot):
            d[i, j] = fcl.distance(h, o, req, fcl.DistanceResult())
    return float(d.min()), d


def service_step(samples: list[tuple[np.ndarray, str, str]], now: Any, n: int) -> dict[str, float]:
    """The avatar service's per-sample work on validated wire messages."""
    from protocol.messages import HmdPose
    from server.services.avatar import _Job, compute
    from server.services.hmd import HmdSample

    dims = BodyDimensions.for_height(1.75)
    T_base_W = tf.translation(0.9, 0.0, -1.0) @ tf.rot_axis([1, 0, 0], math.pi / 2)
    msgs = []
    for T, left, right in samples[:n]:
        p, q = tf.to_pos_quat(T)
        msgs.append(
            HmdPose.model_validate(
                {
                    "type": "hmd_pose",
                    "stamp": 0.0,
                    "head": {"position": p, "orientation": q, "frame": "W"},
                    "left": {"packed": left},
                    "right": {"packed": right},
                }
            )
        )
    out, prev = [], None
    for i, m in enumerate(msgs):
        job = _Job(HmdSample(m, i / RATE, i / RATE, "bench"), prev, 1.0 / RATE, T_base_W)
        t0 = now()
        done = compute(job, dims)
        out.append((now() - t0) * 1e6)
        prev = done.avatar
    return stats(out)


def watch_step(kin: Kinematics, human: CapsuleSet, now: Any, n: int) -> dict[str, Any]:
    """The execution service's check per avatar update, on a 4 s straight joint move."""
    from server.execution.operator_watch import RobotCapsules, SweptPath, watch
    from server.planning.robot import LINK_CAPSULES

    robot = RobotCapsules.of(
        [(int(c.link.split("_")[1]), c.a, c.b, c.radius, c.link) for c in LINK_CAPSULES]
    )
    q0 = np.array([0.0, 0.5, 0.0, -1.2, 0.0, 0.9, 0.0])
    q1 = np.array([0.6, 0.8, -0.2, -1.0, 0.3, 0.6, 0.4])
    s = np.linspace(0.0, 1.0, 801)  # 5 ms samples
    poses = np.array([kin.link_poses(q0 + k * (q1 - q0)) for k in s])
    path = SweptPath.build(4.0 * s, poses, robot, 0.02)
    out: dict[str, Any] = {"kept": len(path), "dense": len(s), "pad_mm": path.pad * 1000}
    for name, t in (("watch at start", 0.0), ("watch halfway", 2.0)):
        us = []
        for i in range(n):
            q = q0 + (i / n) * (q1 - q0)
            t0 = now()
            current = robot.place(kin.link_poses(q))
            watch(human, current, path, t, 0.1)
            us.append((now() - t0) * 1e6)
        out[name] = stats(us)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer samples (< 30 s)")
    ap.add_argument("--wall", action="store_true", help="time by the wall clock, not CPU time")
    args = ap.parse_args()
    n = 600 if args.quick else 6000
    rng = np.random.default_rng(14)
    dims = BodyDimensions.for_height(1.75)
    samples = operator_samples(rng, n)
    kin = Kinematics()
    lim = planning_limits()
    lo, hi = lim.q_min, lim.q_max
    # W (Y up, -Z forward) -> robot_base (Z up): base 0.9 m in front of the operator, facing them
    T_base_W = tf.translation(0.9, 0.0, -1.0) @ tf.rot_axis([1, 0, 0], math.pi / 2)
    T_base_W = T_base_W @ tf.rot_axis([0, 1, 0], -math.pi / 2)
    qs = rng.uniform(lo, hi, (n, 7))
    robots = [robot_capsules(kin, q) for q in qs]

    t_avatar, t_transform, t_sep, t_total, t_fcl, t_wall = [], [], [], [], [], []
    # thread CPU time: other processes on a shared machine do not count (wall clock beside)
    now = time.perf_counter if args.wall else time.thread_time
    worst_diff = 0.0
    previous: Avatar | None = None
    fcl_every = 10 if args.quick else 30
    for k, (T, left, right) in enumerate(samples):
        a, b, r = robots[k]
        w0 = time.perf_counter()
        t0 = now()
        av = avatar_from_hmd(
            T, unpacked(left, "left"), unpacked(right, "right"), dims, previous, 1.0 / RATE
        )
        t1 = now()
        av_base = transform(av, T_base_W, "robot_base")
        t2 = now()
        human = CapsuleSet.from_shapes(av_base.shapes)
        sep = minimum_separation(human, CapsuleSet.of(a, b, r))
        t3 = now()
        w3 = time.perf_counter()
        previous = av
        t_avatar.append((t1 - t0) * 1e6)
        t_transform.append((t2 - t1) * 1e6)
        t_sep.append((t3 - t2) * 1e6)
        t_total.append((t3 - t0) * 1e6)
        t_wall.append((w3 - w0) * 1e6)
        if k % fcl_every == 0:
            robot_objs = fcl_objects(a, b, r)
            t4 = now()
            human_objs = fcl_objects(human.a, human.b, human.radius)
            _, D = fcl_min(human_objs, robot_objs)
            t_fcl.append((now() - t4) * 1e6)
            apart = sep.distances > 1e-3
            if apart.any():
                worst_diff = max(worst_diff, float(np.abs(D - sep.distances)[apart].max()))

    # a remaining trajectory: the last avatar against 100 robot states at once
    states = min(100, n)
    A = np.concatenate([robots[k][0] for k in range(states)])
    B = np.concatenate([robots[k][1] for k in range(states)])
    Rr = np.concatenate([robots[k][2] for k in range(states)])
    swept = CapsuleSet.of(A, B, Rr)
    reps = 20 if args.quick else 100
    t0 = now()
    for _ in range(reps):
        D_swept = pairwise_distances(human, swept)
    t_swept = (now() - t0) / reps * 1e6
    swept_objs = fcl_objects(A, B, Rr)
    t0 = now()
    human_objs = fcl_objects(human.a, human.b, human.radius)
    _, D_fcl_swept = fcl_min(human_objs, swept_objs)
    t_fcl_swept = (now() - t0) * 1e6
    apart = D_swept > 1e-3
    worst_diff = max(worst_diff, float(np.abs(D_fcl_swept - D_swept)[apart].max()))

    svc = service_step(samples, now, 60 if args.quick else 600)
    wat = watch_step(kin, human, now, 50 if args.quick else 300)

    s_av, s_tr, s_sep, s_tot, s_fcl, s_wall = (
        stats(x) for x in (t_avatar, t_transform, t_sep, t_total, t_fcl, t_wall)
    )
    clock = "wall clock" if args.wall else "thread CPU time"
    print(f"avatar benchmark: {n} headset samples (26 joints per hand), 8 link capsules; {clock}")
    print(f"{'step':<34}{'median us':>12}{'p99 us':>12}")
    for name, s in (
        ("avatar_from_hmd", s_av),
        ("transform to robot_base", s_tr),
        ("separation 8 x 8 (ours)", s_sep),
        ("total per sample", s_tot),
        ("total per sample (wall clock)", s_wall),
        ("separation 8 x 8 (python-fcl)", s_fcl),
    ):
        print(f"{name:<34}{s['median_us']:>12.1f}{s['p99_us']:>12.1f}")
    print(
        f"trajectory re-check 8 x {len(swept)} pairs: ours {t_swept:.0f} us, "
        f"python-fcl {t_fcl_swept:.0f} us ({t_fcl_swept / t_swept:.1f}x)"
    )
    print(f"largest |ours - python-fcl| over separated pairs: {worst_diff:.2e} m")
    print(
        f"{'service step (hmd_pose -> avatar)':<34}{svc['median_us']:>12.1f}{svc['p99_us']:>12.1f}"
    )
    for name, st in wat.items():
        if isinstance(st, dict):
            print(f"{name:<34}{st['median_us']:>12.1f}{st['p99_us']:>12.1f}")
    print(f"swept path: {wat['kept']} kept samples of {wat['dense']}, pad {wat['pad_mm']:.1f} mm")
    ratio = s_fcl["median_us"] / s_sep["median_us"]
    ok = s_tot["p99_us"] < BUDGET_P99_US and worst_diff < 1e-6
    print(f"budget: p99 total < {BUDGET_P99_US:.0f} us -> {'ok' if ok else 'NOT met'}")
    result = {
        "bench": "avatar_bench",
        "ok": bool(ok),
        "samples": n,
        "avatar_median_us": round(s_av["median_us"], 1),
        "avatar_p99_us": round(s_av["p99_us"], 1),
        "separation_median_us": round(s_sep["median_us"], 1),
        "separation_p99_us": round(s_sep["p99_us"], 1),
        "total_median_us": round(s_tot["median_us"], 1),
        "total_p99_us": round(s_tot["p99_us"], 1),
        "total_wall_median_us": round(s_wall["median_us"], 1),
        "total_wall_p99_us": round(s_wall["p99_us"], 1),
        "clock": clock,
        "fcl_separation_median_us": round(s_fcl["median_us"], 1),
        "trajectory_pairs": int(len(human) * len(swept)),
        "trajectory_us": round(t_swept, 1),
        "fcl_trajectory_us": round(t_fcl_swept, 1),
        "max_abs_diff_vs_fcl_m": worst_diff,
        "budget": f"p99 total < {BUDGET_P99_US:.0f} us",
        "ratio": round(ratio, 2),
        "service_step_median_us": round(svc["median_us"], 1),
        "service_step_p99_us": round(svc["p99_us"], 1),
        "watch_start_median_us": round(wat["watch at start"]["median_us"], 1),
        "watch_start_p99_us": round(wat["watch at start"]["p99_us"], 1),
        "watch_half_median_us": round(wat["watch halfway"]["median_us"], 1),
        "watch_kept_samples": wat["kept"],
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
