"""server/config.py: defaults, clear errors naming the key, overrides."""

from __future__ import annotations

from pathlib import Path

import pytest

from server.cli import main as ramsd_main
from server.config import ConfigError, load_config, parse_override


def test_defaults_simulate_everything_on_loopback() -> None:
    cfg = load_config()
    assert cfg.server.host == "127.0.0.1" and cfg.server.port == 7300
    assert cfg.simulated
    assert cfg.devices.ndi.mode == cfg.devices.iiwa.mode == cfg.devices.clicker.mode == "simulated"
    assert cfg.server.handshake_timeout_s == 5.0 and cfg.server.max_frame_bytes == 8 * 1024 * 1024


def test_wrong_key_names_the_key(tmp_path: Path) -> None:
    p = tmp_path / "lab.toml"
    p.write_text("[server]\nprot = 7301\n")
    with pytest.raises(ConfigError, match=r"server\.prot"):
        load_config(p)


def test_wrong_value_names_the_key(tmp_path: Path) -> None:
    p = tmp_path / "lab.toml"
    p.write_text('[devices.ndi]\nmode = "telepathy"\n')
    with pytest.raises(ConfigError, match=r"devices\.ndi\.mode"):
        load_config(p)


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "lab.toml"
    p.write_text("[server\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")


def test_listening_off_loopback_needs_a_token() -> None:
    with pytest.raises(ConfigError, match=r"requires server\.token"):
        load_config(None, {"server.host": "0.0.0.0"})
    cfg = load_config(None, {"server.host": "0.0.0.0", "server.token": "x" * 32})
    assert cfg.server.token == "x" * 32


def test_overrides_parse_toml_values() -> None:
    assert parse_override("server.port=7400") == ("server.port", 7400)
    assert parse_override("devices.ndi.mode=off") == ("devices.ndi.mode", "off")
    assert parse_override("server.handshake_timeout_s=0.5") == ("server.handshake_timeout_s", 0.5)
    with pytest.raises(ConfigError):
        parse_override("no-equals")


def test_ramsd_exits_2_on_a_bad_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "lab.toml"
    p.write_text("[server]\nport = -1\n")
    assert ramsd_main(["--config", str(p)]) == 2
    assert "server.port" in capsys.readouterr().err
    assert ramsd_main(["--check-config"]) == 0


def test_the_readme_example_config_is_valid(tmp_path: Path) -> None:
    import re

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    (block,) = re.findall(r"```toml\n(.*?)\n```", readme, re.S)
    p = tmp_path / "lab.toml"
    p.write_text(block)
    cfg = load_config(p)
    assert cfg.server.host == "0.0.0.0" and cfg.server.token
    assert cfg.devices.ndi.mode == "serial" and cfg.devices.ndi.tools[0].role == "patient"
    assert cfg.devices.iiwa.mode == "real" and cfg.devices.clicker.devices[0].id == 1
    assert not cfg.simulated
