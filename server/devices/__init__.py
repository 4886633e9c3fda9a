"""Device adapters: one module per device, each with ``Config`` and ``make_service(config)``."""

from __future__ import annotations

import importlib
from types import ModuleType

DEVICE_NAMES: tuple[str, ...] = ("ndi", "iiwa", "clicker")


def adapter(name: str) -> ModuleType:
    """The adapter module ``server.devices.<name>``."""
    if name not in DEVICE_NAMES:
        raise KeyError(name)
    return importlib.import_module(f"server.devices.{name}")
