"""SwiftVGGT's point cloud ``points_3d.ply``, collected while the chunks pass by.

SwiftVGGT (``align_chunks``, with ``--save_points``) exports, frame by frame in frame order,
the points of every chunk that holds the frame mapped by the chunk's accumulated Sim(3) and
averaged, with the depth confidences averaged the same way; it keeps the pixels whose mean
confidence is at least ``point_conf_threshold`` (0.75) times the frame's mean and samples
``sampling_ratio`` (0.15) of them.  Which pixels are kept does not depend on the transforms, so
:class:`SwiftFrameCollector` decides it as soon as every chunk holding a frame has been seen,
and keeps only those pixels (each holder's point in its own chunk frame, and the colour) in a
spill file; :func:`write_swift_cloud` maps and averages them once the transforms are final.
Memory: the chunks that hold a not yet finished frame (two with the default overlap).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from chunk_adapters.core.prediction import ChunkPrediction, finite_points
from chunk_adapters.core.sim3 import Sim3
from vggt_align.dense.host_rules import PointRule, confidence_threshold, confident_mask, host_colours, sample_indices
from vggt_align.dense.ply import write_ply_stream

log = logging.getLogger(__name__)

__all__ = ["SWIFT_FILE", "SwiftFrameCollector", "write_swift_cloud"]

SWIFT_FILE = "points_3d.ply"


class SwiftFrameCollector:
    """Chunks in, finished frames' kept pixels out (see the module docstring).

    :param windows: ``[(start, end), ...]`` frames of each chunk.
    :param images_of: chunk k -> its (F,3,H,W) images in [0, 1] or None (grey), asked when
        chunk k arrives (realign: the cached chunk, in memory at that moment).
    :param seed: frame f's sample is seeded with ``[seed, f]``.
    """

    def __init__(self, rule: PointRule, windows: Sequence[tuple[int, int]], spill_dir: str | Path,
                 images_of: Callable[[int], Any], seed: int = 0):
        self.rule = rule
        self.windows = [(int(a), int(b)) for a, b in windows]
        self.n_frames = max(b for _, b in self.windows)
        self.spill_dir = Path(spill_dir)
        self.spill_dir.mkdir(parents=True, exist_ok=True)
        self.images_of = images_of
        self.seed = int(seed)
        self.counts: dict[int, int] = {}        # frame -> points kept
        self.batches: list[Path] = []
        self._held: dict[int, tuple[ChunkPrediction, Any]] = {}
        self._next_frame = 0
        self._next_chunk = 0

    def holders(self, frame: int) -> list[int]:
        return [k for k, (a, b) in enumerate(self.windows) if a <= frame < b]

    def add_chunk(self, index: int, chunk: ChunkPrediction) -> None:
        """Chunk ``index`` (chunks arrive in order; a repeat is ignored); finishes the frames no
        later chunk holds."""
        k = int(index)
        if k < self._next_chunk:
            return
        if k != self._next_chunk:
            raise RuntimeError(f"SwiftVGGT point export: chunk {k} arrived before chunk {self._next_chunk}")
        self._held[k] = (chunk, self.images_of(k))
        self._next_chunk = k + 1
        upto = self.windows[k + 1][0] if k + 1 < len(self.windows) else self.n_frames
        self._finish_frames(upto)

    def missing(self, n_chunks: int) -> list[int]:
        return list(range(self._next_chunk, int(n_chunks)))

    def _finish_frames(self, upto: int) -> None:
        out: dict[str, np.ndarray] = {}
        frames = []
        for f in range(self._next_frame, upto):
            ks = self.holders(f)
            parts = [(self._held[k][0], f - self.windows[k][0]) for k in ks]
            conf = np.mean(np.stack([np.asarray(c.conf[j], dtype=np.float32) for c, j in parts]), axis=0)
            finite = np.logical_and.reduce([finite_points(c.world_points[j]) for c, j in parts])
            keep = confident_mask(conf, confidence_threshold(conf, self.rule.conf_coef)) & finite
            flat = np.flatnonzero(keep.reshape(-1))
            sel = sample_indices(flat.size, self.rule.sample_ratio, np.random.default_rng([self.seed, f]))
            if sel is not None:
                flat = flat[sel]
            img = self._held[ks[0]][1]
            frame_img = None if img is None else np.asarray(img)[parts[0][1]][None]
            out[f"c_{f}"] = host_colours(frame_img, flat, int(conf.size))
            out[f"h_{f}"] = np.asarray(ks, dtype=np.int64)
            for (c, j), k in zip(parts, ks):
                out[f"p_{f}_{k}"] = np.asarray(c.world_points[j]).reshape(-1, 3)[flat]
            self.counts[f] = int(flat.size)
            frames.append(f)
        if frames:
            path = self.spill_dir / f"frames_{len(self.batches)}.npz"
            np.savez(path, frames=np.asarray(frames, dtype=np.int64), **out)
            self.batches.append(path)
        self._next_frame = max(self._next_frame, upto)
        first_open = self._next_frame
        for k in [k for k in self._held if self.windows[k][1] <= first_open]:   # no open frame left in it
            del self._held[k]

    def blocks(self, transforms: Sequence[Sim3]) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Per frame, in frame order: (n,3) float32 mean of the holders' mapped points, (n,3) colours."""
        for path in self.batches:
            with np.load(path) as z:
                for f in z["frames"]:
                    ks = z[f"h_{f}"]
                    pts = np.mean([transforms[k].apply(z[f"p_{f}_{k}"].astype(np.float64)) for k in ks], axis=0)
                    yield pts.astype(np.float32).reshape(-1, 3), z[f"c_{f}"]

    @property
    def total(self) -> int:
        return int(sum(self.counts.values()))


def write_swift_cloud(collector: SwiftFrameCollector, transforms: Sequence[Sim3], out_dir: str | os.PathLike) -> dict:
    """SwiftVGGT's ``points_3d.ply`` under ``out_dir``, streamed one frame at a time."""
    if collector.missing(len(transforms)) or collector._next_frame < collector.n_frames:
        raise RuntimeError(f"SwiftVGGT point export: chunks {collector.missing(len(transforms))[:5]} never arrived")
    path = Path(out_dir) / SWIFT_FILE
    write_ply_stream(path, collector.total, collector.blocks(transforms))
    log.info("point cloud: %d points -> %s", collector.total, path)
    return {"files": [SWIFT_FILE], "points": collector.total}
