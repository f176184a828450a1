"""Compiled kernel of :func:`vggt_align.export.points.find_tracks` (imported only with numba installed).

No ``fastmath``: every product, sum, division and comparison is the numpy path's, in its order,
so both find exactly the same observations at exactly the same coordinates.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["find_tracks"]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def find_tracks(P, Q, src, src_xy, c2w, K, maps, pcx, pcy, tol, e2w, Ke, sizes, lo, hi):  # pragma: no cover
    """Points ``lo:hi``: (observations per point (hi-lo,), local frame of each (M,), xy (M,2)),
    point by point, frames in order (see :func:`vggt_align.export.points.find_tracks`)."""
    n = hi - lo
    F, H, W = maps.shape[0], maps.shape[1], maps.shape[2]
    counts = np.zeros(n, dtype=np.int64)
    obs_g = np.empty(n * F, dtype=np.int32)
    obs_xy = np.empty((n * F, 2), dtype=np.float64)
    m = 0
    for ii in range(n):
        i = lo + ii
        for g in range(F):
            if src[i] == g:
                obs_g[m] = g
                obs_xy[m, 0] = src_xy[i, 0]
                obs_xy[m, 1] = src_xy[i, 1]
                m += 1
                counts[ii] += 1
                continue
            cx, cy, cz = c2w[g, 0, 3], c2w[g, 1, 3], c2w[g, 2, 3]
            dx = P[i, 0] - cx
            dy = P[i, 1] - cy
            dz = P[i, 2] - cz
            z = (c2w[g, 0, 2] * dx + c2w[g, 1, 2] * dy) + c2w[g, 2, 2] * dz
            if not z > 0.0:
                continue
            x = (c2w[g, 0, 0] * dx + c2w[g, 1, 0] * dy) + c2w[g, 2, 0] * dz
            y = (c2w[g, 0, 1] * dx + c2w[g, 1, 1] * dy) + c2w[g, 2, 1] * dz
            col = np.rint((K[g, 0, 0] * (x / z) + K[g, 0, 2]) - pcx)
            row = np.rint((K[g, 1, 1] * (y / z) + K[g, 1, 2]) - pcy)
            if not (col >= 0.0 and col < W and row >= 0.0 and row < H):
                continue
            r = int(row)
            c = int(col)
            sx = np.float64(maps[g, r, c, 0]) - cx
            sy = np.float64(maps[g, r, c, 1]) - cy
            sz = np.float64(maps[g, r, c, 2]) - cz
            zm = (c2w[g, 0, 2] * sx + c2w[g, 1, 2] * sy) + c2w[g, 2, 2] * sz
            if not abs(z - zm) <= tol * z:
                continue
            # the observation: the point in the run's frame through the exported camera of frame g
            ex, ey, ez = Q[i, 0] - e2w[g, 0, 3], Q[i, 1] - e2w[g, 1, 3], Q[i, 2] - e2w[g, 2, 3]
            qz = (e2w[g, 0, 2] * ex + e2w[g, 1, 2] * ey) + e2w[g, 2, 2] * ez
            qx = (e2w[g, 0, 0] * ex + e2w[g, 1, 0] * ey) + e2w[g, 2, 0] * ez
            qy = (e2w[g, 0, 1] * ex + e2w[g, 1, 1] * ey) + e2w[g, 2, 1] * ez
            u = Ke[g, 0, 0] * (qx / qz) + Ke[g, 0, 2]
            v = Ke[g, 1, 1] * (qy / qz) + Ke[g, 1, 2]
            if not (qz > 0.0 and u >= 0.0 and u < sizes[g, 0] and v >= 0.0 and v < sizes[g, 1]):
                continue
            obs_g[m] = g
            obs_xy[m, 0] = u
            obs_xy[m, 1] = v
            m += 1
            counts[ii] += 1
    return counts, obs_g[:m].copy(), obs_xy[:m].copy()
