"""Protocol 1.11: a procedure's workflow (TMS or femoroplasty) as explicit steps.

The lease holder starts a procedure with ``workflow_start``; the daemon then follows the other
requests' results (a calibration stored, a target set, a placement previewed, confirmed,
executed) and moves the workflow on by itself. ``workflow_advance`` accepts the current step's
result (the instrument preview, the trajectory) or, in a calibration step, the result already
stored; ``workflow_back`` reopens the previous step; ``workflow_abort`` ends the procedure (and
stops the robot). Every reply is a ``workflow_state``; the same status is published on the
reliable ``workflow`` topic. A request the current step does not allow gets ``wrong_step`` with
a sentence saying why and what to do, and changes nothing.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from protocol.common import RequestId, WireModel
from protocol.topics import WorkflowMessage, WorkflowProcedure, WorkflowStatus, WorkflowStep


# -- client -> server ----------------------------------------------------------------------------
class WorkflowStart(WireModel):
    """Start ``procedure`` (refused while another procedure is active: abort it first)."""

    type: Literal["workflow_start"] = "workflow_start"
    id: RequestId
    procedure: WorkflowProcedure


class WorkflowAdvance(WireModel):
    """Accept the current step's result, or (calibration steps) the stored one."""

    type: Literal["workflow_advance"] = "workflow_advance"
    id: RequestId
    step: WorkflowStep | None = Field(
        default=None,
        description="the step the operator means; refused if the workflow is elsewhere",
    )


class WorkflowBack(WireModel):
    """Reopen the previous step."""

    type: Literal["workflow_back"] = "workflow_back"
    id: RequestId
    step: WorkflowStep | None = Field(
        default=None, description="the step the operator means (the current one)"
    )


class WorkflowAbort(WireModel):
    """End the procedure now; a motion in progress is stopped."""

    type: Literal["workflow_abort"] = "workflow_abort"
    id: RequestId
    reason: str = Field(default="", max_length=512)


class GetWorkflow(WireModel):
    type: Literal["get_workflow"] = "get_workflow"
    id: RequestId


# -- server -> client ----------------------------------------------------------------------------
class WorkflowState(WorkflowStatus):
    type: Literal["workflow_state"] = "workflow_state"
    reply_to: RequestId | None = None


__all__ = [
    "GetWorkflow",
    "WorkflowAbort",
    "WorkflowAdvance",
    "WorkflowBack",
    "WorkflowMessage",
    "WorkflowStart",
    "WorkflowState",
    "WorkflowStatus",
]
