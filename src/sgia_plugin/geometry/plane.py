"""Ground-plane fit: batched RANSAC, SVD refit on the inliers, orientation toward the cameras.

The plane is ``{x : n . x + d = 0}`` with ``n`` a unit normal pointing to the side the
cameras are on, so ``n . c + d`` is a camera centre's height above the ground (chunk units).

RANSAC draws every hypothesis at once from the seeded generator and scores them all in
one matrix product (no per-hypothesis Python loop): first on a random subset of the
candidates, then the best ground-like hypotheses are re-scored on all candidates
(preemptive scoring, Nister 2003).  Hypotheses whose normal is more than
``max_normal_angle_deg`` from the cameras' up axis are not ground and cannot win, so a
wall or the back of a truck filling the bottom rows is not mistaken for the road.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sgia_plugin.config import SGIAConfig
from sgia_plugin.geometry.order_stats import column_mean

__all__ = ["PlaneFit", "fit_ground_plane"]


@dataclass(frozen=True)
class PlaneFit:
    """Result of :func:`fit_ground_plane`.

    Attributes:
        normal: (3,) unit normal toward the cameras (chunk frame); zeros when failed.
        offset: d of ``n . x + d = 0`` (chunk units).
        inliers: (n,) bool over the candidates, True within ``threshold`` of the plane.
        threshold: the final (narrowest) inlier band half-width (chunk units).
        support: candidates within the RANSAC band of the final plane (the plane's
            support, used for the inlier ratio and the minimum-points test).
        angle_deg: angle between ``normal`` and the cameras' up axis.
        reason: None when the plane is usable, else why not ('no plane', ...).
    """

    normal: np.ndarray
    offset: float
    inliers: np.ndarray
    threshold: float
    angle_deg: float
    reason: str | None = None
    support: int = 0

    @property
    def ok(self) -> bool:
        return self.reason is None

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def inlier_ratio(self) -> float:
        """Support / candidates (the RANSAC band's inlier ratio of the final plane)."""
        n = int(self.inliers.size)
        return float(self.support / n) if n else 0.0

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        """(...,) signed distance of points (...,3) to the plane (positive on the camera side)."""
        return np.einsum("...j,j->...", np.asarray(x, dtype=np.float64), self.normal) + self.offset


def _failed(n: int, threshold: float, reason: str, angle: float = float("nan"),
            inliers: np.ndarray | None = None) -> PlaneFit:
    return PlaneFit(np.zeros(3), 0.0, np.zeros(n, bool) if inliers is None else inliers, float(threshold),
                    float(angle), reason)


def _hypotheses(xc: np.ndarray, k: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``k`` planes through random triples of ``xc`` (n,3): unit normals (k,3), offsets (k,), valid (k,)."""
    n = xc.shape[0]
    idx = rng.integers(0, n, size=(k, 3))
    a, b, c = xc[idx[:, 0]], xc[idx[:, 1]], xc[idx[:, 2]]
    nrm = np.cross(b - a, c - a)
    norm = np.linalg.norm(nrm, axis=1)
    scale = float(np.abs(xc).max()) if n else 1.0
    valid = (idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])
    valid &= norm > 1e-12 * max(scale, 1e-300) ** 2
    nrm = np.where(valid[:, None], nrm / np.where(norm > 0, norm, 1.0)[:, None], 0.0)
    off = -np.einsum("ij,ij->i", nrm, a)
    return nrm, off, valid


#: multiply-adds per GEMM call below which OpenBLAS stays single-threaded; larger calls
#: spawn threads that stall for milliseconds when the host keeps the other cores busy
_GEMM_SINGLE_THREAD = 65536


def _count_inliers(x_aug_t: np.ndarray, planes: np.ndarray, threshold: float) -> np.ndarray:
    """Inlier counts of every plane at once: ``x_aug_t`` (4,n) float32 rows x, y, z, 1;
    ``planes`` (k,4) rows n_x, n_y, n_z, d.

    The (k,n) absolute distances come from one matrix product, issued in column blocks
    small enough for a single-threaded GEMM (robust to busy CPUs, bit-identical results);
    the counts run along contiguous rows.
    """
    n, k = x_aug_t.shape[1], planes.shape[0]
    p32 = np.ascontiguousarray(planes, dtype=np.float32)
    dist = np.empty((k, n), dtype=np.float32)
    cols = max(8, _GEMM_SINGLE_THREAD // max(k, 1))
    for s in range(0, n, cols):
        np.matmul(p32, x_aug_t[:, s:s + cols], out=dist[:, s:s + cols])
    np.abs(dist, out=dist)
    return np.count_nonzero(dist <= np.float32(threshold), axis=1)


def _moments(xa: np.ndarray, inliers: np.ndarray) -> np.ndarray:
    """``(w * xa).T @ xa`` (4,4) for (k,4) ``xa = [x, 1]`` and 0/1 weights ``inliers``.

    Scatter, sums and count of the inliers in one pass, summed over row blocks small
    enough for single-threaded GEMMs (no boolean-index copy, no multi-threading stalls).
    """
    w = inliers.astype(np.float64)
    rows = max(8, _GEMM_SINGLE_THREAD // 16)
    out = np.zeros((4, 4))
    for s in range(0, xa.shape[0], rows):
        blk = xa[s:s + rows]
        out += (blk * w[s:s + rows, None]).T @ blk
    return out


def _refit(xa: np.ndarray, inliers: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Least-squares plane through the inliers of ``xa = [x, 1]`` (n,4): SVD of the 3x3 covariance."""
    M = _moments(xa, inliers)
    k = M[3, 3]
    if k < 3:
        return None
    s1 = M[:3, 3]
    mu = s1 / k
    cov = M[:3, :3] - np.outer(s1, mu)     # x is centred on the candidates' mean: no cancellation
    if not np.all(np.isfinite(cov)):
        return None
    _, sv, vt = np.linalg.svd(cov)
    if sv[1] <= 1e-12 * max(sv[0], 1e-300):     # collinear inliers: the normal is undefined
        return None
    nrm = vt[2]
    return nrm, float(-nrm @ mu)


def _matvec(x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``x[:, :3] @ v`` by columns (a multi-threaded GEMV stalls on busy CPUs)."""
    return x[:, 0] * v[0] + x[:, 1] * v[1] + x[:, 2] * v[2]


def fit_ground_plane(points: np.ndarray, up: np.ndarray, camera_centers: np.ndarray, threshold: float,
                     config: SGIAConfig, rng: np.random.Generator, refit_iterations: int | None = None) -> PlaneFit:
    """Fit the ground plane to candidate points.

    Args:
        points: (n,3) candidates, chunk frame.
        up: (3,) unit up axis of the cameras (mean of their -down axes), chunk frame.
        camera_centers: (F,3) camera centres, chunk frame; the normal is oriented to
            their side.
        threshold: inlier band half-width, chunk units (> 0).
        config: ransac_iterations, ransac_score_points, ransac_verify_top,
            refit_iterations, max_normal_angle_deg, min_ground_points, min_inlier_ratio.
        rng: seeded generator.
        refit_iterations: overrides ``config.refit_iterations``.

    Returns:
        A :class:`PlaneFit`; ``reason`` is one of None, 'no plane', 'plane not
        ground-like', 'cameras below the plane'.
    """
    x = np.asarray(points, dtype=np.float64)
    n = int(x.shape[0])
    if n < 3 or not (threshold > 0 and math.isfinite(threshold)):
        return _failed(n, threshold, "no plane")
    mu = column_mean(x)
    xc = x - mu                                             # centred: float32 scoring stays precise
    cos_max = math.cos(math.radians(config.max_normal_angle_deg))
    min_inl = max(config.min_ground_points, int(math.ceil(config.min_inlier_ratio * n)), 3)

    nrm, off, valid = _hypotheses(xc, config.ransac_iterations, rng)
    ground_like = valid & (np.abs(nrm @ up) >= cos_max - 1e-12)
    planes = np.concatenate([nrm, off[:, None]], axis=1)
    xa = np.empty((n, 4))
    xa[:, :3] = xc
    xa[:, 3] = 1.0
    x_aug_t = np.ascontiguousarray(xa.T, dtype=np.float32)   # (4,n): scoring runs along rows
    m = n if config.ransac_score_points is None else min(n, config.ransac_score_points)

    def dominant_non_ground() -> bool:
        # only on failure: does a plane that is not ground-like hold enough inliers?
        others = np.flatnonzero(valid & ~ground_like)
        if others.size == 0:
            return False
        best_other = int(_count_inliers(x_aug_t[:, :m], planes[others], threshold).max())
        return best_other * n >= min_inl * m

    cand_idx = np.flatnonzero(ground_like)
    if cand_idx.size == 0:
        return _failed(n, threshold, "plane not ground-like" if dominant_non_ground() else "no plane")
    counts = _count_inliers(x_aug_t[:, :m], planes[cand_idx], threshold)   # every ground-like hypothesis, one batch
    if m < n:
        top = np.argsort(-counts, kind="stable")[: config.ransac_verify_top]
        full = _count_inliers(x_aug_t, planes[cand_idx[top]], threshold)
        best = int(cand_idx[top[int(np.argmax(full))]])
    else:
        best = int(cand_idx[int(np.argmax(counts))])

    normal, offset = nrm[best], float(off[best])
    inliers = np.abs(_matvec(xc, normal) + offset) <= threshold
    band = threshold
    for k in range(config.refit_iterations if refit_iterations is None else refit_iterations):
        fit = _refit(xa, inliers)
        if fit is None:
            break
        normal, offset = fit
        # coarse to fine: each refit re-selects its inliers in a narrower band, so points
        # at the foot of walls and vehicles (inside the RANSAC band, but all above the
        # road) stop tilting the plane
        band_k = threshold * config.refit_shrink ** (k + 1)
        new = np.abs(_matvec(xc, normal) + offset) <= band_k
        if int(np.count_nonzero(new)) < 3:
            break
        band = band_k
        if np.array_equal(new, inliers):
            break
        inliers = new
    ransac_band, threshold = threshold, band
    support = int(np.count_nonzero(np.abs(_matvec(xc, normal) + offset) <= ransac_band))

    # orient toward the cameras (their mean centre), then back to uncentred coordinates
    cc = np.asarray(camera_centers, dtype=np.float64).mean(axis=0) - mu
    if float(cc @ normal + offset) < 0:
        normal, offset = -normal, -offset
    offset = offset - float(normal @ mu)
    cos_up = float(np.clip(normal @ up, -1.0, 1.0))
    angle = math.degrees(math.acos(cos_up))
    if support < min_inl:
        # the best ground-like plane is weak: say whether a non-ground plane dominates
        reason = "plane not ground-like" if dominant_non_ground() else "no plane"
        return PlaneFit(np.zeros(3), 0.0, inliers, float(threshold), angle, reason, support)
    if abs(cos_up) < cos_max - 1e-9:
        return PlaneFit(normal, offset, inliers, float(threshold), angle, "plane not ground-like", support)
    if cos_up < 0:
        return PlaneFit(normal, offset, inliers, float(threshold), angle, "cameras below the plane", support)
    return PlaneFit(normal, offset, inliers, float(threshold), angle, None, support)
