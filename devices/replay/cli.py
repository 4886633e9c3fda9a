"""``rams-sim replay FILE``: play a recording back into a daemon (see docs/replay.md)."""

from __future__ import annotations

import argparse
import signal
import sys
from typing import Any

from devices.replay.player import Endpoints, Replay, check_speed, write_config
from devices.replay.recording import NothingToReplay, ReplayError, load_recording


def _address(text: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``PORT`` or ``HOST:PORT``."""
    host, _, port = text.rpartition(":")
    try:
        n = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not PORT or HOST:PORT") from None
    if not 1 <= n <= 65535:
        raise argparse.ArgumentTypeError(f"port {n} is not in 1..65535")
    return (host.strip("[]") or default_host, n)


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "replay",
        help="play a ramsd recording (MCAP) back to a daemon: tracker, robot, clicker, operator",
        description="Play a recording back: the tracker's replies on a pty (or TCP), the FRI "
        "controller's datagrams to --fri, the clicker's datagrams to --clicker, the lease "
        "holder's session to --daemon. Prints the daemon configuration that points at it.",
    )
    p.add_argument("file", help="a recording (DATA_DIR/recordings/ramsd-*.mcap)")
    p.add_argument("--speed", type=float, default=1.0, help="1 = real time, 2 = twice as fast")
    p.add_argument("--ndi-link", metavar="PATH", help="a symlink to the tracker's pty")
    p.add_argument(
        "--ndi-tcp", type=int, metavar="PORT", help="also serve the tracker on TCP (0: any port)"
    )
    p.add_argument("--no-pty", action="store_true", help="the tracker on TCP only (--ndi-tcp)")
    p.add_argument("--no-ndi", action="store_true", help="do not replay the tracker")
    p.add_argument(
        "--fri", "--fri-port", type=_address, metavar="[HOST:]PORT", help="the daemon's FRI port"
    )
    p.add_argument(
        "--clicker",
        "--clicker-port",
        type=_address,
        metavar="[HOST:]PORT",
        help="the daemon's clicker UDP port",
    )
    p.add_argument(
        "--daemon", type=_address, metavar="[HOST:]PORT", help="the daemon's protocol port"
    )
    p.add_argument("--token", default=None, help="the daemon's token (server.token)")
    p.add_argument("--session", default=None, help="the session to replay (default: lease holder)")
    p.add_argument("--write-config", metavar="FILE", help="also write the daemon config here")
    p.add_argument(
        "--start-timeout",
        type=float,
        default=300.0,
        help="seconds to wait for the daemon's first tracking command",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    def err(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    def out(text: str) -> None:
        print(text, flush=True)

    try:
        check_speed(args.speed)
        rec = load_recording(args.file)
        if not rec.messages:
            raise NothingToReplay(f"{args.file}: the recording holds no message")
        ep = Endpoints(
            ndi_pty=not args.no_ndi and not args.no_pty,
            ndi_link=args.ndi_link,
            ndi_tcp=None if args.no_ndi else args.ndi_tcp,
            fri=args.fri,
            clicker=args.clicker,
            daemon=args.daemon,
            token=args.token,
            session=args.session,
        )
        replay = Replay(rec, ep, args.speed, report=lambda text: err(f"replay: {text}"))
    except ReplayError as e:
        err(f"replay: error: {e}")
        return 1
    for line in rec.missing():
        err(f"replay: the recording has {line}: not replayed")
    for note in replay.notes:
        err(f"replay: {note}")
    if not any((replay.tracker, replay.fri, replay.clicker, replay.session)):
        err("replay: error: nothing to replay (give --fri, --clicker or --daemon, or a tracker)")
        return 1

    def stop(*_: object) -> None:
        replay.timeline.stopped.set()

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    replay.start()
    try:
        if replay.server is not None and replay.server.slave_path:
            out(f"ndi pty {replay.server.slave_path}")
        if replay.server is not None and replay.server.tcp_port is not None:
            out(f"ndi tcp 127.0.0.1:{replay.server.tcp_port}")
        out(replay.config_toml().rstrip("\n"))
        if args.write_config:
            write_config(replay, args.write_config)
        if replay.tracker is not None:
            out("replay: waiting for the daemon's first tracking command")
        return replay.run(start_timeout_s=args.start_timeout, out=out)
    finally:
        replay.stop()
