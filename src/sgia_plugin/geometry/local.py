"""Per-frame local ground planes, seeded by the chunk's plane: the camera height of each frame.

A chunk spans tens of metres of road whose slope changes (hills, crests, dips), so one
plane for the whole chunk puts the cameras at heights that differ from their height
above the road they are on; on real KITTI trajectories that alone is a 1-3 % error in
g per chunk.  Here every frame gets its own plane, fitted to that frame's ground
candidates (starting from the chunk plane's wide band, then narrowing around the frame's
own plane), all frames at once: per-frame moments by ``np.bincount``, one batched 3x3
eigen-decomposition per iteration, no loop over frames.  The camera height of frame f is
the distance of its centre to its own plane.

Frames and units: chunk frame, chunk units; candidate coordinates are taken relative to
their own camera centre, so a frame's plane offset *is* its camera height.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sgia_plugin.config import SGIAConfig
from sgia_plugin.geometry.candidates import Candidates
from sgia_plugin.geometry.order_stats import column_mean
from sgia_plugin.geometry.plane import PlaneFit

__all__ = ["LocalPlanes", "fit_local_planes"]


@dataclass(frozen=True)
class LocalPlanes:
    """Per-frame ground planes.

    Attributes:
        heights: (F,) camera height above the frame's own plane; NaN where the frame has
            no usable plane (too few points, too steep against the chunk plane).
        normals: (F,3) unit normals, chunk frame, oriented like the chunk plane's normal
            (rows of a frame without a plane hold the chunk normal).
        inliers: (n,) bool, candidates on their own frame's plane (final band).
        counts: (F,) inliers per frame.
    """

    heights: np.ndarray
    normals: np.ndarray
    inliers: np.ndarray
    counts: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.heights)


def _moment_rows(xt: np.ndarray) -> np.ndarray:
    """(10,n) rows ``1, x, y, z, xx, xy, xz, yy, yz, zz`` of points given as (3,n) ``xt``."""
    x, y, z = xt
    A = np.empty((10, xt.shape[1]))
    A[0] = 1.0
    A[1:4] = xt
    for row, (u, v) in enumerate(((x, x), (x, y), (x, z), (y, y), (y, z), (z, z)), start=4):
        np.multiply(u, v, out=A[row])
    return A


def _frame_moments(A: np.ndarray, w: np.ndarray, starts: np.ndarray, counts: np.ndarray):
    """Per-frame weighted count (F,), first (F,3) and second (F,3,3) moments.

    ``A`` (10,n) holds the moment rows of candidates sorted by frame; one
    ``np.add.reduceat`` sums every frame's segment.
    """
    F = counts.shape[0]
    n = A.shape[1]
    if n == 0:
        return np.zeros(F), np.zeros((F, 3)), np.zeros((F, 3, 3))
    M = np.add.reduceat(A * w, np.minimum(starts, n - 1), axis=1).T    # (F,10)
    M[counts == 0] = 0.0                                  # reduceat's value for an empty segment
    s2 = M[:, [4, 5, 6, 5, 7, 8, 6, 8, 9]].reshape(F, 3, 3)
    return M[:, 0], M[:, 1:4], s2


def _residuals(xt: np.ndarray, normals: np.ndarray, d: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(n,) signed distance of each candidate (sorted by frame, (3,n)) to its frame's plane."""
    r = np.repeat(normals[:, 0], counts) * xt[0]
    r += np.repeat(normals[:, 1], counts) * xt[1]
    r += np.repeat(normals[:, 2], counts) * xt[2]
    r += np.repeat(d, counts)
    return r


def _group_by_frame(frames: np.ndarray, F: int) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """(order, counts (F,), starts (F,)): ``order`` sorts the candidates by frame (stable),
    None when they already are (select_candidates draws them in memory order)."""
    order = None
    if frames.size > 1 and np.any(frames[1:] < frames[:-1]):
        order = np.argsort(frames, kind="stable")
    counts = np.bincount(frames, minlength=F)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return order, counts, starts


