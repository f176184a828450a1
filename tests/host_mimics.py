"""Test mimics of the real hosts: VGGT-Long's ``VGGT_Long`` and SwiftVGGT's ``SwiftVGGT``.

Written here (not copied) from the public sources (DengKaiCQ/VGGT-Long ``vggt_long.py``
with its ``base_models`` model adapters; Jho-Yonsei/SwiftVGGT ``swiftvggt.py``), keeping
exactly what an adapter can see or touch: class, method and attribute names, their call
order, argument lists, the module globals the hosts call through (VGGT-Long's
``weighted_align_point_maps``, ``process_loop_list``, ``compute_sim3_ab``,
``accumulate_sim3_transforms``; SwiftVGGT's ``umeyama_sim3``, ``compute_sim3_ij``,
``accumulate_sim3_transforms``, ``save_camera_poses``), the data layouts (torch tensors
with a batch axis from the models, squeezed to numpy; chunk files or ``temp_storage``;
world-to-camera (F,3,4) extrinsics in SwiftVGGT) and the output files.

The hosts' numerics are the mimics' own, not the library's: VGGT-Long's alignment is the
benchmark's straightforward reference code (``benchmarks/irls_reference.py``: per-frame masks,
centred copies, the numpy or the float32 numba path by ``align_method``); SwiftVGGT's depth
alignment, unprojection, Umeyama and both hosts' accumulation are written below.  So the
in-tree loops can be checked against them (tests/test_host_reference.py).

What is simplified, because no adapter reaches it: image loading (images are virtual
paths / rendered frames; SwiftVGGT's rendered frames carry their frame number in pixel
(0, 0) of channel 0 so that the mimic VGGT knows which frames it sees), loop *detection*
(the loop list is given in the config / args), the loop optimiser (it records its inputs
and returns the sequential transforms unchanged), plots, point clouds and printing.

Both model stand-ins predict with the simulated VGGT
(:class:`chunk_adapters.sim.model.SimulatedModel`) and hold a small torch module with a
LayerNorm, which is what a TTA plugin must find: ``pipeline.model.model`` (VGGT-Long,
created only by ``load()`` inside ``run()``) or ``pipeline.model`` (SwiftVGGT).
"""

from __future__ import annotations

import bisect
import glob
import os
import sys
from argparse import Namespace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from chunk_adapters.core.sim3 import Sim3

_BENCH = str(Path(__file__).resolve().parents[1] / "benchmarks")
if _BENCH not in sys.path:
    sys.path.insert(0, _BENCH)
import irls_reference  # noqa: E402 - benchmarks/: the host's alignment as straightforward reference code

# Every call of the module-level alignment functions, for the tests: (function, n_points or shape).
CALLS: list = []


# =========================================================================== shared pieces
class TinyNormNet(nn.Module):
    """The 'torch VGGT' of the mimics: a LayerNorm and a linear layer (what TTA adapts)."""

    def __init__(self):
        super().__init__()
        self.norm = nn.LayerNorm(4)
        self.head = nn.Linear(4, 4)

    def forward(self, x):  # pragma: no cover - never called by the mimics
        return self.head(self.norm(x))


def accumulate_sim3_transforms(transforms):
    """Both hosts' chaining: entry i (chunk i+1 -> chunk i) becomes chunk i+1 -> chunk 0."""
    out = []
    for s_n, R_n, t_n in transforms:
        if not out:
            out.append((s_n, R_n, t_n))
            continue
        s_c, R_c, t_c = out[-1]
        out.append((s_c * s_n, R_c @ R_n, s_c * (R_c @ t_n) + t_c))
    return out


def remove_duplicates(data_list):
    """Drop loop items within one chunk and repeated chunk pairs (both hosts do this)."""
    seen, result = set(), []
    for item in data_list:
        if item[0] == item[2]:
            continue
        key = (item[0], item[2])
        if key not in seen:
            seen.add(key)
            result.append(item)
    return result


def _frame_range(chunk, idx, half_window):
    begin, end = chunk
    if idx - half_window < begin:
        return (begin, min(end, begin + 2 * half_window))
    if idx + half_window > end:
        return (max(begin, end - 2 * half_window), end)
    return (idx - half_window, idx + half_window)


def process_loop_list(chunk_index, loop_list, half_window=10):
    """Loop frame pairs -> ``(chunk_idx_1, range_1, chunk_idx_2, range_2)`` items."""
    starts = [c[0] for c in chunk_index]
    out = []
    for idx1, idx2 in loop_list:
        c1 = bisect.bisect_right(starts, idx1) - 1
        c2 = bisect.bisect_right(starts, idx2) - 1
        out.append((c1, _frame_range(chunk_index[c1], idx1, half_window),
                    c2, _frame_range(chunk_index[c2], idx2, half_window)))
    return out


def _compose_loop(S_a, S_b):
    """S_b o S_a^{-1}: with S_a: loop chunk -> a and S_b: loop chunk -> b, maps a into b."""
    Ta, Tb = Sim3.from_tuple(S_a), Sim3.from_tuple(S_b)
    return Tb.compose(Ta.inverse()).as_tuple()


