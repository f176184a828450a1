"""Voxel grids for point clouds: one key per cubic cell, centroids per cell, and a streaming
accumulator that merges many scans into one cloud in bounded memory.

Cells are ``floor(p / size)`` per axis; a cell's point is the centroid of the points that
fell into it (Open3D's ``voxel_down_sample`` rule).  Keys pack the three cell indices into
one int64 (21 bits each), so a grid spans 2**20 cells either side of the origin per axis
(52 km at 5 cm).
"""

from __future__ import annotations

import numpy as np

__all__ = ["voxel_keys", "voxel_centroids", "VoxelAccumulator", "MAX_CELL"]

#: largest |cell index| per axis a key can hold
MAX_CELL = 2 ** 20 - 1
_OFFSET = 2 ** 20
_BITS = 21


def _check_size(size: float) -> float:
    s = float(size)
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"voxel size must be a finite positive number, got {size!r}")
    return s


def voxel_keys(points: np.ndarray, size: float) -> np.ndarray:
    """(N,) int64 cell keys of (N,3) ``points`` for cubic cells of edge ``size`` (points' units).

    :raises ValueError: a non-positive size, or a point whose cell index exceeds
        :data:`MAX_CELL` (the cloud is too large for this cell size; the message gives both).
    """
    s = _check_size(size)
    P = np.asarray(points)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"voxel_keys: points must be (N,3), got shape {P.shape}")
    cells = np.floor(P / s)
    if cells.size and np.abs(cells).max() > MAX_CELL:
        raise ValueError(f"voxel_keys: the cloud spans {np.ptp(P, axis=0).max():.4g} units, more than "
                         f"{MAX_CELL} cells of {s:g} from the origin; use a larger voxel size")
    c = cells.astype(np.int64) + _OFFSET
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def _grouped_sums(keys: np.ndarray, sums: np.ndarray, counts: np.ndarray):
    """Merge rows with equal keys: (unique keys, summed (M,3) sums, summed (M,) counts)."""
    uniq, inverse = np.unique(keys, return_inverse=True)
    out = np.empty((uniq.size, 3), dtype=np.float64)
    for j in range(3):
        out[:, j] = np.bincount(inverse, weights=sums[:, j], minlength=uniq.size)
    return uniq, out, np.bincount(inverse, weights=counts, minlength=uniq.size)


def voxel_centroids(points: np.ndarray, size: float) -> np.ndarray:
    """(M,3) float64 centroids of the occupied cells of (N,3) ``points``, in key order
    (deterministic: the same points in any order give the same result up to rounding)."""
    P = np.asarray(points, dtype=np.float64)
    keys = voxel_keys(P, size)
    if keys.size == 0:
        return np.zeros((0, 3))
    _, sums, counts = _grouped_sums(keys, P, np.ones(P.shape[0]))
    return sums / counts[:, None]


class VoxelAccumulator:
    """Merges point batches into per-cell centroids, holding one entry per occupied cell.

    Batches are buffered and merged once the buffer outgrows the merged grid (or
    ``buffer_points``), so the work stays O(total log total) and the memory O(cells +
    buffer).  :meth:`centroids` returns the same result as :func:`voxel_centroids` on all
    points at once (up to rounding of the sums).

    :param size: cell edge, in the points' units.
    :param buffer_points: merge at the latest when this many points are buffered.
    """

    def __init__(self, size: float, buffer_points: int = 2_000_000):
        self.size = _check_size(size)
        self.buffer_points = max(1, int(buffer_points))
        self._keys = np.zeros(0, dtype=np.int64)
        self._sums = np.zeros((0, 3))
        self._counts = np.zeros(0)
        self._buf: list[np.ndarray] = []
        self._n_buf = 0
        self.n_added = 0

    def add(self, points: np.ndarray) -> None:
        """Add (N,3) points (finite; the caller filters)."""
        P = np.asarray(points, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != 3:
            raise ValueError(f"VoxelAccumulator.add: points must be (N,3), got shape {P.shape}")
        if P.shape[0] == 0:
            return
        self._buf.append(P)
        self._n_buf += P.shape[0]
        self.n_added += P.shape[0]
        if self._n_buf >= max(self.buffer_points, self._keys.size):
            self._merge()

    def _merge(self) -> None:
        if not self._buf:
            return
        P = np.concatenate(self._buf)
        self._buf, self._n_buf = [], 0
        keys = np.concatenate([self._keys, voxel_keys(P, self.size)])
        sums = np.concatenate([self._sums, P])
        counts = np.concatenate([self._counts, np.ones(P.shape[0])])
        self._keys, self._sums, self._counts = _grouped_sums(keys, sums, counts)

    @property
    def n_cells(self) -> int:
        self._merge()
        return int(self._keys.size)

    def centroids(self) -> np.ndarray:
        """(M,3) float64 cell centroids, in key order."""
        self._merge()
        return self._sums / np.maximum(self._counts, 1.0)[:, None]
