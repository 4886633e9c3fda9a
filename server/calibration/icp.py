"""Trimmed point-to-plane ICP of a point cloud against a :class:`~.surface.Surface`.

Seeded by a paired-point registration (ICP only finds the nearest local minimum). Each iteration
pairs every transformed source point with its nearest surface point (KD-tree), drops pairs
beyond ``max_distance`` and then all but the ``trim_fraction`` closest (trimmed ICP,
Chetverikov et al. 2002), and takes one linearised point-to-plane step (Chen & Medioni 1992,
linearised as in Low 2004).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from server.calibration import _checks
from server.calibration.errors import InvalidInput, TooFewSamples
from server.calibration.surface import Surface

MIN_PAIRS = 6


class StopReason(StrEnum):
    TRANSFORM = "transform_change"  # the last step moved the paired points less than step_tol
    RMS = "rms_change"  # the RMS changed by less than the relative tolerance
    MAX_ITERATIONS = "max_iterations"


@dataclass(frozen=True)
class IcpResult:
    T_target_source: NDArray[np.float64]  # (4, 4)
    rms: float  # RMS point-to-plane distance of the pairs used at the final pose, metres
    iterations: int
    reason: StopReason
    inlier_fraction: float  # source points within inlier_distance of the surface at the end
    used_fraction: float  # source points paired (not trimmed, not too far) at the end


def icp_point_to_plane(
    source: ArrayLike,
    surface: Surface,
    T_init: ArrayLike,
    *,
    max_iterations: int = 30,
    trim_fraction: float = 0.9,
    max_distance: float | None = 0.01,
    rms_rtol: float = 1e-3,
    step_tol: float = 5e-5,
    inlier_distance: float = 0.002,
    coarse_points: int | None = 2000,
    workers: int = -1,
) -> IcpResult:
    """Refine ``T_init`` (target <- source) so the ``source`` points (N, 3) lie on ``surface``.

    Stops when a step moves the paired points by less than ``step_tol`` (m, RMS; the transform
    change), when the trimmed RMS changes by less than ``rms_rtol`` relative between two
    iterations, or after ``max_iterations`` (counted over both stages). With more than
    2 x ``coarse_points`` source points, it first iterates on an evenly strided subset of about
    ``coarse_points`` until one of the criteria holds, then on all points (``None``: all
    points from the start). When the last step was below ``step_tol`` the final figures use the
    last pairs at the final pose (a step that small cannot change the pairing in any way that
    matters at the surface's sampling, and it saves one KD-tree query).
    """
    p = _checks.points(source, "source", min_count=MIN_PAIRS)
    T = _checks.pose(T_init, "T_init").copy()
    keep = _checks.fraction(trim_fraction, "trim_fraction")
    far = None if max_distance is None else _checks.positive(max_distance, "max_distance")
    tol_step = _checks.positive(step_tol, "step_tol")
    tol_in = _checks.positive(inlier_distance, "inlier_distance")
    if max_iterations < 1:
        raise InvalidInput(f"max_iterations must be >= 1, got {max_iterations}")

    # coarse to fine: iterate on an evenly spread subset first, then on every point
    stages = [p]
    if coarse_points is not None and p.shape[0] > 2 * coarse_points >= 2 * MIN_PAIRS:
        stages.insert(0, p[:: p.shape[0] // coarse_points])
    reason = StopReason.MAX_ITERATIONS
    iterations = 0
    pairs: _Pairs | None = None  # the last pairing of the full point set, if still valid
    for pts in stages:
        full = pts is p
        previous = np.inf
        reason = StopReason.MAX_ITERATIONS
        while iterations < max_iterations:
            iterations += 1
            x = pts @ T[:3, :3].T + T[:3, 3]
            found = _pairs(x, surface, keep, far, workers)
            rms = float(np.sqrt(np.mean(found.r[found.used] ** 2)))
            if np.isfinite(previous) and abs(previous - rms) <= rms_rtol * max(previous, 1e-12):
                reason = StopReason.RMS
                pairs = found if full else None  # the pose has not moved since this pairing
                break
            previous = rms
            u = found.used
            step = _step(x[u], found.n[u], found.r[u])
            T = step @ T
            moved = x[u] @ (step[:3, :3] - np.eye(3)).T + step[:3, 3]  # step x - x
            if float(np.sqrt(np.mean(np.sum(moved**2, axis=1)))) < tol_step:
                reason = StopReason.TRANSFORM
                pairs = found.moved_to(pts @ T[:3, :3].T + T[:3, 3]) if full else None
                break
        if iterations >= max_iterations:
            break

    if pairs is None:
        pairs = _pairs(p @ T[:3, :3].T + T[:3, 3], surface, keep, far, workers)
    inlier = (np.abs(pairs.r) <= tol_in) & (pairs.d <= tol_in + surface.spacing)
    return IcpResult(
        T_target_source=T,
        rms=float(np.sqrt(np.mean(pairs.r[pairs.used] ** 2))),
        iterations=iterations,
        reason=reason,
        inlier_fraction=float(inlier.mean()),
        used_fraction=float(pairs.used.mean()),
    )


@dataclass(frozen=True)
class _Pairs:
    used: NDArray[np.bool_]  # not beyond max_distance, not trimmed
    q: NDArray[np.float64]  # the paired surface points
    n: NDArray[np.float64]  # their normals
    r: NDArray[np.float64]  # signed point-to-plane distances
    d: NDArray[np.float64]  # point distances

    def moved_to(self, x: NDArray[np.float64]) -> _Pairs:
        """The same pairs evaluated for the source points now at ``x``."""
        diff = x - self.q
        r = np.einsum("ij,ij->i", diff, self.n)
        d = np.where(np.isfinite(self.d), np.linalg.norm(diff, axis=1), np.inf)  # unpaired: inf
        return _Pairs(self.used, self.q, self.n, r, d)


def _pairs(
    x: NDArray[np.float64],
    surface: Surface,
    keep: float,
    far: float | None,
    workers: int,
) -> _Pairs:
    """Nearest surface point of every ``x``, the used-pair mask and the residuals."""
    # a point with no surface point within ``far`` is unused: bounding the search saves a
    # third to a half of the query time (such points get d = inf and the index M)
    bound = np.inf if far is None else far
    d, idx = surface.tree.query(x, k=1, workers=workers, distance_upper_bound=bound)
    used = np.isfinite(d)
    idx = np.where(used, idx, 0)
    q = surface.points[idx]
    n = surface.normals[idx]
    r = np.einsum("ij,ij->i", x - q, n)
    count = int(used.sum())
    if keep < 1.0 and count > MIN_PAIRS:
        k = max(MIN_PAIRS, int(np.ceil(keep * count)))
        # trimmed ICP: keep the k pairs with the smallest point distances
        limit = np.partition(d[used], k - 1)[k - 1]
        used &= d <= limit
    if used.sum() < MIN_PAIRS:
        raise TooFewSamples(
            f"ICP: {int(used.sum())} source points have a surface point within "
            f"{(far or np.inf) * 1e3:.1f} mm; the seed is too far off",
            pairs=int(used.sum()),
            required=MIN_PAIRS,
        )
    return _Pairs(used, q, n, r, d)


def _step(
    x: NDArray[np.float64], n: NDArray[np.float64], r: NDArray[np.float64]
) -> NDArray[np.float64]:
    """One Gauss-Newton step of point-to-plane ICP, as a transform to left-multiply."""
    c = x.mean(axis=0)  # linearise about the centroid: better conditioned than the origin
    xc = x - c
    # Low 2004 eq. 6-8 with R ~ I + [w]x: [(x_i - c) x n_i, n_i] . [w; t] = -r_i
    A = np.hstack([np.cross(xc, n), n])
    H = A.T @ A
    g = -(A.T @ r)
    sol, *_ = np.linalg.lstsq(H, g, rcond=1e-12)  # minimum-norm along unconstrained directions
    R = Rotation.from_rotvec(sol[:3]).as_matrix()  # exact rotation from the small-angle step
    step = np.eye(4)
    step[:3, :3] = R
    step[:3, 3] = c + sol[3:] - R @ c
    return step
