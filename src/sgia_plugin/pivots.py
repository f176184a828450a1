"""The point a corrected pair transform keeps in place (chunk b's units), from the hook's
overlap or, for a pair the hooks did not show, from the overlap the chunk store gives."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["pair_pivot", "pivot_from_chunk_store"]


def pair_pivot(chunk_b: Any, overlap: Any, rule: str) -> np.ndarray:
    """(3,) the point of chunk b whose image the corrected transform keeps: the overlap
    points' confidence-weighted centroid (``rule='overlap_points'``) or the centroid of chunk
    b's overlap camera centres (``'overlap_cameras'``)."""
    if rule == "overlap_cameras":
        n = int(getattr(overlap, "num_frames", 0) or np.asarray(overlap.points_b).shape[0])
        return np.asarray(chunk_b.cam_to_world, dtype=np.float64)[:max(n, 1), :3, 3].mean(axis=0)
    return np.asarray(overlap.centroid_b(), dtype=np.float64)


def pivot_from_chunk_store(i: int, chunk_store: Any, rule: str) -> np.ndarray:
    """(3,) pair i's pivot from ``chunk_store``: chunk i+1 and pair i's overlap as the host
    aligned it (``chunk_store.overlap(i)``, cut by the host's own rule)."""
    return pair_pivot(chunk_store.get(i + 1), chunk_store.overlap(i), rule)
