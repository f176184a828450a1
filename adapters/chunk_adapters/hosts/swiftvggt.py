"""Adapter for SwiftVGGT ``SwiftVGGT`` pipelines (the real host's and the reference host's).

SwiftVGGT aligns each temporal chunk to the previous one inside
``run_single_temporal_chunk`` and appends the transform to ``sim3_list`` before the chunk's
dict reaches ``temporal_chunk_list``; both are reachable when the call returns.  So the one
sequential seam wraps ``run_single_temporal_chunk`` per instance: ``pre_chunk_inference``
before it (with autograd on: the host's ``run()`` is ``@torch.no_grad()``), then the pair
(chunk_idx - 1, chunk_idx) through ``post_irls_alignment``, its answer written back into
``sim3_list``; after the last chunk, ``post_sequential_alignment``.  With loops,
``run_loop_detection`` and ``get_sim3_for_loops`` are wrapped too (docs/hosts.md).
Chunk data comes from ``temporal_chunk_list`` (world-to-camera ``extrinsic`` inverted).
"""

from __future__ import annotations

import contextlib
import inspect
import logging
import sys
from typing import Any, Mapping

import numpy as np

from chunk_adapters.align.swift import overlap_mask
from chunk_adapters.core.guards import Attachment
from chunk_adapters.core.overlap import Overlap, no_threshold
from chunk_adapters.core.prediction import ChunkPrediction, ChunkValidationError
from chunk_adapters.hosts.base import ABSENT as _ABSENT
from chunk_adapters.hosts.base import (PairHookAdapter, first_missing_attribute, resolve_torch_model, restore_saved,
                                       set_wrapper)
from chunk_adapters.hosts.loop_lock import install_loop_seam
from chunk_adapters.io.chunk_io import MemoryChunkStore

log = logging.getLogger(__name__)

__all__ = ["SwiftVGGTAdapter", "missing_swiftvggt_attribute", "chunk_from_swiftvggt", "swiftvggt_overlap",
           "swift_overlap_rule", "swift_loop_mask_rule"]

_REQUIRED = ("run_single_temporal_chunk", "temporal_chunk_list", "sim3_list", "chunk_list", "args")


def missing_swiftvggt_attribute(obj: Any) -> str | None:
    """None when ``obj`` looks like a ``SwiftVGGT``; else a text naming the missing attribute."""
    missing = first_missing_attribute(obj, _REQUIRED, ("run_single_temporal_chunk",))
    if missing is not None:
        return missing
    for name in ("chunk_size", "overlap_size"):
        if not hasattr(obj.args, name):
            return f"missing attribute 'args.{name}'"
    return None


def chunk_from_swiftvggt(data: Mapping[str, Any], frame_indices: Any = None, validate: bool = True) -> ChunkPrediction:
    """A :class:`ChunkPrediction` from one ``temporal_chunk_list`` dict.

    Keys: ``points_3d`` (F,H,W,3) chunk-frame points, ``depth_conf`` (F,H,W), ``extrinsic``
    (F,3,4) or (F,4,4) world-to-camera, ``intrinsic`` (F,3,3), ``depth_map`` (F,H,W).
    """
    for key in ("points_3d", "depth_conf", "extrinsic"):
        if key not in data:
            raise ChunkValidationError(f"SwiftVGGT chunk dict: missing key '{key}' (have {sorted(data)})")
    pts = np.asarray(data["points_3d"])
    if pts.dtype != np.float32:
        pts = pts.astype(np.float32)
    conf = np.asarray(data["depth_conf"], dtype=np.float32)
    E = np.asarray(data["extrinsic"], dtype=np.float64)
    w2c = np.tile(np.eye(4), (E.shape[0], 1, 1))
    w2c[:, :3, :4] = E[:, :3, :4]
    depth = data.get("depth_map")
    if depth is not None:
        depth = np.asarray(depth)
        if depth.ndim == 4:
            depth = depth[..., 0]
    idx = np.arange(pts.shape[0]) if frame_indices is None else np.asarray(list(frame_indices), dtype=np.int64)
    chunk = ChunkPrediction(world_points=pts, conf=conf, cam_to_world=np.linalg.inv(w2c), frame_indices=idx,
                            intrinsics=None if data.get("intrinsic") is None else np.asarray(data["intrinsic"]),
                            depth=depth, depth_conf=conf)
    return chunk.validate() if validate else chunk


