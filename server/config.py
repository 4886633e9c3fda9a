"""Daemon configuration: a TOML file validated by pydantic, plus command-line overrides.

With no file every device is simulated and the daemon listens on 127.0.0.1:7300. A wrong key or
value is a :class:`ConfigError` naming the key (``devices.ndi.port: ...``).
"""

from __future__ import annotations

import ipaddress
import json
import os
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model, model_validator

from protocol.framing import DEFAULT_MAX_FRAME
from server.devices import clicker as clicker_adapter
from server.devices import iiwa as iiwa_adapter
from server.devices import ndi as ndi_adapter
from server.services import SERVICES
from server.store import default_data_dir


class ConfigError(ValueError):
    """The configuration is invalid; the message names the key."""


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class ServerConfig(Strict):
    host: str = "127.0.0.1"
    port: int = Field(default=7300, ge=0, le=65535)
    token: str | None = Field(default=None, min_length=16, description="required off loopback")
    max_frame_bytes: int = Field(default=DEFAULT_MAX_FRAME, ge=1024, le=256 * 1024 * 1024)
    handshake_timeout_s: float = Field(default=5.0, gt=0.0, le=120.0)
    reliable_queue_limit: int = Field(default=256, ge=1, le=100_000)
    slow_client_timeout_s: float = Field(default=10.0, gt=0.0, le=3600.0)
    status_rate_hz: float = Field(default=1.0, gt=0.0, le=50.0)
    max_clients: int = Field(default=64, ge=1, le=10_000)
    write_buffer_bytes: int = Field(
        default=64 * 1024, ge=4096, description="user-space send buffer high-water mark"
    )
    socket_send_buffer_bytes: int = Field(
        default=64 * 1024,
        ge=4096,
        description="kernel send buffer per client: bounds what a slow client can have in flight",
    )
    idle_timeout_s: float = Field(
        default=30.0,
        ge=0.0,
        le=3600.0,
        description="close a client that sent nothing (keepalives count) for this long; 0 = never",
    )
    lease_force_after_s: float = Field(
        default=5.0,
        ge=0.0,
        le=3600.0,
        description="take_lease with force succeeds only after the holder was silent this long",
    )
    supervisors: list[str] = Field(
        default_factory=list,
        description="client names (from hello) that may force the lease at any time",
    )

    @model_validator(mode="after")
    def _token_off_loopback(self) -> ServerConfig:
        if not _is_loopback(self.host) and not self.token:
            raise ValueError(
                f"listening on {self.host!r} (not loopback) requires server.token "
                "(at least 16 characters)"
            )
        return self


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class WorkersConfig(Strict):
    """``[workers]``: the processes that run CPU-heavy jobs (planning, ICP, mesh preparation)."""

    processes: int = Field(default=2, ge=1, le=64, description="worker processes")
    max_queue: int = Field(default=32, ge=1, le=10_000, description="jobs waiting; more: busy")
    preload: list[str] = Field(
        default_factory=lambda: ["numpy", "scipy.spatial"],
        description="modules each worker imports at start (warm start)",
    )


class RecordingConfig(Strict):
    """``[recording]``: every session to MCAP files in ``DATA_DIR/recordings`` (on by default)."""

    enabled: bool = Field(default=True, description="record every session")
    max_file_mb: float = Field(default=256.0, gt=0.0, le=65536.0, description="then a new file")
    max_file_age_s: float = Field(default=3600.0, gt=0.0, le=86400.0, description="then a new file")
    keep_mb: float = Field(
        default=4096.0, gt=0.0, le=1048576.0, description="the oldest files go beyond this total"
    )
    flush_s: float = Field(
        default=1.0, gt=0.0, le=60.0, description="at most this much is lost if ramsd is killed"
    )
    queue_limit: int = Field(default=100_000, ge=100, le=10_000_000)


class LoggingConfig(Strict):
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["text", "json"] = "text"


class DevicesConfig(Strict):
    ndi: ndi_adapter.Config = Field(default_factory=ndi_adapter.Config)
    iiwa: iiwa_adapter.Config = Field(default_factory=iiwa_adapter.Config)
    clicker: clicker_adapter.Config = Field(default_factory=clicker_adapter.Config)


ServicesConfig: type[BaseModel] = create_model(  # type: ignore[call-overload]
    "ServicesConfig",
    __base__=Strict,
    **{cls.name: (cls.Config, Field(default_factory=cls.Config)) for cls in SERVICES},
)
"""One ``[services.NAME]`` section per built-in service, validated by the service's own model."""