def compute_sim3_ab(S_a, S_b):
    CALLS.append(("compute_sim3_ab", None))
    return _compose_loop(S_a, S_b)


def compute_sim3_ij(S_i, S_j):
    CALLS.append(("compute_sim3_ij", None))
    return _compose_loop(S_i, S_j)


class Sim3LoopOptimizer:
    """Records what it is given; returns a *new* list equal to the sequential transforms, or,
    with ``mimic_optimise`` in the config (VGGT-Long: ``config['Loop']``; SwiftVGGT: ``args``),
    the sequential transforms of a solved Sim(3) pose graph (our own,
    :func:`chunk_adapters.align.posegraph.optimize_pose_graph`: the hosts solve the same graph
    with pypose)."""

    def __init__(self, config):
        self.config = config
        self.inputs = []
        loop_cfg = config.get("Loop", {}) if isinstance(config, dict) else vars(config)
        self.solve = bool(loop_cfg.get("mimic_optimise", False))

    def sequential_to_absolute_poses(self, sim3_list):
        acc = accumulate_sim3_transforms(sim3_list)
        return torch.tensor(np.array([[0.0, 0.0, 0.0]] + [t for _, _, t in acc]))

    def optimize(self, sequential_transforms, loop_constraints, max_iterations=None, lambda_init=None):
        # the real signature (VGGT-Long loop_utils/sim3loop.py; SwiftVGGT's and DA3-Streaming's alike)
        sim3_list, loop_sim3_list = sequential_transforms, loop_constraints
        self.inputs.append(([tuple(x) for x in sim3_list], list(loop_sim3_list)))
        if self.solve and len(loop_sim3_list):
            from chunk_adapters.align.posegraph import optimize_pose_graph

            return optimize_pose_graph(sim3_list, loop_sim3_list).sequential
        return [(s, np.array(R), np.array(t)) for s, R, t in sim3_list]


# =========================================================================== VGGT-Long
def weighted_align_point_maps(point_map1, conf1, point_map2, conf2, mask, conf_threshold, config,
                              precompute_scale=None):
    """VGGT-Long's module-level aligner (point_map2 -> point_map1): per-frame masks, then the
    host's numpy or numba-path IRLS (``config['Model']['align_method']``), from the benchmark's
    straightforward reference code (not the library's vectorised one)."""
    c1, c2 = conf1, conf2
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        c1 = np.where(m, c1, -np.inf)
        c2 = np.where(m, c2, -np.inf)
    if precompute_scale is not None:
        point_map2 = point_map2 * precompute_scale
    s, R, t = irls_reference.align_point_maps(point_map1, c1, point_map2, c2, conf_threshold, config)
    CALLS.append(("weighted_align_point_maps", int(np.sum((c1 > conf_threshold) & (c2 > conf_threshold)))))
    return np.float64(s), np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)


class LoopDetector:
    """Stand-in for VGGT-Long's DINO loop detector: the loop list comes from the config."""

    def __init__(self, image_dir, output, config):
        self.config = config
        self.loop_list = []

    def run(self):
        self.loop_list = [tuple(x) for x in self.config["Loop"]["mimic_loop_list"]]

    def get_loop_list(self):
        return self.loop_list


class VGGTAdapter:
    """base_models.base_model.VGGTAdapter stand-in: ``load()`` creates ``.model``;
    ``infer_chunk(paths)`` returns batched torch tensors with camera-to-world ``extrinsic``."""

    def __init__(self, config, device="cpu"):
        self.config = config
        self.device = device
        self.model = None
        self.k = None
        self.update = True
        self.inferred = []

    def load(self):
        self.model = TinyNormNet()
        self.sim = self.config["Weights"]["VGGT"]          # the "weights": a SimulatedModel

    def infer_chunk(self, image_paths):
        if self.model is None:
            raise RuntimeError("VGGTAdapter.infer_chunk before load()")
        frames = [int(Path(p).stem) for p in image_paths]
        self.inferred.append(frames)
        d = self.sim.predict_chunk(frames)
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a))[None]  # noqa: E731 - batch axis
        return {"world_points": t(d["world_points"]), "world_points_conf": t(d["world_points_conf"]),
                "extrinsic": t(d["extrinsic"]), "intrinsic": t(d["intrinsic"]),
                "depth": t(d["depth"][..., None]), "depth_conf": t(d["depth_conf"]),
                "images": t(d["images"]), "mask": None}