def swift_overlap_rule(args: Any):
    """SwiftVGGT's pixel selection of a sequential pair as a mask rule: depth agreement within
    ``depth_diff_threshold`` and per-frame relative confidence (:func:`overlap_mask`)."""
    def rule(ov: Overlap) -> np.ndarray | None:
        if ov.depth_a is None or ov.depth_b is None or ov.depth_a.shape != ov.depth_b.shape:
            return None
        return overlap_mask(ov.depth_a, ov.conf_a, ov.depth_b, ov.conf_b,
                            float(getattr(args, "depth_diff_threshold", 0.2)),
                            float(getattr(args, "conf_threshold", 0.5)),
                            int(getattr(args, "min_overlap_pixels", 20000)))
    return rule


def swiftvggt_overlap(chunk_a: ChunkPrediction, chunk_b: ChunkPrediction, args: Any) -> Overlap:
    """The overlap SwiftVGGT aligned: chunk b's first ``overlap_size`` frames against the
    same frames of chunk a, selected by the host's mask (SwiftVGGT has no single confidence
    threshold)."""
    return Overlap.between(chunk_a, chunk_b, int(args.overlap_size), no_threshold, swift_overlap_rule(args))


def grad_enabled():
    """``torch.enable_grad()`` when the host uses torch (already imported), else a no-op.

    SwiftVGGT decorates ``run()`` with ``@torch.no_grad()``, so its temporal chunks, and
    the hook called before each, would otherwise run with autograd off.  The host's own
    inference is unaffected: grad mode is restored when the hook returns.
    """
    torch = sys.modules.get("torch")
    return torch.enable_grad() if torch is not None else contextlib.nullcontext()


def swift_loop_mask_rule(args: Any):
    """SwiftVGGT's selection between a temporal chunk (side a) and a loop chunk (side b), as in
    its ``get_sim3_for_single_loop``: depths within ``2 * depth_diff_threshold`` and both
    confidences above ``conf_threshold`` times their frame's mean."""
    def rule(ov: Overlap) -> np.ndarray | None:
        if ov.depth_a is None or ov.depth_b is None:
            return None
        thr = float(getattr(args, "conf_threshold", 0.5))
        diff = float(getattr(args, "depth_diff_threshold", 0.2)) * 2
        return (np.abs(ov.depth_b - ov.depth_a) < diff) & (ov.conf_b > ov.conf_b.mean(axis=(1, 2), keepdims=True) * thr) \
            & (ov.conf_a > ov.conf_a.mean(axis=(1, 2), keepdims=True) * thr)
    return rule


