"""Human-aware execution, the geometry: the operator's capsules against the robot now and against
the rest of the confirmed motion.

    robot = RobotCapsules.of([(link_index, a, b, radius, name), ...])   # link frames, once
    path = SweptPath.build(times, link_poses, robot, step=0.02)        # at confirm, FK per sample
    result = watch(operator, robot.place(link_poses_now), path, t, separation)

Two checks (docs/safety.md, "Operator avatar"):

- **separation**: the smallest surface distance between the operator's capsules and the robot's
  link capsules at its measured joints; violated when below ``separation`` (m).
- **swept volume**: the robot's link capsules at every kept sample of the trajectory from ``t`` on,
  each radius padded by ``path.pad``; violated when any overlaps an operator capsule. ``build``
  keeps a sample whenever some capsule end point has moved ``step`` from the last kept one, and
  pads by the largest end-point displacement between kept samples, measured on the given samples
  (the capsules between two kept samples lie within that pad of one of them when the given
  samples are dense, e.g. the trajectory's own samples at the command period).

Pure numpy over ``server.avatar``'s vectorised capsule distances: one call per check, every pair
at once. Link poses come from the caller's forward kinematics, so this module needs no robot
model library.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from server.avatar.separation import CapsuleSet, minimum_separation, pairwise_distances

Array = NDArray[np.float64]


class InvalidWatch(ValueError):
    """A path or capsule set that cannot be checked (wrong shapes, non-finite values)."""


@dataclass(frozen=True)
class RobotCapsules:
    """K capsules fixed to links: ``link`` (K,) indices into a stack of link poses; straight parts
    ``a`` -> ``b`` (K, 3) m in the link's frame; ``radius`` (K,) m."""

    link: NDArray[np.int64]
    a: Array
    b: Array
    radius: Array
    names: tuple[str, ...]

    @classmethod
    def of(
        cls,
        capsules: Sequence[tuple[int, ArrayLike, ArrayLike, float, str]],
    ) -> RobotCapsules:
        if not capsules:
            raise InvalidWatch("the robot has no capsules")
        link = np.array([c[0] for c in capsules], dtype=np.int64)
        a = np.array([np.asarray(c[1], dtype=np.float64) for c in capsules])
        b = np.array([np.asarray(c[2], dtype=np.float64) for c in capsules])
        r = np.array([float(c[3]) for c in capsules])
        if a.shape != (len(capsules), 3) or b.shape != a.shape:
            raise InvalidWatch(f"capsule end points must be (K, 3), got {a.shape} and {b.shape}")
        if not (np.isfinite(a).all() and np.isfinite(b).all() and np.isfinite(r).all()):
            raise InvalidWatch("capsule end points and radii must be finite")
        if (r < 0).any() or (link < 0).any():
            raise InvalidWatch("capsule radii and link indices must be non-negative")
        return cls(link, a, b, r, tuple(c[4] for c in capsules))

    def ends(self, link_poses: ArrayLike) -> tuple[Array, Array]:
        """End points in the poses' frame: ``link_poses`` (..., L, 4, 4) -> two (..., K, 3)."""
        P = np.asarray(link_poses, dtype=np.float64)
        if P.ndim < 3 or P.shape[-2:] != (4, 4) or P.shape[-3] <= int(self.link.max()):
            raise InvalidWatch(
                f"link poses must be (..., L, 4, 4) with L > {int(self.link.max())}, got {P.shape}"
            )
        if not np.isfinite(P).all():
            raise InvalidWatch("link poses must be finite")
        T = P[..., self.link, :, :]
        R, t = T[..., :3, :3], T[..., :3, 3]
        a = np.einsum("...ij,...j->...i", R, np.broadcast_to(self.a, R.shape[:-1])) + t
        b = np.einsum("...ij,...j->...i", R, np.broadcast_to(self.b, R.shape[:-1])) + t
        return a, b

    def place(self, link_poses: ArrayLike) -> CapsuleSet:
        """The capsules at one configuration: ``link_poses`` (L, 4, 4)."""
        a, b = self.ends(link_poses)
        if a.ndim != 2:
            raise InvalidWatch(f"place() takes one configuration's poses, got {a.shape[:-2]}")
        return CapsuleSet(a, b, self.radius.copy(), self.names)


