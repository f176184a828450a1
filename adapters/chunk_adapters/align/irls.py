"""VGGT-Long's overlap alignment, vectorised: confidence-weighted Huber IRLS Sim(3)/SE(3).

The same mathematics as VGGT-Long's ``loop_utils/sim3utils.py`` (``weighted_align_point_maps``
and its numpy and numba procedures), written here without per-frame Python loops, centred
copies or compiled kernels:

* correspondences: pixel (f, i, j) of the two (B,H,W,3) point maps, where both confidences
  exceed the threshold (the host's ``0.1 * min(median(conf1), median(conf2))``, see
  :func:`conf_threshold_rule`), weighted by ``sqrt(conf1 * conf2)``;
* :func:`weighted_estimate_sim3`: weighted means, the scale as the *ratio of weighted point
  spreads* ``sqrt(sum w |y - mu_y|^2 / sum w |x - mu_x|^2)``, the rotation from the SVD of the
  weighted cross-covariance (reflection fixed), ``t = mu_y - s R mu_x``;
  :func:`weighted_estimate_se3`: the same with ``s = 1``;
* :func:`robust_weighted_estimate_sim3`: Huber IRLS.  Each iteration computes the residuals of
  the current fit, Huber weights ``min(1, delta / r)``, combined weights ``w0 * huber``
  normalised by ``sum + 1e-12``, and a new fit; it stops, *keeping the current fit*, when
  ``|s' - s| + |t' - t| < tol`` and the rotation change is under 0.1 degree, or when the
  Huber error ``sum(huber(r) * w0)`` changed by less than ``tol`` times its previous value;
  otherwise it takes the new fit (at most ``max_iters`` iterations);
* ``align_method: 'numba'`` (the host's default) runs the same procedure in float32, as the
  host's compiled path does: inputs, fits, residuals, weights and errors are float32, so the
  stopping rule sees float32 changes, and the compiled vector sums (weights, means, spreads)
  add element by element, as numba's do; the fitted scale is then the host's to the last bit
  (``benchmarks/bench_irls.py`` compares against a numba build of the host's procedure);
* ``'numpy'`` runs it in float64 from weighted moments about a fixed pivot (the initial
  weighted means): one pass per fit, no centred copies.  The host's numpy path keeps float32
  point maps in float32 (with numpy's pairwise sums, accurate to ~1e-8); the two agree to
  7e-9 in scale at 4.6 M correspondences (``bench_irls.py``) and to 1e-6 of the trajectory
  length on the reference chunks (tests/test_host_reference.py).

The transform maps ``point_map2`` onto ``point_map1`` (chunk b into chunk a): ``x_a = s R x_b + t``,
both in their chunk's units.  A difference from the host, on purpose: non-finite points are
dropped from the correspondences (the host would propagate NaN into the fit).

Our former variant, Umeyama's least-squares scale in place of the spread ratio, is kept as the
named option ``scale_rule='umeyama'`` (``config['Model']['IRLS']['scale_rule']``); it is not the
host's and not the default.
"""

from __future__ import annotations

import logging

import numpy as np

from chunk_adapters.align.irls_config import (ALIGN_METHODS, IRLS_DEFAULTS, SCALE_RULES, IRLSConfig,  # noqa: F401
                                              irls_config_from_host)
from chunk_adapters.core.prediction import finite_points
from chunk_adapters.core.sim3 import Sim3

log = logging.getLogger(__name__)

__all__ = [
    "IRLSConfig", "IRLS_DEFAULTS", "ALIGN_METHODS", "SCALE_RULES", "irls_config_from_host", "conf_threshold_rule",
    "overlap_correspondences", "weighted_estimate_sim3", "weighted_estimate_se3", "robust_weighted_estimate_sim3",
    "robust_sim3", "weighted_align_point_maps",
]


def conf_threshold_rule(conf1: np.ndarray, conf2: np.ndarray) -> float:
    """VGGT-Long's pair threshold: ``0.1 * min(median(conf1), median(conf2))`` over the overlap frames."""
    return float(min(np.median(conf1), np.median(conf2)) * 0.1)


