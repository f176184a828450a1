"""Compiled kernels of :mod:`chunk_adapters.align.irls_split` (imported only with numba installed).

Both release the GIL (``nogil``): the two halves of a pair's pixels are gathered at once, one
per CPU core.  No ``fastmath``: the comparisons and the float32 weight round as numpy's do.
"""

from __future__ import annotations

import numba
import numpy as np

from chunk_adapters.core.pixel_kernels_numba import aligned_pixel

__all__ = ["gather_range", "move_columns"]

_F = dict(cache=True, nogil=True, error_model="numpy")


@numba.njit(**_F)
def gather_range(p1, c1, p2, c2, thr, mask, use_mask, lo, hi, out, k0):  # pragma: no cover - compiled
    """The host's correspondences among pixels ``[lo, hi)`` (flat, the host's order): pixel i
    is kept when ``c1[i] > thr`` and ``c2[i] > thr`` (float32), ``mask[i]`` (with ``use_mask``)
    and both points are finite (``isfinite((x + y) + z)`` in float32).  Kept pixels go to
    ``out[:, k0:]`` in order: rows 0-2 point 2 (chunk b, the fit's source), 3-5 point 1 (chunk
    a), 6 the weight ``sqrt(c1 * c2)`` (float32).  Returns how many were kept."""
    q1, q2, e1, e2 = p1[lo:hi], p2[lo:hi], c1[lo:hi], c2[lo:hi]
    m = mask[lo:hi] if use_mask else mask
    o0, o1, o2, o3, o4, o5, o6 = out[0, k0:], out[1, k0:], out[2, k0:], out[3, k0:], out[4, k0:], out[5, k0:], out[6, k0:]
    k = 0
    for i in range(e1.shape[0]):
        a = e1[i]
        b = e2[i]
        x1 = q1[i, 0]
        y1 = q1[i, 1]
        z1 = q1[i, 2]
        x2 = q2[i, 0]
        y2 = q2[i, 1]
        z2 = q2[i, 2]
        keep = aligned_pixel(a, b, thr, m[i] if use_mask else True, x1, y1, z1, x2, y2, z2)
        o0[k] = x2                  # branch-free: written always, kept by advancing k
        o1[k] = y2
        o2[k] = z2
        o3[k] = x1
        o4[k] = y1
        o5[k] = z1
        o6[k] = np.sqrt(a * b)
        k += keep
    return k


@numba.njit(**_F)
def move_columns(out, r0, r1, src, dst, k):  # pragma: no cover - compiled
    """``out[r0:r1, dst:dst + k] = out[r0:r1, src:src + k]`` for ``dst <= src`` (overlapping: front to back)."""
    for r in range(r0, r1):
        row = out[r]
        for j in range(k):
            row[dst + j] = row[src + j]
