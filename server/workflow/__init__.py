"""The procedures' workflows as state machines: pure and synchronous (``now`` is an argument).

:mod:`server.workflow.steps` names the procedures, their steps in order and what the operator
does at each; :mod:`server.workflow.machine` is the one table of allowed transitions and the
:class:`Workflow` that walks it. The service in ``server/services/workflow.py`` feeds it what the
other pipelines did and what the operator asked, and publishes, audits and persists the result.
"""

from server.workflow.machine import (
    DAEMON,
    OPERATOR,
    TRANSITIONS,
    Actor,
    Event,
    InvalidSnapshot,
    InvalidTransition,
    StepResult,
    Stored,
    Transition,
    Workflow,
    WorkflowConfig,
    WorkflowError,
    mermaid,
)
from server.workflow.steps import (
    CALIBRATION_OF,
    DURABLE,
    ORDER,
    STEP_OF_CALIBRATION,
    TERMINAL,
    Procedure,
    Step,
    hint,
)

__all__ = [
    "CALIBRATION_OF",
    "DAEMON",
    "DURABLE",
    "OPERATOR",
    "ORDER",
    "STEP_OF_CALIBRATION",
    "TERMINAL",
    "TRANSITIONS",
    "Actor",
    "Event",
    "InvalidSnapshot",
    "InvalidTransition",
    "Procedure",
    "Step",
    "StepResult",
    "Stored",
    "Transition",
    "Workflow",
    "WorkflowConfig",
    "WorkflowError",
    "hint",
    "mermaid",
]
