"""Typed in-process events and the one bus that carries them.

Device adapters emit small frozen dataclasses (a clicker press, a marker lost, an FRI state
change); pipelines subscribe by type. Subscribing to a base class receives its subclasses too
(``DeviceEvent`` sees everything). Handlers are plain synchronous callables run on the event loop:
they must be quick (no I/O; schedule a task for anything longer). A handler that raises is logged
with the event and never stops delivery to the others.

No asyncio import: the bus is plain Python, so it can be tested and used without a loop.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, TypeVar

log = logging.getLogger("ramsd.events")


@dataclass(frozen=True)
class DeviceEvent:
    """Base of every event. ``stamp``: the daemon's monotonic clock, seconds."""

    stamp: float

    @property
    def source(self) -> str:
        return "daemon"

    def fields(self) -> dict[str, Any]:
        """The event's fields, for logs and the audit trail."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


# -- clicker -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ClickerEventBase(DeviceEvent):
    device_id: int
    buttons: int = 0
    battery: float | None = None
    device_seq: int | None = None

    @property
    def source(self) -> str:
        return "clicker"


@dataclass(frozen=True)
class ClickerSelect(ClickerEventBase):
    """A click: select the target under the probe's ray."""


@dataclass(frozen=True)
class ClickerNudge(ClickerEventBase):
    """Joystick deflection: move the target in its tangent plane at ``velocity_m_s``."""

    velocity_m_s: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class ClickerConfirm(ClickerEventBase):
    """A long press configured as confirm."""


@dataclass(frozen=True)
class ClickerCancel(ClickerEventBase):
    """A long press configured as cancel."""


@dataclass(frozen=True)
class ClickerLost(ClickerEventBase):
    """No accepted datagram from this clicker for its loss budget."""


@dataclass(frozen=True)
class ClickerFound(ClickerEventBase):
    """The first accepted datagram of a clicker, or the first after it was lost."""


# -- NDI tracker ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class MarkerEvent(DeviceEvent):
    tool: str  # configured tool name
    role: str  # patient | clicker | tool | hmd | reference
    frame: str  # the marker's frame in the graph, e.g. "O_head"

    @property
    def source(self) -> str:
        return "ndi"


@dataclass(frozen=True)
class MarkerLost(MarkerEvent):
    reason: str = ""  # "missing", "out_of_volume", "invalid: ...", "tracker disconnected"


@dataclass(frozen=True)
class MarkerFound(MarkerEvent):
    pass


# -- KUKA iiwa -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class FriEvent(DeviceEvent):
    @property
    def source(self) -> str:
        return "iiwa"


@dataclass(frozen=True)
class FriStateChanged(FriEvent):
    old: str | None
    new: str
    explanation: str = ""


@dataclass(frozen=True)
class FriQualityChanged(FriEvent):
    old: str | None
    new: str
    explanation: str = ""


@dataclass(frozen=True)
class FriStalled(FriEvent):
    what: str
    seconds: float
    explanation: str = ""


@dataclass(frozen=True)
class FollowerChanged(FriEvent):
    state: str
    fault: str | None = None


@dataclass(frozen=True)
class FriCommandClamped(FriEvent):
    reason: str


@dataclass(frozen=True)
class FriProcessExited(FriEvent):
    explanation: str


# -- pipelines: the moments other services (the workflow) follow ------------------------------
@dataclass(frozen=True)
class PipelineEvent(DeviceEvent):
    """A pipeline service's result, emitted once when it happens."""

    @property
    def source(self) -> str:
        return "service"


@dataclass(frozen=True)
class CalibrationStored(PipelineEvent):
    """A calibration run's result was stored and applied (``procedure``: hmd, pivot, patient,
    robot); ``record`` is its row in the store."""

    procedure: str
    record: int
    run: int
    session: str
    client: str
    translation_mm: float = 0.0
    rotation_deg: float = 0.0
    figures: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class TargetSet(PipelineEvent):
    """The navigation target changed: ``available`` when it has an instrument pose (else
    ``reason`` says why not, or the target was cleared: ``point`` is None)."""

    available: bool
    point: tuple[float, float, float] | None = None  # MRI, metres
    name: str = ""
    how: str = ""  # ray, nudge, named, landmark, mri
    reason: str = ""


@dataclass(frozen=True)
class PreviewReady(PipelineEvent):
    """A plan became the latest preview (``kind``: placement, joint_move)."""

    plan_id: str
    kind: str
    session: str
    client: str
    duration_s: float = 0.0


@dataclass(frozen=True)
class ExecutionConfirmed(PipelineEvent):
    """The lease holder confirmed ``plan_id`` and the robot started it."""

    plan_id: str
    kind: str
    session: str
    client: str


@dataclass(frozen=True)
class ExecutionEnded(PipelineEvent):
    """A plan ended without moving further: ``state`` done, stopped, faulted, or refused (it
    failed re-validation at its confirm)."""

    plan_id: str
    kind: str
    state: str
    code: str = ""
    message: str = ""
    session: str = ""  # who stopped it (stop_motion, a workflow abort); empty: the daemon
    client: str = ""


@dataclass(frozen=True)
class PatientMovedAtTarget(PipelineEvent):
    """After a TMS placement ended ``done`` with the instrument at its target, the patient
    marker moved beyond the patient motion tolerance (the target must be recomputed)."""

    plan_id: str
    session: str  # who confirmed the placement
    message: str
    translation: float  # m, the marker from its pose at the end of the placement
    rotation: float  # rad


E = TypeVar("E", bound=DeviceEvent)
Handler = Callable[[Any], None]


class EventBus:
    """Typed publish/subscribe. ``subscribe(MarkerLost, fn)`` returns a function that undoes it."""

    def __init__(self) -> None:
        self._handlers: list[tuple[type[DeviceEvent], Handler]] = []
        self.emitted = 0
        self.handler_errors = 0

    def subscribe(self, kind: type[E], handler: Callable[[E], None]) -> Callable[[], None]:
        entry = (kind, handler)
        self._handlers.append(entry)

        def unsubscribe() -> None:
            if entry in self._handlers:
                self._handlers.remove(entry)

        return unsubscribe

    def emit(self, event: DeviceEvent) -> int:
        """Deliver ``event`` to every handler of its type or a base type; return how many."""
        self.emitted += 1
        n = 0
        for kind, handler in list(self._handlers):
            if not isinstance(event, kind):
                continue
            n += 1
            try:
                handler(event)
            except Exception:
                self.handler_errors += 1
                log.exception("event handler failed on %s", type(event).__name__)
        if n == 0:
            log.debug("event with no subscriber: %s %s", type(event).__name__, event.fields())
        return n

    def __repr__(self) -> str:
        return f"<EventBus handlers={len(self._handlers)} emitted={self.emitted}>"