def overlap_correspondences(point_map1: np.ndarray, conf1: np.ndarray, point_map2: np.ndarray, conf2: np.ndarray,
                            conf_threshold: float, mask: np.ndarray | None = None):
    """Per-pixel correspondences of two (B,H,W,3) point maps, in the host's order (frame by
    frame, row-major within a frame): frame f of both is masked by ``conf > conf_threshold``
    in both and by ``mask`` (optional (B,H,W[,1]) bool, the chunks' masks ANDed); the first
    ``min(B1, B2)`` frames are used.

    :return: (pts1 (N,3), pts2 (N,3), weights (N,) = sqrt(conf1 * conf2)), in the inputs'
        floating dtype (float32 point maps stay float32, as the host's concatenations do).
    :raises ValueError: on shape mismatch or when no pixel passes the threshold.
    """
    p1 = np.asarray(point_map1)
    p2 = np.asarray(point_map2)
    c1 = np.asarray(conf1)
    c2 = np.asarray(conf2)
    if p1.ndim != 4 or p1.shape[-1] != 3 or p2.ndim != 4 or p2.shape[-1] != 3:
        raise ValueError(f"point maps must be (B,H,W,3), got {p1.shape} and {p2.shape}")
    b = min(p1.shape[0], p2.shape[0])
    if p1.shape[1:3] != p2.shape[1:3]:
        raise ValueError(f"point maps differ in image size: {p1.shape[1:3]} vs {p2.shape[1:3]}")
    if c1.shape[:3] != p1.shape[:3] or c2.shape[:3] != p2.shape[:3]:
        raise ValueError(f"confidence shapes {c1.shape}, {c2.shape} do not match point maps {p1.shape}, {p2.shape}")
    p1, p2, c1, c2 = p1[:b], p2[:b], c1[:b].reshape(p1[:b].shape[:3]), c2[:b].reshape(p2[:b].shape[:3])
    valid = (c1 > conf_threshold) & (c2 > conf_threshold)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)[:b].reshape(valid.shape)
    valid &= finite_points(p1) & finite_points(p2)
    if not valid.any():
        raise ValueError("No matching point pairs were found!")
    return p1[valid], p2[valid], np.sqrt(c1[valid] * c2[valid])


