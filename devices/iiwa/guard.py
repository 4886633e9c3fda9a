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

import math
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
        self._req_l: list[float] | None = None  # the previous request (its velocity is tracked)
        self._c = list(
            zip(
                limits.q_min.tolist(),
                limits.q_max.tolist(),
                limits.qd_max.tolist(),
                limits.qdd_max.tolist(),
                strict=True,
            )
        )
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
        self._req_l = None
        self._v = np.zeros(7) if v is None else np.asarray(v, dtype=np.float64).reshape(7).copy()

    def step(self, q_request: Array | None, dt: float) -> GuardResult:
        """The command to send this period, as close to ``q_request`` as the limits allow.

        Per-joint scalar arithmetic: for 7 values it is several times cheaper than numpy, and
        this runs in the FRI loop on every reply.
        """
        if self._q is None:
            raise RuntimeError("CommandGuard.step before reset(): no reference position")
        if not dt > 0:
            raise ValueError(f"command period must be > 0, got {dt}")
        c = self._c
        q0 = self._q.tolist()
        v0 = self._v.tolist()
        reason = ""
        req: list[float] | None = None
        if q_request is not None:
            req = [float(x) for x in np.asarray(q_request, dtype=np.float64).reshape(7)]
            if not all(map(math.isfinite, req)):
                self.hold_count += 1
                reason = "non_finite"
                req = None
        prev_req = self._req_l if req is not None else None
        acc_hit = vel_hit = pos_hit = False
        q_out = [0.0] * 7
        v_out = [0.0] * 7
        dt2_8 = dt * dt / 8
        for j in range(7):
            qmin, qmax, vmax, a = c[j]
            q0j, v0j = q0[j], v0[j]
            if req is None:
                v = 0.0
            else:
                gap = req[j] - q0j
                v = gap / dt
                # approach the request without overshoot: beyond the request's own velocity,
                # close the gap no faster than a brake at the acceleration limit allows
                vt = 0.0 if prev_req is None else (req[j] - prev_req[j]) / dt
                agap = abs(gap)
                # a gap under a dt^2 closes in one step and stops in the next within a
                slack = agap / dt if agap <= a * dt * dt else _brake(agap, a, dt, dt2_8)
                v = vt + min(max(v - vt, -slack), slack)
            # acceleration
            lo, hi = v0j - a * dt, v0j + a * dt
            if v < lo or v > hi:
                v = lo if v < lo else hi
                acc_hit = True
            # velocity
            if v < -vmax or v > vmax:
                v = -vmax if v < -vmax else vmax
                vel_hit = True
            # position: braking bound toward each limit
            up = _brake(qmax - q0j, a, dt, dt2_8)
            down = _brake(q0j - qmin, a, dt, dt2_8)
            if v > up or v < -down:
                v = up if v > up else -down
                pos_hit = True
            q = q0j + v * dt
            # rounding guard; a joint already outside its limits (tightened limits) has a zero
            # braking bound outward and moves back inside no faster than the other bounds allow
            if qmin <= q0j <= qmax:
                q = min(max(q, qmin), qmax)
            q_out[j] = q
            v_out[j] = (q - q0j) / dt
        if not reason:
            reason = (
                "acceleration"
                if acc_hit
                else "velocity"
                if vel_hit
                else "position"
                if pos_hit
                else ""
            )
        if reason and reason != "non_finite":
            self.clamp_count += 1
        self._req_l = req
        self._q = np.array(q_out)
        self._v = np.array(v_out)
        return GuardResult(q=self._q.copy(), clamped=bool(reason), reason=reason)


def _brake(distance: float, a: float, dt: float, dt2_8: float) -> float:
    """Scalar :func:`braking_speed`."""
    d = distance - a * dt2_8
    if d <= 0.0:
        return 0.0
    return a * (-dt / 2 + math.sqrt(dt * dt / 4 + 2 * d / a))
