"""Trajectory follower: streams the interpolated position of a joint trajectory each command
cycle, and stops smoothly (within the limits) on request or on any fault.

It runs inside :class:`~devices.iiwa.session.FriSession`: ``observe`` sees every monitoring
message (fault checks), ``desired`` is asked for the position whenever a reply is due in
COMMANDING_ACTIVE; the session's :class:`~devices.iiwa.guard.CommandGuard` then enforces the
limits on whatever it returns. Faults: connection quality below ``min_quality`` (GOOD), a safety
stop, the controller leaving COMMANDING_ACTIVE, commanded-vs-measured deviation beyond
``deviation_tolerance``, and the trajectory's source gone stale (no ``heartbeat`` for
``stale_after`` s).

A stop keeps to the path: trajectory time is slowed by a rate that ramps linearly from its value
to 0 over ``T_stop = max_j |qd_j| / (0.5 qdd_max_j)``, so the robot decelerates along the planned
path with half the acceleration budget to spare (the guard holds the hard limit anyway).
"""

from __future__ import annotations

import logging
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from devices.iiwa.limits import JointLimits
from devices.iiwa.messages import MonitoringMessage, Quality, SafetyState, SessionState
from devices.iiwa.trajectory import JointTrajectory

Array = NDArray[np.float64]
log = logging.getLogger(__name__)


class FollowerState(StrEnum):
    IDLE = "idle"  # nothing to follow; holds
    PENDING = "pending"  # a trajectory is loaded, waiting for COMMANDING_ACTIVE
    FOLLOWING = "following"
    STOPPING = "stopping"  # decelerating along the path (requested or fault)
    STOPPED = "stopped"  # at rest after a stop request
    DONE = "done"  # reached the end of the trajectory
    FAULT = "fault"  # at rest (or the session left ACTIVE) after a fault; see ``fault``


_ACTIVE = (FollowerState.PENDING, FollowerState.FOLLOWING, FollowerState.STOPPING)


