"""A minimal in-tree SwiftVGGT-style loop with the host's names, call order and data.

``SwiftVGGT(args, device, dtype)`` loads the model and images and chunks them
(``get_idx_list``); ``run()``: ``run_loop_detection`` (patch tokens of all frames once, the
loop items), ``run_temporal_chunks`` -> ``run_single_temporal_chunk(...)`` per chunk (world-to-
camera ``extrinsic``, depth aligned to the first chunk's intrinsics, points unprojected, the
overlap mask, module-level :func:`umeyama_sim3` appended to ``sim3_list`` before the chunk's
dict reaches ``temporal_chunk_list``), loop-centric chunks and ``get_sim3_for_loops``, the loop
optimiser, :func:`accumulate_sim3_transforms`, :func:`save_camera_poses`.

On purpose unlike the host: loop items come from the model's ``loop_pairs()`` or
``args.loop_list`` (no descriptors); the model is pluggable (protocol:
:class:`~chunk_adapters.sim.simulated_swift.SimulatedSwiftModel`); ``camera_poses.txt`` is
written rigid; the accumulated transforms are kept as ``aligned_sim3_list``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from chunk_adapters.align.posegraph import Sim3LoopOptimizer
from chunk_adapters.align.swift import (align_intrinsics_and_depth, apply_sim3_direct, overlap_mask, to_numpy,
                                        umeyama_sim3, unproject_depth_map_to_point_map)
from chunk_adapters.core.sim3 import Sim3, accumulate_sim3_transforms
from chunk_adapters.io.pose_io import write_intrinsics, write_poses
from chunk_adapters.reference_hosts.swiftvggt_loop_closure import SwiftLoopClosureMixin, compute_sim3_ij  # noqa: F401

log = logging.getLogger(__name__)

__all__ = [
    "SwiftVGGT", "Sim3LoopOptimizer", "make_args", "DEFAULT_ARGS",
    "align_intrinsics_and_depth", "unproject_depth_map_to_point_map", "overlap_mask", "umeyama_sim3",
    "accumulate_sim3_transforms", "apply_sim3_direct", "save_camera_poses", "compute_sim3_ij",
]

#: SwiftVGGT's command-line defaults (run.py), plus the in-tree ``min_overlap_pixels``.
DEFAULT_ARGS: dict[str, Any] = {
    "image_dir": None,
    "output_path": None,
    "ckpt": None,
    "save_points": False,
    "chunk_size": 75,
    "overlap_size": 30,
    "topk": 8,
    "similarity_threshold": 0.98,
    "neighbor_threshold": 100,
    "depth_diff_threshold": 0.2,
    "conf_threshold": 0.5,
    "loop_max_iteration": 1000,
    "loop_lambda_init": 1e-6,
    "point_conf_threshold": 0.75,
    "sampling_ratio": 0.15,
    "min_overlap_pixels": 20000,
}


def make_args(args: Any = None, **overrides: Any) -> argparse.Namespace:
    """SwiftVGGT's ``args`` namespace: defaults, then ``args`` (Namespace or mapping), then overrides."""
    values = dict(DEFAULT_ARGS)
    if args is not None:
        values.update(vars(args) if isinstance(args, argparse.Namespace) else dict(args))
    values.update(overrides)
    return argparse.Namespace(**values)


def _w2c_to_c2w(extrinsic: np.ndarray) -> np.ndarray:
    E = np.asarray(extrinsic, dtype=np.float64)
    w2c = np.tile(np.eye(4), (E.shape[0], 1, 1))
    w2c[:, :3, :4] = E[:, :3, :4]
    return np.linalg.inv(w2c)


