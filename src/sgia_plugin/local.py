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

from .candidates import Candidates
from .config import SGIAConfig
from .plane import PlaneFit
from .stats import column_mean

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


def _frame_moments(rel: np.ndarray, frames: np.ndarray, w: np.ndarray, F: int):
    """Per-frame weighted count (F,), mean (F,3) and scatter (F,3,3) of ``rel`` (n,3)."""
    k = np.bincount(frames, weights=w, minlength=F)
    wx = rel * w[:, None]
    s1 = np.stack([np.bincount(frames, weights=wx[:, j], minlength=F) for j in range(3)], axis=1)
    s2 = np.empty((F, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            v = np.bincount(frames, weights=wx[:, a] * rel[:, b], minlength=F)
            s2[:, a, b] = v
            s2[:, b, a] = v
    return k, s1, s2


def _group_by_frame(frames: np.ndarray, F: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(order, counts (F,), starts (F,)): ``order`` sorts the candidates by frame (stable)."""
    if frames.size > 1 and np.any(frames[1:] < frames[:-1]):
        order = np.argsort(frames, kind="stable")
    else:
        order = np.arange(frames.size)
    counts = np.bincount(frames, minlength=F)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return order, counts, starts


def fit_local_planes(cand: Candidates, plane: PlaneFit, centers: np.ndarray, threshold: float,
                     config: SGIAConfig, rng: np.random.Generator) -> LocalPlanes:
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
        config: local_hypotheses, min_local_points, max_local_tilt_deg, refit_iterations,
            refit_shrink.
        rng: seeded generator.

    Returns:
        :class:`LocalPlanes`.
    """
    F = int(centers.shape[0])
    n0 = plane.normal
    order, counts, starts = _group_by_frame(cand.frames, F)
    f = cand.frames[order]
    rel = cand.points[order] - centers[f]                 # relative to the own camera
    n = rel.shape[0]
    cos_tilt = math.cos(math.radians(config.max_local_tilt_deg))
    has = counts >= max(config.min_local_points, 3)

    # ---- batched per-frame RANSAC: (F, K) hypotheses, scored on the frames' padded points
    K = config.local_hypotheses
    span = np.maximum(counts, 1)
    tri = starts[:, None, None] + np.minimum((rng.random((F, K, 3)) * span[:, None, None]).astype(np.int64),
                                             (span - 1)[:, None, None])
    tri = np.minimum(tri, max(n - 1, 0))
    a, b, c = rel[tri[..., 0]], rel[tri[..., 1]], rel[tri[..., 2]]
    nrm = np.cross(b - a, c - a)
    norm = np.linalg.norm(nrm, axis=2)
    good = (norm > 0) & has[:, None]
    nrm = nrm / np.where(norm > 0, norm, 1.0)[..., None]
    cosang = nrm @ n0
    nrm = np.where((cosang < 0)[..., None], -nrm, nrm)
    good &= np.abs(cosang) >= cos_tilt
    off = -np.einsum("fki,fki->fk", nrm, a)
    n_max = int(counts.max()) if F else 0
    j = np.arange(n_max)
    pad = starts[:, None] + np.minimum(j[None, :], np.maximum(counts - 1, 0)[:, None])
    pad = np.minimum(pad, max(n - 1, 0))
    real = j[None, :] < counts[:, None]                   # (F, n_max)
    P = rel[pad]                                          # (F, n_max, 3)
    D = np.matmul(P, nrm.transpose(0, 2, 1))              # (F, n_max, K), batched small GEMMs
    D += off[:, None, :]
    np.abs(D, out=D)
    score = np.count_nonzero((D <= threshold) & real[:, :, None], axis=1)   # (F, K)
    score = np.where(good, score, -1)
    best = np.argmax(score, axis=1)
    rows = np.arange(F)
    ok = score[rows, best] >= max(config.min_local_points, 3)
    normals = np.where(ok[:, None], nrm[rows, best], n0)
    d = np.where(ok, off[rows, best], 0.0)

    # ---- least-squares refits over a sliding window of frames, narrowing band.  The
    # window's points cover the road around camera f; pooling them steadies the tilt
    # (whose error is levered from the ground ahead back to the camera), while the road
    # may still bend from one window to the next.
    origin = column_mean(cand.points) if n else np.zeros(3)
    xc = cand.points[order] - origin                      # chunk frame, centred on the candidates
    cc = centers - origin                                 # (F,3) centres, centred
    d = d - np.einsum("fi,fi->f", normals, cc)            # offsets of the RANSAC planes, centred coords
    half = max(int(config.local_window), 0)
    lo = np.maximum(np.arange(F) - half, 0)
    hi = np.minimum(np.arange(F) + half, F - 1) + 1
    band = threshold
    min_pts = max(config.min_local_points, 3)
    for k in range(max(config.refit_iterations, 1)):
        res = np.einsum("ij,ij->i", xc, normals[f]) + d[f]
        inl = (np.abs(res) <= band) & ok[f]
        kf, s1, s2 = _frame_moments(xc, f, inl.astype(np.float64), F)
        # window sums of the per-frame moments (prefix sums over frames)
        ck = np.concatenate([[0.0], np.cumsum(kf)])
        c1 = np.concatenate([np.zeros((1, 3)), np.cumsum(s1, axis=0)])
        c2 = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(s2, axis=0)])
        kw, s1w, s2w = ck[hi] - ck[lo], c1[hi] - c1[lo], c2[hi] - c2[lo]
        enough = kw >= min_pts
        kk = np.where(enough, kw, 1.0)
        mu = s1w / kk[:, None]
        cov = s2w - s1w[:, :, None] * mu[:, None, :]
        cov = np.where((enough & ok)[:, None, None] & np.isfinite(cov), cov, np.eye(3))
        _, vecs = np.linalg.eigh(cov)                     # batched, ascending eigenvalues
        nf = vecs[:, :, 0]
        nf = np.where((nf @ n0)[:, None] < 0, -nf, nf)
        df = -np.einsum("fi,fi->f", nf, mu)
        ok = ok & enough & (nf @ n0 >= cos_tilt) & (kf >= min_pts)
        normals = np.where(ok[:, None], nf, n0)
        d = np.where(ok, df, 0.0)
        band = threshold * config.refit_shrink ** (k + 1)
    res = np.einsum("ij,ij->i", xc, normals[f]) + d[f]
    inl_sorted = (np.abs(res) <= band / config.refit_shrink) & ok[f]
    inliers = np.zeros(n, bool)
    inliers[order] = inl_sorted
    h = np.einsum("fi,fi->f", normals, cc) + d            # camera heights above their planes
    heights = np.where(ok & (h > 0), h, np.nan)
    counts_in = np.bincount(f, weights=inl_sorted.astype(np.float64), minlength=F).astype(np.int64)
    return LocalPlanes(heights=heights, normals=normals, inliers=inliers, counts=counts_in)
