"""The frames two chunks share, as a host aligns them: :class:`Overlap` and how it is cut.

A host decides which pixels it aligns: a confidence threshold (:data:`ThresholdRule`, e.g.
VGGT-Long's ``0.1 * min(median(conf_a), median(conf_b))``) and/or a pixel mask
(:data:`MaskRule`, e.g. SwiftVGGT's depth agreement).  The host adapter builds the overlap
once per pair with :meth:`Overlap.between` (or :meth:`Overlap.with_loop_chunk` for a loop
chunk) and hands that object to the hooks; plugins never rebuild it.

Array shapes: O overlap frames, H x W pixels.  Each side is in its own chunk's frame and units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from chunk_adapters.core.pixel_kernels import weighted_point_sums
from chunk_adapters.core.prediction import ChunkPrediction, finite_points
from chunk_adapters.core.two_cores import halves

__all__ = ["Overlap", "ThresholdRule", "MaskRule", "no_threshold"]

#: Pixels from which :meth:`Overlap.centroid` sums the two halves of the frames on two cores.
SPLIT_PIXELS = 1 << 17

#: ``rule(conf_a (O,H,W), conf_b (O,H,W)) -> threshold``: pixels with both confidences above it are used.
ThresholdRule = Callable[[np.ndarray, np.ndarray], float]
#: ``rule(overlap) -> (O,H,W) bool`` or None: the host's own pixel selection on the cut overlap.
MaskRule = Callable[["Overlap"], "np.ndarray | None"]


def _point_sums(points_a, points_b, conf_a, conf_b, threshold, mask, side):
    """:func:`~chunk_adapters.core.pixel_kernels.weighted_point_sums` over (O,...) frames; at
    real size the first and second half of the frames at once
    (:func:`chunk_adapters.core.two_cores.halves`), their counts and float64 sums added
    (first half + second half: the same value whatever the threads)."""
    o = int(np.asarray(conf_a).shape[0]) if np.ndim(conf_a) else 0
    parts = halves(lambda a, b: weighted_point_sums(points_a[a:b], points_b[a:b], conf_a[a:b], conf_b[a:b],
                                                    threshold, None if mask is None else mask[a:b], side),
                   o, split=np.asarray(conf_a).size >= SPLIT_PIXELS)
    if any(p is None for p in parts):
        return None
    if len(parts) == 1:
        return parts[0]
    (n1, w1, s1), (n2, w2, s2) = parts
    return n1 + n2, w1 + w2, s1 + s2


def no_threshold(conf_a: np.ndarray, conf_b: np.ndarray) -> float:
    """The rule of a host that selects pixels by its mask only: threshold 0."""
    return 0.0


@dataclass
class Overlap:
    """The frames two chunks share, as the host aligned them.

    ``points_a``/``conf_a`` are chunk a's frames (chunk a's frame and units), ``points_b``/
    ``conf_b`` chunk b's (chunk b's frame and units); pixel (f, i, j) of both shows the same
    scene point.  ``conf_threshold`` is the host's; ``mask`` (optional, (O,H,W) bool) its own
    pixel selection where a threshold cannot express it; :meth:`valid_mask` ANDs both.
    ``depth_a``/``depth_b`` (optional, (O,H,W)) are the frames' depths, for hosts whose
    selection or scale uses them.  ``frame_indices`` are the global frame numbers.
    """

    points_a: np.ndarray
    conf_a: np.ndarray
    points_b: np.ndarray
    conf_b: np.ndarray
    conf_threshold: float
    frame_indices: np.ndarray | None = None
    mask: np.ndarray | None = None
    depth_a: np.ndarray | None = None
    depth_b: np.ndarray | None = None

    # ------------------------------------------------------------------ cutting
    @classmethod
    def between(cls, chunk_a: ChunkPrediction, chunk_b: ChunkPrediction, n: int,
                threshold_rule: ThresholdRule = no_threshold, mask_rule: MaskRule | None = None) -> "Overlap":
        """Chunk a's last ``n`` frames against chunk b's first ``n`` (a sequential pair).

        The threshold is ``threshold_rule(conf_a, conf_b)`` on those frames; the mask is
        ``mask_rule(overlap)`` ANDed with both chunks' own masks where they have them.
        """
        n = int(n)
        if not 1 <= n <= min(chunk_a.num_frames, chunk_b.num_frames):
            raise ValueError(f"overlap of {n} frames between chunks of {chunk_a.num_frames} and "
                             f"{chunk_b.num_frames} frames")
        return cls._cut(chunk_a, slice(chunk_a.num_frames - n, None), chunk_b, slice(None, n),
                        np.asarray(chunk_b.frame_indices)[:n], threshold_rule, mask_rule)

    @classmethod
    def with_loop_chunk(cls, chunk: ChunkPrediction, frame_range: Sequence[int], loop_chunk: ChunkPrediction,
                        first: bool, threshold_rule: ThresholdRule = no_threshold,
                        mask_rule: MaskRule | None = None) -> "Overlap":
        """A sequential chunk's frames ``[start, end)`` (global frame numbers) against the loop
        chunk's first (``first``) or last ``end - start`` frames: side a is the sequential chunk."""
        start, end = int(frame_range[0]), int(frame_range[1])
        n = end - start
        r0 = start - int(np.asarray(chunk.frame_indices)[0])
        if n < 1 or r0 < 0 or r0 + n > chunk.num_frames or n > loop_chunk.num_frames:
            raise ValueError(f"frames [{start}, {end}) are not in the chunk's {chunk.num_frames} frames from "
                             f"{int(np.asarray(chunk.frame_indices)[0])} or the loop chunk's {loop_chunk.num_frames}")
        loop_slice = slice(None, n) if first else slice(loop_chunk.num_frames - n, None)
        return cls._cut(chunk, slice(r0, r0 + n), loop_chunk, loop_slice, np.arange(start, end), threshold_rule,
                        mask_rule)

    @classmethod
    def _cut(cls, chunk_a: ChunkPrediction, sa: slice, chunk_b: ChunkPrediction, sb: slice, frames: np.ndarray,
             threshold_rule: ThresholdRule, mask_rule: MaskRule | None) -> "Overlap":
        conf_a, conf_b = chunk_a.conf[sa], chunk_b.conf[sb]
        ov = cls(points_a=chunk_a.world_points[sa], conf_a=conf_a, points_b=chunk_b.world_points[sb], conf_b=conf_b,
                 conf_threshold=float(threshold_rule(conf_a, conf_b)), frame_indices=frames,
                 depth_a=None if chunk_a.depth is None else chunk_a.depth[sa],
                 depth_b=None if chunk_b.depth is None else chunk_b.depth[sb])
        masks = [np.asarray(m, dtype=bool) for m in (chunk_a.mask[sa] if chunk_a.mask is not None else None,
                                                     chunk_b.mask[sb] if chunk_b.mask is not None else None)
                 if m is not None]
        if len(masks) == 1:                       # one chunk without a mask: the host ANDs only a pair of masks
            masks = []
        rule_mask = mask_rule(ov) if mask_rule is not None else None
        if rule_mask is not None:
            masks.append(np.asarray(rule_mask, dtype=bool))
        if masks:
            m = masks[0]
            for other in masks[1:]:
                m = m & other
            ov.mask = m
        return ov

    # ------------------------------------------------------------------ reading
    @property
    def num_frames(self) -> int:
        return int(min(self.points_a.shape[0], self.points_b.shape[0]))

    def valid_mask(self) -> np.ndarray:
        """(O,H,W) pixels both chunks are confident about and that are finite."""
        n = self.num_frames
        m = (self.conf_a[:n] > self.conf_threshold) & (self.conf_b[:n] > self.conf_threshold)
        m &= finite_points(self.points_a[:n]) & finite_points(self.points_b[:n])
        if self.mask is not None:
            m &= np.asarray(self.mask, dtype=bool)[:n].reshape(m.shape)
        return m

    def centroid(self, side: str = "b") -> np.ndarray:
        """(3,) confidence-weighted centroid of the valid overlap points of ``side`` ('a' or 'b'),
        in that side's chunk frame; the plain mean of its finite points when no pixel is valid."""
        if side not in ("a", "b"):
            raise ValueError(f"side must be 'a' or 'b', got {side!r}")
        n = self.num_frames
        points = self.points_a if side == "a" else self.points_b
        mask = None if self.mask is None else np.asarray(self.mask, dtype=bool)[:n]
        got = _point_sums(self.points_a[:n], self.points_b[:n], self.conf_a[:n], self.conf_b[:n],
                          self.conf_threshold, mask, side)   # compiled passes, no gathers
        if got is not None and got[0] > 0 and np.isfinite(got[1]) and got[1] > 0:
            return got[2] / got[1]
        m = self.valid_mask()
        idx = np.flatnonzero(m)               # gathers by flat index: the same points, in order, ~10x faster
        pts = np.take(np.asarray(points[:n]).reshape(-1, 3), idx, axis=0).astype(np.float64)
        if pts.shape[0] == 0:
            allp = points[:n].reshape(-1, 3).astype(np.float64)
            allp = allp[np.isfinite(allp).all(1)]
            return allp.mean(0) if allp.shape[0] else np.zeros(3)
        ca = np.take(np.asarray(self.conf_a[:n]).reshape(-1), idx)
        cb = np.take(np.asarray(self.conf_b[:n]).reshape(-1), idx)
        w = np.sqrt(np.clip(ca, 0, None) * np.clip(cb, 0, None)).astype(np.float64)
        if not np.isfinite(w.sum()) or w.sum() <= 0:
            return pts.mean(0)
        return (w @ pts) / w.sum()

    def centroid_b(self) -> np.ndarray:
        """(3,) :meth:`centroid` of chunk b's side, chunk b's frame."""
        return self.centroid("b")
