"""``rams-sim clicker``: send scripted, authentic clicker datagrams to a host and port."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys
from typing import Any

from devices.clicker.script import Script, ScriptError
from devices.clicker.simulator import run_simulator
from protocol import clicker as wire

DEFAULT_SCRIPT = "idle:0.5,press:0.15,idle:0.5,hold:1.5,idle:0.3,sweep_x:2,sweep_y:2,circle:2,loop"
KEY_ENV = "RAMS_CLICKER_KEY_HEX"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "clicker",
        help="send scripted clicker datagrams (press, hold, joystick sweeps) over UDP",
        description=(
            "Simulate the hand-held clicker: send authentic datagrams at 50 Hz and on every "
            "change, following a script. Script steps: idle:D, press:D, hold:D, sweep_x:D[:A], "
            "sweep_y:D[:A], circle:D[:A], stick:D:AX:AY, and a final 'loop'."
        ),
    )
    p.add_argument("--host", default="127.0.0.1", help="daemon host (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=wire.DEFAULT_PORT, help="daemon UDP port")
    p.add_argument("--device-id", type=int, default=1, help="clicker device id (1..65535)")
    p.add_argument(
        "--key-hex",
        default=None,
        help=f"the device key as hex (16..64 bytes); default: ${KEY_ENV}",
    )
    p.add_argument("--script", default=DEFAULT_SCRIPT, help="gesture script (see above)")
    p.add_argument("--seq-start", type=int, default=1, help="first sequence number")
    p.add_argument("--battery", type=int, default=87, help="battery percent (255 = unknown)")
    p.add_argument("-v", "--verbose", action="store_true", help="log every datagram sent")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO)
    key_hex = args.key_hex or os.environ.get(KEY_ENV)
    if not key_hex:
        sys.stderr.write(f"rams-sim clicker: give --key-hex or set {KEY_ENV}\n")
        return 2
    try:
        key = bytes.fromhex(key_hex)
        script = Script.parse(args.script)
    except (ValueError, ScriptError) as e:
        sys.stderr.write(f"rams-sim clicker: {e}\n")
        return 2
    if not wire.KEY_MIN_BYTES <= len(key) <= wire.KEY_MAX_BYTES:
        sys.stderr.write(f"rams-sim clicker: key must be 16..64 bytes, got {len(key)}\n")
        return 2
    if not wire.DEVICE_ID_MIN <= args.device_id <= wire.DEVICE_ID_MAX:
        sys.stderr.write("rams-sim clicker: --device-id must be 1..65535\n")
        return 2
    log = logging.getLogger("rams-sim.clicker")

    def on_send(data: bytes, state: object) -> None:
        if args.verbose:
            log.debug("sent %s %s", data.hex(), state)

    log.info(
        "clicker %d -> %s:%d, script %r (%.1f s%s)",
        args.device_id,
        args.host,
        args.port,
        args.script,
        script.duration_s,
        ", looped" if script.loop else "",
    )
    try:
        clicker = asyncio.run(
            run_simulator(
                args.host,
                args.port,
                device_id=args.device_id,
                key=key,
                script=script,
                seq_start=args.seq_start,
                battery=args.battery,
                on_send=on_send,
            )
        )
    except KeyboardInterrupt:
        return 0
    except ValueError as e:
        sys.stderr.write(f"rams-sim clicker: {e}\n")
        return 2
    log.info("sent %d datagrams, next seq %d", clicker.sent, clicker.seq)
    return 0