# --------------------------------------------------------------------------- the fits
class _Moments:
    """Weighted moments of fixed (N,3) point sets about a fixed pivot, for repeated fits.

    The points are stored once as (3,N) rows shifted by ``pivot_src`` / ``pivot_dst`` (so every
    product below is one BLAS call over N), with their squared norms: a fit costs two
    matrix-vector products and one 3xN by Nx3 product; the residuals one 3x3 by 3xN product.
    """

    def __init__(self, src: np.ndarray, dst: np.ndarray, w0: np.ndarray, dtype: type):
        wn = w0 / w0.sum()
        self.dtype = dtype
        self.pivot_src = (wn @ src).astype(np.float64)
        self.pivot_dst = (wn @ dst).astype(np.float64)
        self.src = np.ascontiguousarray((src - self.pivot_src.astype(dtype)).T, dtype=dtype)   # (3,N)
        self.dst = np.ascontiguousarray((dst - self.pivot_dst.astype(dtype)).T, dtype=dtype)   # (3,N)
        self.ss = np.einsum("ij,ij->j", self.src, self.src)
        self.dd = np.einsum("ij,ij->j", self.dst, self.dst)

    def fit(self, weights: np.ndarray, using_sim3: bool, scale_rule: str) -> tuple[float, np.ndarray, np.ndarray]:
        """The host's weighted fit in pivot coordinates: ``(s, R, t)`` with ``dst' ~ s R src' + t``."""
        total = weights.sum()
        if not total >= 1e-6:
            raise ValueError("Total weight too small for meaningful estimation")
        wn = (weights / total).astype(self.dtype, copy=False)
        mu_s = (self.src @ wn).astype(np.float64)
        mu_d = (self.dst @ wn).astype(np.float64)
        cov = ((self.dst * wn) @ self.src.T).astype(np.float64) - np.outer(mu_d, mu_s)   # sum w (y-mu)(x-mu)^T
        U, D, Vt = np.linalg.svd(cov)
        sign = np.ones(3)
        if np.linalg.det(U @ Vt) < 0:  # the host's reflection fix: flip the weakest axis
            sign[2] = -1.0
        R = (U * sign) @ Vt
        if not using_sim3:
            s = 1.0
        else:
            var_s = float(self.ss @ wn) - float(mu_s @ mu_s)
            if scale_rule == "spread":
                var_d = float(self.dd @ wn) - float(mu_d @ mu_d)
                s = float(np.sqrt(max(var_d, 0.0) / var_s)) if var_s > 0 else np.inf
            else:
                s = float((D * sign).sum() / var_s) if var_s > 0 else np.inf
        t = mu_d - s * (R @ mu_s)
        if self.dtype is np.float32:  # the host's compiled path returns float32 fits
            return float(np.float32(s)), R.astype(np.float32), t.astype(np.float32)
        return s, R, t

    def residuals(self, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(N,) |dst' - (s R src' + t)| in the working precision."""
        A = (s * np.asarray(R, dtype=np.float64)).astype(self.dtype)
        d = self.dst - A @ self.src
        d -= np.asarray(t, dtype=self.dtype)[:, None]
        return np.sqrt(np.einsum("ij,ij->j", d, d))

    def unpivot(self, s: float, R: np.ndarray, t: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """The fit in the original coordinates (float64)."""
        R = np.asarray(R, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64) + self.pivot_dst - float(s) * (R @ self.pivot_src)
        return float(s), R, t


class _Float32Fits:
    """The host's compiled (numba) path, float32, in numpy: the same operations in the same order.

    Its compiled ``np.sum`` of a vector adds element by element in float32 (not numpy's
    pairwise sum); at millions of correspondences that rounding moves the scale by ~1e-4, so
    those sums are taken sequentially here too (``np.cumsum``; a sum over an (N,3) array's
    first axis is the same per-column sequential sum).  The points are kept as (3,N) rows, so
    every per-point expression is a contiguous vector operation; they stay in their own
    coordinates, as the host's do.
    """

    dtype = np.float32

    def __init__(self, src: np.ndarray, dst: np.ndarray):
        self.src = np.ascontiguousarray(np.asarray(src, dtype=np.float32).T)   # (3,N)
        self.dst = np.ascontiguousarray(np.asarray(dst, dtype=np.float32).T)   # (3,N)

    @staticmethod
    def _seq_sum(v: np.ndarray) -> np.float32:
        return np.cumsum(v, dtype=np.float32)[-1]

    def fit(self, weights: np.ndarray, using_sim3: bool, scale_rule: str) -> tuple[float, np.ndarray, np.ndarray]:
        w = weights.astype(np.float32, copy=False)
        total = self._seq_sum(w)
        if not total >= 1e-6:
            raise ValueError("Total weight too small for meaningful estimation")
        wn = w / total
        seq = self._seq_sum
        mu_s = np.array([seq(wn * x) for x in self.src], dtype=np.float32)
        mu_d = np.array([seq(wn * y) for y in self.dst], dtype=np.float32)
        sc = self.src - mu_s[:, None]
        tc = self.dst - mu_d[:, None]
        s = np.float32(1.0)
        var_s = None
        if using_sim3:
            var_s = seq(wn * ((sc[0] * sc[0] + sc[1] * sc[1]) + sc[2] * sc[2]))
            if scale_rule == "spread":
                s = np.sqrt(seq(wn * ((tc[0] * tc[0] + tc[1] * tc[1]) + tc[2] * tc[2]))) / np.sqrt(var_s)
        sc *= wn
        H = sc @ tc.T                                       # sum_i w_i x_i y_i^T (centred)
        if scale_rule == "spread":
            H *= s                                          # the host's H carries the scale
        U, D, Vt = np.linalg.svd(H)
        R = Vt.T @ U.T
        sign = np.ones(3, dtype=np.float32)
        if np.linalg.det(R) < 0:
            Vt[2, :] *= -1
            sign[2] = -1.0
            R = Vt.T @ U.T
        if using_sim3 and scale_rule == "umeyama":
            s = np.float32((D * sign).sum() / var_s) if var_s > 0 else np.float32(np.inf)
        if not np.isfinite(s) or s <= 0:
            raise ValueError(f"non-finite or non-positive scale {float(s)!r} (degenerate points)")
        t = mu_d - s * (R @ mu_s)
        return float(s), R.astype(np.float32), t.astype(np.float32)

    def residuals(self, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(N,) float32 |dst - (s R src + t)|, the host's per-point transform (s in float64)."""
        R = np.asarray(R, np.float32)
        t = np.asarray(t, np.float32)
        x, y, z = self.src
        r2 = None
        for k in range(3):
            rk = R[k, 0] * x
            rk += R[k, 1] * y
            rk += R[k, 2] * z
            moved = (float(s) * rk.astype(np.float64) + t[k]).astype(np.float32)
            d = self.dst[k] - moved
            d *= d
            r2 = d if r2 is None else r2 + d
        return np.sqrt(r2)

    def unpivot(self, s: float, R: np.ndarray, t: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        return float(s), np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)


