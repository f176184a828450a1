"""Merged, coloured point cloud of the aligned chunks, written as PLY through trimesh.

Each chunk's ``world_points`` (chunk frame, chunk units) are mapped to the world by the
chunk's Sim(3) (chunk -> world, e.g. the accumulated alignment), filtered by confidence,
subsampled with a seeded generator and coloured from the chunk's images when present (else
one colour per chunk).  trimesh writes the file (binary PLY, vertex x y z and RGBA colours).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from chunk_adapters.core.prediction import ChunkPrediction, finite_points
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.io.atomic import atomic_write

__all__ = ["export_point_cloud", "chunk_colour", "collect_points"]

logger = logging.getLogger(__name__)

# tab10, as uint8 RGB: one colour per chunk when there are no images.
_PALETTE = np.array(
    [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
     [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]],
    dtype=np.uint8,
)


def chunk_colour(k: int) -> np.ndarray:
    """(3,) uint8 RGB colour of chunk ``k`` when a chunk has no images."""
    return _PALETTE[int(k) % len(_PALETTE)].copy()


def collect_points(
    chunks: Sequence[ChunkPrediction],
    transforms: Sequence[Sim3],
    conf_percentile: float = 50.0,
    unique_frames: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The confidence-filtered world points of all chunks, before subsampling.

    Args:
        chunks: the chunk predictions (``world_points`` (F,H,W,3) in the chunk frame).
        transforms: one Sim(3) per chunk mapping chunk coordinates to the world.
        conf_percentile: per chunk, keep pixels whose ``conf`` is at least this percentile
            (0-100) of the chunk's finite confidences; 0 keeps every finite point.
        unique_frames: export each global frame (``frame_indices``) from the first chunk that
            has it, so overlap frames are not doubled.

    Returns:
        ``(points (P,3) float64 world, colours (P,3) uint8 RGB, chunk_id (P,) int64)``.
    """
    if len(chunks) != len(transforms):
        raise ValueError(f"export_point_cloud: {len(chunks)} chunks but {len(transforms)} transforms")
    if not chunks:
        raise ValueError("export_point_cloud: no chunks given")
    p = float(conf_percentile)
    if not 0.0 <= p <= 100.0:
        raise ValueError(f"export_point_cloud: conf_percentile must be in [0, 100], got {conf_percentile}")
    seen: set[int] = set()
    pts_all, col_all, id_all = [], [], []
    for k, (chunk, S) in enumerate(zip(chunks, transforms)):
        if not isinstance(S, Sim3):
            raise TypeError(f"transforms[{k}]: expected a Sim3, got {type(S).__name__}")
        P = np.asarray(chunk.world_points)
        if P.ndim != 4 or P.shape[-1] != 3:
            raise ValueError(f"chunk {k}: world_points must be (F,H,W,3), got shape {P.shape}")
        F, H, W, _ = P.shape
        C = np.asarray(chunk.conf)
        if C.ndim == 4 and C.shape[-1] == 1:
            C = C[..., 0]
        if C.shape != (F, H, W):
            raise ValueError(f"chunk {k}: conf must be {(F, H, W)}, got shape {C.shape}")
        keep_frame = np.ones(F, dtype=bool)
        if unique_frames:
            idx = np.asarray(chunk.frame_indices).reshape(-1)
            if idx.shape[0] == F:
                keep_frame = np.array([int(i) not in seen for i in idx])
                seen.update(int(i) for i in idx)
        m = finite_points(P) & np.isfinite(C) & keep_frame[:, None, None]
        if chunk.mask is not None:
            m &= np.asarray(chunk.mask, dtype=bool)
        if not m.any():
            logger.warning("export_point_cloud: chunk %d has no finite points to export", k)
            continue
        if p > 0.0:
            thr = np.percentile(C[m], p)
            m &= C >= thr
        pts = S.apply(P[m].astype(np.float64))
        if chunk.images is not None:
            img = np.asarray(chunk.images)
            if img.shape != (F, 3, H, W):
                raise ValueError(f"chunk {k}: images must be {(F, 3, H, W)}, got shape {img.shape}")
            rgb = np.moveaxis(img, 1, -1)[m]
            col = np.clip(np.rint(np.nan_to_num(rgb.astype(np.float64)) * 255.0), 0, 255).astype(np.uint8)
        else:
            col = np.broadcast_to(chunk_colour(k), (pts.shape[0], 3))
        pts_all.append(pts)
        col_all.append(col)
        id_all.append(np.full(pts.shape[0], k, dtype=np.int64))
    if not pts_all:
        raise ValueError("export_point_cloud: no point passed the filters (all NaN, masked or no chunks)")
    return np.concatenate(pts_all), np.concatenate(col_all), np.concatenate(id_all)


def export_point_cloud(
    chunks: Sequence[ChunkPrediction],
    transforms: Sequence[Sim3],
    path: str | os.PathLike,
    conf_percentile: float = 50.0,
    max_points: int | None = 2_000_000,
    seed: int = 0,
    unique_frames: bool = True,
) -> int:
    """Write the merged point cloud of ``chunks`` mapped by ``transforms`` to a PLY file.

    Args:
        chunks: chunk predictions in their own frames and units.
        transforms: per chunk, the Sim(3) chunk -> world (world frame and units of the output).
        path: the ``.ply`` file (written atomically).
        conf_percentile: per-chunk confidence percentile below which points are dropped.
        max_points: keep at most this many points, drawn uniformly without replacement with
            ``numpy.random.default_rng(seed)``; None keeps all.
        seed: subsampling seed (same inputs and seed give the same file).
        unique_frames: take each global frame from the first chunk that contains it.

    Returns:
        The number of points written.
    """
    import trimesh

    pts, col, _ = collect_points(chunks, transforms, conf_percentile=conf_percentile,
                                 unique_frames=unique_frames)
    if max_points is not None:
        if int(max_points) < 1:
            raise ValueError(f"export_point_cloud: max_points must be >= 1 or None, got {max_points}")
        if pts.shape[0] > int(max_points):
            sel = np.sort(np.random.default_rng(seed).choice(pts.shape[0], int(max_points), replace=False))
            pts, col = pts[sel], col[sel]
    rgba = np.concatenate([col, np.full((col.shape[0], 1), 255, dtype=np.uint8)], axis=1)
    cloud = trimesh.PointCloud(vertices=pts, colors=rgba)
    data = cloud.export(file_type="ply")
    atomic_write(Path(path), lambda f: f.write(data))
    logger.info("wrote %d points to %s", pts.shape[0], path)
    return int(pts.shape[0])
