"""Straight Cartesian approach of the TCP from the pre-placement pose to the final pose.

The TCP moves on the line between the two poses (same orientation) in steps of at most ``step``
metres. Each step is solved with the analytic IK at the pre-placement configuration's global
configuration and arm angle, so the elbow does not swing and every sample reaches its pose
exactly; where that fails (a joint limit inside the interval, a singular jump) the step is taken
by DLS from the previous configuration instead. Every sample is collision-checked; the instrument
may not touch the anatomy (margin 0) except in the last ``contact_tolerance`` metres before the
final pose, where instrument-anatomy pairs are off. Consecutive samples may differ by at most
``max_joint_step`` rad.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from devices.iiwa.limits import JointLimits
from server.planning.errors import ApproachBlocked
from server.planning.ik_analytic import arm_angle, solve_batch
from server.planning.ik_dls import dls_ik
from server.planning.robot import Kinematics
from server.planning.scene import CollisionScene

Array = NDArray[np.float64]


def line_poses(T_from: Array, T_to: Array, step: float) -> Array:
    """Poses on the straight line T_from -> T_to (orientation of T_to), both ends included."""
    d = float(np.linalg.norm(T_to[:3, 3] - T_from[:3, 3]))
    n = max(1, int(np.ceil(d / step)))
    out = np.repeat(T_to[None], n + 1, axis=0)
    for i, s in enumerate(np.linspace(0.0, 1.0, n + 1)):
        out[i, :3, 3] = (1.0 - s) * T_from[:3, 3] + s * T_to[:3, 3]
    return out


def cartesian_approach(
    scene: CollisionScene,
    kin: Kinematics,
    q_pre: Array,
    T_base_flange_final: Array,
    limits: JointLimits,
    step: float = 0.002,
    max_joint_step: float = 0.05,
    contact_within: float | None = None,
) -> Array:
    """Joint configurations (M, 7) from q_pre to the final flange pose along the straight line.

    ``contact_within`` (m): the distance from the final pose within which the instrument may
    touch the anatomy (default the scene's contact tolerance; a correction at the goal passes its
    bound: the instrument already rests there)."""
    T_pre = kin.fk(q_pre)
    poses = line_poses(T_pre, T_base_flange_final, step)
    gc, psi = arm_angle(q_pre)
    analytic = solve_batch(poses, psi, [gc])[0]  # every step at once
    path = [q_pre]
    before = scene.contact_allowed
    tol = scene.spec.margins.contact_tolerance if contact_within is None else contact_within
    try:
        for k, T in enumerate(poses[1:], start=1):
            near = np.linalg.norm(T[:3, 3] - T_base_flange_final[:3, 3]) <= tol + 1e-12
            scene.set_instrument_anatomy(None if near else 0.0)
            prev = path[-1]
            q = analytic[k]
            ok = (
                np.all(np.isfinite(q))
                and np.all(q >= limits.q_min)
                and np.all(q <= limits.q_max)
                and np.abs(q - prev).max() <= max_joint_step
            )
            if not ok:
                r = dls_ik(kin, T, prev, limits.q_min, limits.q_max)
                if not r.converged or np.abs(r.q - prev).max() > max_joint_step:
                    raise ApproachBlocked(
                        f"no continuous IK at approach step {k}/{len(poses) - 1} "
                        f"({k * step * 1e3:.0f} mm from the pre-placement pose)",
                        step=k,
                    )
                q = r.q
            if not scene.is_valid(q):
                raise ApproachBlocked(
                    f"approach collides at step {k}/{len(poses) - 1}: {scene.colliding_pairs(q)}",
                    step=k,
                )
            path.append(q)
    finally:
        scene.contact_allowed = before
    return np.array(path)
