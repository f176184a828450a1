"""Compiled kernels of :mod:`chunk_adapters.core.pixel_kernels` (imported only with numba installed).

No ``fastmath``: every comparison and float32 product rounds as numpy's does, so each kernel
selects exactly the pixels (and, for the float32 values it returns, exactly the values) of the
numpy expression it replaces.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["finite_point", "aligned_pixel", "count_bracket", "gather_bracket", "confident_pixels", "count_pair_pixels",
           "pair_pixels_at", "seam_pixel", "weighted_point_sums", "float32_bits_max"]

_F = dict(cache=True, nogil=True, error_model="numpy")


_EXP = np.uint32(0x7F800000)      # a float32's exponent bits: all set for inf / NaN
_ABS = np.uint32(0x7FFFFFFF)      # all but the sign bit


@numba.njit(**_F)
def float32_bits_max(bits):  # pragma: no cover - compiled
    """Of float32 values given as their bits (uint32, 1-D): ``(max(bits & 0x7FFFFFFF),
    max(bits))``.  Two unsigned maxima (no comparison of floats), which LLVM vectorises: one
    pass at memory speed.  See :func:`chunk_adapters.core.pixel_kernels.float32_signs`."""
    top_abs = np.uint32(0)
    top = np.uint32(0)
    for i in range(bits.shape[0]):
        u = bits[i]
        top_abs = max(top_abs, u & _ABS)
        top = max(top, u)
    return top_abs, top


@numba.njit(inline="always", **_F)
def finite_point(x, y, z):  # pragma: no cover - compiled
    """A point is finite when ``(x + y) + z`` is (float32), as ``core.prediction.finite_points``."""
    return np.isfinite((x + y) + z)


@numba.njit(inline="always", **_F)
def aligned_pixel(a, b, thr, in_mask, x1, y1, z1, x2, y2, z2):  # pragma: no cover - compiled
    """The hosts' alignment pixel (``Overlap.valid_mask``): both confidences above ``thr``
    (float32), in the mask, both points finite."""
    return (a > thr) & (b > thr) & in_mask & finite_point(x1, y1, z1) & finite_point(x2, y2, z2)


@numba.njit(**_F)
def count_bracket(v, lo, hi):  # pragma: no cover - compiled
    """``(count(v < lo), count(lo <= v <= hi))``: comparisons and integer sums only, which LLVM
    vectorises (one pass at memory speed)."""
    below = 0
    inside = 0
    for i in range(v.shape[0]):
        x = v[i]
        below += x < lo
        inside += (x >= lo) & (x <= hi)
    return below, inside


@numba.njit(**_F)
def gather_bracket(v, lo, hi, out):  # pragma: no cover - compiled
    """``out[:k] = v[lo <= v <= hi]`` in order; returns k.  ``out`` needs one element more than
    the values gathered (:func:`count_bracket` tells how many): every value is written at
    ``out[k]`` and kept by advancing ``k`` (no branch on a data-dependent coin flip), so the
    writes stay in a buffer that fits the CPU cache."""
    k = 0
    for i in range(v.shape[0]):
        x = v[i]
        out[k] = x
        k += (x >= lo) & (x <= hi)
    return k


@numba.njit(inline="always", **_F)
def seam_pixel(a, b, ta, tb, x1, y1, z1, x2, y2, z2):  # pragma: no cover - compiled
    """The hosts' point rule in both chunks: ``a >= ta``, ``a > 1e-5``, ``b >= tb``, ``b > 1e-5``
    (float32) and both points finite."""
    eps = np.float32(1e-5)
    return ((a >= ta) & (a > eps) & (b >= tb) & (b > eps)
            & finite_point(x1, y1, z1) & finite_point(x2, y2, z2))


@numba.njit(**_F)
def count_pair_pixels(ca, cb, ta, tb, pa, pb):  # pragma: no cover - compiled
    """How many pixels are :func:`seam_pixel` pixels (nothing stored)."""
    k = 0
    for i in range(ca.shape[0]):
        k += seam_pixel(ca[i], cb[i], ta, tb, pa[i, 0], pa[i, 1], pa[i, 2], pb[i, 0], pb[i, 1], pb[i, 2])
    return k


@numba.njit(**_F)
def pair_pixels_at(ca, cb, ta, tb, pa, pb, ranks, out):  # pragma: no cover - compiled
    """``out[j]`` = the index of the ``ranks[j]``-th :func:`seam_pixel` pixel (counting from 0;
    ``ranks`` increasing); returns how many were found (``len(ranks)`` when each rank is below
    the pixels' count)."""
    m = ranks.shape[0]
    if m == 0:
        return 0
    j = 0
    r = 0
    want = ranks[0]
    for i in range(ca.shape[0]):
        if seam_pixel(ca[i], cb[i], ta, tb, pa[i, 0], pa[i, 1], pa[i, 2], pb[i, 0], pb[i, 1], pb[i, 2]):
            if r == want:
                out[j] = i
                j += 1
                if j == m:
                    return j
                want = ranks[j]
            r += 1
    return j


@numba.njit(**_F)
def confident_pixels(c, t, p, out):  # pragma: no cover - compiled
    """Indices i with ``c[i] >= t``, ``c[i] > 1e-5`` and ``(x + y) + z`` of ``p[i]`` finite
    (float32), written to ``out``; returns how many."""
    eps = np.float32(1e-5)
    k = 0
    for i in range(c.shape[0]):
        a = c[i]
        keep = (a >= t) & (a > eps) & finite_point(p[i, 0], p[i, 1], p[i, 2])
        out[k] = i                  # branch-free: written always, kept by advancing k
        k += keep
    return k


@numba.njit(**_F)
def weighted_point_sums(pa, pb, ca, cb, thr, mask, use_mask, side_a, out):  # pragma: no cover - compiled
    """Over i with ``ca[i] > thr``, ``cb[i] > thr``, ``mask[i]`` (with ``use_mask``) and both
    points finite: ``out = [sum w, sum w x, sum w y, sum w z]`` (float64, in order) of side a's
    points (``side_a``) or b's, ``w = float64(sqrt(max(ca, 0) * max(cb, 0)))`` (float32 product
    and root).  Returns the number of pixels."""
    zero = np.float32(0.0)
    n = 0
    sw = 0.0
    sx = 0.0
    sy = 0.0
    sz = 0.0
    for i in range(ca.shape[0]):
        a = ca[i]
        b = cb[i]
        ax = pa[i, 0]
        ay = pa[i, 1]
        az = pa[i, 2]
        bx = pb[i, 0]
        by = pb[i, 1]
        bz = pb[i, 2]
        keep = aligned_pixel(a, b, thr, mask[i] | (not use_mask), ax, ay, az, bx, by, bz)
        # branch-free: a pixel not kept adds +0.0 (a sum plus 0.0 is the same sum)
        w = np.float64(np.sqrt(max(a, zero) * max(b, zero))) if keep else 0.0
        x = np.float64(ax if side_a else bx) if keep else 0.0
        y = np.float64(ay if side_a else by) if keep else 0.0
        z = np.float64(az if side_a else bz) if keep else 0.0
        sx += w * x
        sy += w * y
        sz += w * z
        sw += w
        n += keep
    out[0] = sw
    out[1] = sx
    out[2] = sy
    out[3] = sz
    return n
