"""VGGT-Long's overlap alignment, vectorised: confidence-weighted Huber IRLS Sim(3)/SE(3).

The same mathematics as VGGT-Long's ``loop_utils/sim3utils.py`` (``weighted_align_point_maps``
and its numpy and numba procedures), written here without per-frame Python loops or centred
copies (compiled kernels only as an optional accelerator of the float32 path, numba):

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
  stopping rule sees float32 changes.  Its vector sums add element by element in float32, as
  numba's compiled ``np.sum`` does, at any size: up to :data:`EXACT_SUM_MAX` (65,536)
  correspondences over the whole arrays (``np.cumsum``), above it block by block with the
  running float32 sum carried from block to block (:mod:`chunk_adapters.align.irls_seq32`:
  the same chain bit for bit, compiled with numba where it is installed, numpy otherwise;
  with numba the correspondences and each step's residual pass run on two cores,
  :mod:`chunk_adapters.align.irls_split`, the same values).
  The fitted scale of a step is then the host's to the last bit; the cross-covariance ``H``
  (one BLAS product in the host, whose order is its BLAS's) is summed in float64 per block
  above 65,536, which moves the rotation by ~1e-7 rad (``benchmarks/bench_realign_scale.py
  --fidelity`` measures what remains on a trajectory: ~1e-8 of the path length);
* ``'numpy'`` runs it in float64 (the host's numpy path), always in blocks.
* ``'numpy'`` goes through :class:`_BlockedFits` above :data:`EXACT_SUM_MAX`: the points are stored
  once about a fixed pivot and every IRLS iteration is *one* sweep over them (residuals,
  Huber weights, Huber error and every weighted sum of the next fit, block by block in the
  CPU cache) instead of a dozen passes over memory; the host's numpy path and ours agree to
  1e-13 in scale at 2.4 M correspondences, and to 1e-6 of the trajectory length on the
  reference chunks (tests/test_host_reference.py).

The transform maps ``point_map2`` onto ``point_map1`` (chunk b into chunk a): ``x_a = s R x_b + t``,
both in their chunk's units.  A difference from the host, on purpose: non-finite points are
dropped from the correspondences (the host would propagate NaN into the fit).

Our former variant, Umeyama's least-squares scale in place of the spread ratio, is kept as the
named option ``scale_rule='umeyama'`` (``config['Model']['IRLS']['scale_rule']``); it is not the
host's and not the default.
"""

from __future__ import annotations

import logging
import threading
import weakref
from collections import OrderedDict

import numpy as np

from chunk_adapters.align import irls_split
from chunk_adapters.align.irls_config import (ALIGN_METHODS, IRLS_DEFAULTS, SCALE_RULES, IRLSConfig,  # noqa: F401
                                              irls_config_from_host)
from chunk_adapters.align.irls_seq32 import SequentialFloat32Engine, finish_fit
from chunk_adapters.core.pixel_kernels import count_and_gather
from chunk_adapters.core.prediction import finite_points
from chunk_adapters.core.sim3 import Sim3

log = logging.getLogger(__name__)

__all__ = [
    "IRLSConfig", "IRLS_DEFAULTS", "ALIGN_METHODS", "SCALE_RULES", "irls_config_from_host", "conf_threshold_rule",
    "overlap_correspondences", "weighted_estimate_sim3", "weighted_estimate_se3", "robust_weighted_estimate_sim3",
    "robust_sim3", "weighted_align_point_maps",
]


#: The last medians taken of read-only arrays: (weak reference to the array's base, where the
#: view starts, shape, strides) -> median.  The host's alignment and the hook adapter cut the
#: same overlap of the same pair; the second pays nothing.
_MEDIANS: "OrderedDict[tuple, tuple]" = OrderedDict()
_MEDIANS_LOCK = threading.Lock()            # the read-ahead thread primes it (prime_overlap_medians)