def _prepare(src: np.ndarray, dst: np.ndarray, weights: np.ndarray, dtype: type):
    src = np.asarray(src)
    dst = np.asarray(dst)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"expected two (N,3) point arrays of equal shape, got {src.shape} and {dst.shape}")
    w0 = np.asarray(weights).astype(dtype, copy=False).reshape(-1)
    if w0.shape[0] != src.shape[0]:
        raise ValueError(f"weights has {w0.shape[0]} entries for {src.shape[0]} points")
    total = w0.sum()
    if not total >= 1e-6:
        raise ValueError("Total weight too small for meaningful estimation")
    if dtype is np.float32:
        return _Float32Fits(src, dst), w0
    return _Moments(src.astype(dtype, copy=False), dst.astype(dtype, copy=False), w0, dtype), w0


def weighted_estimate_sim3(source_points: np.ndarray, target_points: np.ndarray, weights: np.ndarray,
                           align_method: str = "numpy", scale_rule: str = "spread"):
    """The host's weighted Sim(3) fit ``target ~ s R source + t`` (scale: ratio of spreads).

    :param source_points: (N,3).  :param target_points: (N,3).  :param weights: (N,) >= 0.
    :return: ``(s, R (3,3), t (3,))``.
    :raises ValueError: when the total weight is below 1e-6 (the host's message).
    """
    M, w0 = _prepare(source_points, target_points, weights, ALIGN_METHODS[align_method])
    return M.unpivot(*M.fit(w0, True, scale_rule))


def weighted_estimate_se3(source_points: np.ndarray, target_points: np.ndarray, weights: np.ndarray,
                          align_method: str = "numpy"):
    """The host's weighted rigid fit (``s = 1``); arguments as :func:`weighted_estimate_sim3`."""
    M, w0 = _prepare(source_points, target_points, weights, ALIGN_METHODS[align_method])
    return M.unpivot(*M.fit(w0, False, "spread"))


def _rotation_angle(R_new: np.ndarray, R: np.ndarray) -> float:
    return float(np.arccos(min(1.0, max(-1.0, (float(np.trace(R_new @ R.T)) - 1.0) / 2.0))))


