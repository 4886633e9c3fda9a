"""``rams-stub``: the stub client's command line.

rams-stub status                       one status sample, readable
rams-stub watch TOPIC [--frame W:MRI]  print samples as JSON lines
rams-stub hmd --scenario reach-in      stream a scripted operator at 60 Hz
rams-stub lease [--force]              take the control lease and hold it until Ctrl-C
rams-stub move-to --named park         take the lease, preview, ask, confirm, follow to the end
rams-stub console                      one session, commands typed by hand (lease, move-to,
                                       confirm, stop, status, quit)
rams-stub calibrate hmd|pivot|register|robot
                                       a calibration run with simulated measurements (needs a
                                       simulated daemon); prints the stored result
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
from collections.abc import Sequence
from typing import Any

from clients.unity_stub import calibrate, motion
from clients.unity_stub.client import StubClient, StubError
from clients.unity_stub.scenarios import DEFAULT_PATIENT_IN_W, SCENARIOS, scenario
from clients.unity_stub.unity import Vec3, quat_conj, rotate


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
    le = sub.add_parser("lease", help="take the control lease and hold it until Ctrl-C")
    le.add_argument("--force", action="store_true", help="take it from a silent holder")
    mv = sub.add_parser("move-to", help="move the robot to joints or a named pose (previewed)")
    _move_args(mv)
    mv.add_argument("--yes", action="store_true", help="confirm without asking")
    mv.add_argument("--force-lease", action="store_true")
    sub.add_parser("console", help="an interactive operator session")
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
    return p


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
        for msg in scenario(
            args.scenario, args.rate, args.duration, t0=time.time(), patient_in_w=target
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


async def cmd_lease(args: argparse.Namespace) -> int:
    c = _motion_client(args)
    await c.connect()
    try:
        if not await _ensure_lease(c, args.force):
            return 1
        print("holding the control lease; Ctrl-C releases it", file=sys.stderr)
        await asyncio.Event().wait()
    finally:
        await c.close()
    return 0


async def cmd_move_to(args: argparse.Namespace) -> int:
    c = _motion_client(args)
    await c.connect()
    try:
        if not await _ensure_lease(c, args.force_lease):
            return 1
        return await _preview_confirm_follow(c, args, ask=not args.yes)
    except StubError as e:
        print(f"rams-stub: refused: {e.message}", file=sys.stderr)
        return 1
    finally:
        await c.close()


CONSOLE_HELP = """commands:
  lease [force]                      take the control lease
  release                            release it
  move-to park | move-to Q1 .. Q7    preview a move (a named pose, or 7 joints in degrees)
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


async def cmd_calibrate(args: argparse.Namespace) -> int:
    c = _motion_client(args)
    welcome = await c.connect()
    try:
        if "sim" not in welcome.get("topics", []):
            print("rams-stub: calibrate needs a simulated daemon (the sim topic)", file=sys.stderr)
            return 1
        if not await _ensure_lease(c, args.force_lease):
            return 1
        await asyncio.sleep(0.5)  # the daemon's first clock probes of this client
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
    except StubError as e:
        print(f"rams-stub: {e.code}: {e.message}", file=sys.stderr)
        return 1
    finally:
        await c.close()


COMMANDS = {
    "status": cmd_status,
    "watch": cmd_watch,
    "hmd": cmd_hmd,
    "lease": cmd_lease,
    "move-to": cmd_move_to,
    "console": cmd_console,
    "calibrate": cmd_calibrate,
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
