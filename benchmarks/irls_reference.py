"""Straightforward reference code for VGGT-Long's overlap alignment, in the host's own structure.

Written here from the host's published procedure (``loop_utils/sim3utils.py``), not copied:
per-frame masking with ``np.where`` and concatenation, centred copies and a fresh weighted
fit per IRLS iteration, and the same stopping rule.  Three procedures:

* :func:`robust_numpy`: the host's numpy path (float64);
* :func:`robust_float32`: the host's numba path written in plain numpy float32 (the same
  operations, no compiler; what the test mimic of the host uses);
* :func:`robust_numba`: the numba path with ``@njit`` kernels as the host compiles them
  (per-point loops for the transform, residuals and Huber weights), when ``numba`` imports.

Used by ``bench_irls.py`` (speed) and ``tests/host_mimics.py`` (the host's numbers); the
library's vectorised version is :mod:`chunk_adapters.align.irls`.
"""

from __future__ import annotations

import numpy as np

try:  # optional: only the benchmark's numba column needs it
    import numba
except ImportError:  # pragma: no cover - depends on the environment
    numba = None

__all__ = ["correspondences", "estimate", "robust_numpy", "robust_float32", "robust_numba", "align_point_maps",
           "HAVE_NUMBA"]

HAVE_NUMBA = numba is not None


def correspondences(p1, c1, p2, c2, conf_threshold):
    """Frame by frame: pixels with both confidences above the threshold; weights sqrt(c1 c2)."""
    a, b, w = [], [], []
    for i in range(min(len(p1), len(p2))):
        idx = np.where((c1[i] > conf_threshold) & (c2[i] > conf_threshold))
        if len(idx[0]) == 0:
            continue
        a.append(p1[i][idx])
        b.append(p2[i][idx])
        w.append(np.sqrt(c1[i][idx] * c2[i][idx]))
    if not a:
        raise ValueError("No matching point pairs were found!")
    return np.concatenate(a), np.concatenate(b), np.concatenate(w)


def estimate(src, tgt, w, using_sim3=True, vsum=np.sum):
    """Weighted fit with centred copies; scale = ratio of weighted spreads (or 1).

    ``vsum`` sums a vector (numpy's pairwise ``np.sum``; the compiled path adds in order)."""
    total = vsum(w)
    if total < 1e-6:
        raise ValueError("Total weight too small for meaningful estimation")
    wn = w / total
    mu_s = np.sum(wn[:, None] * src, axis=0)      # row by row, in both paths
    mu_t = np.sum(wn[:, None] * tgt, axis=0)
    sc = src - mu_s
    tc = tgt - mu_t
    if using_sim3:
        s = np.sqrt(vsum(wn * np.sum(tc ** 2, axis=1))) / np.sqrt(vsum(wn * np.sum(sc ** 2, axis=1)))
    else:
        s = 1.0
    H = ((s * sc) * np.sqrt(wn)[:, None]).T @ (tc * np.sqrt(wn)[:, None])
    U, _, Vt = np.linalg.svd(H)
    R = Vt.T @ U.T
    if np.linalg.det(R) < 0:
        Vt[2, :] *= -1
        R = Vt.T @ U.T
    return s, R, mu_t - s * R @ mu_s


def _huber(r, delta):
    return np.where(np.abs(r) <= delta, 0.5 * r ** 2, delta * (np.abs(r) - 0.5 * delta))


def _irls(src, tgt, w0, delta, max_iters, tol, using_sim3, fit, residuals):
    s, R, t = fit(src, tgt, w0, using_sim3)
    prev = float("inf")
    for _ in range(max_iters):
        res = residuals(src, tgt, s, R, t)
        hw = np.ones_like(res)
        big = res > delta
        hw[big] = delta / res[big]
        cw = w0 * hw
        cw /= np.sum(cw) + 1e-12
        s2, R2, t2 = fit(src, tgt, cw, using_sim3)
        change = np.abs(s2 - s) + np.linalg.norm(t2 - t)
        angle = np.arccos(min(1.0, max(-1.0, (np.trace(R2 @ R.T) - 1) / 2)))
        err = np.sum(_huber(res.astype(np.float64), float(delta)).astype(res.dtype) * w0)
        if (change < tol and angle < np.radians(0.1)) or abs(prev - err) < tol * prev:
            break
        s, R, t, prev = s2, R2, t2, err
    return s, R, t


def _residuals(src, tgt, s, R, t):
    return np.linalg.norm(tgt - (s * (src @ R.T) + t), axis=1)


