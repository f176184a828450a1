"""What the dense outputs need from each chunk, taken while the host aligns its pairs.

:class:`DenseRecorder` is a plugin that answers nothing: on ``post_irls_alignment`` (both
hosts, every sequential pair, with both chunks in memory) it

* keeps, for VGGT-Long's point rule, the chunk's exported points in the chunk's own frame
  (confidence filter and seeded sample, :mod:`vggt_align.dense.host_rules`) with their
  colours, one file per chunk in a spill folder: the chunk files are not read again after the
  alignment, and only one chunk's points are in memory at a time;
* samples the seam: pixels of the pair's shared frames that both chunks keep by the
  confidence rule (up to ``seam_samples`` of them, seeded), as points of chunk a and of chunk
  b in their own frames (:mod:`vggt_align.dense.seams` maps them once the transforms are final).

Chunks the hook never saw (a run of one chunk, a pair whose chunk data could not be read) are
taken afterwards with :meth:`DenseRecorder.add_chunk`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from chunk_adapters.core.hookspecs import hookimpl
from chunk_adapters.core.prediction import ChunkPrediction
from vggt_align.dense.host_rules import PointRule, confidence_threshold, confident_mask, host_colours, sample_indices
from vggt_align.dense.ply import records

log = logging.getLogger(__name__)

__all__ = ["DenseRecorder", "SeamSample", "chunk_points"]


@dataclass
class SeamSample:
    """Pixels of one seam (pair ``pair``: chunks ``pair``, ``pair + 1``) kept by both chunks.

    Attributes:
        frames: (first, last + 1) global frames shared by the two chunks.
        n_pixels: shared pixels both chunks keep (before sampling).
        points_a, points_b: (n,3) float64 the sampled pixels' points in chunk a's and chunk
            b's own frame and units (row j of both is the same pixel).
    """

    pair: int
    frames: tuple[int, int]
    n_pixels: int
    points_a: np.ndarray
    points_b: np.ndarray


def chunk_points(chunk: ChunkPrediction, rule: PointRule, rng: np.random.Generator) -> np.ndarray:
    """VGGT-Long's exported points of one chunk, in the chunk's frame: (P,) :data:`VERTEX_DTYPE`
    records in pixel order (confidence >= ``mean(conf) * rule.conf_coef``, finite, then
    ``int(n * rule.sample_ratio)`` drawn by ``rng``), colours from the chunk's images."""
    pts = np.asarray(chunk.world_points)
    conf = np.asarray(chunk.conf)
    n_pix = int(np.prod(conf.shape))
    flat = np.flatnonzero(confident_mask(conf, confidence_threshold(conf, rule.conf_coef), pts).reshape(-1))
    sel = sample_indices(flat.size, rule.sample_ratio, rng)
    if sel is not None:
        flat = flat[sel]
    return records(pts.reshape(-1, 3)[flat], host_colours(chunk.images, flat, n_pix))


class DenseRecorder:
    """The dense outputs' plugin (see the module docstring).

    :param rule: the host's point rule; ``keep_points`` False: seams only (SwiftVGGT's points
        are exported from the host's own state after the run).
    :param spill_dir: where each chunk's points wait for the final transforms.
    :param seed: seeds the point sample of chunk k (``[seed, k]``) and of seam i (``[seed, i, 1]``).
    :param seam_samples: at most this many pixels per seam.
    """

    plugin_key = "dense"

    def __init__(self, rule: PointRule, spill_dir: str | Path, seed: int = 0, seam_samples: int = 20_000,
                 keep_points: bool = True):
        self.rule = rule
        self.spill_dir = Path(spill_dir)
        self.seed = int(seed)
        self.seam_samples = int(seam_samples)
        self.keep_points = bool(keep_points)
        self.counts: dict[int, int] = {}
        self.seams: dict[int, SeamSample] = {}
        self.spill_dir.mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------------ the hook
    @hookimpl(tryfirst=True)
    def post_irls_alignment(self, pair_index, chunk_a, chunk_b, overlap):
        """Takes chunk b's points (and chunk a's at the first pair) and the seam; answers None."""
        if self.keep_points:
            if pair_index == 0 and 0 not in self.counts:
                self.add_chunk(0, chunk_a)
            self.add_chunk(int(pair_index) + 1, chunk_b)
        self.add_seam(int(pair_index), chunk_a, chunk_b, overlap)
        return None

    # ------------------------------------------------------------------ parts
    def spill_path(self, index: int) -> Path:
        return self.spill_dir / f"chunk_{int(index)}.npy"

    def add_chunk(self, index: int, chunk: ChunkPrediction) -> int:
        """Keep chunk ``index``'s exported points (chunk frame) in the spill folder; their count."""
        rec = chunk_points(chunk, self.rule, np.random.default_rng([self.seed, int(index)]))
        np.save(self.spill_path(index), rec)
        self.counts[int(index)] = int(rec.shape[0])
        return self.counts[int(index)]

    def load_chunk(self, index: int) -> np.ndarray:
        """Chunk ``index``'s spilled (P,) records (memory-mapped)."""
        return np.load(self.spill_path(index), mmap_mode="r")

    def missing(self, n_chunks: int) -> list[int]:
        """Chunks whose points were not taken (only when ``keep_points``)."""
        return [k for k in range(int(n_chunks)) if k not in self.counts] if self.keep_points else []

    def add_seam(self, pair: int, chunk_a: ChunkPrediction, chunk_b: ChunkPrediction, overlap) -> SeamSample:
        """Sample the pixels of the pair's shared frames that both chunks keep by the rule's
        confidence test (each chunk's own ``mean(conf) * conf_coef``), finite in both."""
        coef = self.rule.conf_coef
        keep = (confident_mask(overlap.conf_a, confidence_threshold(chunk_a.conf, coef), overlap.points_a)
                & confident_mask(overlap.conf_b, confidence_threshold(chunk_b.conf, coef), overlap.points_b))
        flat = np.flatnonzero(keep.reshape(-1))
        n = flat.size
        if n > self.seam_samples:
            rng = np.random.default_rng([self.seed, int(pair), 1])
            flat = flat[np.sort(rng.choice(n, size=self.seam_samples, replace=False))]
        pa = np.asarray(overlap.points_a, dtype=np.float64).reshape(-1, 3)[flat]
        pb = np.asarray(overlap.points_b, dtype=np.float64).reshape(-1, 3)[flat]
        idx = overlap.frame_indices
        frames = (int(idx[0]), int(idx[-1]) + 1) if idx is not None and len(idx) else (-1, -1)
        self.seams[int(pair)] = SeamSample(int(pair), frames, int(n), pa, pb)
        return self.seams[int(pair)]