class DaemonConfig(Strict):
    server: ServerConfig = Field(default_factory=ServerConfig)
    logging: LoggingConfig = Field(default_factory=LoggingConfig)
    devices: DevicesConfig = Field(default_factory=DevicesConfig)
    services: ServicesConfig = Field(default_factory=ServicesConfig)
    workers: WorkersConfig = Field(default_factory=WorkersConfig)
    recording: RecordingConfig = Field(default_factory=RecordingConfig)
    data_dir: str = Field(
        default_factory=lambda: str(default_data_dir()),
        description="absolute: $XDG_DATA_HOME/ramsd, else ~/.local/share/ramsd",
    )

    @property
    def simulated(self) -> bool:
        """True when any device is simulated: the simulated world exists."""
        return any(
            getattr(self.devices, name).mode == "simulated" for name in DevicesConfig.model_fields
        )


def _format(err: ValidationError) -> str:
    lines = []
    for e in err.errors(include_url=False):
        key = ".".join(str(p) for p in e["loc"]) or "(top level)"
        lines.append(f"{key}: {e['msg']}")
    return "invalid configuration:\n  " + "\n  ".join(lines)


def _set_dotted(tree: dict[str, Any], dotted: str, value: Any) -> None:
    node = tree
    parts = dotted.split(".")
    for p in parts[:-1]:
        child = node.setdefault(p, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{dotted}: {p} is not a section")
        node = child
    node[parts[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """``section.key=value`` with a TOML value (bare words are strings)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like section.key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def load_config(
    path: str | Path | None = None, overrides: dict[str, Any] | None = None
) -> DaemonConfig:
    tree: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            tree = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"config file {p} does not exist") from None
        except IsADirectoryError:
            raise ConfigError(f"config file {p} is a directory, not a TOML file") from None
        except PermissionError:
            raise ConfigError(f"config file {p} cannot be read: permission denied") from None
        except UnicodeDecodeError as e:
            raise ConfigError(
                f"config file {p} is not UTF-8 text (byte {e.start}: {e.reason})"
            ) from None
        except OSError as e:
            raise ConfigError(f"config file {p} cannot be read: {e.strerror or e}") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config file {p} is not valid TOML: {e}") from None
    for key, value in (overrides or {}).items():
        _set_dotted(tree, key, value)
    try:
        return DaemonConfig.model_validate(tree)
    except ValidationError as e:
        raise ConfigError(_format(e)) from None


def preflight(config: DaemonConfig) -> None:
    """What start-up would refuse beyond the schema: unusable paths and files the devices need.

    Raises :class:`ConfigError` listing every problem (``ramsd --check-config`` runs this).
    """
    problems: list[str] = []
    data = Path(config.data_dir)
    probe = data
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        problems.append(f"data_dir: {probe} is not a directory")
    elif not os.access(probe, os.W_OK | os.X_OK):
        problems.append(
            f"data_dir: {data} cannot be created or written (no write access to {probe})"
        )
    for name in DevicesConfig.model_fields:
        dev = getattr(config.devices, name)
        check = getattr(dev, "preflight", None)
        if dev.mode != "off" and check is not None:
            problems.extend(f"devices.{name}.{p}" for p in check())
    if problems:
        raise ConfigError("configuration cannot be used:\n  " + "\n  ".join(problems))


def to_toml(config: DaemonConfig) -> str:
    """The effective configuration as TOML, every default included (``ramsd --print-config``)."""
    lines: list[str] = []

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(type(v))

    def table(name: str, d: dict[str, Any]) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict) and not _is_tables(v)}
        if name and scalars:
            lines.append(f"\n[{name}]")
        for k, v in scalars.items():
            if v is None:
                lines.append(f"# {k} = (unset)")
            else:
                lines.append(f"{k} = {value(v)}")
        for k, v in d.items():
            full = f"{name}.{k}" if name else k
            if isinstance(v, dict):
                table(full, v)
            elif _is_tables(v):
                for item in v:
                    lines.append(f"\n[[{full}]]")
                    lines.extend(f"{ik} = {value(iv)}" for ik, iv in item.items() if iv is not None)

    table("", config.model_dump(mode="json"))
    return "\n".join(lines).lstrip("\n") + "\n"


def _is_tables(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)
