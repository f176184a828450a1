"""Loop closure of the in-tree VGGT-Long loop, with the host's names and order: ``get_loop_pairs``
(frame pairs), loop chunks inferred from both places' frames before the sequential chunks
(``_tmp_results_loop/loop_{a0}_{a1}_{b0}_{b1}.npy``), each aligned to both chunks with the
module-global ``weighted_align_point_maps`` and combined by ``compute_sim3_ab`` (a into b) into
``loop_sim3_list``.  With ``align_fallback`` (realign) a loop chunk that cannot be aligned or
read is dropped with a warning instead of raising.
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from chunk_adapters.align.irls import conf_threshold_rule
from chunk_adapters.align.loop_closure import (compute_sim3_ab, loop_chunk_filename, process_loop_list,
                                               read_loop_closures, remove_duplicates)
from chunk_adapters.core.overlap import Overlap
from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.io.atomic import atomic_save_npy
from chunk_adapters.io.chunk_io import load_chunk_file

log = logging.getLogger(__name__)

__all__ = ["LoopClosureMixin"]


class LoopClosureMixin:
    """The loop-closure steps of the in-tree ``VGGT_Long``."""

    def get_loop_pairs(self) -> None:
        """Fill ``self.loop_list`` with frame pairs (see the module docstring for the sources)."""
        loop_cfg = self.config.get("Loop") or {}
        model = getattr(self, "model", None)
        if callable(getattr(model, "loop_pairs", None)):
            self.loop_list = [tuple(int(x) for x in p) for p in model.loop_pairs()]
        elif loop_cfg.get("loop_list") is not None:
            self.loop_list = [tuple(int(x) for x in p) for p in loop_cfg["loop_list"]]
        else:
            path = loop_cfg.get("loop_file") or os.path.join(self.output_dir, "loop_closures.txt")
            if not os.path.isfile(path):
                raise FileNotFoundError(f"loop_enable: no loop pairs (the model has no loop_pairs(), "
                                        f"config['Loop'] has no 'loop_list', and {path} does not exist)")
            self.loop_list = read_loop_closures(path)
        log.info("%d loop pairs", len(self.loop_list))

    def _infer_loop_chunks(self) -> None:
        items = process_loop_list(self.chunk_indices, self.loop_list, half_window=int(self.loop_chunk_size / 2))
        items = remove_duplicates(items)
        self.loop_predict_list = []
        for item in items:
            try:
                predictions = self.process_single_chunk(item[1], range_2=item[3], is_loop=True)
            except FileNotFoundError as exc:
                if not self.align_fallback:
                    raise
                log.warning("loop pair of chunks %d, %d skipped: %s", item[0], item[2], exc)
                continue
            self.loop_predict_list.append((item, predictions))

    def _process_loop_chunk(self, range_1: Any, range_2: Any) -> dict:
        """One loop chunk: inferred from both ranges' frames (or read back without a model)."""
        if range_2 is None:
            raise ValueError("a loop chunk needs range_2")
        paths = list(self.img_list[range_1[0]:range_1[1]]) + list(self.img_list[range_2[0]:range_2[1]])
        save_path = Path(self.result_loop_dir) / loop_chunk_filename(range_1, range_2)
        if self.model is None:
            if not save_path.is_file():
                raise FileNotFoundError(f"no model and no cached loop chunk file {save_path}")
            return load_chunk_file(save_path)
        predictions = dict(self.model.infer_chunk(paths))
        for key, val in predictions.items():
            if isinstance(val, np.ndarray) and key != "sim_meta" and val.ndim >= 1 and val.shape[0] == 1 \
                    and len(paths) != 1:
                predictions[key] = val[0]  # squeeze a batch axis, as the host does
        frames = list(range(*range_1)) + list(range(*range_2))
        ChunkPrediction.from_vggt_long(predictions, frames, validate=False).validate_structure()
        os.makedirs(self.result_loop_dir, exist_ok=True)
        atomic_save_npy(save_path, predictions)
        return predictions

    def _aligner(self):
        """``weighted_align_point_maps`` as the host's module holds it now (looked up at call
        time, as the host calls its star-imported global; a user may rebind it)."""
        for cls in type(self).__mro__:
            fn = getattr(sys.modules.get(cls.__module__), "weighted_align_point_maps", None)
            if callable(fn):
                return fn
        from chunk_adapters.align.irls import weighted_align_point_maps

        return weighted_align_point_maps

    def _align_loop_part(self, chunk_idx: int, chunk_range: Any, loop: dict, first: bool) -> tuple:
        """The loop chunk's part that shows ``chunk_range`` aligned into chunk ``chunk_idx``."""
        loop_chunk = ChunkPrediction.from_vggt_long(loop, validate=False)
        ov = Overlap.with_loop_chunk(self._chunk(chunk_idx), chunk_range, loop_chunk, first, conf_threshold_rule)
        s, R, t = self._aligner()(ov.points_a, ov.conf_a, ov.points_b, ov.conf_b, ov.mask,
                                  conf_threshold=ov.conf_threshold, config=self.config)
        Sim3.from_tuple((s, R, t))  # raises on a non-finite or non-positive result
        return s, R, t

    def _align_loops(self) -> None:
        """``loop_sim3_list`` from ``loop_predict_list`` (a into b per item)."""
        k = 0
        while k < len(self.loop_predict_list):
            item, loop = self.loop_predict_list[k]
            try:
                S_a = self._align_loop_part(item[0], item[1], loop, first=True)
                S_b = self._align_loop_part(item[2], item[3], loop, first=False)
            except Exception as exc:  # noqa: BLE001 - re-raised unless align_fallback
                if not self.align_fallback:
                    raise RuntimeError(f"aligning loop chunk {k} (chunks {item[0]}, {item[2]}) failed: {exc}") from exc
                log.warning("loop chunk %d (chunks %d, %d) dropped: alignment failed (%s)", k, item[0], item[2], exc)
                del self.loop_predict_list[k]
                continue
            self.loop_sim3_list.append((item[0], item[2], compute_sim3_ab(S_a, S_b)))
            k += 1
