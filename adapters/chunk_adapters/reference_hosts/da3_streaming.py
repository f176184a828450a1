"""A minimal in-tree DA3-Streaming-style loop, with the host's names, call order and files.

Written from ``da3_streaming/da3_streaming.py`` (ByteDance-Seed/Depth-Anything-3, commit
2c21ea8), so the adapter that patches the real ``DA3_Streaming`` is exercised on the same seams:

* ``run()`` lists images and calls ``process_long_sequence()``; chunking by
  ``get_chunk_indices()`` (VGGT-Long's rule);
* per chunk ``process_single_chunk(range_1, chunk_idx)`` calls
  ``self.model.inference(paths, ref_view_strategy=...)``, squeezes ``depth``, subtracts 1 from
  ``conf``, appends ``(range, extrinsics)`` (world-to-camera (N,3,4)) to ``all_camera_poses``,
  saves the ``Prediction`` as ``_tmp_results_unaligned/chunk_{i}.npy`` and returns it;
* pairs are aligned *as the chunks arrive* (after chunk i's inference, pair i-1): both chunks
  unprojected (:func:`~chunk_adapters.align.da3.depth_to_points`), the last / first ``overlap``
  frames, ``self.align_2pcds(...)`` (threshold ``0.1 * min median conf``; for ``scale+se3``
  the depth scale first), the result appended to ``self.sim3_list``;
* ``accumulate_sim3_transforms``, then ``save_camera_poses()``: ``camera_poses.txt`` (16
  numbers, camera-to-world, rotation renormalised; an overlap frame takes the later chunk's
  pose, as the host skips the last ``overlap`` frames of every chunk but the last) and
  ``intrinsic.txt``.

Differences, on purpose: no loop closure (the host's needs its SALAD loop detector; the config
must say ``loop_enable: False``) and no point-cloud files; with ``model=None`` the chunks come
from ``chunk_source(i)`` or the cached files in ``unaligned_dir`` and nothing is written there
(how ``vggt-align realign --host da3-streaming`` re-runs a cached run); the RANSAC subsample of
the depth scale draws from ``self.rng`` (``np.random.RandomState(seed)``), where the host
draws from numpy's unseeded global generator.
"""

from __future__ import annotations

import copy
import logging
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from chunk_adapters.align.da3 import align_2pcds, chunk_from_da3, da3_config_from_host
from chunk_adapters.core.chunking import chunk_windows
from chunk_adapters.core.overlap import Overlap
from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.sim3 import Sim3, accumulate_sim3_transforms
from chunk_adapters.io.chunk_io import chunk_path
from chunk_adapters.io.da3_cache import load_da3_chunk_file, save_da3_chunk_file
from chunk_adapters.io.pose_io import write_intrinsics, write_poses

log = logging.getLogger(__name__)

__all__ = ["DA3_Streaming"]


