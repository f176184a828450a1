"""Adapter for DA3-Streaming ``DA3_Streaming`` pipelines (the real host's and the reference host's).

DA3-Streaming is VGGT-Long's loop with DepthAnything3 as its model, so it also looks like a
VGGT-Long pipeline; the registry tries this adapter first and knows it by ``align_2pcds``.
Seams, per instance (docs/hosts.md):

* ``process_single_chunk`` is wrapped: ``pre_chunk_inference`` before a sequential chunk, and
  the ``Prediction`` it returns is kept (the last two chunks: DA3-Streaming aligns each pair
  right after the second chunk's inference, so no file is read for a sequential pair);
* for the duration of ``process_long_sequence``, ``sim3_list`` is a list whose ``append``
  fires ``post_irls_alignment`` (after ``align_2pcds``) and stores the answer; without loop
  closure the last append fires ``post_sequential_alignment``;
* ``get_loop_sim3_from_loop_predict`` (the host builds ``loop_sim3_list`` from its return
  value, right before ``self.loop_optimizer.optimize``) is wrapped: each returned edge goes
  through ``post_loop_alignment``, then ``post_sequential_alignment`` sees every pair and edge,
  and rejected edges are removed from the returned list.

Chunk data: the kept ``Prediction`` objects, else ``result_unaligned_dir/chunk_{i}.npy`` read
without the ``depth_anything_3`` package (:mod:`chunk_adapters.io.da3_cache`); points are
unprojected from depth by the host's rule (:func:`chunk_adapters.align.da3.chunk_from_da3`).
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from typing import Any

from chunk_adapters.align.da3 import chunk_from_da3, da3_config_from_host
from chunk_adapters.align.irls import conf_threshold_rule
from chunk_adapters.core.guards import Attachment
from chunk_adapters.core.overlap import Overlap
from chunk_adapters.hosts.base import ABSENT as _ABSENT
from chunk_adapters.hosts.base import PairHookAdapter, first_missing_attribute, hooked_list, set_wrapper
from chunk_adapters.hosts.loop_lock import install_loop_seam
from chunk_adapters.io.chunk_io import MemoryChunkStore, chunk_path
from chunk_adapters.io.da3_cache import load_da3_chunk_file

log = logging.getLogger(__name__)

__all__ = ["DA3StreamingAdapter", "missing_da3_attribute"]

_REQUIRED = ("process_long_sequence", "process_single_chunk", "align_2pcds", "sim3_list", "overlap",
             "result_unaligned_dir")
_WRAPPED = ("process_single_chunk", "process_long_sequence", "get_loop_sim3_from_loop_predict")


def missing_da3_attribute(obj: Any) -> str | None:
    """None when ``obj`` looks like a ``DA3_Streaming``; else a text naming the missing attribute."""
    return first_missing_attribute(obj, _REQUIRED, ("process_single_chunk", "align_2pcds"))


class DA3StreamingAdapter(PairHookAdapter):
    """Installs the hook seams on one ``DA3_Streaming`` instance; ``uninstall`` restores it."""

    host_name = "DA3-Streaming"
    backbone = "da3"

    def __init__(self, pipeline: Any, attachment: Attachment):
        super().__init__(pipeline, attachment)
        self.settings = da3_config_from_host(getattr(pipeline, "config", None))   # refuses unknown options
        self._kept: "OrderedDict[int, Any]" = OrderedDict()
        self._store: MemoryChunkStore | None = None
        self._finished = False

    def host_fit(self) -> str:
        """``config['Model']['align_method']``: 'sim3', 'se3' or 'scale+se3'."""
        return self.settings.align_method

    # -------------------------------------------------------------- install
    def install(self) -> None:
        if self._installed:
            return
        p = self.pipeline
        inst = vars(p)
        for name in _WRAPPED:
            self._saved[name] = inst.get(name, _ABSENT)
        orig_chunk = p.process_single_chunk
        orig_seq = p.process_long_sequence
        orig_loops = getattr(p, "get_loop_sim3_from_loop_predict", None)

        def process_single_chunk(range_1, chunk_idx=None, range_2=None, is_loop=False):
            sequential = not is_loop and range_2 is None and chunk_idx is not None
            if sequential:
                self.shielded("pre_chunk_inference", chunk_idx, self.before_chunk, range_1, int(chunk_idx))
            predictions = orig_chunk(range_1, chunk_idx=chunk_idx, range_2=range_2, is_loop=is_loop)
            if sequential:
                self._keep(int(chunk_idx), predictions)
            return predictions

        def process_long_sequence(*args, **kwargs):
            self._kept.clear()
            self._store = None
            self._finished = False
            self.start_run()
            try:
                with hooked_list(self, "sim3_list"):
                    return orig_seq(*args, **kwargs)
            finally:
                self._kept.clear()
                self._store = None
                if self.ledger.total_fallbacks:
                    log.warning("DA3-Streaming run: %d hook fallbacks to the host's result (%s)",
                                self.ledger.total_fallbacks, self.ledger.summary())

        set_wrapper(p, "process_single_chunk", process_single_chunk, orig_chunk)
        set_wrapper(p, "process_long_sequence", process_long_sequence, orig_seq)
        if callable(orig_loops):
            def get_loop_sim3_from_loop_predict(loop_predict_list):
                entries = orig_loops(loop_predict_list)
                return self.shielded("post_loop_alignment", None, self.on_loop_entries, entries, loop_predict_list,
                                     default=entries)

            set_wrapper(p, "get_loop_sim3_from_loop_predict", get_loop_sim3_from_loop_predict, orig_loops)
        install_loop_seam(self, self._saved)
        self._installed = True

    def after_uninstall(self) -> None:
        self._kept.clear()

    # ---------------------------------------------------------------- seams
    def before_chunk(self, range_1, chunk_idx: int) -> None:
        self.announce_chunk(chunk_idx, int(range_1[0]), int(range_1[1]))

    def _keep(self, chunk_idx: int, predictions: Any) -> None:
        if predictions is None:
            return
        self._kept[chunk_idx] = predictions
        while len(self._kept) > 2:
            self._kept.popitem(last=False)

    def _fetch(self, index: int) -> Any:
        if index in self._kept:
            return self._kept[index]
        return load_da3_chunk_file(chunk_path(self.pipeline.result_unaligned_dir, index))

    def chunk_store(self) -> MemoryChunkStore:
        """The run's chunks: the two kept ``Prediction`` objects, else the chunk files."""
        if self._store is None:
            self._store = MemoryChunkStore(self._fetch, self.pipeline.chunk_indices,
                                           convert=lambda pred, rng: chunk_from_da3(pred, rng, validate=True),
                                           capacity=2, name="DA3-Streaming chunks")
        return self._store

    def make_overlap(self, chunk_a, chunk_b) -> Overlap:
        """The last/first ``overlap`` frames, threshold ``0.1 * min(median(conf1), median(conf2))``
        (no mask; the depths ride along for ``scale+se3``)."""
        return Overlap.between(chunk_a, chunk_b, int(self.pipeline.overlap), conf_threshold_rule)

    def _loops_enabled(self) -> bool:
        return bool(getattr(self.pipeline, "loop_enable", False))

    def maybe_finish_sequential(self, lst: list) -> None:
        """After the last sequential pair (no loop closure): ``post_sequential_alignment`` once."""
        indices = getattr(self.pipeline, "chunk_indices", None)
        if self._finished or self._loops_enabled() or indices is None or len(lst) != len(indices) - 1:
            return
        self._finished = True
        for i, srt in enumerate((self.sequential_replacements(list(lst)) or [])[:len(lst)]):
            list.__setitem__(lst, i, srt)

    def on_loop_entries(self, entries: list, loop_predict_list: list) -> list:
        """The host's loop edges ``[(a, b, (s, R, t)), ...]`` -> what the host should keep: each
        through ``post_loop_alignment``, then ``post_sequential_alignment`` with all of them."""
        p = self.pipeline
        out = list(entries)
        for k, entry in enumerate(entries):
            out[k] = self.shielded("post_loop_alignment", k, self._on_loop_entry, k, entry, loop_predict_list,
                                   default=entry)
        if self._finished:
            return out
        self._finished = True
        seq = p.sim3_list
        replacement = self.sequential_replacements(list(seq), with_loops=True) or []
        n = len(seq)
        for i, srt in enumerate(replacement[:n]):
            list.__setitem__(seq, i, srt)
        for edge, srt in zip(self.loop_edges(), replacement[n:]):
            if srt is not None:
                out[edge.index] = (out[edge.index][0], out[edge.index][1], srt)
        self.drop_rejected(out)
        return out

    def _on_loop_entry(self, k: int, entry: Any, loop_predict_list: list) -> Any:
        self.loop_record(k, entry)
        if not self.att.pm.hook.post_loop_alignment.get_hookimpls():
            return entry
        try:
            item, predictions = loop_predict_list[k]
            loop_chunk = chunk_from_da3(predictions, list(range(*item[1])) + list(range(*item[3])))
            chunk_a, chunk_b, ov_a, ov_b = self.loop_overlaps(entry, item, loop_chunk, conf_threshold_rule)
        except Exception as exc:  # noqa: BLE001 - a missing chunk must not stop the host
            log.warning("loop edge %d: chunk data unavailable (%s); keeping the host's transform", k, exc)
            self.ledger.record_fallback("post_loop_alignment", k, f"chunk data: {exc}")
            return entry
        return self.on_loop_aligned(k, entry, chunk_a, chunk_b, loop_chunk, ov_a, ov_b, list(self.pipeline.sim3_list))


#: What :mod:`chunk_adapters.hosts.registry` lists for this host.
HOST_NAME = "DA3-Streaming"
ADAPTER = DA3StreamingAdapter
missing_attribute = missing_da3_attribute