def vggt_long_config(sim, chunk_size, overlap, loop_list=(), temp_files_location="disk", loop_chunk_size=6,
                     align_method="numba", using_sim3=True, optimise=False):
    """A VGGT-Long config dict (the keys the host reads, its defaults) for the mimic."""
    return {
        "Weights": {"model": "VGGT", "VGGT": sim},
        "Model": {"chunk_size": chunk_size, "overlap": overlap, "loop_enable": bool(loop_list), "useDBoW": False,
                  "delete_temp_files": False, "temp_files_location": temp_files_location,
                  "align_method": align_method, "using_sim3": using_sim3, "reference_frame_mid": False,
                  "loop_chunk_size": loop_chunk_size, "IRLS": {"delta": 0.1, "max_iters": 5, "tol": "1e-9"},
                  "Pointcloud_Save": {"conf_threshold_coef": 0.75, "sample_ratio": 0.015}},
        "Loop": {"mimic_loop_list": list(loop_list), "mimic_optimise": bool(optimise)},
    }


class VGGT_Long:  # noqa: N801 - the host's name
    def __init__(self, image_dir, save_dir, config):
        self.config = config
        self.chunk_size = self.config["Model"]["chunk_size"]
        self.overlap = self.config["Model"]["overlap"]
        self.conf_threshold = 1.5
        self.seed = 42
        self.device = "cpu"
        self.sky_mask = False
        self.useDBoW = self.config["Model"]["useDBoW"]
        self.img_dir = image_dir
        self.img_list = None
        self.output_dir = save_dir
        self.result_unaligned_dir = os.path.join(save_dir, "_tmp_results_unaligned")
        self.result_aligned_dir = os.path.join(save_dir, "_tmp_results_aligned")
        self.result_loop_dir = os.path.join(save_dir, "_tmp_results_loop")
        self.pcd_dir = os.path.join(save_dir, "pcd")
        for d in (self.result_unaligned_dir, self.result_aligned_dir, self.result_loop_dir, self.pcd_dir):
            os.makedirs(d, exist_ok=True)
        self.all_camera_poses = []
        self.all_camera_intrinsics = []
        self.delete_temp_files = self.config["Model"]["delete_temp_files"]
        self.temp_files_location = self.config["Model"]["temp_files_location"]
        self.temp_storage = {} if self.temp_files_location == "cpu_memory" else None
        if self.config["Weights"]["model"] == "VGGT":
            self.model = VGGTAdapter(self.config)
        else:
            raise ValueError(f"Unsupported model: {self.config['Weights']['model']}. ")
        self.skyseg_session = None
        self.chunk_indices = None
        self.loop_list = []
        self.loop_optimizer = Sim3LoopOptimizer(self.config)
        self.sim3_list = []
        self.loop_sim3_list = []
        self.loop_predict_list = []
        self.loop_enable = self.config["Model"]["loop_enable"]
        if self.loop_enable:
            self.loop_detector = LoopDetector(image_dir=image_dir, output=os.path.join(save_dir, "loop_closures.txt"),
                                              config=self.config)

    def get_loop_pairs(self):
        self.loop_detector.run()
        self.loop_list = self.loop_detector.get_loop_list()

    def process_single_chunk(self, range_1, chunk_idx=None, range_2=None, is_loop=False):
        start_idx, end_idx = range_1
        chunk_image_paths = self.img_list[start_idx:end_idx]
        if range_2 is not None:
            start_idx, end_idx = range_2
            chunk_image_paths += self.img_list[start_idx:end_idx]
        predictions = self.model.infer_chunk(chunk_image_paths)
        for key in predictions.keys():
            if isinstance(predictions[key], torch.Tensor):
                predictions[key] = predictions[key].cpu().numpy().squeeze(0)
        if self.temp_files_location == "cpu_memory":
            if is_loop:
                key = f"loop_{range_1[0]}_{range_1[1]}_{range_2[0]}_{range_2[1]}"
            else:
                if chunk_idx is None:
                    raise ValueError("chunk_idx must be provided when is_loop is False")
                key = f"chunk_{chunk_idx}"
            if not is_loop and range_2 is None:
                chunk_range = self.chunk_indices[chunk_idx]
                self.all_camera_poses.append((chunk_range, predictions["extrinsic"]))
                self.all_camera_intrinsics.append((chunk_range, predictions["intrinsic"]))
            self.temp_storage[key] = predictions
            return predictions if is_loop or range_2 is not None else None
        if is_loop:
            save_dir = self.result_loop_dir
            filename = f"loop_{range_1[0]}_{range_1[1]}_{range_2[0]}_{range_2[1]}.npy"
        else:
            if chunk_idx is None:
                raise ValueError("chunk_idx must be provided when is_loop is False")
            save_dir = self.result_unaligned_dir
            filename = f"chunk_{chunk_idx}.npy"
        if not is_loop and range_2 is None:
            chunk_range = self.chunk_indices[chunk_idx]
            self.all_camera_poses.append((chunk_range, predictions["extrinsic"]))
            self.all_camera_intrinsics.append((chunk_range, predictions["intrinsic"]))
        predictions["depth"] = np.squeeze(predictions["depth"])
        np.save(os.path.join(save_dir, filename), predictions)
        return predictions if is_loop or range_2 is not None else None

    def _chunk(self, i):
        if self.temp_files_location == "cpu_memory":
            return self.temp_storage[f"chunk_{i}"]
        return np.load(os.path.join(self.result_unaligned_dir, f"chunk_{i}.npy"), allow_pickle=True).item()

    def process_long_sequence(self):
        if self.overlap >= self.chunk_size:
            raise ValueError(f"[SETTING ERROR] Overlap ({self.overlap}) must be less than chunk size ({self.chunk_size})")
        if len(self.img_list) <= self.chunk_size:
            self.chunk_indices = [(0, len(self.img_list))]
        else:
            step = self.chunk_size - self.overlap
            num_chunks = (len(self.img_list) - self.overlap + step - 1) // step
            self.chunk_indices = [(i * step, min(i * step + self.chunk_size, len(self.img_list)))
                                  for i in range(num_chunks)]

        for chunk_idx in range(len(self.chunk_indices)):
            self.process_single_chunk(self.chunk_indices[chunk_idx], chunk_idx=chunk_idx)

        if self.loop_enable:
            loop_results = process_loop_list(self.chunk_indices, self.loop_list,
                                             half_window=int(self.config["Model"]["loop_chunk_size"] / 2))
            loop_results = remove_duplicates(loop_results)
            for item in loop_results:
                single_chunk_predictions = self.process_single_chunk(item[1], range_2=item[3], is_loop=True)
                self.loop_predict_list.append((item, single_chunk_predictions))

        del self.model  # Save GPU Memory

        for chunk_idx in range(len(self.chunk_indices) - 1):
            chunk_data1 = self._chunk(chunk_idx)
            chunk_data2 = self._chunk(chunk_idx + 1)
            point_map1 = chunk_data1["world_points"][-self.overlap:]
            point_map2 = chunk_data2["world_points"][:self.overlap]
            conf1 = chunk_data1["world_points_conf"][-self.overlap:]
            conf2 = chunk_data2["world_points_conf"][:self.overlap]
            mask = None
            if chunk_data1["mask"] is not None:
                mask = chunk_data1["mask"][-self.overlap:].squeeze() & chunk_data2["mask"][:self.overlap].squeeze()
            conf_threshold = min(np.median(conf1), np.median(conf2)) * 0.1
            s, R, t = weighted_align_point_maps(point_map1, conf1, point_map2, conf2, mask,
                                                conf_threshold=conf_threshold, config=self.config,
                                                precompute_scale=None)
            self.sim3_list.append((s, R, t))

        if self.loop_enable:
            for item in self.loop_predict_list:
                chunk_idx_a, chunk_a_range = item[0][0], item[0][1]
                chunk_idx_b, chunk_b_range = item[0][2], item[0][3]
                point_map_loop = item[1]["world_points"][:chunk_a_range[1] - chunk_a_range[0]]
                conf_loop = item[1]["world_points_conf"][:chunk_a_range[1] - chunk_a_range[0]]
                a0 = chunk_a_range[0] - self.chunk_indices[chunk_idx_a][0]
                a1 = a0 + chunk_a_range[1] - chunk_a_range[0]
                chunk_data_a = self._chunk(chunk_idx_a)
                point_map_a = chunk_data_a["world_points"][a0:a1]
                conf_a = chunk_data_a["world_points_conf"][a0:a1]
                conf_threshold = min(np.median(conf_a), np.median(conf_loop)) * 0.1
                s_a, R_a, t_a = weighted_align_point_maps(point_map_a, conf_a, point_map_loop, conf_loop, None,
                                                          conf_threshold=conf_threshold, config=self.config,
                                                          precompute_scale=None)
                point_map_loop = item[1]["world_points"][-chunk_b_range[1] + chunk_b_range[0]:]
                conf_loop = item[1]["world_points_conf"][-chunk_b_range[1] + chunk_b_range[0]:]
                b0 = chunk_b_range[0] - self.chunk_indices[chunk_idx_b][0]
                b1 = b0 + chunk_b_range[1] - chunk_b_range[0]
                chunk_data_b = self._chunk(chunk_idx_b)
                point_map_b = chunk_data_b["world_points"][b0:b1]
                conf_b = chunk_data_b["world_points_conf"][b0:b1]
                conf_threshold = min(np.median(conf_b), np.median(conf_loop)) * 0.1
                s_b, R_b, t_b = weighted_align_point_maps(point_map_b, conf_b, point_map_loop, conf_loop, None,
                                                          conf_threshold=conf_threshold, config=self.config,
                                                          precompute_scale=None)
                s_ab, R_ab, t_ab = compute_sim3_ab((s_a, R_a, t_a), (s_b, R_b, t_b))
                self.loop_sim3_list.append((chunk_idx_a, chunk_idx_b, (s_ab, R_ab, t_ab)))

        if self.loop_enable:
            self.loop_optimizer.sequential_to_absolute_poses(self.sim3_list)
            self.sim3_list = self.loop_optimizer.optimize(self.sim3_list, self.loop_sim3_list)
            self.loop_optimizer.sequential_to_absolute_poses(self.sim3_list)

        self.sim3_list = accumulate_sim3_transforms(self.sim3_list)
        for chunk_idx in range(len(self.chunk_indices) - 1):
            s, R, t = self.sim3_list[chunk_idx]
            chunk_data = self._chunk(chunk_idx + 1)
            chunk_data["world_points"] = apply_sim3_direct(chunk_data["world_points"], s, R, t)
            if self.temp_files_location == "cpu_memory":
                self.temp_storage[f"chunk_{chunk_idx + 1}"] = chunk_data
            else:
                np.save(os.path.join(self.result_aligned_dir, f"chunk_{chunk_idx + 1}.npy"), chunk_data)
        self.save_camera_poses()

    def run(self):
        self.img_list = sorted(glob.glob(os.path.join(self.img_dir, "*.jpg")) +
                               glob.glob(os.path.join(self.img_dir, "*.png")))
        if len(self.img_list) == 0:
            raise ValueError(f"[DIR EMPTY] No images found in {self.img_dir}!")
        if self.loop_enable:
            self.get_loop_pairs()
            del self.loop_detector
        self.model.load()
        self.process_long_sequence()

    def save_camera_poses(self):
        all_poses = [None] * len(self.img_list)
        first_chunk_range, first_chunk_extrinsics = self.all_camera_poses[0]
        for i, idx in enumerate(range(first_chunk_range[0], first_chunk_range[1])):
            all_poses[idx] = first_chunk_extrinsics[i]
        for chunk_idx in range(1, len(self.all_camera_poses)):
            chunk_range, chunk_extrinsics = self.all_camera_poses[chunk_idx]
            s, R, t = self.sim3_list[chunk_idx - 1]
            S = np.eye(4)
            S[:3, :3] = s * R
            S[:3, 3] = t
            for i, idx in enumerate(range(chunk_range[0], chunk_range[1])):
                transformed_c2w = S @ chunk_extrinsics[i]
                transformed_c2w[:3, :3] /= s
                all_poses[idx] = transformed_c2w
        with open(os.path.join(self.output_dir, "camera_poses.txt"), "w") as f:
            for pose in all_poses:
                f.write(" ".join(str(x) for x in pose.flatten()) + "\n")