def camera_poses_from_chunks(all_camera_extrinsics: Sequence, sim3_list: Sequence, num_imgs: int) -> np.ndarray:
    """(N,4,4) rigid camera-to-world poses in chunk 0's frame from per-chunk world-to-camera
    extrinsics and accumulated transforms; a frame in two chunks takes the later chunk's."""
    poses = np.full((int(num_imgs), 4, 4), np.nan)
    for chunk_idx, (rng, ext) in enumerate(all_camera_extrinsics):
        c2w = _w2c_to_c2w(ext)
        S = Sim3() if chunk_idx == 0 else Sim3.from_tuple(sim3_list[chunk_idx - 1])
        poses[int(rng[0]):int(rng[1])] = S.apply_to_poses(c2w)
    return poses


def frame_intrinsics(all_camera_intrinsics: Sequence, num_imgs: int) -> np.ndarray:
    """(N,3,3) intrinsics per frame from per-chunk ``(range, (F,3,3))`` entries (a frame in two
    chunks takes the later chunk's)."""
    first = np.asarray(all_camera_intrinsics[0][1])
    K = np.full((int(num_imgs), 3, 3), np.nan, dtype=np.result_type(first.dtype, np.float32))
    for rng, Ks in all_camera_intrinsics:
        K[int(rng[0]):int(rng[1])] = np.asarray(Ks)
    return K


def save_camera_poses(all_camera_extrinsics: Sequence, all_camera_intrinsics: Sequence, sim3_list: Sequence,
                      output_path: str | os.PathLike, num_imgs: int) -> Path:
    """Write ``camera_poses.txt`` (12 numbers per frame, camera-to-world ``[R | t]``, chunk 0's
    frame) and ``intrinsic.txt`` (``fx fy cx cy``) as SwiftVGGT does; poses rigid."""
    poses = camera_poses_from_chunks(all_camera_extrinsics, sim3_list, num_imgs)
    if not np.all(np.isfinite(poses)):
        missing = np.where(~np.isfinite(poses).all(axis=(1, 2)))[0]
        raise RuntimeError(f"{len(missing)} frames have no pose (first: {missing[0]})")
    out = Path(output_path)
    out.mkdir(parents=True, exist_ok=True)
    path = write_poses(out / "camera_poses.txt", poses, fmt="kitti")
    write_intrinsics(out / "intrinsic.txt", frame_intrinsics(all_camera_intrinsics, num_imgs))
    return path


def _no_grad():
    try:
        import torch
    except ImportError:
        return contextlib.nullcontext()
    return torch.no_grad()


def _concat(parts: list) -> Any:
    if parts and hasattr(parts[0], "detach"):
        import torch

        return torch.cat(parts, dim=0)
    return np.concatenate(parts, axis=0)


