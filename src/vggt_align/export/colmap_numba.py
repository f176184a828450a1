"""Compiled kernel of :func:`vggt_align.export.colmap.layout` (imported only with numba installed):
integer bookkeeping and copies only, so it gives the numpy path's arrays exactly."""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["layout"]


@numba.njit(cache=True, nogil=True)
def layout(track_start, order, obs_frame, obs_xy, starts):  # pragma: no cover - compiled
    """One pass over the tracks in point-id order (see :func:`vggt_align.export.colmap.layout`)."""
    M = obs_frame.shape[0]
    img_x = np.empty(M, dtype=np.float64)
    img_y = np.empty(M, dtype=np.float64)
    img_pid = np.empty(M, dtype=np.int64)
    el_img = np.empty(M, dtype=np.uint32)
    el_idx = np.empty(M, dtype=np.uint32)
    nxt = starts[:-1].copy()
    e = 0
    for rank in range(order.shape[0]):
        p = order[rank]
        for r in range(track_start[p], track_start[p + 1]):
            f = obs_frame[r]
            k = nxt[f]
            nxt[f] += 1
            img_x[k] = obs_xy[r, 0]
            img_y[k] = obs_xy[r, 1]
            img_pid[k] = rank + 1
            el_img[e] = f + 1
            el_idx[e] = k - starts[f]
            e += 1
    return img_x, img_y, img_pid, el_img, el_idx