# =========================================================================== SwiftVGGT
# SwiftVGGT's numerics, written here from its utils (chunk_utils, VGGT's geometry), independent of
# chunk_adapters.align.swift, so that the in-tree SwiftVGGT loop is checked against them.
def align_intrinsics_and_depth(Ks, K_ref, depths):
    """Each frame gets K_ref's focal lengths and principal point; its depth is scaled by the mean focal ratio."""
    depths_aligned = np.zeros_like(depths)
    Ks_aligned = np.zeros_like(Ks)
    for i in range(depths.shape[0]):
        scale_mean = 0.5 * (K_ref[0, 0] / Ks[i][0, 0] + K_ref[1, 1] / Ks[i][1, 1])
        K_new = Ks[i].copy()
        K_new[0, 0], K_new[1, 1], K_new[0, 2], K_new[1, 2] = K_ref[0, 0], K_ref[1, 1], K_ref[0, 2], K_ref[1, 2]
        Ks_aligned[i] = K_new
        depths_aligned[i] = depths[i] * scale_mean
    return Ks_aligned, depths_aligned


def unproject_depth_map_to_point_map(depth_map, extrinsics_cam, intrinsics_cam):
    """Frame by frame: camera points from pixel (u, v) = (column, row) and depth, then world = R^T (x - t)."""
    depth = np.asarray(depth_map)[..., 0] if np.asarray(depth_map).ndim == 4 else np.asarray(depth_map)
    out = []
    for d, E, K in zip(depth, extrinsics_cam, intrinsics_cam):
        H, W = d.shape
        u, v = np.meshgrid(np.arange(W), np.arange(H))
        x = (u - K[0, 2]) / K[0, 0] * d
        y = (v - K[1, 2]) / K[1, 1] * d
        cam = np.stack([x, y, d], axis=-1).reshape(-1, 3)
        R, t = E[:3, :3], E[:3, 3]
        out.append(((cam - t) @ R).reshape(H, W, 3))              # R^T (x - t), row vectors
    return np.stack(out).astype(np.float32)