def robust_weighted_estimate_sim3(src: np.ndarray, tgt: np.ndarray, init_weights: np.ndarray,
                                  delta: float = IRLS_DEFAULTS["delta"], max_iters: int = IRLS_DEFAULTS["max_iters"],
                                  tol: float = IRLS_DEFAULTS["tol"], using_sim3: bool = IRLS_DEFAULTS["using_sim3"],
                                  align_method: str = IRLS_DEFAULTS["align_method"],
                                  scale_rule: str = IRLS_DEFAULTS["scale_rule"], iterate_sim3: bool | None = None):
    """The host's Huber IRLS (see the module docstring for the exact rule): ``tgt ~ s R src + t``.

    :param src: (N,3) chunk b's points.  :param tgt: (N,3) chunk a's points.
    :param init_weights: (N,) prior weights (the host's ``sqrt(conf1 * conf2)``).
    :param delta: Huber threshold in ``tgt``'s units.
    :param using_sim3: the first fit with scale (True) or rigid.
    :param iterate_sim3: the reweighted fits with scale or rigid; None: as ``using_sim3``.
        DA3-Streaming's numpy path for ``scale+se3`` starts rigid and iterates with scale.
    :return: ``(s, R, t)`` as float64 (``float``, (3,3), (3,)).
    """
    dtype = ALIGN_METHODS[align_method]
    M, w0 = _prepare(src, tgt, init_weights, dtype)
    s, R, t = M.fit(w0, using_sim3, scale_rule)
    iterate_sim3 = using_sim3 if iterate_sim3 is None else iterate_sim3
    prev_error = float("inf")
    for _ in range(int(max_iters)):
        r = M.residuals(s, R, t)
        big = r > delta
        huber = np.ones_like(r)
        np.divide(float(delta), r, out=huber, where=big, casting="unsafe")   # min(1, delta / r)
        combined = w0 * huber
        combined /= combined.sum() + dtype(1e-12)
        s_new, R_new, t_new = M.fit(combined, iterate_sim3, scale_rule)
        change = abs(s_new - s) + float(np.linalg.norm(t_new - t))
        angle = _rotation_angle(R_new, R)
        r64 = r.astype(np.float64, copy=False)
        loss = np.where(big, delta * (r64 - 0.5 * delta), 0.5 * r64 * r64).astype(dtype, copy=False)   # Huber
        error = float((loss * w0).sum())
        if (change < tol and angle < np.radians(0.1)) or abs(prev_error - error) < tol * prev_error:
            break
        s, R, t = s_new, R_new, t_new
        prev_error = error
    return M.unpivot(s, R, t)


def robust_sim3(src: np.ndarray, dst: np.ndarray, weights: np.ndarray, cfg: IRLSConfig = IRLSConfig()) -> Sim3:
    """:func:`robust_weighted_estimate_sim3` with an :class:`IRLSConfig`, as a :class:`Sim3`
    mapping ``src`` (chunk b) onto ``dst`` (chunk a).

    :raises ValueError: on degenerate input (zero weight, or a non-finite / non-positive scale).
    """
    s, R, t = robust_weighted_estimate_sim3(src, dst, weights, delta=cfg.delta, max_iters=cfg.max_iters, tol=cfg.tol,
                                            using_sim3=cfg.using_sim3, align_method=cfg.align_method,
                                            scale_rule=cfg.scale_rule)
    return Sim3(s, R, t)


def weighted_align_point_maps(point_map1, conf1, point_map2, conf2, mask=None, conf_threshold=0.0, config=None,
                              precompute_scale=None):
    """VGGT-Long's module-level alignment call (its signature): ``point_map2 -> point_map1``.

    :param point_map1: (B,H,W,3) chunk a's overlap frames (chunk a units).
    :param point_map2: (B,H,W,3) chunk b's overlap frames (chunk b units).
    :param mask: optional (B,H,W) bool, the chunks' masks ANDed (None: all pixels).
    :param conf_threshold: pixels with both confidences above it are used.
    :param config: VGGT-Long config dict (see :func:`irls_config_from_host`), or None for the defaults.
    :param precompute_scale: optional scale applied to ``point_map2`` first (not in place).
    :return: ``(s, R, t)`` with ``x_a = s R x_b + t``.
    """
    cfg = irls_config_from_host(config)
    p2 = np.asarray(point_map2)
    if precompute_scale is not None:
        p2 = p2 * float(precompute_scale)
    pts1, pts2, w = overlap_correspondences(point_map1, conf1, p2, conf2, conf_threshold, mask)
    log.debug("overlap alignment on %d correspondences (%s, %s)", pts1.shape[0], cfg.align_method,
              "sim3" if cfg.using_sim3 else "se3")
    T = robust_sim3(pts2, pts1, w, cfg)
    return T.s, T.R, T.t