def exact_median(a: np.ndarray):
    """``np.median(a)``, the same numpy scalar, without partitioning the whole array.

    A strided sample of ~32k values brackets the middle element(s) between two sample values
    ``lo <= hi``; one pass counts the values below ``lo`` and gathers those in ``[lo, hi]``,
    and only those are partitioned.  The counts prove the middle ranks lie in the bracket
    (else ``np.median`` runs instead), so the result is exact whatever the sample.  The middle
    pair is averaged by ``np.mean``, as ``np.median`` does.  Arrays with a NaN, a bracket
    holding zero (its two signs), and small or non-float arrays go to ``np.median``.
    """
    a = np.asarray(a)
    n = a.size
    if n < (1 << 16) or a.dtype.kind != "f":
        return np.median(a)
    v = a.reshape(-1)
    if np.isnan(v.min()):
        return np.median(a)
    step = max(1, n >> 15)
    sample = np.sort(v[::step])
    m = sample.size
    ks = (n // 2,) if n % 2 else (n // 2 - 1, n // 2)
    margin = 3 * int(np.sqrt(m)) + 8          # ~6 standard deviations of the middle's rank in the sample
    lo = sample[max(0, ks[0] * m // n - margin)]
    hi = sample[min(m - 1, ks[-1] * m // n + margin)]
    if lo <= 0 <= hi:
        return np.median(a)
    got = count_and_gather(v, lo, hi)          # compiled passes where numba is installed
    if got is None:
        below = int(np.count_nonzero(v < lo))
        inside = v[(v >= lo) & (v <= hi)]
    else:
        below, inside = got
    if not (below <= ks[0] and ks[-1] < below + inside.size):
        return np.median(a)
    part = np.partition(inside, [k - below for k in ks])
    return np.mean(part[[k - below for k in ks]])


def _median(a: np.ndarray):
    """``np.median(a)`` (a numpy scalar, :func:`exact_median`), remembered for views of a read-only array that owns its memory (a
    streamed chunk's arrays are; their values cannot change while they live)."""
    a = np.asarray(a)
    base = a if a.base is None else a.base
    if not (isinstance(base, np.ndarray) and base.base is None and not base.flags.writeable):
        return exact_median(a)
    key = (id(base), a.__array_interface__["data"][0] - base.__array_interface__["data"][0], a.shape, a.strides)
    with _MEDIANS_LOCK:
        hit = _MEDIANS.get(key)
    if hit is not None and hit[0]() is base:
        return hit[1]
    value = exact_median(a)                  # a numpy scalar of a's precision, as the host's
    with _MEDIANS_LOCK:
        _MEDIANS[key] = (weakref.ref(base), value)
        while len(_MEDIANS) > 8:
            _MEDIANS.popitem(last=False)
    return value


def prime_overlap_medians(conf: np.ndarray, overlap: int, head: bool = True, tail: bool = True) -> None:
    """Take (and remember) the medians :func:`conf_threshold_rule` will ask of a read-only
    chunk's confidences: its first ``overlap`` frames (``head``, the pair before it) and its
    last ``overlap`` frames (``tail``, the pair after it).  Meant for a thread reading chunks
    ahead of the alignment (see :meth:`chunk_adapters.io.chunk_run.ChunkRun.warm_with`); the
    values are those ``np.median`` gives.  ``conf``: (F,H,W), F > ``overlap``."""
    c = np.asarray(conf)
    n = int(overlap)
    if c.ndim < 1 or not 1 <= n <= c.shape[0]:
        return
    if head:
        _median(c[:n])
    if tail:
        _median(c[c.shape[0] - n:])


def conf_threshold_rule(conf1: np.ndarray, conf2: np.ndarray) -> float:
    """VGGT-Long's pair threshold: ``0.1 * min(median(conf1), median(conf2))`` over the overlap frames."""
    return float(min(_median(conf1), _median(conf2)) * 0.1)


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
    # gather by flat index (one pass per array; boolean indexing of the (B,H,W,3) maps is ~10x slower)
    idx = np.flatnonzero(valid)
    pts1 = np.take(p1.reshape(-1, 3), idx, axis=0)
    pts2 = np.take(p2.reshape(-1, 3), idx, axis=0)
    ok = finite_points(pts1) & finite_points(pts2)
    if not ok.all():
        idx, pts1, pts2 = idx[ok], pts1[ok], pts2[ok]
    if idx.size == 0:
        raise ValueError("No matching point pairs were found!")
    return pts1, pts2, np.sqrt(np.take(c1.reshape(-1), idx) * np.take(c2.reshape(-1), idx))


# --------------------------------------------------------------------------- the fits
#: Up to this many correspondences the float32 path adds its vector sums element by element over
#: the whole arrays (the reference); above it block by block with the float32 carry (the same sums).
EXACT_SUM_MAX = 1 << 16
#: Points per block of one sweep (:class:`_BlockedFits`): the block's arrays stay in the CPU cache.
BLOCK = 1 << 15


class _BlockedFits:
    """The host's weighted fits and residuals in one sweep over the points per IRLS step.

    The points are stored once, shifted by a fixed pivot (their initial weighted mean), as the
    rows of one (9,N) array ``[x'; 1; y'; |x'|^2; |y'|^2]`` (src, a row of ones, dst and their
    squared norms) in the working precision.  A sweep over blocks of :data:`BLOCK` points
    computes, per block, the residuals of the current fit, the Huber weights, the Huber error
    and the weighted sums a fit needs (one matrix-vector product for ``sum c [x';1;y';|x'|^2;
    |y'|^2]`` and nine dot products for ``sum c y' x'^T``); each block's sums are BLAS sums in
    the working precision, accumulated over blocks in float64.  So an IRLS iteration reads the
    points once, instead of once per vector operation.  The fit from the sums is the host's
    (weighted means, spread-ratio scale, SVD of the weighted cross-covariance with the
    reflection fix): the same mathematics in the pivot's coordinates, where the one-pass
    moments do not lose precision.
    """

    def __init__(self, src: np.ndarray, dst: np.ndarray, w0: np.ndarray, dtype: type, block: int = BLOCK):
        self.dtype = dtype
        self.block = int(block)
        n = src.shape[0]
        w = np.asarray(w0, dtype=dtype)
        total = float(w.sum(dtype=np.float64))
        self.pivot_src = (np.dot(w, src.astype(dtype, copy=False)) / total).astype(np.float64)  # (3,)
        self.pivot_dst = (np.dot(w, dst.astype(dtype, copy=False)) / total).astype(np.float64)
        F = np.empty((9, n), dtype=dtype)
        np.subtract(src.T, self.pivot_src.astype(dtype)[:, None], out=F[0:3], casting="unsafe")
        F[3] = 1
        np.subtract(dst.T, self.pivot_dst.astype(dtype)[:, None], out=F[4:7], casting="unsafe")
        for row, first in ((7, 0), (8, 4)):
            np.multiply(F[first], F[first], out=F[row])
            F[row] += F[first + 1] * F[first + 1]
            F[row] += F[first + 2] * F[first + 2]
        self.F = F
        self.w0 = np.ascontiguousarray(w)
        b = min(self.block, max(n, 1))
        self._m = np.empty((3, b), dtype=dtype)
        self._v = [np.empty(b, dtype=dtype) for _ in range(4)]

    def _sums(self, c: np.ndarray, a: int, b: int, v: np.ndarray, H: np.ndarray) -> None:
        """Add block [a, b)'s ``sum c [x';1;y';|x'|^2;|y'|^2]`` to ``v`` and ``sum c y' x'^T`` to ``H``."""
        Fb = self.F[:, a:b]
        v += Fb @ c
        cy = self._m[:, :b - a]
        np.multiply(Fb[4:7], c, out=cy)
        x = Fb[0:3]
        for i in range(3):
            H[i] += x @ cy[i]

    def sweep(self, fit: tuple | None, delta: float) -> tuple[np.ndarray, np.ndarray, float]:
        """One pass: the sums ``(v (9,), H (3,3))`` under the weights ``w0 * huber(residual of
        fit)`` (``w0`` alone when ``fit`` is None) and the Huber error ``sum w0 huber(r)`` of ``fit``."""
        v = np.zeros(9)
        H = np.zeros((3, 3))
        err = 0.0
        n = self.F.shape[1]
        if fit is not None:
            s, R, t = fit
            A = np.empty((3, 4), dtype=self.dtype)
            A[:, :3] = float(s) * np.asarray(R, dtype=np.float64)
            A[:, 3] = np.asarray(t, dtype=np.float64)
            d = self.dtype(delta)
        for a in range(0, n, self.block):
            b = min(a + self.block, n)
            k = b - a
            w0 = self.w0[a:b]
            if fit is None:
                self._sums(w0, a, b, v, H)
                continue
            m = self._m[:, :k]
            r, mn, q, c = (x[:k] for x in self._v)
            np.matmul(A, self.F[0:4, a:b], out=m)               # s R x' + t'
            np.subtract(self.F[4:7, a:b], m, out=m)             # y' - (s R x' + t')
            np.multiply(m, m, out=m)
            np.add(m[0], m[1], out=r)
            np.add(r, m[2], out=r)
            np.sqrt(r, out=r)                                   # residual r
            np.minimum(r, d, out=mn)
            np.maximum(r, d, out=q)
            np.multiply(w0, mn, out=c)
            err += float(np.dot(c, r)) - 0.5 * float(np.dot(c, mn))   # w0 huber(r) = w0 min(r,d) (r - min(r,d)/2)
            np.divide(d, q, out=q)                              # huber weight min(1, delta / r)
            np.multiply(w0, q, out=c)
            self._sums(c, a, b, v, H)
        return v, H, err

    @staticmethod
    def fit_from(v: np.ndarray, H: np.ndarray, using_sim3: bool, scale_rule: str) -> tuple[float, np.ndarray, np.ndarray]:
        """The host's fit from the sums of :meth:`sweep`, in pivot coordinates (float64)."""
        total = v[3]
        if not total >= 1e-6:
            raise ValueError("Total weight too small for meaningful estimation")
        mu_s = v[0:3] / total
        mu_d = v[4:7] / total
        cov = H / total - np.outer(mu_d, mu_s)                  # sum w (y-mu)(x-mu)^T / sum w
        U, D, Vt = np.linalg.svd(cov)
        sign = np.ones(3)
        if np.linalg.det(U @ Vt) < 0:  # the host's reflection fix: flip the weakest axis
            sign[2] = -1.0
        R = (U * sign) @ Vt
        if not using_sim3:
            s = 1.0
        else:
            var_s = float(v[7]) / total - float(mu_s @ mu_s)
            if scale_rule == "spread":
                var_d = float(v[8]) / total - float(mu_d @ mu_d)
                s = float(np.sqrt(max(var_d, 0.0) / var_s)) if var_s > 0 else np.inf
            else:
                s = float((D * sign).sum() / var_s) if var_s > 0 else np.inf
        if not np.isfinite(s) or s <= 0:
            raise ValueError(f"non-finite or non-positive scale {float(s)!r} (degenerate points)")
        return s, R, mu_d - s * (R @ mu_s)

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
        var_s = var_d = None
        if using_sim3:
            var_s = seq(wn * ((sc[0] * sc[0] + sc[1] * sc[1]) + sc[2] * sc[2]))
            if scale_rule == "spread":
                var_d = seq(wn * ((tc[0] * tc[0] + tc[1] * tc[1]) + tc[2] * tc[2]))
        sc *= wn
        H = sc @ tc.T                                       # sum_i w_i x_i y_i^T (centred)
        s, R, t = finish_fit(total, mu_s, mu_d, var_s, var_d, H, using_sim3, scale_rule)
        return float(s), R, t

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


class _ExactFloat32Engine:
    """The IRLS steps on :class:`_Float32Fits` (the compiled path's exact sums, N <= EXACT_SUM_MAX)."""

    def __init__(self, src: np.ndarray, dst: np.ndarray, w0: np.ndarray):
        self.fits = _Float32Fits(src, dst)
        self.w0 = w0

    def first_fit(self, using_sim3: bool, scale_rule: str):
        return self.fits.fit(self.w0, using_sim3, scale_rule)

    def step(self, fit, delta: float, using_sim3: bool, scale_rule: str):
        """(the next fit, the Huber error of ``fit``), as the host's loop computes them."""
        r = self.fits.residuals(*fit)
        big = r > delta
        huber = np.ones_like(r)
        np.divide(float(delta), r, out=huber, where=big, casting="unsafe")   # min(1, delta / r)
        combined = self.w0 * huber
        combined /= combined.sum() + np.float32(1e-12)
        new = self.fits.fit(combined, using_sim3, scale_rule)
        r64 = r.astype(np.float64, copy=False)
        loss = np.where(big, delta * (r64 - 0.5 * delta), 0.5 * r64 * r64).astype(np.float32, copy=False)
        return new, float((loss * self.w0).sum())

    @staticmethod
    def raw(fit):
        s, R, t = fit
        return float(s), np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)


class _BlockedEngine:
    """The IRLS steps on :class:`_BlockedFits`: one sweep per step.  In float32 (``align_method``
    'numba') the fits are rounded to float32 in the original coordinates, as the host's
    compiled path returns them, and so is the Huber error its stopping rule compares."""

    def __init__(self, src: np.ndarray, dst: np.ndarray, w0: np.ndarray, dtype: type):
        self.fits = _BlockedFits(src, dst, w0, dtype)
        self.f32 = dtype is np.float32

    def _rounded(self, fit):
        if not self.f32:
            return fit
        s, R, t = self.fits.unpivot(*fit)
        s32, R32, t32 = float(np.float32(s)), R.astype(np.float32).astype(np.float64), t.astype(np.float32)
        t_piv = t32.astype(np.float64) - self.fits.pivot_dst + s32 * (R32 @ self.fits.pivot_src)
        return s32, R32, t_piv

    def first_fit(self, using_sim3: bool, scale_rule: str):
        v, H, _ = self.fits.sweep(None, 0.0)
        return self._rounded(self.fits.fit_from(v, H, using_sim3, scale_rule))

    def step(self, fit, delta: float, using_sim3: bool, scale_rule: str):
        v, H, err = self.fits.sweep(fit, delta)
        new = self._rounded(self.fits.fit_from(v, H, using_sim3, scale_rule))
        return new, float(np.float32(err)) if self.f32 else err

    def raw(self, fit):
        s, R, t = self.fits.unpivot(*fit)
        if self.f32:
            return s, R, t.astype(np.float32).astype(np.float64)
        return s, R, t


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
        if src.shape[0] <= EXACT_SUM_MAX:
            return _ExactFloat32Engine(src, dst, w0)
        return SequentialFloat32Engine(src, dst, w0)
    return _BlockedEngine(src, dst, w0, dtype)


def weighted_estimate_sim3(source_points: np.ndarray, target_points: np.ndarray, weights: np.ndarray,
                           align_method: str = "numpy", scale_rule: str = "spread"):
    """The host's weighted Sim(3) fit ``target ~ s R source + t`` (scale: ratio of spreads).

    :param source_points: (N,3).  :param target_points: (N,3).  :param weights: (N,) >= 0.
    :return: ``(s, R (3,3), t (3,))``.
    :raises ValueError: when the total weight is below 1e-6 (the host's message).
    """
    E = _prepare(source_points, target_points, weights, ALIGN_METHODS[align_method])
    return E.raw(E.first_fit(True, scale_rule))


def weighted_estimate_se3(source_points: np.ndarray, target_points: np.ndarray, weights: np.ndarray,
                          align_method: str = "numpy"):
    """The host's weighted rigid fit (``s = 1``); arguments as :func:`weighted_estimate_sim3`."""
    E = _prepare(source_points, target_points, weights, ALIGN_METHODS[align_method])
    return E.raw(E.first_fit(False, "spread"))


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
    E = _prepare(src, tgt, init_weights, ALIGN_METHODS[align_method])
    return _irls(E, delta, max_iters, tol, using_sim3, scale_rule, iterate_sim3)


def _irls(E, delta: float, max_iters: int, tol: float, using_sim3: bool, scale_rule: str,
          iterate_sim3: bool | None = None):
    """The host's IRLS loop on an engine (:func:`_prepare`); see :func:`robust_weighted_estimate_sim3`."""
    iterate_sim3 = using_sim3 if iterate_sim3 is None else iterate_sim3
    fit = E.first_fit(using_sim3, scale_rule)
    raw = E.raw(fit)
    prev_error = float("inf")
    lazy = hasattr(E, "step_error")      # the engine can give a step's error before its fit
    for _ in range(int(max_iters)):
        if lazy:
            error = E.step_error(fit, delta)
            if abs(prev_error - error) < tol * prev_error:
                break                    # the host stops here whatever the new fit: it is not computed
            new = E.step_fit(iterate_sim3, scale_rule)
        else:
            new, error = E.step(fit, delta, iterate_sim3, scale_rule)
        raw_new = E.raw(new)
        change = abs(raw_new[0] - raw[0]) + float(np.linalg.norm(raw_new[2] - raw[2]))
        angle = _rotation_angle(raw_new[1], raw[1])
        if (change < tol and angle < np.radians(0.1)) or abs(prev_error - error) < tol * prev_error:
            break
        fit, raw = new, raw_new
        prev_error = error
    return raw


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
    if ALIGN_METHODS[cfg.align_method] is np.float32:
        T = _rows_alignment(point_map1, conf1, p2, conf2, conf_threshold, mask, cfg)
        if T is not None:
            return T.s, T.R, T.t
    pts1, pts2, w = overlap_correspondences(point_map1, conf1, p2, conf2, conf_threshold, mask)
    log.debug("overlap alignment on %d correspondences (%s, %s)", pts1.shape[0], cfg.align_method,
              "sim3" if cfg.using_sim3 else "se3")
    T = robust_sim3(pts2, pts1, w, cfg)
    return T.s, T.R, T.t


def _rows_alignment(point_map1, conf1, point_map2, conf2, conf_threshold, mask, cfg: IRLSConfig) -> Sim3 | None:
    """The float32 path with the correspondences gathered by the compiled kernel straight into
    the engine's rows (no (N,3) copies, no transposes): the same correspondences, weights and
    fit as :func:`overlap_correspondences` + :func:`robust_sim3`.  None where the kernel does
    not apply (no numba, other dtypes, few correspondences: the caller's path runs)."""
    p1, p2, c1, c2 = (np.asarray(a) for a in (point_map1, point_map2, conf1, conf2))
    if not (p1.ndim == 4 and p2.ndim == 4 and p1.shape == p2.shape and p1.shape[-1] == 3
            and c1.shape[:3] == p1.shape[:3] and c2.shape[:3] == p2.shape[:3] and c1.size == c2.size == p1.size // 3):
        return None                     # unequal frame counts, odd shapes: the general path (and its errors)
    if mask is not None and np.asarray(mask).size != c1.size:
        return None
    if not irls_split.available():
        return None
    ws = irls_split.workspace()
    split = irls_split.gather_split(p1, c1, p2, c2, conf_threshold, mask, out=ws.rows(c1.size))
    if split is None:
        return None
    src, dst, w0 = split                # src: chunk b, dst: chunk a
    n = w0.shape[0]
    if n <= EXACT_SUM_MAX:
        return None                     # small: the exact reference engine on (N,3) arrays
    log.debug("overlap alignment on %d correspondences (%s, %s, rows)", n, cfg.align_method,
              "sim3" if cfg.using_sim3 else "se3")
    if not w0.sum() >= 1e-6:
        raise ValueError("Total weight too small for meaningful estimation")
    E = SequentialFloat32Engine(None, None, w0, rows=src + dst, workspace=ws)
    s, R, t = _irls(E, cfg.delta, cfg.max_iters, cfg.tol, cfg.using_sim3, cfg.scale_rule)
    return Sim3(s, R, t)
