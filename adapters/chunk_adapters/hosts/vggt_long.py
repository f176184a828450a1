"""Adapter for VGGT-Long ``VGGT_Long`` pipelines (the real host's and the reference host's).

Seams, per instance (docs/hosts.md has the details): ``process_single_chunk`` is wrapped
(``pre_chunk_inference`` before a sequential chunk); for the duration of
``process_long_sequence``, ``sim3_list`` and ``loop_sim3_list`` are lists whose ``append``
fires ``post_irls_alignment`` / ``post_loop_alignment`` and stores the answer, and the last
append fires ``post_sequential_alignment`` before the host's loop optimisation.  Chunk data
comes from ``result_unaligned_dir/chunk_{i}.npy`` or the host's ``temp_storage``.
"""

from __future__ import annotations

import inspect
import logging
from typing import Any

from chunk_adapters.align.irls import conf_threshold_rule
from chunk_adapters.core.guards import Attachment
from chunk_adapters.core.overlap import Overlap
from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.hosts.backbones import vggt_long_backbone
from chunk_adapters.hosts.base import ABSENT as _ABSENT
from chunk_adapters.hosts.base import HookedSim3List, PairHookAdapter, first_missing_attribute, hooked_list, set_wrapper
from chunk_adapters.hosts.loop_lock import install_loop_seam
from chunk_adapters.io.chunk_io import ChunkStore, MemoryChunkStore

log = logging.getLogger(__name__)

__all__ = ["VGGTLongAdapter", "missing_vggt_long_attribute"]

_REQUIRED = ("process_long_sequence", "process_single_chunk", "sim3_list", "overlap", "result_unaligned_dir")


def missing_vggt_long_attribute(obj: Any) -> str | None:
    """None when ``obj`` looks like a ``VGGT_Long``; else a text naming the missing attribute."""
    return first_missing_attribute(obj, _REQUIRED, ("process_single_chunk",))


class _HookedLoopList(HookedSim3List):
    """``loop_sim3_list`` stand-in: each ``append`` goes through ``post_loop_alignment`` first."""

    HOOK = "post_loop_alignment"
    ON_ITEM = "on_loop_entry"
    FINISH = "maybe_finish_loops"


