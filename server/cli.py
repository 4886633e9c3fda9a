"""``ramsd``: the daemon. With no config file every device is simulated.

Exit codes: 0 after a clean shutdown (SIGINT/SIGTERM), 2 for a configuration error.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import logging
import signal
import sys
from collections.abc import Sequence
from typing import Any

from server.config import (
    ConfigError,
    DaemonConfig,
    load_config,
    parse_override,
    preflight,
    to_toml,
)
from server.log import setup_logging

log = logging.getLogger("ramsd")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ramsd",
        description="ramsd: mixed-reality robot-assisted instrument planning daemon. "
        "Without --config, every device is simulated.",
    )
    p.add_argument("-c", "--config", help="TOML config file (see README: Configuration)")
    p.add_argument("--host", help="listen address (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="TCP port (default 7300; 0 = any free port)")
    p.add_argument("--data-dir", help="where calibrations, plans and the audit log live")
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    p.add_argument("--log-format", choices=["text", "json"])
    p.add_argument(
        "--set",
        metavar="KEY=VALUE",
        action="append",
        default=[],
        help="override any config key, e.g. --set devices.ndi.mode=serial (repeatable)",
    )
    p.add_argument(
        "--check-config",
        action="store_true",
        help="validate the config as start-up would (files, paths) and exit: 0 ok, 2 not",
    )
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the effective configuration, every default included, as TOML, and exit",
    )
    p.add_argument("--version", action="version", version=f"ramsd {_version()}")
    return p


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    from protocol.version import VERSION

    try:
        v = version("ramsd")
    except PackageNotFoundError:
        v = "0+unknown"
    return f"{v} (protocol {VERSION})"


def config_from_args(args: argparse.Namespace) -> DaemonConfig:
    overrides: dict[str, Any] = dict(parse_override(s) for s in args.set)
    for flag, key in (
        ("host", "server.host"),
        ("port", "server.port"),
        ("data_dir", "data_dir"),
        ("log_level", "logging.level"),
        ("log_format", "logging.format"),
    ):
        value = getattr(args, flag)
        if value is not None:
            overrides[key] = value
    return load_config(args.config, overrides)


async def run(config: DaemonConfig) -> int:
    from server.app import Daemon
    from server.store import StoreError

    daemon = Daemon(config)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        await daemon.start()
    except StoreError as e:
        log.error("cannot start: %s", e)
        await daemon.stop("start-up failed")
        return 2
    except OSError as e:
        log.error("cannot listen on %s:%s: %s", config.server.host, config.server.port, e)
        await daemon.stop("start-up failed")
        return 1
    # everything built at start-up (modules, meshes, models) moves out of the collector's way:
    # a full collection then walks only what was made since. Measured on the simulated
    # daemon: a full collection of the started heap paused the loop for about 0.3 s; after the
    # freeze, 0.01 ms
    gc.collect()
    gc.freeze()
    await stop.wait()
    await daemon.stop("daemon shutting down")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = config_from_args(args)
        if args.check_config:
            preflight(config)
    except ConfigError as e:
        print(f"ramsd: {e}", file=sys.stderr)
        return 2
    if args.print_config:
        print(to_toml(config), end="")
        return 0
    setup_logging(config.logging.level, config.logging.format)
    if args.check_config:
        print("configuration ok")
        return 0
    try:
        import uvloop

        return uvloop.run(run(config))
    except ImportError:  # pragma: no cover - uvloop is a dependency on POSIX
        return asyncio.run(run(config))


if __name__ == "__main__":
    sys.exit(main())
