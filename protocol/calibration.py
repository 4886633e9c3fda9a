"""Protocol 1.9: calibration and registration runs (HMD, clicker pivot, patient, robot).

Each procedure is a run the lease holder drives with four requests: ``calibration_start``,
``calibration_sample`` (record one sample now), ``calibration_finish`` (solve, check, store and
apply) and ``calibration_cancel``. Every request is answered with a ``calibration_state`` (the
finish with a ``calibration_result``); the same states and results are published on the reliable
``calibration`` topic, so a second display follows the run.

- ``hmd``: the headset sends its own infrared-tracking readings of the reference marker as
  ``hmd_marker`` messages (``H <- O_ref``, stamped on the headset's clock like ``hmd_pose``);
  each is paired with the tracker's readings at that instant. No ``calibration_sample`` needed.
- ``pivot``: each ``calibration_sample`` records the tracker's clicker marker pose while the
  operator pivots the clicker about its tip.
- ``patient``: a ``calibration_sample`` with ``fiducial`` digitises that fiducial at the
  calibrated clicker tip; without it, one surface point.
- ``robot``: each ``calibration_sample`` previews the next proposed robot pose (answered with
  a ``plan_preview``); the operator confirms it with ``confirm_execute``; when the motion is done
  the daemon records the flange and tool-marker poses by itself.

In simulated mode navigation's ``sim_clicker`` (with a ``pose``) moves the simulated clicker
(what a hand would do).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from protocol.common import Bool, FrameName, Name, Pose, RequestId, Stamp, WireModel
from protocol.topics import CalibrationMessage, Fiducial, Procedure, Result, RunState, RunStatus


# -- client -> server ----------------------------------------------------------------------------
class CalibrationStart(WireModel):
    """Start a run of ``procedure`` (a run of the same procedure in progress is cancelled)."""

    type: Literal["calibration_start"] = "calibration_start"
    id: RequestId
    procedure: Procedure
    auto: Bool = Field(
        default=False,
        description="pivot, and patient surface points: record a sample whenever the tracked "
        "clicker has moved enough since the last one (no calibration_sample needed)",
    )


class CalibrationSample(WireModel):
    """Record one sample of the running ``procedure`` now (see the module text per procedure)."""

    type: Literal["calibration_sample"] = "calibration_sample"
    id: RequestId
    procedure: Procedure
    fiducial: Name | None = Field(
        default=None, description="patient: the fiducial digitised now; absent: a surface point"
    )


class CalibrationFinish(WireModel):
    """Solve the run, check it against the configured bounds, store it and apply it."""

    type: Literal["calibration_finish"] = "calibration_finish"
    id: RequestId
    procedure: Procedure


class CalibrationCancel(WireModel):
    type: Literal["calibration_cancel"] = "calibration_cancel"
    id: RequestId
    procedure: Procedure


class HmdMarker(WireModel):
    """The headset's infrared-tracking reading of a marker: ``pose`` is ``H <- marker``."""

    type: Literal["hmd_marker"] = "hmd_marker"
    stamp: Stamp = Field(description="when the headset measured it, on the headset's clock")
    marker: FrameName = Field(default="O_ref", description="which marker (the reference)")
    pose: Pose = Field(description="the marker in the headset frame H (frame must be 'H')")


# -- server -> client ----------------------------------------------------------------------------
class CalibrationState(RunStatus):
    type: Literal["calibration_state"] = "calibration_state"
    reply_to: RequestId | None = None


class CalibrationResult(Result):
    type: Literal["calibration_result"] = "calibration_result"
    reply_to: RequestId | None = None


__all__ = [
    "CalibrationCancel",
    "CalibrationFinish",
    "CalibrationMessage",
    "CalibrationResult",
    "CalibrationSample",
    "CalibrationStart",
    "CalibrationState",
    "Fiducial",
    "HmdMarker",
    "Procedure",
    "Result",
    "RunState",
    "RunStatus",
]
