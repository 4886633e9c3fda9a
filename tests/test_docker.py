"""docker/: the image installs as the README does (no Docker engine here, so no build)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def readme_start_command() -> str:
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```sh\n(.*?)\n```", text, re.S)
    return blocks[0]


def test_dockerfile_installs_like_the_readme() -> None:
    docker = (ROOT / "docker" / "Dockerfile").read_text()
    install = readme_start_command().split("&&")[:2]  # venv + pip install, without starting
    for step in install:
        assert step.strip() in docker, step
    assert "ramsd" in docker and "/var/lib/ramsd" in docker


def test_compose_has_host_network_serial_and_data_volume() -> None:
    compose = (ROOT / "docker" / "compose.yaml").read_text()
    assert "network_mode: host" in compose
    assert re.search(r"/dev/tty\w+:/dev/tty\w+", compose)
    assert "/var/lib/ramsd" in compose


def test_ci_runs_the_readme_test_command_verbatim() -> None:
    test_cmd = re.findall(r"```sh\n(.*?)\n```", (ROOT / "README.md").read_text(), re.S)[1]
    assert test_cmd in (ROOT / ".ci" / "run").read_text()
