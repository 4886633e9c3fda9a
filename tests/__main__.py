"""The whole check, as the README runs it: ruff (lint + format), mypy, then pytest.

Usage: python -m tests [extra pytest args]
"""

from __future__ import annotations

import subprocess
import sys

STEPS: list[tuple[str, list[str]]] = [
    ("ruff check", [sys.executable, "-m", "ruff", "check", "."]),
    ("ruff format", [sys.executable, "-m", "ruff", "format", "--check", "."]),
    ("mypy", [sys.executable, "-m", "mypy"]),
]


def main() -> int:
    for name, cmd in STEPS:
        print(f"== {name}", flush=True)
        rc = subprocess.call(cmd)
        if rc != 0:
            print(f"== {name} failed (exit {rc})", flush=True)
            return rc
    print("== pytest", flush=True)
    return subprocess.call([sys.executable, "-m", "pytest", *sys.argv[1:]])


if __name__ == "__main__":
    sys.exit(main())