def umeyama_sim3(X, Y, with_scale=True, weights=None):
    """SwiftVGGT's Umeyama: ``Y ~ s R X + t`` (weighted, reflection fixed, variance + 1e-12)."""
    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float)
    w = np.ones(len(X)) if weights is None else np.clip(np.asarray(weights, dtype=float).reshape(-1), 1e-12, None)
    w = w / np.sum(w)
    mu_x, mu_y = np.sum(X * w[:, None], axis=0), np.sum(Y * w[:, None], axis=0)
    Xc, Yc = X - mu_x, Y - mu_y
    U, D, Vt = np.linalg.svd((Xc * w[:, None]).T @ Yc)
    sgn = np.sign(np.linalg.det(Vt.T @ U.T))
    C = np.eye(3)
    C[-1, -1] = sgn
    R = Vt.T @ C @ U.T
    if with_scale:
        c = np.ones(3)
        c[-1] = sgn
        s = (D * c).sum() / (np.sum(w * np.sum(Xc ** 2, axis=1)) + 1e-12)
    else:
        s = 1.0
    return s, R, mu_y - s * (R @ mu_x)


def apply_sim3_direct(point_maps, s, R, t):
    return s * np.squeeze(np.matmul(R, point_maps[..., None]), -1) + t


def pose_encoding_to_extri_intri(pose_enc, image_size_hw):
    """Unpack the mimic VGGT's pose encoding (12 numbers of w2c [R|t], 9 of K)."""
    B, S = pose_enc.shape[:2]
    return pose_enc[..., :12].reshape(B, S, 3, 4), pose_enc[..., 12:21].reshape(B, S, 3, 3)