def fit_local_planes(cand: Candidates, plane: PlaneFit, centers: np.ndarray, threshold: float,
                     rough: float, config: SGIAConfig, rng: np.random.Generator) -> LocalPlanes:
    """Fit every frame's own ground plane, all frames in one batch.

    Per frame: RANSAC over ``local_hypotheses`` planes through triples of the frame's
    candidates, constrained to within ``max_local_tilt_deg`` of the chunk plane and scored
    (all frames and hypotheses at once, one batched matrix product) with the chunk's
    RANSAC band; then least-squares refits in a band narrowing like the chunk plane's.

    Args:
        cand: the chunk's candidates (points chunk frame, ``frames`` in 0..F-1).
        plane: the chunk plane (usable), its normal oriented toward the cameras.
        centers: (F,3) camera centres.
        threshold: the chunk's RANSAC band half-width (chunk units).
        rough: rough camera-to-ground distance (chunk units), scales the sampling band.
        config: local_hypotheses, local_sample_band, local_score_points, min_local_points,
            max_local_tilt_deg, local_refit_iterations, local_window, refit_shrink.
        rng: seeded generator.

    Returns:
        :class:`LocalPlanes`.
    """
    F = int(centers.shape[0])
    n0 = plane.normal
    order, counts, starts = _group_by_frame(cand.frames, F)
    pts = cand.points if order is None else cand.points[order]
    f = cand.frames if order is None else cand.frames[order]
    origin = column_mean(pts) if pts.shape[0] else np.zeros(3)
    xc = pts - origin                                     # chunk frame, centred on the candidates
    cc = centers - origin                                 # (F,3) camera centres, same coordinates
    n = xc.shape[0]
    cos_tilt = math.cos(math.radians(config.max_local_tilt_deg))
    min_pts = max(config.min_local_points, 3)
    has = counts >= min_pts

    # ---- batched per-frame RANSAC: (F, K) hypotheses through triples of each frame's
    # points, scored on the frames' padded points in one batched product
    # triples are drawn from the frame's candidates near the chunk plane (a wide band:
    # ground-rich even where an obstacle fills most of the view, yet wide enough for a
    # road whose slope differs from the chunk's); all of the frame's candidates score them
    K = config.local_hypotheses
    chunk_res = xc[:, 0] * n0[0] + xc[:, 1] * n0[1] + xc[:, 2] * n0[2] + (plane.offset + float(n0 @ origin))
    near = np.abs(chunk_res) <= config.local_sample_band * rough
    pool = np.flatnonzero(near)
    p_counts = np.bincount(f[pool], minlength=F)
    use_pool = p_counts >= 3
    p_starts = np.concatenate([[0], np.cumsum(p_counts)[:-1]])
    span = np.where(use_pool, p_counts, np.maximum(counts, 1))
    first = np.where(use_pool, p_starts, starts)
    tri = np.minimum((rng.random((F, K, 3)) * span[:, None, None]).astype(np.int64), (span - 1)[:, None, None])
    tri = first[:, None, None] + tri
    tri = np.where(use_pool[:, None, None], pool[np.minimum(tri, max(pool.size - 1, 0))] if pool.size else 0,
                   np.minimum(tri, max(n - 1, 0)))
    a, b, c = xc[tri[..., 0]], xc[tri[..., 1]], xc[tri[..., 2]]
    nrm = np.cross(b - a, c - a)
    norm = np.linalg.norm(nrm, axis=2)
    good = (norm > 0) & has[:, None]
    nrm = nrm / np.where(norm > 0, norm, 1.0)[..., None]
    cosang = nrm @ n0
    nrm = np.where((cosang < 0)[..., None], -nrm, nrm)
    good &= np.abs(cosang) >= cos_tilt
    off = -np.einsum("fki,fki->fk", nrm, a)
    # scoring points: up to local_score_points per frame, evenly strided through the
    # frame's candidates (they are in image order, so the stride spans the rows)
    m = int(min(int(counts.max()) if F else 0, config.local_score_points))
    j = np.arange(m)
    stride = np.maximum(counts // max(m, 1), 1)
    pick = starts[:, None] + j[None, :] * stride[:, None]
    real = j[None, :] < counts[:, None]
    pick = np.minimum(np.where(real, pick, starts[:, None]), max(n - 1, 0))
    PT = np.ascontiguousarray(xc[pick].astype(np.float32).transpose(0, 2, 1))   # (F, 3, m)
    PT[np.broadcast_to(~real[:, None, :], PT.shape)] = 1e9   # padding never counts
    D = np.matmul(nrm.astype(np.float32), PT)             # (F, K, m) signed distances
    D += off.astype(np.float32)[:, :, None]
    np.abs(D, out=D)
    score = np.count_nonzero(D <= np.float32(threshold), axis=2)            # (F, K)
    score = np.where(good, score, -1)
    best = np.argmax(score, axis=1)
    rows = np.arange(F)
    ok = score[rows, best] >= min(min_pts, m) if m else np.zeros(F, bool)
    normals = np.where(ok[:, None], nrm[rows, best], n0)
    d = np.where(ok, off[rows, best], 0.0)

    # ---- least-squares refits, narrowing band.  Each frame's plane passes through the
    # centroid of its own ground inliers; its normal is the count-weighted mean of the
    # least-squares normals of the frames f - local_window .. f + local_window.  The tilt
    # is what the ground ahead levers back to the camera, so pooling it steadies the
    # height, and a window average follows a road whose slope changes linearly exactly.
    xt = np.ascontiguousarray(xc.T)                       # (3,n): row-wise arithmetic is contiguous
    A = _moment_rows(xt)
    half = max(int(config.local_window), 0)
    lo = np.maximum(rows - half, 0)
    hi = np.minimum(rows + half, F - 1) + 1
    band = threshold
    for k in range(max(config.local_refit_iterations, 1)):
        res = _residuals(xt, normals, d, counts)
        inl = (np.abs(res) <= band) & np.repeat(ok, counts)
        kf, s1, s2 = _frame_moments(A, inl.astype(np.float64), starts, counts)
        enough = kf >= min_pts
        kk = np.where(enough, kf, 1.0)
        mu = s1 / kk[:, None]
        cov = s2 - s1[:, :, None] * mu[:, None, :]
        cov = np.where((enough & ok)[:, None, None] & np.isfinite(cov), cov, np.eye(3))
        _, vecs = np.linalg.eigh(cov)                     # batched, ascending eigenvalues
        nf = vecs[:, :, 0]
        nf = np.where((nf @ n0)[:, None] < 0, -nf, nf)
        ok = ok & enough & (nf @ n0 >= cos_tilt)
        if half > 0:                                      # window mean of the normals (prefix sums)
            wn = nf * np.where(ok, kf, 0.0)[:, None]
            cn = np.concatenate([np.zeros((1, 3)), np.cumsum(wn, axis=0)])
            sm = cn[hi] - cn[lo]
            smn = np.linalg.norm(sm, axis=1)
            nf = np.where((smn > 0)[:, None], sm / np.where(smn > 0, smn, 1.0)[:, None], nf)
        normals = np.where(ok[:, None], nf, n0)
        d = np.where(ok, -np.einsum("fi,fi->f", normals, mu), 0.0)
        band = threshold * config.refit_shrink ** (k + 1)
    res = _residuals(xt, normals, d, counts)
    inl_sorted = (np.abs(res) <= band / config.refit_shrink) & np.repeat(ok, counts)
    if order is None:
        inliers = inl_sorted
    else:
        inliers = np.zeros(n, bool)
        inliers[order] = inl_sorted
    h = np.einsum("fi,fi->f", normals, cc) + d            # camera heights above their planes
    heights = np.where(ok & (h > 0), h, np.nan)
    counts_in = np.bincount(f, weights=inl_sorted.astype(np.float64), minlength=F).astype(np.int64)
    return LocalPlanes(heights=heights, normals=normals, inliers=inliers, counts=counts_in)
