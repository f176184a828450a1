"""Loop closure of the in-tree SwiftVGGT loop (a mixin of
:class:`chunk_adapters.reference_hosts.swiftvggt.SwiftVGGT`), with the host's names and order:

* ``run_loop_detection(args)`` returns ``(patch_tokens, loop_results)``; SwiftVGGT finds
  loops from its own DINO tokens, the in-tree loop takes the model's ``loop_pairs()``
  (the simulator's ground-truth revisits) or ``args.loop_list``, then
  ``process_loop_list(chunk_list, loop_list, half_window=10)`` and ``remove_duplicates``;
* after the temporal chunks, ``run_loop_centric_chunks(patch_tokens, loop_results)``: per
  item the tokens and images of both ranges, concatenated, through
  ``run_single_loop_centric_chunks`` (the model, depth aligned to the first chunk's
  intrinsics, points unprojected) into ``loop_prediction_list``;
* ``get_sim3_for_loops()``: per item ``get_sim3_for_single_loop`` aligns the loop chunk's
  first part to chunk i and its last part to chunk j (masked Umeyama, the host's mask:
  depths within ``2 * depth_diff_threshold``, confidences above ``conf_threshold`` times
  their frame's mean), ``compute_sim3_ij`` composes them (i into j) and
  ``(i, j, (s, R, t))`` goes to ``loop_sim3_list``;
* then ``run()`` calls ``self.loop_optimizer.optimize(self.sim3_list, self.loop_sim3_list)``.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from chunk_adapters.align.loop_closure import compute_sim3_ab, process_loop_list, remove_duplicates
from chunk_adapters.align.swift import (align_intrinsics_and_depth, to_numpy, umeyama_sim3,
                                        unproject_depth_map_to_point_map)

log = logging.getLogger(__name__)

__all__ = ["SwiftLoopClosureMixin", "compute_sim3_ij"]

#: SwiftVGGT's name for the composition (same rule as VGGT-Long's ``compute_sim3_ab``).
compute_sim3_ij = compute_sim3_ab


def _concat(parts: list) -> Any:
    if parts and hasattr(parts[0], "detach"):
        import torch

        return torch.cat(parts, dim=0)
    return np.concatenate(parts, axis=0)


class SwiftLoopClosureMixin:
    """The loop-closure steps of the in-tree ``SwiftVGGT``."""

    def detect_loops(self, args: Any) -> list:
        """Loop items ``(chunk_i, range_i, chunk_j, range_j)`` for this run."""
        pairs = None
        for src in (self.model, getattr(self.model, "sim", None)):
            if src is not None and callable(getattr(src, "loop_pairs", None)):
                pairs = list(src.loop_pairs())
                break
        if pairs is None:
            pairs = list(getattr(args, "loop_list", None) or [])
        if not pairs:
            return []
        items = remove_duplicates(process_loop_list(self.chunk_list, pairs, half_window=10))
        log.info("%d loop pairs -> %d loop-centric chunks", len(pairs), len(items))
        return items

    def run_single_loop_centric_chunks(self, patch_tokens_chunk, images_chunk, item) -> None:
        prediction_chunk = self.model.infer_temporal_chunk(patch_tokens_chunk, images_chunk)
        extrinsic = to_numpy(prediction_chunk["extrinsic"]).squeeze(0).astype(np.float32)
        intrinsic = to_numpy(prediction_chunk["intrinsic"]).squeeze(0).astype(np.float32)
        depth_map = to_numpy(prediction_chunk["depth"]).squeeze(0).astype(np.float32)
        depth_conf = to_numpy(prediction_chunk["depth_conf"]).squeeze(0).astype(np.float32)
        if depth_map.ndim == 4:
            depth_map = depth_map[..., 0]
        intrinsic, depth_map = align_intrinsics_and_depth(intrinsic, self.intrinsic_ref, depth_map)
        points_3d = unproject_depth_map_to_point_map(depth_map[..., None], extrinsic, intrinsic)
        self.loop_prediction_list.append((item, {"extrinsic": extrinsic, "intrinsic": intrinsic, "depth_map": depth_map,
                                                 "depth_conf": depth_conf, "points_3d": points_3d}))

    def run_loop_centric_chunks(self, patch_tokens, loop_results) -> None:
        for item in loop_results:
            (s1, e1), (s2, e2) = item[1], item[3]
            tokens = _concat([patch_tokens[s1:e1], patch_tokens[s2:e2]])
            images = _concat([self.vgg_input[s1:e1], self.vgg_input[s2:e2]])
            self.run_single_loop_centric_chunks(tokens, images, item)

    def get_sim3_for_single_loop(self, chunk_idx, chunk_range, predictions, target) -> tuple:
        n = int(chunk_range[1]) - int(chunk_range[0])
        sl = slice(None, n) if target is False else slice(-n, None)
        pts_loop, depth_loop, conf_loop = (predictions[k][sl] for k in ("points_3d", "depth_map", "depth_conf"))
        begin = int(chunk_range[0]) - int(self.chunk_list[chunk_idx][0])
        data = self.temporal_chunk_list[chunk_idx][1]
        pts, depth, conf = (data[k][begin:begin + n] for k in ("points_3d", "depth_map", "depth_conf"))
        thr = float(self.args.conf_threshold)
        mask = (np.abs(depth_loop - depth) < float(self.args.depth_diff_threshold) * 2) \
            & (conf_loop > conf_loop.mean(axis=(1, 2), keepdims=True) * thr) \
            & (conf > conf.mean(axis=(1, 2), keepdims=True) * thr)
        try:
            return umeyama_sim3(pts_loop[mask], pts[mask])
        except ValueError as exc:
            raise RuntimeError(f"loop chunk for chunk {chunk_idx}: cannot align ({int(mask.sum())} pixels "
                               f"selected): {exc}") from None

    def get_sim3_for_loops(self) -> None:
        for item, predictions in self.loop_prediction_list:
            S_i = self.get_sim3_for_single_loop(item[0], item[1], predictions, target=False)
            S_j = self.get_sim3_for_single_loop(item[2], item[3], predictions, target=True)
            self.loop_sim3_list.append((item[0], item[2], compute_sim3_ij(S_i, S_j)))
