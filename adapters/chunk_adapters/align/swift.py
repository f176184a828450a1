"""SwiftVGGT's alignment numerics: depth alignment to reference intrinsics, unprojection, the
overlap mask and the Umeyama Sim(3) on the overlap, for the in-tree loop and the real-host
adapter alike.  Extrinsics are world-to-camera (SwiftVGGT's); points in the chunk's frame.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from chunk_adapters.core.sim3 import Sim3, umeyama

__all__ = ["align_intrinsics_and_depth", "unproject_depth_map_to_point_map", "overlap_mask", "umeyama_sim3",
           "apply_sim3_direct", "to_numpy"]


def align_intrinsics_and_depth(Ks: np.ndarray, K_ref: np.ndarray, depths: np.ndarray):
    """Give every frame the reference focal lengths and principal point; rescale its depth
    by the mean focal ratio ``(fx_ref/fx + fy_ref/fy) / 2`` (SwiftVGGT's rule).

    :param Ks: (N,3,3) intrinsics.  :param K_ref: (3,3).  :param depths: (N,H,W).
    :return: (Ks_aligned (N,3,3), depths_aligned (N,H,W)), same dtypes as the inputs.
    """
    Ks = np.asarray(Ks)
    depths = np.asarray(depths)
    K_ref = np.asarray(K_ref)
    ratio = 0.5 * (K_ref[0, 0] / Ks[:, 0, 0] + K_ref[1, 1] / Ks[:, 1, 1])
    Ks_new = Ks.copy()
    Ks_new[:, 0, 0] = K_ref[0, 0]
    Ks_new[:, 1, 1] = K_ref[1, 1]
    Ks_new[:, 0, 2] = K_ref[0, 2]
    Ks_new[:, 1, 2] = K_ref[1, 2]
    return Ks_new, (depths * ratio[:, None, None]).astype(depths.dtype, copy=False)


def unproject_depth_map_to_point_map(depth_map: np.ndarray, extrinsics_cam: np.ndarray,
                                     intrinsics_cam: np.ndarray) -> np.ndarray:
    """World points (S,H,W,3) from depth (S,H,W[,1]), world-to-camera (S,3,4) and (S,3,3).

    Pixel (i, j) is at image coordinates (u, v) = (j, i), VGGT's convention (pixel centres
    on integers).  Points are in the frame the extrinsics map from (the chunk frame).
    """
    d = np.asarray(depth_map, dtype=np.float64)
    if d.ndim == 4:
        d = d[..., 0]
    E = np.asarray(extrinsics_cam, dtype=np.float64)[:, :3, :4]
    K = np.asarray(intrinsics_cam, dtype=np.float64)
    S, H, W = d.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    fx, fy = K[:, 0, 0][:, None, None], K[:, 1, 1][:, None, None]
    cx, cy = K[:, 0, 2][:, None, None], K[:, 1, 2][:, None, None]
    cam = np.stack([(u[None] - cx) / fx * d, (v[None] - cy) / fy * d, d], axis=-1)     # (S,H,W,3)
    R, t = E[:, :, :3], E[:, :, 3]
    # x_cam = R x_world + t  ->  x_world = R^T (x_cam - t)
    world = np.einsum("sji,shwj->shwi", R, cam - t[:, None, None, :])
    return world.astype(np.float32)


def overlap_mask(depth_prev: np.ndarray, conf_prev: np.ndarray, depth_cur: np.ndarray, conf_cur: np.ndarray,
                 depth_diff_threshold: float = 0.2, conf_threshold: float = 0.5,
                 min_pixels: int = 20000) -> np.ndarray:
    """SwiftVGGT's overlap selection, (O,H,W) bool.

    A pixel is kept when the two chunks' depths agree within ``depth_diff_threshold`` and
    each confidence exceeds ``conf_threshold`` times the mean confidence of its frame; when
    fewer than ``min_pixels`` pass, the depth tolerance is widened by 0.05 once.
    """
    conf_ok = (conf_prev > conf_prev.mean(axis=(1, 2), keepdims=True) * conf_threshold) \
        & (conf_cur > conf_cur.mean(axis=(1, 2), keepdims=True) * conf_threshold)
    diff = np.abs(depth_prev - depth_cur)
    mask = (diff < depth_diff_threshold) & conf_ok
    if int(mask.sum()) < min_pixels:
        mask = (diff < depth_diff_threshold + 0.05) & conf_ok
    return mask


def umeyama_sim3(X: np.ndarray, Y: np.ndarray, with_scale: bool = True, weights: np.ndarray | None = None):
    """Least-squares similarity with ``Y ~ s R X + t`` (SwiftVGGT's argument order).

    SwiftVGGT calls it as ``umeyama_sim3(cur_overlap, prev_overlap)``: the result maps the
    current chunk (b) into the previous one (a).  Returns the host's tuple ``(s, R, t)``.

    :raises ValueError: fewer than 3 points, mismatched shapes or degenerate points.
    """
    T = umeyama(np.asarray(X, dtype=np.float64).reshape(-1, 3), np.asarray(Y, dtype=np.float64).reshape(-1, 3),
                weights=weights, with_scale=with_scale)
    return T.s, T.R, T.t


def apply_sim3_direct(point_maps: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``s R x + t`` over a (..., 3) array."""
    return Sim3(s, R, t).apply(point_maps)


def to_numpy(x: Any) -> np.ndarray:
    """A numpy array from a torch tensor (detached, on the CPU, float32) or any array-like."""
    if hasattr(x, "detach"):  # a torch tensor
        return x.detach().cpu().float().numpy()
    return np.asarray(x)
