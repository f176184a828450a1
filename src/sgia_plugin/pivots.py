"""The point a corrected pair transform keeps in place (chunk b's units), from the hook's
overlap or, for a pair the hooks did not show, from the two chunks of the chunk store."""

from __future__ import annotations

from typing import Any

import numpy as np

from chunk_adapters.align.irls import conf_threshold_rule
from chunk_adapters.core.prediction import Overlap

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
    """(3,) pair i's pivot from chunks i and i+1 of ``chunk_store`` (the overlap is chunk
    b's points at the frames both chunks share, with the host's confidence threshold)."""
    a, b = chunk_store.get(i), chunk_store.get(i + 1)
    shared = np.isin(np.asarray(b.frame_indices), np.asarray(a.frame_indices))
    if not shared.any():
        raise ValueError(f"pair {i}: chunks {i} and {i + 1} share no frame")
    ia = np.isin(np.asarray(a.frame_indices), np.asarray(b.frame_indices))
    cb, ca = b.conf[shared], a.conf[ia]
    ov = Overlap(points_a=a.world_points[ia], conf_a=ca, points_b=b.world_points[shared], conf_b=cb,
                 conf_threshold=conf_threshold_rule(ca, cb), frame_indices=np.asarray(b.frame_indices)[shared])
    return pair_pivot(b, ov, rule)