# --------------------------------------------------------------------------- the loop
class SwiftVGGT(SwiftLoopClosureMixin):
    """In-tree SwiftVGGT-style pipeline.

    :param args: SwiftVGGT's argument namespace (or a mapping); see :data:`DEFAULT_ARGS`.
        ``output_path`` is required; ``image_dir`` unless ``image_paths`` is given.
    :param device: kept for the host's signature (``'cpu'``).
    :param dtype: kept for the host's signature.
    :param model: a model object following :class:`~chunk_adapters.sim.simulated_swift.SimulatedSwiftModel`'s protocol, or a
        zero-argument factory returning one.
    :param image_paths: image paths to use instead of listing ``args.image_dir``.
    """

    def __init__(self, args: Any, device: str = "cpu", dtype: Any = None, model: Any = None,
                 image_paths: Sequence[str] | None = None):
        self.args = make_args(args)
        self.device = device
        self.dtype = dtype
        cs, ov = int(self.args.chunk_size), int(self.args.overlap_size)
        if cs < 2:
            raise ValueError(f"args.chunk_size must be >= 2, got {cs}")
        if not 1 <= ov < cs:
            raise ValueError(f"args.overlap_size ({ov}) must be in [1, chunk_size={cs}) (pairs are aligned on it)")
        if self.args.output_path is None:
            raise ValueError("args.output_path is required")
        self.load_model(model)
        self.load_images(self.args.image_dir, image_paths)
        self.num_chunks, self.chunk_list = self.get_idx_list(cs, ov)
        self.loop_optimizer = Sim3LoopOptimizer(self.args)
        self.camera_extrinsics: list = []
        self.camera_intrinsics: list = []
        self.temporal_chunk_list: list = []
        self.sim3_list: list = []
        self.loop_prediction_list: list = []
        self.loop_sim3_list: list = []
        self.aligned_sim3_list: list | None = None

    # ------------------------------------------------------------------ setup
    def load_model(self, model: Any = None) -> None:
        if model is None:
            raise ValueError("the in-tree SwiftVGGT needs a model (e.g. SimulatedSwiftModel(SimulatedModel(gt)))")
        if callable(model) and not hasattr(model, "infer_temporal_chunk"):
            model = model()
        for name in ("load_images", "patch_tokens", "infer_temporal_chunk"):
            if not callable(getattr(model, name, None)):
                raise TypeError(f"model {type(model).__name__} lacks '{name}()' (see SimulatedSwiftModel)")
        self.model = model

    def load_images(self, image_dir: str | os.PathLike | None, image_paths: Sequence[str] | None = None) -> None:
        if image_paths is None:
            if image_dir is None or not os.path.isdir(image_dir):
                raise FileNotFoundError(f"image folder not found: {image_dir}")
            image_paths = sorted(str(p) for p in Path(image_dir).iterdir()
                                 if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
        self.image_paths = list(image_paths)
        if not self.image_paths:
            raise ValueError(f"no images found in {image_dir}")
        images = np.asarray(self.model.load_images(self.image_paths), dtype=np.float32)
        if images.ndim != 4 or images.shape[0] != len(self.image_paths) or images.shape[1] != 3:
            raise ValueError(f"model.load_images returned shape {images.shape}, expected ({len(self.image_paths)},3,H,W)")
        try:
            import torch

            self.vgg_input = torch.from_numpy(images)
        except ImportError:  # torch is optional: SGIA and the simulated model need only numpy
            self.vgg_input = images

    def get_idx_list(self, chunk_size: int, overlap_size: int):
        """``(num_chunks, [[start, end], ...])``: SwiftVGGT's chunking (the last chunk ends at N)."""
        n = len(self.image_paths)
        step = chunk_size - overlap_size
        idx_list = []
        for start_idx in range(0, n, step):
            end_idx = min(start_idx + chunk_size, n)
            idx_list.append([start_idx, end_idx])
            if end_idx == n:
                break
        return len(idx_list), idx_list

    # ------------------------------------------------------------------ the host's steps
    def run_loop_detection(self, args: Any):
        """Patch tokens of every frame, once, in batches of 64, and the loop items
        (:meth:`~chunk_adapters.reference_hosts.swiftvggt_loop_closure.SwiftLoopClosureMixin.detect_loops`)."""
        parts = []
        n = len(self.image_paths)
        for start in range(0, n, 64):
            end = min(start + 64, n)
            parts.append(self.model.patch_tokens(self.vgg_input[start:end], range(start, end)))
        return _concat(parts), self.detect_loops(args)

    def run_single_temporal_chunk(self, patch_tokens_chunk, images_chunk, chunk_idx, start_idx, end_idx):
        prediction_chunk = self.model.infer_temporal_chunk(patch_tokens_chunk, images_chunk)
        extrinsic = to_numpy(prediction_chunk["extrinsic"]).squeeze(0).astype(np.float32)
        intrinsic = to_numpy(prediction_chunk["intrinsic"]).squeeze(0).astype(np.float32)
        depth_map = to_numpy(prediction_chunk["depth"]).squeeze(0).astype(np.float32)
        depth_conf = to_numpy(prediction_chunk["depth_conf"]).squeeze(0).astype(np.float32)
        del prediction_chunk
        if depth_map.ndim == 4:
            depth_map = depth_map[..., 0]

        if chunk_idx == 0:
            self.intrinsic_ref = intrinsic[0]
        intrinsic, depth_map = align_intrinsics_and_depth(intrinsic, self.intrinsic_ref, depth_map)
        points_3d = unproject_depth_map_to_point_map(depth_map[..., None], extrinsic, intrinsic)

        if chunk_idx != 0:
            prev = self.temporal_chunk_list[-1][1]
            cut = self.args.chunk_size - self.args.overlap_size
            ov = self.args.overlap_size
            mask = overlap_mask(prev["depth_map"][cut:], prev["depth_conf"][cut:], depth_map[:ov], depth_conf[:ov],
                                self.args.depth_diff_threshold, self.args.conf_threshold,
                                int(getattr(self.args, "min_overlap_pixels", 20000)))
            prev_overlap = prev["points_3d"][cut:][mask]
            cur_overlap = points_3d[:ov][mask]
            try:
                s, R, t = umeyama_sim3(cur_overlap, prev_overlap)
            except ValueError as exc:
                raise RuntimeError(f"chunk {chunk_idx}: cannot align on the overlap ({int(mask.sum())} pixels "
                                   f"selected): {exc}") from None
            self.sim3_list.append((s, R, t))

        prediction_chunk = {"extrinsic": extrinsic, "intrinsic": intrinsic, "depth_map": depth_map,
                            "depth_conf": depth_conf, "points_3d": points_3d}
        self.camera_extrinsics.append((self.chunk_list[chunk_idx], extrinsic))
        self.camera_intrinsics.append((self.chunk_list[chunk_idx], intrinsic))
        self.temporal_chunk_list.append(((start_idx, end_idx), prediction_chunk))

    def run_temporal_chunks(self, patch_tokens) -> None:
        for chunk_idx in range(self.num_chunks):
            start_idx, end_idx = self.chunk_list[chunk_idx]
            log.debug("chunk %d/%d: images %d to %d", chunk_idx + 1, self.num_chunks, start_idx, end_idx - 1)
            patch_tokens_chunk = patch_tokens[start_idx:end_idx]
            images_chunk = self.vgg_input[start_idx:end_idx]
            self.run_single_temporal_chunk(patch_tokens_chunk, images_chunk, chunk_idx, start_idx, end_idx)

    def run(self) -> None:
        with _no_grad():  # SwiftVGGT's run() is @torch.no_grad()
            self._run()

    def _run(self) -> None:
        patch_tokens, loop_results = self.run_loop_detection(self.args)
        self.run_temporal_chunks(patch_tokens)
        self.run_loop_centric_chunks(patch_tokens, loop_results)
        self.get_sim3_for_loops()
        sim3_list = self.loop_optimizer.optimize(self.sim3_list, self.loop_sim3_list)
        sim3_list = accumulate_sim3_transforms(sim3_list)
        self.aligned_sim3_list = sim3_list
        save_camera_poses(self.camera_extrinsics, self.camera_intrinsics, sim3_list, self.args.output_path,
                          num_imgs=len(self.image_paths))

    # ------------------------------------------------------------------ results
    def camera_poses(self) -> np.ndarray:
        """(N,4,4) rigid camera-to-world poses in chunk 0's frame (after :meth:`run`)."""
        if self.aligned_sim3_list is None:
            raise RuntimeError("run() first")
        return camera_poses_from_chunks(self.camera_extrinsics, self.aligned_sim3_list, len(self.image_paths))

    def frame_intrinsics(self) -> np.ndarray:
        """(N,3,3) intrinsics per frame, pixels (the depth-aligned reference intrinsics)."""
        return frame_intrinsics(self.camera_intrinsics, len(self.image_paths))

    def chunk_windows(self) -> list[tuple[int, int]]:
        return [(int(a), int(b)) for a, b in self.chunk_list]
