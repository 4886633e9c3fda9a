"""Command guard: every joint position we send stays within position, velocity and acceleration
limits. It clamps or holds; it never disconnects (a guard that closes the connection near a limit
made the FRI session flap in lbr_fri_ros2, spec section 12 #194).

Per joint and per command period ``dt`` (= sendPeriod x receiveMultiplier), with the previous
command ``q0`` and its velocity ``v0 = (q0 - q_-1) / dt``, the next velocity ``v`` is clamped to

- ``|v| <= qd_max`` (velocity limit),
- ``|v - v0| <= qdd_max * dt`` (acceleration limit),
- the braking bound toward each position limit at distance ``d``: the discrete stop sequence
  ``v, v - a dt, v - 2 a dt, ...`` travels ``v dt / 2 + v^2 / (2 a)`` after this step, so
  ``v <= a (-dt/2 + sqrt(dt^2/4 + 2 d' / a))`` with ``d' = d - a dt^2 / 8`` (a stop that does
  not end on a whole step). That bound decreases by exactly ``a dt`` per step
  along a full brake, so following it never needs more than the acceleration limit;

then ``q = q0 + v dt`` (and a final clip into the position limits). When the constraints
conflict (a previous state already outside them, e.g. after the limits were tightened), position
wins over velocity, velocity over acceleration. A non-finite request is held: the guard brakes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from devices.iiwa.limits import JointLimits

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class GuardResult:
    q: Array  # the position to send, (7,) rad
    clamped: bool  # the request was changed
    reason: str  # "" | "position" | "velocity" | "acceleration" | "non_finite" (first cause)


def braking_speed(distance: Array, accel: Array, dt: float) -> Array:
    """Largest speed from which a discrete brake at ``accel`` stops within ``distance`` (>= 0)."""
    # the a dt^2 / 8 term covers a stop that does not end on a whole step: the discrete
    # sum v dt + sum_i (v - i a dt) dt peaks half a step past v / (a dt)
    d = np.maximum(distance - accel * dt * dt / 8, 0.0)
    return accel * (-dt / 2 + np.sqrt(dt * dt / 4 + 2 * d / accel))


class CommandGuard:
    """Stateful: remembers the last command and its velocity. ``reset`` before a new motion."""

    def __init__(self, limits: JointLimits) -> None:
        self.limits = limits
        self._q: Array | None = None
        self._v: Array = np.zeros(7)
        self._req: Array | None = None  # the previous request (its velocity is tracked)
        self.clamp_count = 0
        self.hold_count = 0

    def __repr__(self) -> str:
        return f"<CommandGuard clamps={self.clamp_count} holds={self.hold_count}>"

    @property
    def last(self) -> Array | None:
        return None if self._q is None else self._q.copy()

    @property
    def velocity(self) -> Array:
        return self._v.copy()

    def reset(self, q: Array, v: Array | None = None) -> None:
        """Synchronise to the robot's current command (e.g. the IPO position), at rest."""
        qa = np.asarray(q, dtype=np.float64).reshape(7)
        self._q = qa.copy()
        self._req = None
        self._v = np.zeros(7) if v is None else np.asarray(v, dtype=np.float64).reshape(7).copy()

    def step(self, q_request: Array | None, dt: float) -> GuardResult:
        """The command to send this period, as close to ``q_request`` as the limits allow."""
        if self._q is None:
            raise RuntimeError("CommandGuard.step before reset(): no reference position")
        if not dt > 0:
            raise ValueError(f"command period must be > 0, got {dt}")
        lim = self.limits
        q0, v0 = self._q, self._v
        reason = ""
        if q_request is None:
            self._req = None
            v_req = np.zeros(7)
        else:
            req = np.asarray(q_request, dtype=np.float64).reshape(7)
            if not np.all(np.isfinite(req)):
                self.hold_count += 1
                reason = "non_finite"
                self._req = None
                v_req = np.zeros(7)
            else:
                v_req = (req - q0) / dt
                # approach the request without overshoot: beyond the request's own velocity,
                # close the gap no faster than a brake at the acceleration limit allows
                v_t = np.zeros(7) if self._req is None else (req - self._req) / dt
                gap = req - q0
                slack = braking_speed(np.abs(gap), lim.qdd_max, dt)
                # a gap under a dt^2 closes in one step and stops in the next within the limit
                small = np.abs(gap) <= lim.qdd_max * dt * dt
                slack = np.where(small, np.abs(gap) / dt, slack)
                v_req = v_t + np.clip(v_req - v_t, -slack, slack)
                self._req = req.copy()
        v = v_req.copy()
        # acceleration
        lo_a, hi_a = v0 - lim.qdd_max * dt, v0 + lim.qdd_max * dt
        v_acc = np.clip(v, lo_a, hi_a)
        if not reason and np.any(v_acc != v):
            reason = "acceleration"
        v = v_acc
        # velocity
        v_vel = np.clip(v, -lim.qd_max, lim.qd_max)
        if not reason and np.any(v_vel != v):
            reason = "velocity"
        v = v_vel
        # position (braking bound toward each limit)
        up = braking_speed(lim.q_max - q0, lim.qdd_max, dt)
        down = braking_speed(q0 - lim.q_min, lim.qdd_max, dt)
        v_pos = np.clip(v, -down, up)
        if not reason and np.any(v_pos != v):
            reason = "position"
        v = v_pos
        q = q0 + v * dt
        # rounding guard; a joint already outside its limits (tightened limits) has a zero
        # braking bound outward and moves back inside no faster than the other bounds allow
        inside = (q0 >= lim.q_min) & (q0 <= lim.q_max)
        q = np.where(inside, np.clip(q, lim.q_min, lim.q_max), q)
        v = (q - q0) / dt
        if reason and reason != "non_finite":
            self.clamp_count += 1
        self._q, self._v = q, v
        return GuardResult(q=q.copy(), clamped=bool(reason), reason=reason)
