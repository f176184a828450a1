"""What the dense outputs need from each chunk, taken while the host aligns its pairs.

:class:`DenseRecorder` is a plugin that answers nothing: on ``post_irls_alignment`` (both
hosts, every sequential pair, with both chunks in memory) it

* hands each chunk, once, in order, to the host's point collector, which keeps what the
  host's point export needs in a spill folder (:mod:`vggt_align.dense.vggt_long_points`,
  :mod:`vggt_align.dense.swift_points`): the chunk files are not read again after the alignment;
* samples the seam: pixels of the pair's shared frames that both chunks keep by the
  confidence rule (up to ``seam_samples`` of them, seeded), as points of chunk a and of chunk
  b in their own frames (:mod:`vggt_align.dense.seams` maps them once the transforms are final).

Chunks the hook never saw (a run of one chunk, a pair whose chunk data could not be read) are
given to the collector afterwards (:mod:`vggt_align.dense.outputs`).
"""

from __future__ import annotations

import logging
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np

from chunk_adapters.align.irls_split import both
from chunk_adapters.core.hookspecs import hookimpl
from chunk_adapters.core.pixel_kernels import confident_pair_pixels
from chunk_adapters.core.prediction import ChunkPrediction, finite_points
from vggt_align.dense.host_rules import confidence_threshold, confident_mask

log = logging.getLogger(__name__)

__all__ = ["DenseRecorder", "SeamSample"]


@dataclass
class SeamSample:
    """Pixels of one seam (pair ``pair``: chunks ``pair``, ``pair + 1``) kept by both chunks.

    Attributes:
        frames: (first, last + 1) global frames shared by the two chunks.
        n_pixels: shared pixels both chunks keep (before sampling).
        points_a, points_b: (n,3) in the point maps' dtype (float32 for the hosts' caches) the sampled pixels' points in chunk a's and chunk
            b's own frame and units (row j of both is the same pixel).
    """

    pair: int
    frames: tuple[int, int]
    n_pixels: int
    points_a: np.ndarray
    points_b: np.ndarray


def _seam_pixels(conf_a, conf_b, th_a, th_b, points_a, points_b) -> np.ndarray | None:
    """:func:`~chunk_adapters.core.pixel_kernels.confident_pair_pixels` of a seam, the two
    halves of its pixels on two cores (:func:`chunk_adapters.align.irls_split.both`): the same
    indices, in order.  None without the compiled kernels."""
    ca, cb = np.asarray(conf_a).reshape(-1), np.asarray(conf_b).reshape(-1)
    qa, qb = np.asarray(points_a).reshape(-1, 3), np.asarray(points_b).reshape(-1, 3)
    h = ca.shape[0] // 2
    if h < (1 << 16) or cb.shape[0] != ca.shape[0]:
        return confident_pair_pixels(ca, cb, th_a, th_b, qa, qb)
    first, second = both(lambda: confident_pair_pixels(ca[:h], cb[:h], th_a, th_b, qa[:h], qb[:h]),
                         lambda: confident_pair_pixels(ca[h:], cb[h:], th_a, th_b, qa[h:], qb[h:]))
    if first is None or second is None:
        return None
    return np.concatenate([first, second + h])


class DenseRecorder:
    """The dense outputs' plugin (see the module docstring).

    :param points: the host's point collector (:class:`~vggt_align.dense.vggt_long_points.ChunkPointSpill`
        or :class:`~vggt_align.dense.swift_points.SwiftFrameCollector`): ``add_chunk(k, chunk)``
        for every chunk, in order; None: seams only.
    :param conf_coef: the host rule's confidence factor (which seam pixels count).
    :param seed: seeds seam i's sample (``[seed, i, 1]``).
    :param seam_samples: at most this many pixels per seam.
    """

    plugin_key = "dense"

    def __init__(self, points: Any = None, conf_coef: float = 0.75, seed: int = 0, seam_samples: int = 20_000):
        self.points = points
        self.conf_coef = float(conf_coef)
        self.seed = int(seed)
        self.seam_samples = int(seam_samples)
        self.seams: dict[int, SeamSample] = {}
        self._last_threshold: tuple | None = None

    @hookimpl(tryfirst=True)
    def post_irls_alignment(self, pair_index, chunk_a, chunk_b, overlap):
        """Passes chunk b (and chunk a at the first pair) to the point collector, samples the
        seam; answers None."""
        if self.points is not None:
            if pair_index == 0:
                self.points.add_chunk(0, chunk_a)
            self.points.add_chunk(int(pair_index) + 1, chunk_b)
        self.add_seam(int(pair_index), chunk_a, chunk_b, overlap)
        return None

    def _threshold(self, conf: np.ndarray):
        """:func:`confidence_threshold` of a chunk's confidences; the last chunk's is kept (chunk
        b of pair i is chunk a of pair i + 1: its mean is taken once), checked by identity of the
        array's memory (a weak reference, so a freed chunk is never mistaken for a new one)."""
        c = np.asarray(conf)
        base = c if c.base is None else c.base
        key = (c.__array_interface__["data"][0], c.shape, c.strides, str(c.dtype))
        last = self._last_threshold
        if last is not None and last[0] == key and last[1]() is base:
            return last[2]
        value = confidence_threshold(c, self.conf_coef)
        try:
            self._last_threshold = (key, weakref.ref(base), value)
        except TypeError:                   # a base that takes no weak reference: not remembered
            self._last_threshold = None
        return value

    def add_seam(self, pair: int, chunk_a: ChunkPrediction, chunk_b: ChunkPrediction, overlap) -> SeamSample:
        """Sample the pixels of the pair's shared frames that both chunks keep by the rule's
        confidence test (each chunk's own ``mean(conf) * conf_coef``), finite in both."""
        th_a, th_b = self._threshold(chunk_a.conf), self._threshold(chunk_b.conf)
        flat_a = np.asarray(overlap.points_a).reshape(-1, 3)
        flat_b = np.asarray(overlap.points_b).reshape(-1, 3)
        flat = _seam_pixels(overlap.conf_a, overlap.conf_b, th_a, th_b, overlap.points_a, overlap.points_b)
        if flat is None:            # numpy: the confident pixels, then the finite ones among them
            keep = confident_mask(overlap.conf_a, th_a) & confident_mask(overlap.conf_b, th_b)
            flat = np.flatnonzero(keep.reshape(-1))
            # gathered in the maps' own dtype (np.take: one pass), widened only once sampled
            pa = np.take(flat_a, flat, axis=0)
            pb = np.take(flat_b, flat, axis=0)
            finite = finite_points(pa) & finite_points(pb)
            if not finite.all():
                flat = flat[finite]
        n = flat.size
        if n > self.seam_samples:
            rng = np.random.default_rng([self.seed, int(pair), 1])
            flat = flat[np.sort(rng.choice(n, size=self.seam_samples, replace=False))]
        pa = np.take(flat_a, flat, axis=0)       # only the sampled pixels are gathered
        pb = np.take(flat_b, flat, axis=0)
        # kept in the maps' dtype (float32: half the memory of float64 per seam, for every seam of
        # a long run); widened where they are mapped (dense.seams)
        pa = np.ascontiguousarray(pa)
        pb = np.ascontiguousarray(pb)
        idx = overlap.frame_indices
        frames = (int(idx[0]), int(idx[-1]) + 1) if idx is not None and len(idx) else (-1, -1)
        self.seams[int(pair)] = SeamSample(int(pair), frames, int(n), pa, pb)
        return self.seams[int(pair)]
