"""Compiled kernel of :func:`vggt_align.export.points.visibility` (imported only with numba installed).

No ``fastmath``: every product, sum and comparison is the numpy path's, in its order, so both
find exactly the same observations.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["visibility"]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def visibility(P, src, c2w, K, maps, pcx, pcy, tol):  # pragma: no cover - compiled
    """(n,F) bool: point i lands on a pixel of frame g, in front, with a consistent depth
    (see :func:`vggt_align.export.points.visibility`); False at its own frame."""
    n = P.shape[0]
    F, H, W = maps.shape[0], maps.shape[1], maps.shape[2]
    out = np.zeros((n, F), dtype=np.bool_)
    for g in range(F):
        r00, r01, r02 = c2w[g, 0, 0], c2w[g, 0, 1], c2w[g, 0, 2]
        r10, r11, r12 = c2w[g, 1, 0], c2w[g, 1, 1], c2w[g, 1, 2]
        r20, r21, r22 = c2w[g, 2, 0], c2w[g, 2, 1], c2w[g, 2, 2]
        cx, cy, cz = c2w[g, 0, 3], c2w[g, 1, 3], c2w[g, 2, 3]
        fx, fy, px, py = K[g, 0, 0], K[g, 1, 1], K[g, 0, 2], K[g, 1, 2]
        for i in range(n):
            if src[i] == g:
                continue
            dx = P[i, 0] - cx
            dy = P[i, 1] - cy
            dz = P[i, 2] - cz
            z = (r02 * dx + r12 * dy) + r22 * dz
            if not z > 0.0:
                continue
            x = (r00 * dx + r10 * dy) + r20 * dz
            y = (r01 * dx + r11 * dy) + r21 * dz
            col = np.rint((fx * (x / z) + px) - pcx)
            row = np.rint((fy * (y / z) + py) - pcy)
            if not (col >= 0.0 and col < W and row >= 0.0 and row < H):
                continue
            r = int(row)
            c = int(col)
            sx = np.float64(maps[g, r, c, 0]) - cx
            sy = np.float64(maps[g, r, c, 1]) - cy
            sz = np.float64(maps[g, r, c, 2]) - cz
            zm = (r02 * sx + r12 * sy) + r22 * sz
            out[i, g] = abs(z - zm) <= tol * z
    return out
