"""``rams-stub``: the stub client's command line.

rams-stub status                       one status sample, readable
rams-stub watch TOPIC [--frame W:MRI]  print samples as JSON lines
rams-stub hmd --scenario reach-in      stream a scripted operator at 60 Hz
rams-stub lease [--force]              take the control lease and hold it until Ctrl-C
rams-stub move-to --named park         take the lease, preview, ask, confirm, follow to the end
rams-stub plan --pose X Y Z QX QY QZ QW [--frame F] | --navigation
                                       plan the instrument placement (1.8), ask, confirm, follow
rams-stub edit PLAN_ID K --joints Q1..Q7 | --pose X Y Z QX QY QZ QW
                                       move waypoint K of a preview, ask, confirm, follow
rams-stub console                      one session, commands typed by hand (lease, move-to,
                                       plan, edit, cancel, confirm, stop, status, quit)
rams-stub target --name M1_hand_left   set the target (or --mri X Y Z, --clear); --watch
                                       then prints the target topic
rams-stub mesh head --out head.obj     download a mesh (bulk lane), check it, write OBJ
rams-stub sim-clicker --aim X Y Z --script press:0.15
                                       simulated mode: point the clicker, play gestures
rams-stub calibrate hmd|pivot|register|robot
                                       a calibration run with simulated measurements (needs a
                                       simulated daemon); prints the stored result
rams-stub procedure tms|femoroplasty   a whole procedure through the daemon's workflow, every
                                       step played with simulated measurements; prints each
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import signal
import sys
import time
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

from clients.unity_stub import calibrate, motion, planning, procedure
from clients.unity_stub.client import StubClient, StubError
from clients.unity_stub.scenarios import DEFAULT_PATIENT_IN_W, SCENARIOS, scenario
from clients.unity_stub.unity import Vec3, quat_conj, rotate
from protocol.version import PACKED_HANDS_MINOR


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rams-stub", description="A ramsd client that behaves like the HoloLens app."
    )
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=7300)
    p.add_argument("--token", default=None, help="the daemon's server.token, if it has one")
    p.add_argument("--encoding", choices=["json", "msgpack"], default="json")
    p.add_argument("--name", default="rams-stub")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    sub.add_parser("status", help="print the daemon's status once")
    w = sub.add_parser("watch", help="print a topic's samples as JSON lines")
    w.add_argument("topic")
    w.add_argument("--rate", type=float, default=None, help="max rate, Hz")
    w.add_argument(
        "--frame",
        action="append",
        default=[],
        metavar="TARGET:SOURCE",
        help="for the frames topic (repeatable)",
    )
    w.add_argument("--count", type=int, default=0, help="stop after N samples (0 = never)")
    h = sub.add_parser("hmd", help="stream a scripted operator's head and hands")
    h.add_argument("--scenario", choices=sorted(SCENARIOS), default="reach-in")
    h.add_argument("--rate", type=float, default=60.0)
    h.add_argument("--duration", type=float, default=None, help="seconds (default: until Ctrl-C)")
    h.add_argument(
        "--force-lease", action="store_true", help="take the control lease from another operator"
    )
    h.add_argument(
        "--joints-form",
        action="store_true",
        help="send hands as named joints (the 1.0 form) instead of packed (1.6)",
    )
    le = sub.add_parser("lease", help="take the control lease and hold it until Ctrl-C")
    le.add_argument("--force", action="store_true", help="take it from a silent holder")
    mv = sub.add_parser("move-to", help="move the robot to joints or a named pose (previewed)")
    _move_args(mv)
    mv.add_argument("--yes", action="store_true", help="confirm without asking")
    mv.add_argument("--force-lease", action="store_true")
    pl = sub.add_parser("plan", help="plan the instrument to a TCP pose or the navigation target")
    g = pl.add_mutually_exclusive_group(required=True)
    g.add_argument("--pose", nargs=7, type=float, metavar="V", help="x y z (m) qx qy qz qw")
    g.add_argument("--navigation", action="store_true", help="the navigation service's target")
    pl.add_argument("--frame", default="robot_base", help="the frame of --pose")
    pl.add_argument("--speed", type=float, default=None, help="speed factor (0, 1]")
    pl.add_argument("--yes", action="store_true", help="confirm without asking")
    pl.add_argument("--no-confirm", action="store_true", help="print the preview only")
    pl.add_argument("--force-lease", action="store_true")
    ed = sub.add_parser("edit", help="move a waypoint of the latest placement preview")
    ed.add_argument("plan_id")
    ed.add_argument("index", type=int, help="waypoint index (1 .. last)")
    g = ed.add_mutually_exclusive_group(required=True)
    g.add_argument("--joints", nargs=7, type=float, metavar="Q", help="7 joint positions, degrees")
    g.add_argument("--pose", nargs=7, type=float, metavar="V", help="x y z (m) qx qy qz qw")
    ed.add_argument("--rad", action="store_true", help="--joints are in radians")
    ed.add_argument("--frame", default="robot_base", help="the frame of --pose")
    ed.add_argument("--yes", action="store_true", help="confirm without asking")
    ed.add_argument("--no-confirm", action="store_true", help="print the preview only")
    ed.add_argument("--force-lease", action="store_true")
    sub.add_parser("console", help="an interactive operator session")
    tg = sub.add_parser("target", help="set or clear the navigation target")
    g = tg.add_mutually_exclusive_group(required=True)
    g.add_argument("--name", help="a named target (MNI) or a landmark, e.g. greater_trochanter")
    g.add_argument("--mri", nargs=3, type=float, metavar="M", help="MRI coordinates, metres")
    g.add_argument("--clear", action="store_true")
    tg.add_argument("--watch", action="store_true", help="then print target samples")
    me = sub.add_parser("mesh", help="download a mesh: head, cortex, femur, anatomy, instrument")
    me.add_argument("mesh")
    me.add_argument("--out", default=None, help="an .obj file (Unity-ready on import)")
    sc = sub.add_parser("sim-clicker", help="simulated mode: point the clicker, play gestures")
    sc.add_argument("--aim", nargs=3, type=float, metavar="M", help="MRI point, metres")
    sc.add_argument("--standoff", type=float, default=0.05, help="tip to the point, metres")
    sc.add_argument("--script", default="", help="e.g. press:0.15,idle:0.3,stick:0.5:0.8:0")
    ca = sub.add_parser(
        "calibrate", help="a calibration run with simulated measurements (simulated daemon)"
    )
    ca.add_argument("procedure", choices=["hmd", "pivot", "register", "robot"])
    ca.add_argument("--seed", type=int, default=1, help="of the simulated measurement noise")
    ca.add_argument("--seconds", type=float, default=5.0, help="hmd: how long to look")
    ca.add_argument("--hmd-noise", type=float, default=1.0, help="hmd: x the spec's IR noise")
    ca.add_argument("--poses", type=int, default=20, help="pivot: poses")
    ca.add_argument(
        "--auto",
        action="store_true",
        help="pivot, register (surface): the daemon records each new pose or point by itself",
    )
    ca.add_argument("--points", type=int, default=60, help="register: surface points")
    ca.add_argument("--fle-mm", type=float, default=1.0, help="register: fiducial error")
    ca.add_argument("--yes", action="store_true", help="robot: confirm each motion unasked")
    ca.add_argument("--force-lease", action="store_true")
    pr = sub.add_parser(
        "procedure", help="a whole procedure through the workflow (simulated daemon)"
    )
    pr.add_argument("procedure", choices=["tms", "femoroplasty"])
    pr.add_argument("--seed", type=int, default=1, help="of the simulated measurement noise")
    pr.add_argument("--seconds", type=float, default=4.0, help="hmd: how long to look")
    pr.add_argument("--poses", type=int, default=15, help="pivot: poses")
    pr.add_argument("--points", type=int, default=40, help="patient: surface points")
    pr.add_argument(
        "--use-stored",
        action="store_true",
        help="accept each stored calibration the daemon still holds valid instead of a new run",
    )
    g = pr.add_mutually_exclusive_group()
    g.add_argument("--target", default=None, help="a named target or landmark (set_target)")
    g.add_argument("--mri", nargs=3, type=float, metavar="M", help="target MRI coordinates, m")
    g.add_argument(
        "--aim", nargs=3, type=float, metavar="M", help="aim the simulated clicker there, press"
    )
    pr.add_argument(
        "--resume", action="store_true", help="continue the daemon's workflow instead of a new one"
    )
    pr.add_argument("--force-lease", action="store_true")
    return p


def pose_arg(values: Sequence[float], frame: str) -> dict[str, Any]:
    """``x y z qx qy qz qw`` on the command line -> a wire pose."""
    return {"position": list(values[:3]), "orientation": list(values[3:7]), "frame": frame}


def _move_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--named", help="a named pose of the daemon's config, e.g. park or home")
    g.add_argument("--joints", nargs=7, type=float, metavar="Q", help="7 joint positions, degrees")
    p.add_argument("--rad", action="store_true", help="--joints are in radians")
    p.add_argument("--speed", type=float, default=None, help="speed factor (0, 1]")


def _client(args: argparse.Namespace, role: str) -> StubClient:
    return StubClient(
        args.host, args.port, name=args.name, role=role, token=args.token, encoding=args.encoding
    )


def format_status(s: dict[str, Any]) -> str:
    lines = [
        f"ramsd {s['server_version']} (protocol {s['protocol_version']}), "
        f"up {s['uptime_s']:.0f} s, {'simulated' if s['simulated'] else 'real hardware'}",
        "devices:",
    ]
    for d in s.get("devices", []):
        flag = "ok " if d["ok"] else "ERR"
        sim = " (sim)" if d.get("simulated") else ""
        lines.append(
            f"  {flag} {d['name']:<8}{sim:<6} {d['state']:<18} "
            f"{d.get('rate_hz', 0):6.1f} Hz  {d.get('detail', '')}"
        )
    if not s.get("devices"):
        lines.append("  (none)")
    lines.append("services:")
    for v in s.get("services", []):
        flag = "ok " if v["ok"] else "ERR"
        lines.append(f"  {flag} {v['name']:<10} {v['state']:<14} {v.get('detail', '')}")
    lines.append("clients:")
    for c in s.get("clients", []):
        lease = " [lease]" if c["lease"] else ""
        clock = ""
        if c.get("clock_synchronised"):
            # the offset is against the daemon's monotonic clock; shown against Unix time
            unix_offset = c["clock_offset_s"] - (
                s.get("unix_time", 0.0) - s.get("server_time", 0.0)
            )
            clock = f" clock {unix_offset:+.3f} s from Unix time (rtt {c['clock_rtt_ms']:.1f} ms)"
        lines.append(
            f"  {c['client']} {c['role']}{lease} {c['address']} "
            f"topics={','.join(c.get('topics', []))}{clock}"
        )
    return "\n".join(lines)


async def cmd_status(args: argparse.Namespace) -> int:
    async with _client(args, "viewer") as c:
        sub = await c.subscribe("status")
        print(format_status(await sub.next(timeout=5.0)))
    return 0


async def cmd_watch(args: argparse.Namespace) -> int:
    params: dict[str, Any] = {}
    if args.rate:
        params["rate_hz"] = args.rate
    if args.frame:
        params["frames"] = [
            dict(zip(("target", "source"), f.split(":", 1), strict=True)) for f in args.frame
        ]
    c = _client(args, "viewer")
    await c.connect()
    try:
        sub = await c.subscribe(args.topic, **params)
        n = 0
        async for msg in sub:
            print(json.dumps(msg), flush=True)
            n += 1
            if args.count and n >= args.count:
                break
    finally:
        await c.close()
    return 0


def _mat_apply(edge: dict[str, Any], p: Vec3) -> Vec3:
    pose = edge["pose"]
    r = rotate(tuple(pose["orientation"]), p)
    t = pose["position"]
    return (r[0] + t[0], r[1] + t[1], r[2] + t[2])


def patient_in_w(sim: dict[str, Any]) -> Vec3 | None:
    """The patient's head (MRI origin) in W, from the daemon's simulated ground truth."""
    edges = {(e["parent"], e["child"]): e for e in sim.get("edges", [])}
    try:
        n_w = edges[("N", "W")]
        p_n = _mat_apply(
            edges[("N", "O_head")], _mat_apply(edges[("O_head", "MRI")], (0.0, 0.0, 0.0))
        )
    except KeyError:
        return None
    q = tuple(n_w["pose"]["orientation"])
    t = n_w["pose"]["position"]
    d = (p_n[0] - t[0], p_n[1] - t[1], p_n[2] - t[2])
    return rotate(quat_conj(q), d)


async def cmd_hmd(args: argparse.Namespace) -> int:
    c = _client(args, "operator")
    welcome = await c.connect()
    try:
        if not welcome.get("lease"):
            try:
                await c.request({"type": "take_lease", "force": bool(args.force_lease)})
            except StubError as e:
                print(f"rams-stub: {e.message}", file=sys.stderr)
                return 1
        target = DEFAULT_PATIENT_IN_W
        if "sim" in welcome.get("topics", []):
            sim = await c.subscribe("sim")
            found = patient_in_w(await sim.next(timeout=5.0))
            await sim.close()
            if found is not None:
                target = found
        print(
            f"streaming scenario {args.scenario!r} at {args.rate:g} Hz "
            f"(patient at {tuple(round(v, 2) for v in target)} in W); Ctrl-C to stop",
            file=sys.stderr,
        )
        period = 1.0 / args.rate
        t_start = time.monotonic()
        sent = 0
        packed = c.minor >= PACKED_HANDS_MINOR and not args.joints_form
        for msg in scenario(
            args.scenario,
            args.rate,
            args.duration,
            t0=time.time(),
            patient_in_w=target,
            packed=packed,
        ):
            if not c.connected:
                await c.wait_connected(timeout=30.0)
            with contextlib.suppress(ConnectionError):
                await c.send(msg)
            sent += 1
            delay = t_start + sent * period - time.monotonic()
            await asyncio.sleep(max(0.0, delay))
        print(f"sent {sent} poses", file=sys.stderr)
    finally:
        await c.close()
    return 0


def _motion_client(args: argparse.Namespace) -> StubClient:
    # the daemon stops motion when the lease holder is silent for 1 s: keep talking
    return StubClient(
        args.host,
        args.port,
        name=args.name,
        role="operator",
        token=args.token,
        encoding=args.encoding,
        keepalive_s=0.2,
        reconnect=False,
    )


async def _ensure_lease(c: StubClient, force: bool) -> bool:
    if c.welcome and c.welcome.get("lease"):
        return True
    try:
        await motion.take_lease(c, force)
    except StubError as e:
        print(f"rams-stub: {e.message}", file=sys.stderr)
        return False
    return True


def _joints_of(args: argparse.Namespace) -> list[float] | None:
    if args.joints is None:
        return None
    return [float(v) if args.rad else math.radians(v) for v in args.joints]


async def _preview_confirm_follow(c: StubClient, args: argparse.Namespace, ask: bool) -> int:
    preview = await motion.move_to(
        c, named=args.named, joints=_joints_of(args), speed_factor=args.speed
    )
    print(motion.describe_preview(preview))
    return await _confirm_follow(c, preview, ask)


async def _confirm_follow(c: StubClient, preview: dict[str, Any], ask: bool) -> int:
    if ask:
        answer = await asyncio.to_thread(input, "confirm this motion? [y/N] ")
        if answer.strip().lower() not in ("y", "yes"):
            print("not confirmed: nothing moved")
            return 1
    await c.subscribe("execution")
    started = await motion.confirm(c, preview)
    print(f"executing {started['plan_id']} ({started['duration_s']:.2f} s); Ctrl-C stops it")
    try:
        final = await motion.follow(
            c, preview["plan_id"], on_sample=lambda m: print(motion.describe_sample(m))
        )
    except asyncio.CancelledError:
        await motion.stop(c, "Ctrl-C at rams-stub")
        raise
    return 0 if final["state"] == "done" else 1


async def _as_lease_holder(
    args: argparse.Namespace,
    body: Callable[[StubClient], Awaitable[int]],
    *,
    force: bool,
    simulated: str = "",
) -> int:
    """Connect as an operator, hold the control lease, run ``body``; a refusal is one line.
    ``simulated`` names a command that needs a simulated daemon (and the first clock probes)."""
    c = _motion_client(args)
    welcome = await c.connect()
    try:
        if simulated and "sim" not in welcome.get("topics", []):
            print(
                f"rams-stub: {simulated} needs a simulated daemon (the sim topic)", file=sys.stderr
            )
            return 1
        if not await _ensure_lease(c, force):
            return 1
        if simulated:
            await asyncio.sleep(0.5)  # the daemon's first clock probes of this client
        return await body(c)
    except StubError as e:
        print(f"rams-stub: refused: {e.code}: {e.message}", file=sys.stderr)
        return 1
    finally:
        await c.close()


async def cmd_lease(args: argparse.Namespace) -> int:
    async def hold(c: StubClient) -> int:
        print("holding the control lease; Ctrl-C releases it", file=sys.stderr)
        await asyncio.Event().wait()
        return 0

    return await _as_lease_holder(args, hold, force=args.force)


async def cmd_move_to(args: argparse.Namespace) -> int:
    async def move(c: StubClient) -> int:
        return await _preview_confirm_follow(c, args, ask=not args.yes)

    return await _as_lease_holder(args, move, force=args.force_lease)


async def cmd_plan(args: argparse.Namespace) -> int:
    async def plan(c: StubClient) -> int:
        if args.navigation:
            preview = await planning.plan(c, target="navigation", speed_factor=args.speed)
        else:
            pose = pose_arg(args.pose, args.frame)
            preview = await planning.plan(c, pose=pose, speed_factor=args.speed)
        print(planning.describe_trajectory(preview))
        if args.no_confirm:
            return 0
        return await _confirm_follow(c, preview, ask=not args.yes)

    return await _as_lease_holder(args, plan, force=args.force_lease)


async def cmd_edit(args: argparse.Namespace) -> int:
    async def edit(c: StubClient) -> int:
        preview = {"plan_id": args.plan_id}
        if args.joints is not None:
            new = await planning.edit(c, preview, args.index, joints=_joints_of(args))
        else:
            new = await planning.edit(c, preview, args.index, pose=pose_arg(args.pose, args.frame))
        print(planning.describe_trajectory(new))
        if args.no_confirm:
            return 0
        return await _confirm_follow(c, new, ask=not args.yes)

    return await _as_lease_holder(args, edit, force=args.force_lease)


CONSOLE_HELP = """commands:
  lease [force]                      take the control lease
  release                            release it
  move-to park | move-to Q1 .. Q7    preview a move (a named pose, or 7 joints in degrees)
  plan X Y Z QX QY QZ QW [FRAME]     plan the instrument to a TCP pose (default robot_base)
  plan navigation                    plan to the navigation target
  edit K Q1 .. Q7                    move waypoint K of the last placement to joints (degrees)
  cancel                             cancel the planning job that is running
  confirm                            execute the last preview
  stop                               brake the robot to a stop
  status                             the daemon's status
  quit"""


async def cmd_console(args: argparse.Namespace) -> int:
    c = _motion_client(args)
    await c.connect()
    preview: dict[str, Any] | None = None
    print(CONSOLE_HELP)
    try:
        await c.subscribe("execution")
        while True:
            line = (await asyncio.to_thread(input, "ramsd> ")).split()
            if not line:
                continue
            cmd, rest = line[0], line[1:]
            try:
                if cmd in ("quit", "exit"):
                    return 0
                if cmd == "lease":
                    r = await motion.take_lease(c, force=rest == ["force"])
                    print(f"lease held (generation {r['generation']})")
                elif cmd == "release":
                    await c.request({"type": "release_lease"})
                    print("lease released")
                elif cmd == "move-to" and len(rest) == 1:
                    preview = await motion.move_to(c, named=rest[0])
                    print(motion.describe_preview(preview))
                elif cmd == "move-to" and len(rest) == 7:
                    q = [math.radians(float(v)) for v in rest]
                    preview = await motion.move_to(c, joints=q)
                    print(motion.describe_preview(preview))
                elif cmd == "plan" and rest == ["navigation"]:
                    preview = await planning.plan(c, target="navigation")
                    print(planning.describe_trajectory(preview))
                elif cmd == "plan" and len(rest) in (7, 8):
                    frame = rest[7] if len(rest) == 8 else "robot_base"
                    pose = pose_arg([float(v) for v in rest[:7]], frame)
                    preview = await planning.plan(c, pose=pose)
                    print(planning.describe_trajectory(preview))
                elif cmd == "edit" and len(rest) == 8 and preview is not None:
                    q = [math.radians(float(v)) for v in rest[1:]]
                    preview = await planning.edit(c, preview, int(rest[0]), joints=q)
                    print(planning.describe_trajectory(preview))
                elif cmd == "cancel":
                    r = await planning.cancel(c)
                    print(f"cancelled request {r.get('cancelled') or '(nothing was planning)'}")
                elif cmd == "confirm":
                    if preview is None:
                        print("nothing previewed")
                        continue
                    started = await motion.confirm(c, preview)
                    print(f"executing {started['plan_id']}")
                    final = await motion.follow(
                        c, preview["plan_id"], on_sample=lambda m: print(motion.describe_sample(m))
                    )
                    print(f"plan {final['plan_id']} {final['state']}")
                elif cmd == "stop":
                    r = await motion.stop(c, "console")
                    print(f"stopped {r.get('stopped') or '(nothing was moving)'}")
                elif cmd == "status":
                    sub = c.subscription("status") or await c.subscribe("status")
                    print(format_status(await sub.next(timeout=5.0)))
                else:
                    print(CONSOLE_HELP)
            except StubError as e:
                print(f"refused: {e.code}: {e.message}")
    except (EOFError, KeyboardInterrupt):
        return 0
    finally:
        await c.close()


async def cmd_target(args: argparse.Namespace) -> int:
    async with _client(args, "operator") as c:
        if args.clear:
            reply = await c.request({"type": "clear_target"})
        elif args.name:
            reply = await c.request({"type": "set_target", "name": args.name})
        else:
            reply = await c.request({"type": "set_target", "mri": list(args.mri)})
        print(json.dumps(reply.get("target")), flush=True)
        if args.watch:
            sub = await c.subscribe("target")
            async for msg in sub:
                print(json.dumps(msg), flush=True)
    return 0


async def cmd_mesh(args: argparse.Namespace) -> int:
    from clients.unity_stub.mesh import MeshDownload

    async with _client(args, "viewer") as c:
        t0 = time.monotonic()
        mesh = await MeshDownload(c).get(args.mesh)
        took = time.monotonic() - t0
    info = mesh.info
    print(
        f"{info['mesh']} ({info['source']}): {info['vertex_count']} vertices, "
        f"{info['face_count']} faces in frame {info['frame']} ({info['units']}), "
        f"{info['total_bytes']} bytes in {info['chunks']} chunks, {took:.2f} s, SHA-256 ok"
    )
    if args.out:
        _write_mesh(args.out, mesh)
        print(f"wrote {args.out}")
    return 0


def _write_mesh(path: str, mesh: Any) -> None:
    with open(path, "w") as f:  # OBJ: 1-based indices, right-handed, counter-clockwise
        f.write(f"# ramsd mesh {mesh.info['mesh']}, frame {mesh.info['frame']}, metres\n")
        f.writelines(f"v {x:.7g} {y:.7g} {z:.7g}\n" for x, y, z in mesh.vertices)
        f.writelines(f"vn {x:.6g} {y:.6g} {z:.6g}\n" for x, y, z in mesh.normals)
        f.writelines(
            f"f {a + 1}//{a + 1} {b + 1}//{b + 1} {c + 1}//{c + 1}\n" for a, b, c in mesh.faces
        )


async def cmd_sim_clicker(args: argparse.Namespace) -> int:
    async with _client(args, "operator") as c:
        msg: dict[str, Any] = {"type": "sim_clicker", "standoff_m": args.standoff}
        if args.aim:
            msg["aim"] = list(args.aim)
        if args.script:
            msg["script"] = args.script
        print(json.dumps(await c.request(msg)), flush=True)
    return 0


async def cmd_calibrate(args: argparse.Namespace) -> int:
    async def run(c: StubClient) -> int:
        result: dict[str, Any]
        if args.procedure == "hmd":
            noise = calibrate.HmdNoise().scaled(args.hmd_noise)
            result = await calibrate.calibrate_hmd(
                c, seconds=args.seconds, noise=noise, seed=args.seed
            )
        elif args.procedure == "pivot":
            result = await calibrate.calibrate_pivot(
                c, poses=args.poses, seed=args.seed, auto=args.auto
            )
        elif args.procedure == "register":
            result = await calibrate.register_patient(
                c, points=args.points, fle_m=args.fle_mm * 1e-3, seed=args.seed, auto=args.auto
            )
        else:

            async def ask(preview: dict[str, Any]) -> bool:
                print(motion.describe_preview(preview))
                if args.yes:
                    return True
                answer = await asyncio.to_thread(input, "confirm this motion? [y/N] ")
                return answer.strip().lower() in ("y", "yes")

            result = await calibrate.register_robot(c, confirm=ask)
            if not result:
                print("not confirmed: the robot run was cancelled")
                return 1
        print(calibrate.describe(result))
        return 0

    return await _as_lease_holder(args, run, force=args.force_lease, simulated="calibrate")


async def cmd_procedure(args: argparse.Namespace) -> int:
    async def run(c: StubClient) -> int:
        opts = procedure.Options(
            hmd_seconds=args.seconds,
            pivot_poses=args.poses,
            surface_points=args.points,
            seed=args.seed,
            use_stored=args.use_stored,
            target=args.target if args.mri is None else list(args.mri),
            aim=args.aim,
        )
        final = await procedure.run_procedure(
            c,
            args.procedure,
            options=opts,
            say=lambda s: print(s, flush=True),
            start=not args.resume,
        )
        return 0 if final["step"] == "done" else 1

    return await _as_lease_holder(args, run, force=args.force_lease, simulated="procedure")


COMMANDS = {
    "status": cmd_status,
    "watch": cmd_watch,
    "hmd": cmd_hmd,
    "lease": cmd_lease,
    "move-to": cmd_move_to,
    "plan": cmd_plan,
    "edit": cmd_edit,
    "console": cmd_console,
    "target": cmd_target,
    "mesh": cmd_mesh,
    "sim-clicker": cmd_sim_clicker,
    "calibrate": cmd_calibrate,
    "procedure": cmd_procedure,
}


async def _run(args: argparse.Namespace) -> int:
    task = asyncio.ensure_future(COMMANDS[args.cmd](args))
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, task.cancel)
    try:
        return await task
    except asyncio.CancelledError:
        return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return asyncio.run(_run(args))
    except StubError as e:
        print(f"rams-stub: the daemon refused: {e}", file=sys.stderr)
        return 1
    except (OSError, TimeoutError) as e:
        print(
            f"rams-stub: cannot reach ramsd at {args.host}:{args.port}: {e or 'timeout'}",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