def robust_numpy(src, tgt, w0, delta=0.1, max_iters=5, tol=1e-9, using_sim3=True):
    """The host's numpy path (float64)."""
    return _irls(src, tgt, w0, delta, max_iters, tol, using_sim3, estimate, _residuals)


def _sequential_sum(v):
    return np.cumsum(v, dtype=np.float32)[-1]


def _estimate32(src, tgt, w, using_sim3):
    """The compiled fit in float32; its vector sums add element by element."""
    s, R, t = estimate(src, tgt, w.astype(np.float32), using_sim3, vsum=_sequential_sum)
    return float(s), R, t


def _residuals32(src, tgt, s, R, t):
    moved = (float(s) * (src @ R.T).astype(np.float64) + t).astype(np.float32)   # s is a float64 in the kernel
    return np.sqrt(np.sum((tgt - moved) ** 2, axis=1))


def robust_float32(src, tgt, w0, delta=0.1, max_iters=5, tol=1e-9, using_sim3=True):
    """The host's numba path in plain numpy: float32 inputs, fits, residuals and weights."""
    src, tgt, w0 = src.astype(np.float32), tgt.astype(np.float32), w0.astype(np.float32)
    return _irls(src, tgt, w0, delta, max_iters, tol, using_sim3, _estimate32, _residuals32)


if HAVE_NUMBA:
    @numba.njit(cache=False)
    def _nb_moments(src, tgt, w, using_sim3):
        wn = w / np.sum(w)
        mu_s = np.sum(wn[:, None] * src, axis=0)
        mu_t = np.sum(wn[:, None] * tgt, axis=0)
        sc = src - mu_s
        tc = tgt - mu_t
        s = np.float32(1.0)
        if using_sim3:
            s = np.sqrt(np.sum(wn * np.sum(tc ** 2, axis=1))) / np.sqrt(np.sum(wn * np.sum(sc ** 2, axis=1)))
        sw = np.sqrt(wn)[:, None]
        H = ((s * sc) * sw).T @ (tc * sw)
        return s, mu_s, mu_t, H

    @numba.njit(cache=False)
    def _nb_transform(src, s, R, t):
        out = np.empty_like(src)
        for i in range(src.shape[0]):
            out[i] = s * (R @ src[i]) + t
        return out

    @numba.njit(cache=False)
    def _nb_residuals(tgt, moved):
        r = np.empty(tgt.shape[0], dtype=np.float32)
        for i in range(tgt.shape[0]):
            d = tgt[i] - moved[i]
            r[i] = np.sqrt(np.sum(d ** 2))
        return r

    @numba.njit(cache=False)
    def _nb_huber_weights(r, delta):
        w = np.ones(r.shape, dtype=np.float32)
        for i in range(r.shape[0]):
            if r[i] > delta:
                w[i] = delta / r[i]
        return w


def _nb_fit(src, tgt, w, using_sim3):
    if np.sum(w) < 1e-6:
        raise ValueError("Total weight too small for meaningful estimation")
    s, mu_s, mu_t, H = _nb_moments(src, tgt, w, using_sim3)
    U, _, Vt = np.linalg.svd(H.astype(np.float32))
    R = Vt.T @ U.T
    if np.linalg.det(R) < 0:
        Vt[2, :] *= -1
        R = Vt.T @ U.T
    return float(s), R.astype(np.float32), (mu_t - s * R @ mu_s).astype(np.float32)


def robust_numba(src, tgt, w0, delta=0.1, max_iters=5, tol=1e-9, using_sim3=True):
    """The host's numba path with compiled kernels (needs ``numba``)."""
    if not HAVE_NUMBA:
        raise RuntimeError("numba is not installed")
    src, tgt, w0 = src.astype(np.float32), tgt.astype(np.float32), w0.astype(np.float32)
    res = lambda a, b, s, R, t: _nb_residuals(b, _nb_transform(a, float(s), R, t))  # noqa: E731
    return _irls(src, tgt, w0, float(delta), max_iters, tol, using_sim3, _nb_fit, res)


def align_point_maps(p1, c1, p2, c2, conf_threshold, config):
    """The host's ``weighted_align_point_maps`` (``point_map2 -> point_map1``) for a config in the
    host's layout: ``Model.align_method`` 'numba' | 'numpy', ``Model.using_sim3``, ``Model.IRLS``."""
    m = config["Model"]
    kw = dict(delta=m["IRLS"]["delta"], max_iters=m["IRLS"]["max_iters"], tol=float(m["IRLS"]["tol"]),
              using_sim3=m["using_sim3"])
    tgt, src, w = correspondences(p1, c1, p2, c2, conf_threshold)
    proc = robust_float32 if m["align_method"] == "numba" else robust_numpy
    return proc(src, tgt, w, **kw)
