"""``rams-sim``: standalone device simulators, one subcommand per device.

Each device package provides ``devices/<name>/cli.py`` with ``register(subparsers)``, which adds
its subcommand and sets ``func`` (a callable taking the parsed ``argparse.Namespace`` and
returning an exit code).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

SIMULATORS: tuple[str, ...] = ("ndi", "iiwa", "clicker", "replay")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rams-sim", description="Run a ramsd device simulator on its own."
    )
    sub = parser.add_subparsers(dest="device", metavar="DEVICE", required=True)
    for name in SIMULATORS:
        try:
            mod = importlib.import_module(f"devices.{name}.cli")
        except ModuleNotFoundError as e:
            if e.name != f"devices.{name}.cli":
                raise
            continue
        mod.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