def save_camera_poses(all_camera_extrinsics, all_camera_intrinsics, sim3_list, output_path, num_imgs):
    """SwiftVGGT's writer: ``(S @ c2w)[:3]``, 12 numbers per line (scale stays in the rotation)."""
    all_poses = [None] * num_imgs
    rng0, ext0 = all_camera_extrinsics[0]
    for i, idx in enumerate(range(rng0[0], rng0[1])):
        w2c = np.eye(4)
        w2c[:3, :] = ext0[i]
        all_poses[idx] = np.linalg.inv(w2c)
    for chunk_idx in range(1, len(all_camera_extrinsics)):
        rng, ext = all_camera_extrinsics[chunk_idx]
        s, R, t = sim3_list[chunk_idx - 1]
        S = np.eye(4)
        S[:3, :3] = s * R
        S[:3, 3] = t
        for i, idx in enumerate(range(rng[0], rng[1])):
            w2c = np.eye(4)
            w2c[:3, :] = ext[i]
            all_poses[idx] = S @ np.linalg.inv(w2c)
    with open(os.path.join(output_path, "camera_poses.txt"), "w") as f:
        for pose in all_poses:
            f.write(" ".join(str(x) for x in pose.flatten()[:12]) + "\n")


class _Aggregator(nn.Module):
    def forward_DINOv2(self, images):  # noqa: N802 - the host's name
        return images[:, 0, 0, 0].round().reshape(-1, 1, 1).clone()          # the frame tags

    def forward_aggregator(self, patch_tokens, H, W):
        S = patch_tokens.shape[0]
        tokens = torch.zeros(1, S, 6, 1)
        tokens[0, :, 5, 0] = patch_tokens.reshape(S)
        return [tokens], 5


class MimicVGGT(nn.Module):
    """SwiftVGGT's ``self.model``: a torch module with ``aggregator`` and ``run_heads``."""

    def __init__(self, sim):
        super().__init__()
        self.aggregator = _Aggregator()
        self.norm = nn.LayerNorm(4)
        self.sim = sim
        self.patch_dims = None

    def update_patch_dimensions(self, patch_width, patch_height):
        self.patch_dims = (patch_width, patch_height)

    def run_heads(self, cam_tokens, patch_tokens, images, patch_start_idx):
        frames = [int(round(float(x))) for x in patch_tokens[-1, 0, :, 0, 0]]
        d = self.sim.predict_chunk(frames)
        w2c = np.linalg.inv(d["extrinsic"])[:, :3, :4]
        K = np.array(self.sim.K)
        K[:2, 2] -= 0.5                                          # VGGT's integer pixel centres
        F = len(frames)
        enc = np.concatenate([w2c.reshape(F, 12), np.repeat(K.reshape(1, 9), F, 0)], axis=1)
        return {"pose_enc": torch.from_numpy(enc.astype(np.float32))[None],
                "depth": torch.from_numpy(d["depth"].astype(np.float32))[None, ..., None],
                "depth_conf": torch.from_numpy(d["depth_conf"].astype(np.float32))[None]}


def swiftvggt_args(sim, image_dir, output_path, chunk_size, overlap_size, loop_list=(), optimise=False):
    return Namespace(image_dir=str(image_dir), output_path=str(output_path), ckpt=sim, save_points=False,
                     chunk_size=chunk_size, overlap_size=overlap_size, topk=8, similarity_threshold=0.98,
                     neighbor_threshold=100, pooling_batch_size=64, pca_out_dim=512, pca_remove_first_n=1,
                     signed_power_beta=0.5, depth_diff_threshold=0.2, conf_threshold=0.5,
                     loop_max_iteration=1000, loop_lambda_init=1e-6, point_conf_threshold=0.75,
                     sampling_ratio=0.15, mimic_loop_list=list(loop_list), mimic_optimise=bool(optimise))