class DA3_Streaming:  # noqa: N801 - the host's class name
    """In-tree DA3-Streaming-style pipeline.

    :param image_dir: folder of ``*.png``/``*.jpg`` frames, or None with ``img_list``.
    :param save_dir: output folder.
    :param config: DA3-Streaming config dict (:func:`chunk_adapters.align.da3.default_config`).
    :param model: an object with ``inference(image_paths, ref_view_strategy=...) -> Prediction``
        (raw ``conf``, as ``DepthAnything3``), or None to read cached chunks.
    :param img_list: image paths instead of listing ``image_dir``.
    :param unaligned_dir: where chunk files live (default ``save_dir/_tmp_results_unaligned``).
    :param chunk_source: ``chunk_source(i) -> Prediction`` (cached, ``conf`` already minus 1)
        used instead of the files when ``model`` is None.
    :param seed: seed of :attr:`rng` (RANSAC's subsample in the depth scale).
    """

    def __init__(self, image_dir: str | os.PathLike | None, save_dir: str | os.PathLike, config: dict,
                 model: Any = None, img_list: Sequence[str] | None = None,
                 unaligned_dir: str | os.PathLike | None = None, chunk_source: Callable[[int], Any] | None = None,
                 seed: int = 0):
        if not isinstance(config, dict) or not isinstance(config.get("Model"), dict):
            raise ValueError("config: expected a DA3-Streaming config dict with a 'Model' section")
        self.config = copy.deepcopy(config)
        self.settings = da3_config_from_host(self.config)       # validates every alignment key
        if self.settings.loop_enable:
            raise ValueError("config['Model']['loop_enable']: the in-tree DA3-Streaming loop has no loop closure "
                             "(the host's needs its SALAD loop detector); set it False")
        self.chunk_size = int(self.settings.chunk_size)
        self.overlap = int(self.settings.overlap)
        self.overlap_s = 0
        self.overlap_e = self.overlap - self.overlap_s
        self.img_dir = None if image_dir is None else str(image_dir)
        self.img_list = None if img_list is None else list(img_list)
        self.output_dir = str(save_dir)
        self.result_unaligned_dir = str(unaligned_dir) if unaligned_dir else os.path.join(self.output_dir,
                                                                                          "_tmp_results_unaligned")
        os.makedirs(self.output_dir, exist_ok=True)
        self.model = model
        self.chunk_source = chunk_source
        self.rng = np.random.RandomState(int(seed))
        self.all_camera_poses: list = []
        self.all_camera_intrinsics: list = []
        self.chunk_indices: list[tuple[int, int]] | None = None
        self.loop_enable = False
        self.loop_list: list = []
        self.sim3_list: list = []
        self.loop_sim3_list: list = []
        self.loop_predict_list: list = []
        self.scale_info: list[dict] = []   # per pair: the depth scale of scale+se3 (depth_scale, quality, method)

    # ------------------------------------------------------------------ the host's steps
    def run(self) -> None:
        if self.img_list is None:
            if self.img_dir is None or not os.path.isdir(self.img_dir):
                raise FileNotFoundError(f"image folder not found: {self.img_dir}")
            self.img_list = sorted(str(p) for p in Path(self.img_dir).iterdir()
                                   if p.suffix.lower() in (".png", ".jpg"))
        if len(self.img_list) == 0:
            raise ValueError(f"[DIR EMPTY] No images found in {self.img_dir}!")
        self.process_long_sequence()

    def get_chunk_indices(self) -> tuple[list[tuple[int, int]], int]:
        indices = chunk_windows(len(self.img_list), self.chunk_size, self.overlap)
        return indices, len(indices)

    def process_single_chunk(self, range_1, chunk_idx=None, range_2=None, is_loop=False):
        if is_loop or range_2 is not None:
            raise ValueError("the in-tree DA3-Streaming loop infers no loop chunks")
        if chunk_idx is None:
            raise ValueError("chunk_idx must be provided when is_loop is False")
        start_idx, end_idx = range_1
        if self.model is None:
            predictions = (self.chunk_source(chunk_idx) if self.chunk_source is not None
                           else load_da3_chunk_file(chunk_path(self.result_unaligned_dir, chunk_idx)))
        else:
            predictions = self.model.inference(self.img_list[start_idx:end_idx],
                                               ref_view_strategy=self.config["Model"].get("ref_view_strategy",
                                                                                          "saddle_balanced"))
            predictions.depth = np.squeeze(predictions.depth)
            predictions.conf = predictions.conf - 1.0
            save_da3_chunk_file(chunk_path(self.result_unaligned_dir, chunk_idx), predictions)
        chunk_range = self.chunk_indices[chunk_idx]
        self.all_camera_poses.append((chunk_range, np.asarray(predictions.extrinsics)))
        self.all_camera_intrinsics.append((chunk_range, np.asarray(predictions.intrinsics)))
        return predictions

    def align_2pcds(self, point_map1, conf1, point_map2, conf2, chunk1_depth, chunk2_depth, chunk1_depth_conf,
                    chunk2_depth_conf):
        """The host's method: ``(s, R, t)`` mapping chunk b's points onto chunk a's (the depth
        confidences are the chunks' ``conf``, as the host passes them)."""
        T, info = align_2pcds(point_map1, conf1, point_map2, conf2, chunk1_depth, chunk2_depth, self.settings,
                              self.rng)
        self.scale_info.append(info)
        return T.as_tuple()

    def process_long_sequence(self) -> None:
        if self.overlap >= self.chunk_size:
            raise ValueError(f"[SETTING ERROR] Overlap ({self.overlap}) must be less than chunk size ({self.chunk_size})")
        self.chunk_indices, num_chunks = self.get_chunk_indices()
        log.info("Processing %d images in %d chunks of size %d with %d overlap", len(self.img_list), num_chunks,
                 self.chunk_size, self.overlap)
        scale_se3 = self.settings.align_method == "scale+se3"
        previous: ChunkPrediction | None = None
        for chunk_idx in range(len(self.chunk_indices)):
            predictions = self.process_single_chunk(self.chunk_indices[chunk_idx], chunk_idx=chunk_idx)
            current = chunk_from_da3(predictions, range(*self.chunk_indices[chunk_idx]))
            if chunk_idx > 0:
                ov = Overlap.between(previous, current, self.overlap)
                s, R, t = self.align_2pcds(ov.points_a, ov.conf_a, ov.points_b, ov.conf_b,
                                           ov.depth_a if scale_se3 else None, ov.depth_b if scale_se3 else None,
                                           ov.conf_a if scale_se3 else None, ov.conf_b if scale_se3 else None)
                Sim3.from_tuple((s, R, t))  # raises on a non-finite or non-positive result
                self.sim3_list.append((s, R, t))
            previous = current
        self.sim3_list = accumulate_sim3_transforms(self.sim3_list)
        self.save_camera_poses()

    # ------------------------------------------------------------------ outputs
    def camera_poses(self) -> np.ndarray:
        """(N,4,4) rigid camera-to-world poses in chunk 0's frame (chunk 0 units); an overlap
        frame takes the later chunk's pose."""
        poses = np.full((len(self.img_list), 4, 4), np.nan)
        for chunk_idx, (rng_, w2c) in enumerate(self.all_camera_poses):
            E = np.broadcast_to(np.eye(4), (len(w2c), 4, 4)).copy()
            E[:, :3, :] = np.asarray(w2c, dtype=np.float64)[:, :3, :4]
            S = Sim3() if chunk_idx == 0 else Sim3.from_tuple(self.sim3_list[chunk_idx - 1])
            poses[rng_[0]:rng_[1]] = S.apply_to_poses(np.linalg.inv(E))
        return poses

    def frame_intrinsics(self) -> np.ndarray:
        """(N,3,3) intrinsics per frame (pixels); an overlap frame takes the later chunk's."""
        K = np.full((len(self.img_list), 3, 3), np.nan, dtype=np.float32)
        for rng_, Ks in self.all_camera_intrinsics:
            K[rng_[0]:rng_[1]] = np.asarray(Ks)
        return K

    def save_camera_poses(self) -> Path:
        """``camera_poses.txt`` (16 numbers a line) and ``intrinsic.txt`` (``fx fy cx cy``)."""
        path = write_poses(os.path.join(self.output_dir, "camera_poses.txt"), self.camera_poses(), fmt="vggt_long")
        write_intrinsics(os.path.join(self.output_dir, "intrinsic.txt"), self.frame_intrinsics())
        return path

    def close(self) -> None:
        """Nothing to delete: the in-tree loop writes no aligned chunks or point clouds."""