class VGGTLongAdapter(PairHookAdapter):
    """Installs the hook seams on one ``VGGT_Long`` instance; ``uninstall`` restores it."""

    host_name = "VGGT-Long"

    def __init__(self, pipeline: Any, attachment: Attachment):
        super().__init__(pipeline, attachment)
        self._store: ChunkStore | None = None
        self._finished = False
        self._deferred = False
        self._loops_done = False
        #: 'vggt', 'pi3' or 'mapanything' (``config['Weights']['model']``); an unknown one is refused here
        self.backbone = vggt_long_backbone(pipeline)

    def host_fit(self) -> str:
        """'sim3', or 'se3' with ``config['Model']['using_sim3']`` False (MapAnything's setting) or
        the later layout's ``align_method: 'se3'``."""
        model = (getattr(self.pipeline, "config", None) or {}).get("Model", {})
        if not isinstance(model, dict):
            return "sim3"
        if model.get("align_method") in ("sim3", "se3"):
            return str(model["align_method"])
        return "sim3" if bool(model.get("using_sim3", True)) else "se3"

    # -------------------------------------------------------------- install
    def install(self) -> None:
        if self._installed:
            return
        p = self.pipeline
        inst = vars(p)
        for name in ("process_single_chunk", "process_long_sequence"):
            self._saved[name] = inst.get(name, _ABSENT)
        orig_chunk = getattr(p, "process_single_chunk")
        orig_seq = getattr(p, "process_long_sequence")
        sig = inspect.signature(orig_chunk)

        def process_single_chunk(*args, **kwargs):
            try:
                bound = sig.bind(*args, **kwargs)
                bound.apply_defaults()
                a = bound.arguments
            except TypeError:
                a = None  # let the host raise its own error for a bad call
            if a is not None:
                self.shielded("pre_chunk_inference", a.get("chunk_idx"), self.before_chunk, a.get("range_1"),
                              a.get("chunk_idx"), a.get("range_2"), a.get("is_loop", False))
            return orig_chunk(*args, **kwargs)

        def process_long_sequence(*args, **kwargs):
            self._store = None
            self._finished = self._deferred = self._loops_done = False
            self.start_run()
            try:
                with hooked_list(self, "sim3_list"), hooked_list(self, "loop_sim3_list", _HookedLoopList, True):
                    return orig_seq(*args, **kwargs)
            finally:
                if self._deferred and not self._loops_done:
                    log.warning("VGGT-Long run: %d of %d loop edges arrived; post_sequential_alignment was not "
                                "called", len(self.ledger.loops), self._expected_loops())
                self._store = None
                if self.ledger.total_fallbacks:  # the end-of-run summary
                    log.warning("VGGT-Long run: %d hook fallbacks to the host's result (%s)",
                                self.ledger.total_fallbacks, self.ledger.summary())

        set_wrapper(p, "process_single_chunk", process_single_chunk, orig_chunk)
        set_wrapper(p, "process_long_sequence", process_long_sequence, orig_seq)
        install_loop_seam(self, self._saved)
        self._installed = True

    def after_uninstall(self) -> None:
        p = self.pipeline
        if isinstance(getattr(p, "loop_sim3_list", None), _HookedLoopList):
            p.loop_sim3_list = list(p.loop_sim3_list)

    # ---------------------------------------------------------------- seams
    def before_chunk(self, range_1, chunk_idx, range_2, is_loop) -> None:
        if is_loop or range_2 is not None or chunk_idx is None or range_1 is None:
            return
        self.announce_chunk(chunk_idx, int(range_1[0]), int(range_1[1]))

    def chunk_store(self) -> ChunkStore | MemoryChunkStore:
        """Chunk files of the run, or VGGT-Long's in-memory ``temp_storage`` when the host
        keeps chunks there (``config['Model']['temp_files_location'] == 'cpu_memory'``)."""
        if self._store is None:
            p = self.pipeline
            storage = getattr(p, "temp_storage", None)
            if getattr(p, "temp_files_location", "disk") == "cpu_memory" and isinstance(storage, dict):
                self._store = MemoryChunkStore(lambda i: storage[f"chunk_{i}"], p.chunk_indices, capacity=2,
                                               name="VGGT-Long temp_storage")
            else:
                self._store = ChunkStore(p.result_unaligned_dir, p.chunk_indices, capacity=2)
        return self._store

    def make_overlap(self, chunk_a, chunk_b) -> Overlap:
        """The last/first ``overlap`` frames, with the host's confidence threshold
        ``0.1 * min(median(conf1), median(conf2))`` and the chunks' masks ANDed."""
        return Overlap.between(chunk_a, chunk_b, int(self.pipeline.overlap), conf_threshold_rule)

    def _expected_loops(self) -> int:
        p = self.pipeline
        if not getattr(p, "loop_enable", False):
            return 0
        return len(getattr(p, "loop_predict_list", None) or [])

    def maybe_finish_sequential(self, lst: list) -> None:
        """After the last sequential pair: fire ``post_sequential_alignment`` once, or, when
        the run has loop chunks, leave it to the last loop edge (:meth:`maybe_finish_loops`)."""
        indices = getattr(self.pipeline, "chunk_indices", None)
        if self._finished or indices is None or len(lst) != len(indices) - 1:
            return
        self._finished = True
        if self._expected_loops() > 0:
            self._deferred = True
            return
        replacement = self.sequential_replacements(list(lst))
        for i, srt in enumerate((replacement or [])[:len(lst)]):
            list.__setitem__(lst, i, srt)

    def on_loop_entry(self, loop_index: int, entry: Any) -> Any:
        """One ``loop_sim3_list.append``: chunk data for ``post_loop_alignment``, then the hook."""
        p = self.pipeline
        self.loop_record(loop_index, entry)
        if not self.att.pm.hook.post_loop_alignment.get_hookimpls():
            return entry
        try:
            item, predictions = p.loop_predict_list[loop_index]
            frames = list(range(*item[1])) + list(range(*item[3]))
            loop_chunk = ChunkPrediction.from_vggt_long(predictions, frames, validate=False)
            chunk_a, chunk_b, ov_a, ov_b = self.loop_overlaps(entry, item, loop_chunk, conf_threshold_rule)
        except Exception as exc:  # noqa: BLE001 - a missing chunk must not stop the host
            log.warning("loop edge %d: chunk data unavailable (%s); keeping the host's transform", loop_index, exc)
            self.ledger.record_fallback("post_loop_alignment", loop_index, f"chunk data: {exc}")
            return entry
        return self.on_loop_aligned(loop_index, entry, chunk_a, chunk_b, loop_chunk, ov_a, ov_b, list(p.sim3_list))

    def maybe_finish_loops(self, loops: list) -> None:
        """After the last loop edge: ``post_sequential_alignment`` with every loop edge."""
        if not self._deferred or self._loops_done or len(loops) != self._expected_loops():
            return
        self._loops_done = True
        seq = self.pipeline.sim3_list
        replacement = self.sequential_replacements(list(seq), with_loops=True) or []
        n = len(seq)
        for i, srt in enumerate(replacement[:n]):
            list.__setitem__(seq, i, srt)
        for edge, srt in zip(self.loop_edges(), replacement[n:]):
            k = edge.index
            if srt is not None:
                list.__setitem__(loops, k, (loops[k][0], loops[k][1], srt))
        self.drop_rejected(loops)


#: What :mod:`chunk_adapters.hosts.registry` lists for this host.
HOST_NAME = "VGGT-Long"
ADAPTER = VGGTLongAdapter
missing_attribute = missing_vggt_long_attribute