class SwiftVGGT:
    def __init__(self, args, device, dtype):
        self.args = args
        self.device = device
        self.dtype = dtype
        self.load_model(args.ckpt)
        self.load_images(args.image_dir)
        self.num_chunks, self.chunk_list = self.get_idx_list(args.chunk_size, args.overlap_size)
        self.loop_optimizer = Sim3LoopOptimizer(args)
        self.camera_extrinsics = []
        self.camera_intrinsics = []
        self.temporal_chunk_list = []
        self.sim3_list = []
        self.loop_prediction_list = []
        self.loop_sim3_list = []

    @torch.no_grad()
    def run_loop_detection(self, args):
        num_chunks_loop, chunk_list_loop = self.get_idx_list(chunk_size=64, overlap_size=0)
        patch_tokens_list = []
        for start, end in chunk_list_loop:
            patch_tokens_list.append(self.model.aggregator.forward_DINOv2(self.vgg_input[start:end]))
        patch_tokens = torch.cat(patch_tokens_list, dim=0)
        loop_results = process_loop_list(self.chunk_list, list(args.mimic_loop_list), half_window=10)
        return patch_tokens, remove_duplicates(loop_results)

    def get_idx_list(self, chunk_size, overlap_size):
        step_size = chunk_size - overlap_size
        idx_list = []
        for start_idx in range(0, len(self.image_paths), step_size):
            end_idx = min(start_idx + chunk_size, len(self.image_paths))
            idx_list.append([start_idx, end_idx])
            if end_idx == len(self.image_paths):
                break
        return len(idx_list), idx_list

    def load_images(self, image_dir):
        self.image_paths = sorted(f for f in glob.glob(os.path.join(image_dir, "*"))
                                  if f.lower().endswith((".png", ".jpg", ".jpeg")))
        c = self.model.sim.config
        images = np.full((len(self.image_paths), 3, c.height, c.width), 0.5, dtype=np.float32)
        for i, p in enumerate(self.image_paths):
            images[i, 0, 0, 0] = float(int(Path(p).stem))                     # frame tag
        self.vgg_input = torch.from_numpy(images).to(device=self.device)
        self.model.update_patch_dimensions(c.width // 14, c.height // 14)

    def load_model(self, ckpt):
        model = MimicVGGT(ckpt)
        model = model.eval()
        self.model = model

    def _predict(self, patch_tokens_chunk, images_chunk):
        tokens_chunk, patch_start_idx = self.model.aggregator.forward_aggregator(patch_tokens_chunk,
                                                                                 *images_chunk.shape[-2:])
        cam_tokens_chunk, patch_tokens_chunk = tokens_chunk[-1][:, :, 0:1, :], torch.stack(tokens_chunk)[:, :, :, 5:, :]
        prediction_chunk = self.model.run_heads(cam_tokens_chunk, patch_tokens_chunk, images_chunk, patch_start_idx)
        extrinsic, intrinsic = pose_encoding_to_extri_intri(prediction_chunk["pose_enc"], images_chunk.shape[-2:])
        depth_map, depth_conf = prediction_chunk["depth"], prediction_chunk["depth_conf"]
        extrinsic = extrinsic.squeeze(0).cpu().float().numpy()
        intrinsic = intrinsic.squeeze(0).cpu().float().numpy()
        depth_map = depth_map.squeeze(0).cpu().float().numpy()
        depth_conf = depth_conf.squeeze(0).cpu().float().numpy()
        return extrinsic, intrinsic, depth_map, depth_conf

    def run_single_temporal_chunk(self, patch_tokens_chunk, images_chunk, chunk_idx, start_idx, end_idx):
        extrinsic, intrinsic, depth_map, depth_conf = self._predict(patch_tokens_chunk, images_chunk)
        if chunk_idx == 0:
            self.intrinsic_ref = intrinsic[0]
        intrinsic, depth_map = align_intrinsics_and_depth(intrinsic, self.intrinsic_ref, depth_map[..., 0])
        points_3d = unproject_depth_map_to_point_map(depth_map[..., None], extrinsic, intrinsic)
        if chunk_idx != 0:
            cut, ov = self.args.chunk_size - self.args.overlap_size, self.args.overlap_size
            prev = self.temporal_chunk_list[-1][1]
            dp, cp = prev["depth_map"][cut:], prev["depth_conf"][cut:]
            dc, cc = depth_map[:ov], depth_conf[:ov]
            conf_ok = (cp > cp.mean(axis=(1, 2), keepdims=True) * self.args.conf_threshold) \
                * (cc > cc.mean(axis=(1, 2), keepdims=True) * self.args.conf_threshold)
            mask = (np.abs(dp - dc) < self.args.depth_diff_threshold) * conf_ok
            if mask.sum() < 20000:
                mask = (np.abs(dp - dc) < self.args.depth_diff_threshold + 0.05) * conf_ok
            points_3d_prev_overlap = prev["points_3d"][cut:][mask]
            points_3d_cur_overlap = points_3d[:ov][mask]
            CALLS.append(("umeyama_sim3", int(mask.sum())))
            s, R, t = umeyama_sim3(points_3d_cur_overlap, points_3d_prev_overlap)
            self.sim3_list.append((s, R, t))
        prediction_chunk = {"extrinsic": extrinsic, "intrinsic": intrinsic, "depth_map": depth_map,
                            "depth_conf": depth_conf, "points_3d": points_3d}
        self.camera_extrinsics.append((self.chunk_list[chunk_idx], extrinsic))
        self.camera_intrinsics.append((self.chunk_list[chunk_idx], intrinsic))
        self.temporal_chunk_list.append(((start_idx, end_idx), prediction_chunk))

    def run_temporal_chunks(self, patch_tokens):
        for chunk_idx in range(self.num_chunks):
            start_idx, end_idx = self.chunk_list[chunk_idx]
            patch_tokens_chunk = patch_tokens[start_idx:end_idx]
            images_chunk = self.vgg_input[start_idx:end_idx]
            self.run_single_temporal_chunk(patch_tokens_chunk, images_chunk, chunk_idx, start_idx, end_idx)

    def run_single_loop_centric_chunks(self, patch_tokens_chunk, images_chunk, item):
        extrinsic, intrinsic, depth_map, depth_conf = self._predict(patch_tokens_chunk, images_chunk)
        intrinsic, depth_map = align_intrinsics_and_depth(intrinsic, self.intrinsic_ref, depth_map[..., 0])
        points_3d = unproject_depth_map_to_point_map(depth_map[..., None], extrinsic, intrinsic)
        self.loop_prediction_list.append((item, {"extrinsic": extrinsic, "intrinsic": intrinsic,
                                                 "depth_map": depth_map, "depth_conf": depth_conf,
                                                 "points_3d": points_3d}))

    def run_loop_centric_chunks(self, patch_tokens, loop_results):
        for item in loop_results:
            start1, end1 = item[1]
            start2, end2 = item[3]
            patch_tokens_chunk = torch.cat([patch_tokens[start1:end1], patch_tokens[start2:end2]], dim=0)
            images_chunk = torch.cat([self.vgg_input[start1:end1], self.vgg_input[start2:end2]], dim=0)
            self.run_single_loop_centric_chunks(patch_tokens_chunk, images_chunk, item)

    def get_sim3_for_single_loop(self, chunk_idx, chunk_range, predictions, target):
        n = chunk_range[1] - chunk_range[0]
        sl = slice(None, n) if target is False else slice(-n, None)
        points_3d_chunk = predictions["points_3d"][sl]
        depth_map_chunk = predictions["depth_map"][sl]
        conf_chunk = predictions["depth_conf"][sl]
        begin = chunk_range[0] - self.chunk_list[chunk_idx][0]
        chunk_data = self.temporal_chunk_list[chunk_idx][1]
        points_3d = chunk_data["points_3d"][begin:begin + n]
        depth_map = chunk_data["depth_map"][begin:begin + n]
        conf = chunk_data["depth_conf"][begin:begin + n]
        mask = (np.abs(depth_map_chunk - depth_map) < self.args.depth_diff_threshold * 2) \
            * (conf_chunk > conf_chunk.mean(axis=(1, 2), keepdims=True) * self.args.conf_threshold) \
            * (conf > conf.mean(axis=(1, 2), keepdims=True) * self.args.conf_threshold)
        CALLS.append(("umeyama_sim3", int(mask.sum())))
        return umeyama_sim3(points_3d_chunk[mask], points_3d[mask])

    def get_sim3_for_loops(self):
        for item in self.loop_prediction_list:
            chunk_idx_i, chunk_range_i = item[0][0], item[0][1]
            chunk_idx_j, chunk_range_j = item[0][2], item[0][3]
            S_i = self.get_sim3_for_single_loop(chunk_idx_i, chunk_range_i, item[1], target=False)
            S_j = self.get_sim3_for_single_loop(chunk_idx_j, chunk_range_j, item[1], target=True)
            self.loop_sim3_list.append((chunk_idx_i, chunk_idx_j, compute_sim3_ij(S_i, S_j)))

    def align_chunks(self, sim3_list):
        for idx in range(1, len(self.chunk_list)):
            chunk_data = self.temporal_chunk_list[idx][1]
            s, R, t = sim3_list[idx - 1]
            chunk_data["points_3d"] = apply_sim3_direct(chunk_data["points_3d"], s, R, t)
        return None, None

    @torch.no_grad()
    def run(self):
        patch_tokens, loop_results = self.run_loop_detection(self.args)
        self.run_temporal_chunks(patch_tokens)
        self.run_loop_centric_chunks(patch_tokens, loop_results)
        self.get_sim3_for_loops()
        sim3_list = self.loop_optimizer.optimize(self.sim3_list, self.loop_sim3_list)
        sim3_list = accumulate_sim3_transforms(sim3_list)
        self.align_chunks(sim3_list)
        save_camera_poses(self.camera_extrinsics, self.camera_intrinsics, sim3_list, self.args.output_path,
                          num_imgs=self.vgg_input.shape[0])


def make_image_dir(path, n_frames):
    """A folder of empty ``000000.png ...`` files (the mimics never open them)."""
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    for i in range(n_frames):
        (p / f"{i:06d}.png").touch()
    return p


def read_pose_lines(path):
    """(N,k) numbers of a camera_poses.txt."""
    return np.array([[float(x) for x in line.split()] for line in Path(path).read_text().splitlines() if line.strip()])