@dataclass(frozen=True)
class SweptPath:
    """The robot's capsules along a trajectory: M kept samples of K capsules."""

    times: Array  # (M,) s from the start of the trajectory, increasing
    a: Array  # (M, K, 3)
    b: Array  # (M, K, 3)
    radius: Array  # (K,) m, padded by ``pad``
    pad: float  # m
    names: tuple[str, ...]

    @classmethod
    def build(
        cls, times: ArrayLike, link_poses: ArrayLike, robot: RobotCapsules, step: float = 0.02
    ) -> SweptPath:
        """From the link poses at ``times`` (N,) -> (N, L, 4, 4), keeping a sample every ``step``
        m of end-point motion (the first and the last always)."""
        t = np.asarray(times, dtype=np.float64)
        if t.ndim != 1 or t.size == 0 or not np.isfinite(t).all():
            raise InvalidWatch(f"times must be a non-empty finite (N,) array, got {t.shape}")
        if (np.diff(t) < 0).any():
            raise InvalidWatch("times must not decrease")
        if not (math.isfinite(step) and step > 0.0):
            raise InvalidWatch(f"step must be positive, got {step}")
        a, b = robot.ends(link_poses)
        if a.shape[0] != t.size:
            raise InvalidWatch(f"{t.size} times for {a.shape[0]} link-pose samples")
        keep = [0]
        pad = 0.0
        for i in range(1, t.size):
            last = keep[-1]
            moved = max(
                float(np.max(np.linalg.norm(a[i] - a[last], axis=-1))),
                float(np.max(np.linalg.norm(b[i] - b[last], axis=-1))),
            )
            if moved >= step or i == t.size - 1:
                keep.append(i)
                pad = max(pad, moved)
        k = np.asarray(keep)
        # a capsule between kept samples i and j has its end points within ``moved`` of sample
        # i's (the kept step), so padding each kept capsule by the largest step covers the gap
        return cls(t[k], a[k], b[k], robot.radius + pad, pad, robot.names)

    def __len__(self) -> int:
        return int(self.times.size)

    def remaining(self, t: float) -> CapsuleSet:
        """The capsules of the samples from the last one at or before ``t`` on (past the end:
        the last sample, where the robot comes to rest)."""
        i = max(0, int(np.searchsorted(self.times, t, side="right")) - 1)
        m = self.times.size - i
        k = len(self.names)
        names = tuple(f"{n}@{j}" for j in range(i, self.times.size) for n in self.names)
        return CapsuleSet(
            self.a[i:].reshape(m * k, 3),
            self.b[i:].reshape(m * k, 3),
            np.tile(self.radius, m),
            names,
        )


@dataclass(frozen=True)
class WatchResult:
    separation: float  # m, operator to the robot's links now (negative: overlap depth)
    closest: tuple[str, str]  # (operator shape, link) of that distance
    separation_violated: bool
    path_clearance: float  # m, operator to the padded remaining path (inf: not checked)
    intrusion: bool
    intrusion_at: float | None  # s along the trajectory of the first overlapping sample
    intrusion_pair: tuple[str, str] | None

    def swept_message(self) -> str:
        """The operator's sentence for an intrusion ("" if none)."""
        if not self.intrusion or self.intrusion_at is None or self.intrusion_pair is None:
            return ""
        who, link = self.intrusion_pair
        return (
            f"the operator's {who} is inside the robot's path ({link.split('@')[0]} at "
            f"t = {self.intrusion_at:.2f} s)"
        )

    def separation_message(self, separation: float) -> str:
        """The operator's sentence for a separation violation ("" if none)."""
        if not self.separation_violated:
            return ""
        who, link = self.closest
        return (
            f"the operator's {who} is {self.separation * 1000:.0f} mm from {link} "
            f"(separation distance {separation * 1000:.0f} mm)"
        )


def watch(
    operator: CapsuleSet,
    robot_now: CapsuleSet,
    path: SweptPath | None,
    t: float,
    separation: float,
) -> WatchResult:
    """Both checks at once (see the module docstring); ``t`` s along the trajectory."""
    if not (math.isfinite(separation) and separation >= 0.0):
        raise InvalidWatch(f"separation must be a non-negative distance, got {separation}")
    if not math.isfinite(t):
        raise InvalidWatch(f"t must be finite, got {t}")
    now = minimum_separation(operator, robot_now)
    clearance, hit, at, pair = math.inf, False, None, None
    if path is not None:
        rest = path.remaining(t)
        d = pairwise_distances(operator, rest)  # (N, M * K)
        clearance = float(d.min())
        if clearance <= 0.0:
            hit = True
            k = len(path.names)
            cols = np.nonzero((d <= 0.0).any(axis=0))[0]
            first = int(cols.min())  # the earliest overlapping sample (columns are time-major)
            row = int(np.argmin(d[:, first]))
            i0 = path.times.size - d.shape[1] // k
            at = float(path.times[i0 + first // k])
            pair = (operator.names[row], rest.names[first])
    return WatchResult(
        separation=float(now.distance),
        closest=(now.first, now.second),
        separation_violated=now.distance < separation,
        path_clearance=clearance,
        intrusion=hit,
        intrusion_at=at,
        intrusion_pair=pair,
    )