class TrajectoryFollower:
    def __init__(
        self,
        limits: JointLimits,
        *,
        deviation_tolerance: float = 0.05,
        start_tolerance: float = 0.02,
        stale_after: float | None = None,
        min_quality: Quality = Quality.GOOD,
    ) -> None:
        self.limits = limits
        self.deviation_tolerance = deviation_tolerance
        self.start_tolerance = start_tolerance
        self.stale_after = stale_after
        self.min_quality = min_quality
        self.state = FollowerState.IDLE
        self.fault = ""  # the reason of the last fault, in words
        self.stop_reason = ""
        self._traj: JointTrajectory | None = None
        self._tau = 0.0  # trajectory time
        self._rate = 1.0  # d tau / dt
        self._rate_decay = 0.0  # per second, while stopping
        self._heartbeat: float | None = None
        self._hold: Array | None = None
        self.generation = 0  # bumped on every start, so a caller can tell trajectories apart

    def __repr__(self) -> str:
        return (
            f"<TrajectoryFollower {self.state.value} tau={self._tau:.3f} "
            f"rate={self._rate:.2f}{' fault=' + repr(self.fault) if self.fault else ''}>"
        )

    # -- control (from the application side) ------------------------------------------------
    @property
    def active(self) -> bool:
        return self.state in _ACTIVE

    @property
    def progress(self) -> float:
        return self._tau

    def start(self, traj: JointTrajectory, now: float) -> None:
        """Load a trajectory; it starts at the next command cycle in COMMANDING_ACTIVE."""
        if self.active:
            raise RuntimeError(f"follower is {self.state.value}; stop it first")
        lim = self.limits
        if np.any(traj.positions < lim.q_min) or np.any(traj.positions > lim.q_max):
            raise ValueError("trajectory leaves the joint position limits")
        self._traj = traj
        self._tau, self._rate, self._rate_decay = 0.0, 1.0, 0.0
        self.fault, self.stop_reason = "", ""
        self._heartbeat = now
        self.state = FollowerState.PENDING
        self.generation += 1

    def heartbeat(self, now: float) -> None:
        """The trajectory's source is alive (e.g. the daemon's process, the operator's client)."""
        if self._heartbeat is None or now > self._heartbeat:
            self._heartbeat = now

    def request_stop(self, now: float, reason: str = "stop requested") -> None:
        if self.state is FollowerState.PENDING:
            self.state, self.stop_reason = FollowerState.STOPPED, reason
            return
        if self.state is FollowerState.FOLLOWING:
            self._begin_stop(reason)

    # -- called by the session -------------------------------------------------------------
    def observe(self, msg: MonitoringMessage, last_command: Array | None, now: float) -> None:
        """Fault checks on every monitoring message."""
        if msg.session_state is not SessionState.COMMANDING_ACTIVE:
            self._hold = None  # a later commanding phase holds where the robot is then
        if self.state not in (FollowerState.FOLLOWING, FollowerState.STOPPING):
            if self.state is FollowerState.PENDING and self.stale_after is not None:
                self._check_stale(now)
            return
        if msg.session_state is not SessionState.COMMANDING_ACTIVE:
            self._fault(f"the controller left COMMANDING_ACTIVE ({msg.session_state.name})")
            self.state = FollowerState.FAULT
            return
        if msg.quality < self.min_quality:
            self._fault_stop(
                f"connection quality fell to {msg.quality.name} (below {self.min_quality.name})"
            )
        if msg.safety_state not in (None, SafetyState.NORMAL_OPERATION):
            self._fault_stop(f"the controller reports {msg.safety_state.name}")
        if last_command is not None and msg.measured_q is not None:
            dev = float(np.max(np.abs(last_command - msg.measured_q)))
            if dev > self.deviation_tolerance:
                self._fault_stop(
                    f"commanded and measured joints differ by {dev:.3f} rad "
                    f"(tolerance {self.deviation_tolerance:.3f})"
                )
        self._check_stale(now)

    def desired(self, current: Array, dt: float, now: float) -> Array | None:
        """Position wanted at this command cycle; None = hold (the guard brakes to rest)."""
        traj = self._traj
        if self.state is FollowerState.PENDING and traj is not None:
            gap = float(np.max(np.abs(traj.positions[0] - current)))
            if gap > self.start_tolerance:
                self._fault(f"trajectory starts {gap:.3f} rad away from the robot")
                self.state = FollowerState.FAULT
                return None
            self.state = FollowerState.FOLLOWING
        if self.state not in (FollowerState.FOLLOWING, FollowerState.STOPPING) or traj is None:
            return self._hold
        if self.state is FollowerState.STOPPING:
            self._rate = max(0.0, self._rate - self._rate_decay * dt)
        self._tau = min(self._tau + self._rate * dt, traj.duration)
        q, _ = traj.sample(self._tau)
        if self.state is FollowerState.STOPPING and self._rate <= 0.0:
            self.state = FollowerState.FAULT if self.fault else FollowerState.STOPPED
            log.info("follower at rest after stop (%s)", self.fault or self.stop_reason)
        elif self._tau >= traj.duration:
            self.state = FollowerState.DONE
            log.info("trajectory finished after %.3f s", traj.duration)
        self._hold = q
        return q

    # -- internals -------------------------------------------------------------------------
    def _check_stale(self, now: float) -> None:
        if self.stale_after is None or self._heartbeat is None:
            return
        age = now - self._heartbeat
        if age > self.stale_after:
            self._fault_stop(
                f"the trajectory source went silent {age:.2f} s ago (limit {self.stale_after} s)"
            )

    def _fault(self, reason: str) -> None:
        if not self.fault:
            self.fault = reason
            log.warning("follower fault: %s", reason)

    def _fault_stop(self, reason: str) -> None:
        self._fault(reason)
        if self.state is FollowerState.PENDING:
            self.state = FollowerState.FAULT
        elif self.state is FollowerState.FOLLOWING:
            self._begin_stop(reason)

    def _begin_stop(self, reason: str) -> None:
        assert self._traj is not None
        _, qd = self._traj.sample(self._tau)
        speed = np.abs(qd) * self._rate
        t_stop = float(np.max(speed / (0.5 * self.limits.qdd_max)))
        t_stop = max(t_stop, 0.02)
        self._rate_decay = self._rate / t_stop
        self.stop_reason = reason
        self.state = FollowerState.STOPPING
        log.info("follower stopping within %.3f s: %s", t_stop, reason)
