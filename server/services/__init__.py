"""Pipeline services: one module per pipeline, each with a :class:`~server.services.base.Service`.

``SERVICES`` lists the built-in ones in start order; the config has one section per name.
"""

from __future__ import annotations

from server.services.avatar import AvatarService
from server.services.base import Service
from server.services.calibration import CalibrationService
from server.services.execution import ExecutionService
from server.services.foxglove import FoxgloveService
from server.services.hmd import HmdService
from server.services.navigation import NavigationService
from server.services.planning import PlanningService
from server.services.slicer import SlicerService
from server.services.workflow import WorkflowService

SERVICES: tuple[type[Service], ...] = (
    HmdService,
    AvatarService,
    ExecutionService,
    NavigationService,
    CalibrationService,
    PlanningService,
    WorkflowService,
    SlicerService,
    FoxgloveService,
)


def service_classes() -> dict[str, type[Service]]:
    return {cls.name: cls for cls in SERVICES}
