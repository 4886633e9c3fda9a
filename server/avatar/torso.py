"""Neck, chest yaw and shoulders estimated from the head pose and (when tracked) the wrists.

The recipe (after VRArmIK, Parger et al., "Human Upper-Body Inverse Kinematics for Increased
Embodiment in Consumer-Grade Virtual Reality", VRST 2018):

1. neck = head + R_head (0, -neck_down, +neck_back)   (head frame: +Y up, -Z forward, OpenXR VIEW)
2. chest yaw = the horizontal direction of h_L + h_R, h = unit vectors from the point below the
   neck at shoulder height to each wrist; hands behind the body (the sum points behind the head's
   forward) are mirrored to the front across the head's lateral plane; without both wrists, the
   head's yaw. The result is clamped to +-80 degrees of the head's yaw (after the mirror the
   hands alone give at most 90), low-pass filtered (``smooth_yaw``) and clamped again, so a fast
   head turn drags the chest along.
3. shoulder centre = neck + R_chest (0, -shoulder_drop, +shoulder_back); the shoulder joints are
   +-shoulder_width / 2 along the chest's right axis; the hip centre torso_length below.

The chest stays upright (pitch and roll 0): a crouch or a lean over the table is not modelled.
Time is an argument: the filter state is the previous ``TorsoState`` and the step ``dt``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from server.avatar import _checks as chk
from server.avatar import _vec
from server.avatar._checks import F64
from server.avatar.body import BodyDimensions

UP_W: tuple[float, float, float] = (0.0, 1.0, 0.0)  # the headset world W: gravity-aligned, +Y up
MAX_YAW_OFFSET = math.radians(80.0)  # chest yaw clamp around the head's yaw
YAW_TAU = 0.15  # s, time constant of the chest-yaw low-pass filter


@dataclass(frozen=True)
class TorsoState:
    """What the filter keeps between updates: the chest's forward direction (unit, horizontal)
    and the up axis it was computed with."""

    forward: F64
    up: F64


@dataclass(frozen=True)
class Torso:
    neck: F64  # (3,)
    shoulder_centre: F64
    left_shoulder: F64
    right_shoulder: F64
    hip: F64
    R_chest: F64  # (3, 3): columns right, up, back (the head frame's convention, upright)
    yaw_source: Literal["hands", "head"]
    hands_behind: bool  # the hands' direction was mirrored to the front
    clamped: bool  # the chest yaw hit +-MAX_YAW_OFFSET around the head's yaw
    state: TorsoState

    @property
    def forward(self) -> F64:
        return self.state.forward


def horizontal(v: F64, up: F64) -> F64:
    return v - float(v @ up) * up


def signed_angle(f0: F64, f1: F64, up: F64) -> float:
    """Angle (rad) about ``up`` from horizontal ``f0`` to horizontal ``f1``."""
    return math.atan2(float(up @ _vec.cross(f0, f1)), float(f0 @ f1))


def rotate_about(f: F64, up: F64, angle: float) -> F64:
    """Horizontal ``f`` rotated about ``up`` by ``angle`` (Rodrigues with f . up = 0)."""
    return f * math.cos(angle) + _vec.cross(up, f) * math.sin(angle)


def head_forward(R_head: F64, up: F64) -> F64:
    """The head's yaw as a horizontal unit vector, defined at any pitch.

    f = h(-z) - ((-z) . up) h(y), h = projection on the horizontal plane: for a pure pitch
    theta this is (cos theta + sin^2 theta) times the level forward, never zero for |theta| <=
    90 degrees (looking straight down, the head's +Y points forward)."""
    back, head_up = R_head[:, 2], R_head[:, 1]
    f = horizontal(-back, up) - float(-back @ up) * horizontal(head_up, up)
    n = _vec.norm(f)
    if n < 1e-9:  # upside down and rolled: no yaw to speak of; any horizontal direction
        f = horizontal(np.roll(up, 1), up)
        n = _vec.norm(f)
    return f / n


def smooth_yaw(previous: F64, target: F64, up: F64, dt: float, tau: float = YAW_TAU) -> F64:
    """First-order low-pass of the yaw: psi_k = psi_{k-1} + (1 - exp(-dt / tau)) wrap(psi* -
    psi_{k-1}), the exact step of d psi / dt = (psi* - psi) / tau for a target held over dt."""
    alpha = 1.0 - math.exp(-dt / tau)
    return rotate_about(previous, up, alpha * signed_angle(previous, target, up))


def estimate_torso(
    T_W_head: ArrayLike,
    left_wrist: ArrayLike | None,
    right_wrist: ArrayLike | None,
    dims: BodyDimensions,
    previous: TorsoState | None = None,
    dt: float = 0.0,
    *,
    up: ArrayLike = UP_W,
    tau: float = YAW_TAU,
) -> Torso:
    """Neck, shoulders and hip in the frame of ``T_W_head`` (gravity-aligned, ``up`` the unit up
    axis). Wrists (3,) or None when not tracked; ``previous`` None starts the filter at its
    target; ``dt`` (s, >= 0) since ``previous``."""
    T = chk.pose(T_W_head, "T_W_head")
    u = chk.unit(up, "up")
    dt = chk.non_negative(dt, "dt")
    tau = chk.positive(tau, "tau")
    wl = None if left_wrist is None else chk.finite(left_wrist, "left_wrist", (3,))
    wr = None if right_wrist is None else chk.finite(right_wrist, "right_wrist", (3,))
    prev = None if previous is None else chk.finite(previous.forward, "previous.forward", (3,))
    return torso_of(T, wl, wr, dims, prev, dt, u, tau)


def torso_of(
    T: F64,
    wl: F64 | None,
    wr: F64 | None,
    dims: BodyDimensions,
    previous_forward: F64 | None,
    dt: float,
    u: F64,
    tau: float,
) -> Torso:
    """``estimate_torso`` on validated input (a rigid T, finite wrists, unit ``u``)."""
    R_h, p_h = T[:3, :3], T[:3, 3]

    neck = p_h + R_h @ np.array([0.0, -dims.neck_down, dims.neck_back])
    f_head = head_forward(R_h, u)

    target, source, behind = f_head, "head", False
    if wl is not None and wr is not None:
        ref = neck - dims.shoulder_drop * u  # at shoulder height, independent of the yaw
        hl, hr = wl - ref, wr - ref
        nl, nr = _vec.norm(hl), _vec.norm(hr)
        if nl > 1e-6 and nr > 1e-6:
            s = horizontal(hl / nl + hr / nr, u)
            ns = _vec.norm(s)
            if ns > 1e-3:
                target, source = s / ns, "hands"
                if float(target @ f_head) < 0.0:  # hands behind the body: mirror to the front
                    target = target - 2.0 * float(target @ f_head) * f_head
                    behind = True
    target, clamped = _clamp(target, f_head, u)
    if previous_forward is not None:
        prev = horizontal(previous_forward, u)
        n = _vec.norm(prev)
        if n > 1e-6:
            target, again = _clamp(smooth_yaw(prev / n, target, u, dt, tau), f_head, u)
            clamped = clamped or again
    f = target / _vec.norm(target)

    right = _vec.cross(f, u)
    R_chest = np.column_stack([right, u, -f])
    centre = neck - dims.shoulder_drop * u - dims.shoulder_back * f
    half = 0.5 * dims.shoulder_width * right
    return Torso(
        neck=neck,
        shoulder_centre=centre,
        left_shoulder=centre - half,
        right_shoulder=centre + half,
        hip=centre - dims.torso_length * u,
        R_chest=R_chest,
        yaw_source="hands" if source == "hands" else "head",
        hands_behind=behind,
        clamped=clamped,
        state=TorsoState(forward=f, up=u),
    )


def _clamp(f: F64, f_head: F64, up: F64) -> tuple[F64, bool]:
    a = signed_angle(f_head, f, up)
    if abs(a) <= MAX_YAW_OFFSET:
        return f, False
    return rotate_about(f_head, up, math.copysign(MAX_YAW_OFFSET, a)), True
