"""Daemon adapter for the iiwa device (placeholder until its device issue lands).

The device issue replaces this module: Config (the ``[devices.iiwa]`` section of the config
file, validated by pydantic) and ``make_service(config) -> DeviceService | None``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict

from server.devices.base import DeviceService


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid")
    mode: Literal["simulated", "off"] = "simulated"


def make_service(config: Config) -> DeviceService | None:
    return None
