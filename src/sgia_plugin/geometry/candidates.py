"""Ground candidates: a fixed-size, seeded sample of confident points from the bottom rows.

Memory and time scale with the candidate budget, not with the image: pixels are drawn
from the bottom ``rho`` rows as short horizontal runs and gathered directly out of the
caller's array (a flat ``np.take`` on a contiguous point map, a strided fancy index
otherwise).  The chunk's point map is never copied, and the confidence percentile is
estimated on the drawn pixels (an unbiased estimate of the bottom rows' percentile).

Frames: points stay in the chunk's frame and units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sgia_plugin.config import SGIAConfig
from sgia_plugin.geometry.order_stats import percentile

__all__ = ["Candidates", "bottom_row_start", "as_conf_map", "select_candidates"]

#: points with a coordinate larger than this (chunk units) are treated as invalid
_MAX_ABS_COORD = 1e12


@dataclass(frozen=True)
class Candidates:
    """Candidate ground points of one chunk.

    Attributes:
        points: (n,3) float64 points, chunk frame and units.
        frames: (n,) int64 frame number within the chunk (0..F-1) each point came from.
        conf: (n,) float64 confidences.
        n_drawn: pixels drawn from the bottom rows.
        n_valid: drawn pixels with a finite, positive confidence.
        conf_threshold: the estimated tau-th percentile the candidates passed.
        num_frames: F, frames in the chunk.
    """

    points: np.ndarray
    frames: np.ndarray
    conf: np.ndarray
    n_drawn: int
    n_valid: int
    conf_threshold: float
    num_frames: int

    def __len__(self) -> int:
        return int(self.points.shape[0])


def bottom_row_start(height: int, rho: float) -> int:
    """First row of the bottom ``rho`` fraction of an image of ``height`` rows (>= 1 row)."""
    rows = min(height, max(1, int(round(rho * height))))
    return height - rows


def as_conf_map(conf: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """A (F,H,W) view of a (F,H,W) or (F,H,W,1) confidence array (no copy)."""
    c = np.asarray(conf)
    if c.ndim == 4 and c.shape[-1] == 1:
        c = c[..., 0]
    if c.shape != tuple(shape):
        raise ValueError(f"conf: expected shape {tuple(shape)} or {tuple(shape) + (1,)}, got {np.shape(conf)}")
    return c


def _draw_pixels(rng: np.random.Generator, F: int, H: int, W: int, r0: int, m: int, run: int) -> np.ndarray:
    """Flat indices into (F,H,W) of about ``m`` pixels in rows ``r0..H-1``, in memory order.

    Pixels come in runs of ``run`` horizontally adjacent pixels (one cache line holds a
    run's points), run starts uniform over the bottom rows; all pixels when ``m`` covers them.
    """
    hb = H - r0
    total = F * hb * W
    if m >= total:
        rows = np.arange(F * hb, dtype=np.int64)
        row_base = ((rows // hb) * H + r0 + rows % hb) * W
        return (row_base[:, None] + np.arange(W, dtype=np.int64)).reshape(-1)
    run = max(1, min(run, W))
    n_runs = max(1, -(-m // run))
    span = W - run + 1
    key = rng.integers(0, F * hb * span, size=n_runs, dtype=np.int64)
    key.sort()                                          # memory order: locality, determinism
    fr, c0 = np.divmod(key, span)
    base = ((fr // hb) * H + r0 + fr % hb) * W + c0
    return (base[:, None] + np.arange(run, dtype=np.int64)).reshape(-1)


def _gather(arr: np.ndarray, flat_idx: np.ndarray) -> np.ndarray:
    """Entries ``flat_idx`` of the leading (F,H,W) axes of ``arr``, without copying ``arr``.

    One flat ``np.take`` on a contiguous array; a multi-index gather otherwise.
    """
    F, H, W = arr.shape[:3]
    if arr.flags.c_contiguous:
        flat = arr.reshape((F * H * W,) + arr.shape[3:])   # a view: contiguous
        return np.take(flat, flat_idx, axis=0)
    f, rem = np.divmod(flat_idx, H * W)
    i, j = np.divmod(rem, W)
    return arr[f, i, j]


def select_candidates(world_points: np.ndarray, conf: np.ndarray, config: SGIAConfig,
                      rng: np.random.Generator) -> Candidates:
    """Draw the chunk's ground candidates.

    Args:
        world_points: (F,H,W,3) points, chunk frame (any float dtype; not copied).
        conf: (F,H,W) or (F,H,W,1) confidences (larger is better).
        config: uses rho, tau, candidate_budget, sample_run_length, draw_factor.
        rng: the seeded generator of this chunk's extraction.

    Returns:
        :class:`Candidates` with at most ``candidate_budget`` points: finite, with a
        finite confidence > 0 and >= the tau-th percentile of the drawn valid confidences.
    """
    pts_map = np.asarray(world_points)
    if pts_map.ndim != 4 or pts_map.shape[-1] != 3:
        raise ValueError(f"world_points: expected shape (F,H,W,3), got {pts_map.shape}")
    F, H, W = (int(x) for x in pts_map.shape[:3])
    conf_map = as_conf_map(conf, (F, H, W))
    empty = Candidates(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), 0, 0, float("nan"), F)
    if F == 0 or H == 0 or W == 0:
        return empty
    r0 = bottom_row_start(H, config.rho)
    keep_frac = max(1e-3, 1.0 - config.tau / 100.0)
    m = int(math.ceil(config.candidate_budget * config.draw_factor / keep_frac))
    flat = _draw_pixels(rng, F, H, W, r0, m, config.sample_run_length)

    # confidences first (4 bytes a pixel): threshold and subsample before touching any point
    c = _gather(conf_map, flat).astype(np.float64, copy=False)
    with np.errstate(invalid="ignore"):
        ok = (c > 0) & (c < np.inf)                          # False for NaN, inf, <= 0
    n_valid = int(np.count_nonzero(ok))
    if n_valid == 0:
        return Candidates(empty.points, empty.frames, empty.conf, int(flat.size), 0, float("nan"), F)
    c_ok = c[ok]
    thr = percentile(c_ok, config.tau) if config.tau > 0 else float(c_ok.min())
    with np.errstate(invalid="ignore"):
        sel = np.flatnonzero(ok & (c >= thr))
    if sel.size > config.candidate_budget:
        pick = rng.choice(sel.size, size=config.candidate_budget, replace=False)
        pick.sort()
        sel = sel[pick]
    idx = flat[sel]
    pts = _gather(pts_map, idx).astype(np.float64, copy=False)
    with np.errstate(invalid="ignore"):
        a = np.abs(pts)
        fin = np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2]) < _MAX_ABS_COORD   # False for NaN, inf
    cs = c[sel]
    if not fin.all():
        pts, idx, cs = pts[fin], idx[fin], cs[fin]
    return Candidates(points=pts, frames=idx // (H * W), conf=cs,
                      n_drawn=int(flat.size), n_valid=n_valid, conf_threshold=thr, num_frames=F)