class SwiftVGGTAdapter(PairHookAdapter):
    """Installs the hook seam on one ``SwiftVGGT`` instance; ``uninstall`` restores it."""

    host_name = "SwiftVGGT"

    def __init__(self, pipeline: Any, attachment: Attachment):
        super().__init__(pipeline, attachment)
        self._saved: Any = _ABSENT
        self._installed = False
        self._sim_base = 0
        self._chunk_base = 0
        self._done: set[int] = set()
        self._finished = False
        self._store: MemoryChunkStore | None = None
        self._saved_loops: dict[str, Any] = {}
        self._expected_loops = 0
        self._deferred = False

    # -------------------------------------------------------------- install
    def install(self) -> None:
        if self._installed:
            return
        p = self.pipeline
        self._saved = vars(p).get("run_single_temporal_chunk", _ABSENT)
        orig = getattr(p, "run_single_temporal_chunk")
        sig = inspect.signature(orig)

        def run_single_temporal_chunk(*args, **kwargs):
            try:
                a = sig.bind(*args, **kwargs).arguments
                chunk_idx = int(a["chunk_idx"])
            except (TypeError, KeyError, ValueError):
                return orig(*args, **kwargs)  # an unexpected call: let the host handle it
            n_sim, n_chunks = len(p.sim3_list), len(p.temporal_chunk_list)
            if chunk_idx == 0:
                self.shielded("pre_chunk_inference", chunk_idx, self.start_temporal_run, n_sim, n_chunks)
            self.shielded("pre_chunk_inference", chunk_idx, self.before_temporal_chunk, chunk_idx,
                          a.get("start_idx"), a.get("end_idx"), a.get("images_chunk"))
            result = orig(*args, **kwargs)
            self.shielded("post_irls_alignment", chunk_idx - 1, self.after_temporal_chunk, chunk_idx, n_sim,
                          n_chunks)
            return result

        set_wrapper(p, "run_single_temporal_chunk", run_single_temporal_chunk, orig)
        self._install_loop_seams()
        install_loop_seam(self, self._saved_loops)
        self._installed = True

    def _install_loop_seams(self) -> None:
        p = self.pipeline
        for name in ("run_loop_detection", "get_sim3_for_loops"):
            if callable(getattr(p, name, None)):
                self._saved_loops[name] = vars(p).get(name, _ABSENT)
        if "run_loop_detection" in self._saved_loops:
            orig_detect = getattr(p, "run_loop_detection")

            def run_loop_detection(*args, **kwargs):
                result = orig_detect(*args, **kwargs)
                self.shielded("post_sequential_alignment", None, self.count_loops, result)
                return result

            set_wrapper(p, "run_loop_detection", run_loop_detection, orig_detect)
        if "get_sim3_for_loops" in self._saved_loops:
            orig_loops = getattr(p, "get_sim3_for_loops")

            def get_sim3_for_loops(*args, **kwargs):
                n_before = len(p.loop_sim3_list)
                result = orig_loops(*args, **kwargs)
                self.shielded("post_loop_alignment", None, self.after_loops, n_before)
                return result

            set_wrapper(p, "get_sim3_for_loops", get_sim3_for_loops, orig_loops)

    def uninstall(self) -> None:
        if not self._installed:
            return
        if self._saved is _ABSENT:
            vars(self.pipeline).pop("run_single_temporal_chunk", None)
        else:
            self.pipeline.run_single_temporal_chunk = self._saved
        self._saved = _ABSENT
        restore_saved(self.pipeline, self._saved_loops)
        self._store = None
        self._installed = False

    # ---------------------------------------------------------------- seams
    def start_temporal_run(self, n_sim: int, n_chunks: int) -> None:
        """A run starts (chunk 0): remember where its entries begin in the host's lists."""
        self._sim_base, self._chunk_base = n_sim, n_chunks
        self._done = set()
        self._finished = False
        self._deferred = False
        self._store = None
        super().start_run()

    def count_loops(self, result: Any) -> None:
        """``run_loop_detection`` returned ``(patch_tokens, loop_results)``: remember how many
        loop items this run will align (``post_sequential_alignment`` waits for them)."""
        self._expected_loops = 0
        if isinstance(result, tuple) and len(result) == 2:
            try:
                self._expected_loops = len(result[1])
            except TypeError:
                self._expected_loops = 0

    def after_loops(self, n_before: int) -> None:
        """After ``get_sim3_for_loops``: each new loop edge through ``post_loop_alignment``,
        then the deferred ``post_sequential_alignment`` with every edge."""
        p = self.pipeline
        for k in range(n_before, len(p.loop_sim3_list)):
            entry = p.loop_sim3_list[k]
            p.loop_sim3_list[k] = self.shielded("post_loop_alignment", k, self.on_loop_entry, k, entry,
                                                default=entry)
        if self._deferred:
            self._deferred = False
            self.finish_with_loops(n_before)
        self.drop_rejected(p.loop_sim3_list)

    def on_loop_entry(self, k: int, entry: Any) -> Any:
        p = self.pipeline
        self.loop_record(k, entry)
        if not self.att.pm.hook.post_loop_alignment.get_hookimpls():
            return entry
        try:
            item, data = p.loop_prediction_list[k]
            i, j = int(item[0]), int(item[2])
            if (i, j) != (int(entry[0]), int(entry[1])):
                raise ValueError(f"the edge joins chunks {entry[0]}, {entry[1]} but its loop chunk was made for "
                                 f"chunks {i}, {j}")
            frames = list(range(*item[1])) + list(range(*item[3]))
            loop_chunk = chunk_from_swiftvggt(data, frames, validate=False)
            store = self.chunk_store()
            chunk_a, chunk_b = store.get(i), store.get(j)
            rule = swift_loop_mask_rule(p.args)
            ov_a = Overlap.with_loop_chunk(chunk_a, item[1], loop_chunk, True, no_threshold, rule)
            ov_b = Overlap.with_loop_chunk(chunk_b, item[3], loop_chunk, False, no_threshold, rule)
        except Exception as exc:  # noqa: BLE001 - a missing chunk must not stop the host
            log.warning("loop edge %d: chunk data unavailable (%s); keeping the host's transform", k, exc)
            self.ledger.record_fallback("post_loop_alignment", k, f"chunk data: {exc}")
            return entry
        seq = list(p.sim3_list[self._sim_base:self._sim_base + self.num_chunks() - 1])
        return self.on_loop_aligned(k, entry, chunk_a, chunk_b, loop_chunk, ov_a, ov_b, seq)

    def finish_with_loops(self, n_before: int) -> None:
        p = self.pipeline
        n_pairs, base = self.num_chunks() - 1, self._sim_base
        if n_pairs < 1 or len(p.sim3_list) - base != n_pairs:
            log.warning("post_sequential_alignment skipped: %d transforms for %d pairs", len(p.sim3_list) - base,
                        n_pairs)
            return
        replacement = self.sequential_replacements(list(p.sim3_list[base:base + n_pairs]), with_loops=True)
        if not replacement:
            return
        for i, srt in enumerate(replacement[:n_pairs]):
            p.sim3_list[base + i] = srt
        for edge, srt in zip(self.loop_edges(), replacement[n_pairs:]):
            k = edge.index
            if srt is not None:
                p.loop_sim3_list[k] = (p.loop_sim3_list[k][0], p.loop_sim3_list[k][1], srt)

    def num_chunks(self) -> int:
        p = self.pipeline
        n = getattr(p, "num_chunks", None)
        return int(n) if n is not None else len(p.chunk_list)

    def before_temporal_chunk(self, chunk_idx: int, start_idx: Any, end_idx: Any, images: Any) -> None:
        p = self.pipeline
        try:
            start, end = int(start_idx), int(end_idx)
        except (TypeError, ValueError):
            start, end = (int(x) for x in p.chunk_list[chunk_idx])
        with grad_enabled():  # SwiftVGGT's run() is @torch.no_grad(); adaptation needs gradients
            self.att.guarded("pre_chunk_inference", chunk_idx, pipeline=p, chunk_index=chunk_idx,
                             frame_indices=list(range(start, end)), images=images,
                             model=resolve_torch_model(getattr(p, "model", None)))

    def chunk_store(self) -> MemoryChunkStore:
        """This run's chunks, converted from ``temporal_chunk_list`` on demand."""
        if self._store is None:
            p = self.pipeline
            base = self._chunk_base
            self._store = MemoryChunkStore(lambda i: p.temporal_chunk_list[base + i][1],
                                           [tuple(r) for r in p.chunk_list], convert=chunk_from_swiftvggt,
                                           capacity=2, name="SwiftVGGT temporal_chunk_list")
        return self._store

    def after_temporal_chunk(self, chunk_idx: int, n_sim_before: int, n_chunks_before: int) -> None:
        p = self.pipeline
        pair = chunk_idx - 1
        grew_sim = len(p.sim3_list) - n_sim_before
        grew_chunks = len(p.temporal_chunk_list) - n_chunks_before
        if chunk_idx > 0 and pair not in self._done:
            if grew_sim == 1 and grew_chunks == 1:
                self._done.add(pair)
                pos = len(p.sim3_list) - 1
                p.sim3_list[pos] = self.on_pair_aligned(pair, p.sim3_list[pos])
            else:
                log.warning("SwiftVGGT chunk %d appended %d transforms and %d chunks (expected 1 and 1); "
                            "pair %d left to the host", chunk_idx, grew_sim, grew_chunks, pair)
                self.ledger.record_fallback("post_irls_alignment", pair, "unexpected host list growth")
        if chunk_idx == self.num_chunks() - 1:
            self.finish_sequential()

    def host_fit(self) -> str:
        """SwiftVGGT always fits a Sim(3) (``umeyama_sim3``)."""
        return "sim3"

    def make_overlap(self, chunk_a: ChunkPrediction, chunk_b: ChunkPrediction) -> Overlap:
        return swiftvggt_overlap(chunk_a, chunk_b, self.pipeline.args)

    def finish_sequential(self) -> None:
        """After the last temporal chunk: ``post_sequential_alignment`` once, before loop optimisation."""
        if self._finished:
            return
        self._finished = True
        if self._expected_loops > 0 and "get_sim3_for_loops" in self._saved_loops:
            self._deferred = True           # after get_sim3_for_loops, with the loop edges
            return
        p = self.pipeline
        n_pairs = self.num_chunks() - 1
        if n_pairs < 1:
            return
        base = self._sim_base
        if len(p.sim3_list) - base != n_pairs:
            log.warning("post_sequential_alignment skipped: %d transforms for %d pairs", len(p.sim3_list) - base,
                        n_pairs)
            return
        replacement = self.sequential_replacements(list(p.sim3_list[base:base + n_pairs]))
        for i, srt in enumerate((replacement or [])[:n_pairs]):
            p.sim3_list[base + i] = srt


#: What :mod:`chunk_adapters.hosts.registry` lists for this host.
HOST_NAME = "SwiftVGGT"
ADAPTER = SwiftVGGTAdapter
missing_attribute = missing_swiftvggt_attribute
