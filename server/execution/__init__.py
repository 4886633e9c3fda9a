"""The execution path's pure core: safety supervisor, plan lifecycle, joint moves and braking.

Synchronous and clock-free (``now`` is an argument); no asyncio, sockets, pydantic or protocol.
The service in ``server/services/`` feeds it snapshots and carries out its decisions.
"""

from server.execution.config import ExecutionConfig, InvalidConfig, UnknownPose
from server.execution.joint_move import Braking, InvalidMove, braking_trajectory, plan_joint_move
from server.execution.lifecycle import (
    AuditRecord,
    Confirmed,
    ForbiddenTransition,
    LifecycleError,
    Plan,
    PlanLifecycle,
    PlanState,
    Progress,
    Refusal,
    RefusalCode,
    make_plan,
    plan_id,
)
from server.execution.supervisor import (
    Allow,
    AvatarSnapshot,
    Cause,
    Decision,
    DeviationSnapshot,
    ExecutionSnapshot,
    Fault,
    FriSnapshot,
    Hold,
    LeaseSnapshot,
    PatientMotionSnapshot,
    Reason,
    SafetySupervisor,
    Stop,
    SupervisorInputs,
    assess,
)
from server.execution.trajectory_check import Violation, check_trajectory

__all__ = [
    "Allow",
    "AuditRecord",
    "AvatarSnapshot",
    "Braking",
    "Cause",
    "Confirmed",
    "Decision",
    "DeviationSnapshot",
    "ExecutionConfig",
    "ExecutionSnapshot",
    "Fault",
    "ForbiddenTransition",
    "FriSnapshot",
    "Hold",
    "InvalidConfig",
    "InvalidMove",
    "LeaseSnapshot",
    "LifecycleError",
    "PatientMotionSnapshot",
    "Plan",
    "PlanLifecycle",
    "PlanState",
    "Progress",
    "Reason",
    "Refusal",
    "RefusalCode",
    "SafetySupervisor",
    "Stop",
    "SupervisorInputs",
    "UnknownPose",
    "Violation",
    "assess",
    "braking_trajectory",
    "check_trajectory",
    "make_plan",
    "plan_id",
    "plan_joint_move",
]
