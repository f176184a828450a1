"""What the dense outputs need from each chunk, taken while the host aligns its pairs.

:class:`DenseRecorder` is a plugin that answers nothing: on ``post_irls_alignment`` (both
hosts, every sequential pair, with both chunks in memory) it

* hands each chunk, once, in order, to the host's point collector, which keeps what the
  host's point export needs in a spill folder (:mod:`vggt_align.dense.vggt_long_points`,
  :mod:`vggt_align.dense.swift_points`): the chunk files are not read again after the alignment;
* samples the seam: pixels of the pair's shared frames that both chunks keep by the
  confidence rule (up to ``seam_samples`` of them, seeded), as points of chunk a and of chunk
  b in their own frames (:mod:`vggt_align.dense.seams` maps them once the transforms are final).
  On two cores the sample is taken on a background thread while the host aligns the next
  pair (at most :data:`SEAMS_IN_FLIGHT` pairs ahead, so their chunks' memory is bounded);
  :attr:`DenseRecorder.seams` waits for them.  The samples are the same either way (each is
  seeded by its pair, computed from the pair's own arrays).

Chunks the hook never saw (a run of one chunk, a pair whose chunk data could not be read) are
given to the collector afterwards (:mod:`vggt_align.dense.outputs`).
"""

from __future__ import annotations

import logging
import weakref
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from chunk_adapters.core.hookspecs import hookimpl
from chunk_adapters.core.pixel_kernels import count_pair_pixels, pair_pixels_at
from chunk_adapters.core.prediction import ChunkPrediction, finite_points
from chunk_adapters.core.two_cores import halves, threads
from vggt_align.dense.host_rules import confidence_threshold, confident_mask

log = logging.getLogger(__name__)

__all__ = ["DenseRecorder", "SeamSample", "SEAMS_IN_FLIGHT"]

#: Seams sampled on the background thread at most this many pairs behind the host (each holds
#: its two chunks' confidences and overlap points until it is done).
SEAMS_IN_FLIGHT = 2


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


def _sampled_seam_pixels(conf_a, conf_b, th_a, th_b, points_a, points_b, ranks_of, split: bool
                         ) -> tuple[int, np.ndarray] | None:
    """``(n, flat)``: the number n of the seam's pixels (both chunks' point rule, both points
    finite: :func:`~chunk_adapters.core.pixel_kernels.count_pair_pixels`) and the flat indices
    of those at ``ranks_of(n)`` (increasing; None: every pixel), in order, from two compiled
    passes (a count, then the kept ranks: no index array of every pixel); with ``split`` each
    pass as two halves on two cores (:func:`chunk_adapters.core.two_cores.halves`), the same
    indices.  None without the kernels."""
    ca, cb = np.asarray(conf_a).reshape(-1), np.asarray(conf_b).reshape(-1)
    qa, qb = np.asarray(points_a).reshape(-1, 3), np.asarray(points_b).reshape(-1, 3)
    if cb.shape[0] != ca.shape[0]:
        return None
    n_pix = ca.shape[0]
    split = split and n_pix // 2 >= (1 << 16)          # two halves at once at real size

    counts = halves(lambda a, b: count_pair_pixels(ca[a:b], cb[a:b], th_a, th_b, qa[a:b], qb[a:b]), n_pix, split)
    if any(c is None for c in counts):
        return None
    n = int(sum(counts))
    ranks = ranks_of(n)
    ranks = np.arange(n, dtype=np.int64) if ranks is None else np.asarray(ranks, dtype=np.int64)
    first = np.cumsum([0] + counts)                     # the first rank in each range
    cut = np.searchsorted(ranks, first)                 # the ranks each range holds

    def kept(a: int, b: int) -> np.ndarray:            # range k (0 from 0, 1 from the half) keeps its ranks
        k = int(a > 0)
        return pair_pixels_at(ca[a:b], cb[a:b], th_a, th_b, qa[a:b], qb[a:b], ranks[cut[k]:cut[k + 1]] - first[k]) + a

    found = halves(kept, n_pix, split)
    return n, np.concatenate(found) if len(found) > 1 else found[0]


class DenseRecorder:
    """The dense outputs' plugin (see the module docstring).

    :param points: the host's point collector (:class:`~vggt_align.dense.vggt_long_points.ChunkPointSpill`
        or :class:`~vggt_align.dense.swift_points.SwiftFrameCollector`): ``add_chunk(k, chunk)``
        for every chunk, in order; None: seams only.
    :param conf_coef: the host rule's confidence factor (which seam pixels count).
    :param seed: seeds seam i's sample (``[seed, i, 1]``).
    :param seam_samples: at most this many pixels per seam.
    :param background: sample the seams on a background thread (None: where there are two
        cores, :func:`chunk_adapters.core.two_cores.threads`); False: in the hook.
    """

    plugin_key = "dense"

    def __init__(self, points: Any = None, conf_coef: float = 0.75, seed: int = 0, seam_samples: int = 20_000,
                 background: bool | None = None):
        self.points = points
        self.conf_coef = float(conf_coef)
        self.seed = int(seed)
        self.seam_samples = int(seam_samples)
        self.background = threads() > 1 if background is None else bool(background)
        self._seams: dict[int, SeamSample] = {}
        self._last_threshold: tuple | None = None
        self._pending: deque[tuple[int, Future]] = deque()
        self._pool: ThreadPoolExecutor | None = None

    @property
    def seams(self) -> dict[int, SeamSample]:
        """pair -> its :class:`SeamSample`, every pending background sample waited for first
        (a sample that failed is left out, with a warning)."""
        self.finish()
        return self._seams

    @hookimpl(tryfirst=True)
    def post_irls_alignment(self, pair_index, chunk_a, chunk_b, overlap):
        """Passes chunk b (and chunk a at the first pair) to the point collector, samples the
        seam; answers None."""
        if self.points is not None:
            if pair_index == 0:
                self.points.add_chunk(0, chunk_a)
            self.points.add_chunk(int(pair_index) + 1, chunk_b)
        if not self.background:
            self.add_seam(int(pair_index), chunk_a, chunk_b, overlap)
            return None
        while len(self._pending) >= SEAMS_IN_FLIGHT:
            self._collect_one()
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dense-seams")
        self._pending.append((int(pair_index), self._pool.submit(self._sample_seam, int(pair_index), chunk_a,
                                                                 chunk_b, overlap, False)))
        return None

    def _collect_one(self) -> None:
        pair, fut = self._pending.popleft()
        try:
            fut.result()
        except Exception as exc:  # noqa: BLE001 - a seam statistic lost, never the run
            log.warning("seam %d not sampled (%s: %s): the seam statistics leave it out", pair,
                        type(exc).__name__, exc)

    def finish(self) -> None:
        """Wait for the seams sampled in the background and stop the thread (a later pair
        starts it again)."""
        while self._pending:
            self._collect_one()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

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

    def _sample_ranks(self, pair: int, n: int) -> np.ndarray | None:
        """Which of a seam's ``n`` pixels (by rank, increasing) its sample keeps: ``seam_samples``
        of them drawn without replacement, seeded by ``[seed, pair, 1]``; None (all) when
        ``n <= seam_samples``."""
        if n <= self.seam_samples:
            return None
        rng = np.random.default_rng([self.seed, int(pair), 1])
        return np.sort(rng.choice(n, size=self.seam_samples, replace=False))

    def add_seam(self, pair: int, chunk_a: ChunkPrediction, chunk_b: ChunkPrediction, overlap) -> SeamSample:
        """Sample the pixels of the pair's shared frames that both chunks keep by the rule's
        confidence test (each chunk's own ``mean(conf) * conf_coef``), finite in both; here,
        now (the pixel pass on two cores)."""
        return self._sample_seam(pair, chunk_a, chunk_b, overlap, True)

    def _sample_seam(self, pair: int, chunk_a: ChunkPrediction, chunk_b: ChunkPrediction, overlap,
                     split: bool) -> SeamSample:
        th_a, th_b = self._threshold(chunk_a.conf), self._threshold(chunk_b.conf)
        flat_a = np.asarray(overlap.points_a).reshape(-1, 3)
        flat_b = np.asarray(overlap.points_b).reshape(-1, 3)
        fast = _sampled_seam_pixels(overlap.conf_a, overlap.conf_b, th_a, th_b, overlap.points_a, overlap.points_b,
                                    lambda n: self._sample_ranks(pair, n), split)
        if fast is not None:
            n, flat = fast
        else:                       # numpy: the confident pixels, then the finite ones among them
            keep = confident_mask(overlap.conf_a, th_a) & confident_mask(overlap.conf_b, th_b)
            flat = np.flatnonzero(keep.reshape(-1))
            # gathered in the maps' own dtype (np.take: one pass), widened only once sampled
            pa = np.take(flat_a, flat, axis=0)
            pb = np.take(flat_b, flat, axis=0)
            finite = finite_points(pa) & finite_points(pb)
            if not finite.all():
                flat = flat[finite]
            n = flat.size
            ranks = self._sample_ranks(pair, n)
            if ranks is not None:
                flat = flat[ranks]
        pa = np.take(flat_a, flat, axis=0)       # only the sampled pixels are gathered
        pb = np.take(flat_b, flat, axis=0)
        # kept in the maps' dtype (float32: half the memory of float64 per seam, for every seam of
        # a long run); widened where they are mapped (dense.seams)
        pa = np.ascontiguousarray(pa)
        pb = np.ascontiguousarray(pb)
        idx = overlap.frame_indices
        frames = (int(idx[0]), int(idx[-1]) + 1) if idx is not None and len(idx) else (-1, -1)
        sample = self._seams[int(pair)] = SeamSample(int(pair), frames, int(n), pa, pb)
        return sample
