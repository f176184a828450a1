"""DA3-Streaming's alignment numerics: its config, unprojection, depth scale and pair fit.

DA3-Streaming (``da3_streaming/da3_streaming.py`` and ``loop_utils/sim3utils.py`` of
ByteDance-Seed/Depth-Anything-3, read at commit 2c21ea8) is VGGT-Long's loop with its own
settings (``configs/base_config.yaml``, :class:`Da3Config`):

* points: ``depth_to_point_cloud_vectorized(depth, intrinsics, extrinsics)`` unprojects each
  pixel (u, v) = (column, row) (no half-pixel offset) with the inverse intrinsics, scales by
  the depth and maps it by the inverse of the world-to-camera (N,3,4) extrinsics, in float32
  (:func:`depth_to_points`);
* pair threshold ``0.1 * min(median(conf1), median(conf2))`` on the overlap frames (VGGT-Long's);
* ``align_method``: ``sim3`` (VGGT-Long's spread-ratio Huber IRLS), ``se3`` (rigid) or
  ``scale+se3``: a scale from the overlap depths first (``precompute_scale_chunks_with_depth``,
  ``scale_compute_method`` 'ransac' | 'weighted' | 'auto', :func:`depth_scale`), chunk b's points
  multiplied by it, a fit, and the *precomputed* scale returned with the fit's R and t;
* ``align_lib``: ``numba`` (float32), ``numpy`` (float64 here, float32 numpy in the host: the
  same to ~1e-7), ``torch`` and ``triton`` (the numba rule in float32 on CUDA; here the numba
  rule on the CPU).  One difference between the libraries is the host's and kept: for
  ``scale+se3`` the numpy path starts with a rigid fit and then reweights with *scaled* fits
  (``robust_weighted_estimate_sim3`` takes the sim3 branch for 'scale+se3'), while the
  compiled paths stay rigid throughout.

``depth_threshold`` (15.0 in every shipped config) and ``ref_view_strategy`` do not change
the alignment: the first is read by no code at that commit, the second only selects the
model's reference view at inference.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from chunk_adapters.align.irls import conf_threshold_rule, overlap_correspondences, robust_weighted_estimate_sim3
from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.io.da3_cache import load_da3_chunk_file

log = logging.getLogger(__name__)

__all__ = ["Da3Config", "ALIGN_LIBS", "ALIGN_METHODS", "SCALE_METHODS", "da3_config_from_host", "default_config",
           "depth_to_points", "chunk_from_da3", "load_da3_chunk_dict", "depth_scale", "align_2pcds",
           "weighted_align_point_maps"]

ALIGN_LIBS = ("triton", "torch", "numba", "numpy")
ALIGN_METHODS = ("sim3", "se3", "scale+se3")
SCALE_METHODS = ("auto", "ransac", "weighted")
#: our IRLS path for each ``align_lib`` (numba's float32 rule for the compiled libraries)
_IRLS_PATH = {"numba": "numba", "torch": "numba", "triton": "numba", "numpy": "numpy"}


@dataclass(frozen=True)
class Da3Config:
    """DA3-Streaming's ``config['Model']`` settings, with its defaults (``configs/base_config.yaml``).

    :param chunk_size: frames per chunk (120).  :param overlap: frames shared by neighbours (60).
    :param align_lib: 'triton' (default), 'torch', 'numba' or 'numpy'.
    :param align_method: 'sim3' (default), 'se3' or 'scale+se3'.
    :param scale_compute_method: 'auto' (default), 'ransac' or 'weighted' (for 'scale+se3').
    :param ref_view_strategy: the model's reference view (inference only).
    :param depth_threshold: read by no code of the host (kept for the record).
    :param irls_delta: Huber threshold, chunk a's units (0.1).  :param irls_max_iters: (5).
    :param irls_tol: stopping tolerance (1e-9).
    :param loop_enable: loop closure (True in the host; needs its SALAD loop detector).
    :param loop_chunk_size: frames of each place in a loop chunk (20).
    """

    chunk_size: int = 120
    overlap: int = 60
    align_lib: str = "triton"
    align_method: str = "sim3"
    scale_compute_method: str = "auto"
    ref_view_strategy: str = "saddle_balanced"
    depth_threshold: float = 15.0
    irls_delta: float = 0.1
    irls_max_iters: int = 5
    irls_tol: float = 1e-9
    loop_enable: bool = True
    loop_chunk_size: int = 20

    def __post_init__(self) -> None:
        for name, value, allowed in (("align_lib", self.align_lib, ALIGN_LIBS),
                                     ("align_method", self.align_method, ALIGN_METHODS),
                                     ("scale_compute_method", self.scale_compute_method, SCALE_METHODS)):
            if value not in allowed:
                raise ValueError(f"config['Model']['{name}'] = {value!r}: DA3-Streaming supports "
                                 f"{', '.join(repr(a) for a in allowed)}")
        if not (np.isfinite(self.irls_delta) and self.irls_delta > 0):
            raise ValueError(f"config['Model']['IRLS']['delta'] must be > 0, got {self.irls_delta!r}")
        if int(self.irls_max_iters) != self.irls_max_iters or self.irls_max_iters < 0:
            raise ValueError(f"config['Model']['IRLS']['max_iters'] must be an integer >= 0, got {self.irls_max_iters!r}")
        if not 1 <= int(self.overlap) < int(self.chunk_size):
            raise ValueError(f"[SETTING ERROR] Overlap ({self.overlap}) must be in [1, chunk size ({self.chunk_size}))")

    @property
    def irls_path(self) -> str:
        """Our IRLS path ('numba' float32 or 'numpy' float64) for :attr:`align_lib`."""
        return _IRLS_PATH[self.align_lib]

    def fits(self) -> tuple[bool, bool]:
        """(first fit with scale, reweighted fits with scale) of the host's IRLS."""
        if self.align_method == "sim3":
            return True, True
        if self.align_method == "scale+se3" and self.align_lib == "numpy":
            return False, True
        return False, False

    def to_dict(self) -> dict:
        return asdict(self)


def default_config(chunk_size: int = 120, overlap: int = 60, **model: Any) -> dict:
    """A DA3-Streaming-shaped config dict: ``configs/base_config.yaml``'s ``Model`` section,
    with ``loop_enable`` False (the in-tree loop has no loop detector); ``model`` entries
    override ``config['Model']`` keys (e.g. ``align_lib='numpy'``)."""
    d = Da3Config()
    cfg = {"Model": {
        "chunk_size": int(chunk_size), "overlap": int(overlap), "loop_chunk_size": d.loop_chunk_size,
        "loop_enable": False, "useDBoW": False, "delete_temp_files": False, "align_lib": d.align_lib,
        "align_method": d.align_method, "scale_compute_method": d.scale_compute_method, "align_type": "dense",
        "ref_view_strategy": d.ref_view_strategy, "ref_view_strategy_loop": d.ref_view_strategy,
        "depth_threshold": d.depth_threshold, "save_depth_conf_result": False, "save_debug_info": False,
        "IRLS": {"delta": d.irls_delta, "max_iters": d.irls_max_iters, "tol": "1e-9"},
        "Pointcloud_Save": {"sample_ratio": 0.015, "conf_threshold_coef": 0.75},
    }}
    cfg["Model"].update(model)
    return cfg


def da3_config_from_host(config: Mapping[str, Any] | None) -> Da3Config:
    """Read a DA3-Streaming config dict (``config['Model']``) into a :class:`Da3Config`.

    ``IRLS.tol`` may be YAML's string ``'1e-9'`` (parsed as a number, never evaluated; the host
    ``eval``s it).  Missing keys take the defaults.

    :raises ValueError: naming the key, on a wrong value.
    """
    model = (config or {}).get("Model", {}) if isinstance(config, Mapping) else None
    if not isinstance(model, Mapping):
        raise ValueError("config: expected a DA3-Streaming config dict with a 'Model' section")
    irls = model.get("IRLS") or {}
    kw: dict[str, Any] = {}
    for key in ("chunk_size", "overlap", "align_lib", "align_method", "scale_compute_method", "ref_view_strategy",
                "depth_threshold", "loop_enable", "loop_chunk_size"):
        if key in model:
            kw[key] = model[key]
    for key, name in (("delta", "irls_delta"), ("max_iters", "irls_max_iters"), ("tol", "irls_tol")):
        if key in irls:
            raw = irls[key]
            try:
                kw[name] = float(raw.strip()) if isinstance(raw, str) else float(raw)
            except (TypeError, ValueError):
                raise ValueError(f"config['Model']['IRLS']['{key}'] must be a number, got {raw!r}") from None
    if "irls_max_iters" in kw and kw["irls_max_iters"] == int(kw["irls_max_iters"]):
        kw["irls_max_iters"] = int(kw["irls_max_iters"])
    return Da3Config(**kw)


# --------------------------------------------------------------------------- points
def depth_to_points(depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """The host's unprojection: (N,H,W,3) float32 points in the chunk frame.

    :param depth: (N,H,W) z-depth, chunk units.  :param intrinsics: (N,3,3) pixels.
    :param extrinsics: (N,3,4) or (N,4,4) world-to-camera (chunk frame -> camera).
    Pixel (row v, column u) is the ray ``K^-1 (u, v, 1)``: no half-pixel offset, as the host.
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 3:
        raise ValueError(f"depth: expected shape (N,H,W), got {depth.shape}")
    N, H, W = depth.shape
    K = np.asarray(intrinsics, dtype=np.float32)
    E = np.asarray(extrinsics, dtype=np.float32)
    if K.shape != (N, 3, 3):
        raise ValueError(f"intrinsics: expected shape ({N},3,3), got {K.shape}")
    if E.shape not in ((N, 3, 4), (N, 4, 4)):
        raise ValueError(f"extrinsics: expected shape ({N},3,4) world-to-camera, got {E.shape}")
    E4 = np.zeros((N, 4, 4), dtype=np.float32)
    E4[:, :3, :4] = E[:, :3, :4]
    E4[:, 3, 3] = 1.0
    c2w = np.linalg.inv(E4)
    K_inv = np.linalg.inv(K)
    u = np.arange(W, dtype=np.float32)[None, :]
    v = np.arange(H, dtype=np.float32)[:, None]
    # K^-1 (u, v, 1) per frame, then times depth: (N,H,W,3) in camera coordinates
    cam = (K_inv[:, None, None, :, 0] * u[None, :, :, None] + K_inv[:, None, None, :, 1] * v[None, :, :, None]
           + K_inv[:, None, None, :, 2]) * depth[..., None]
    R, t = c2w[:, None, None, :3, :3], c2w[:, None, None, :3, 3]
    return (np.einsum("nhwij,nhwj->nhwi", np.broadcast_to(R, (N, H, W, 3, 3)), cam) + t).astype(np.float32)


def chunk_from_da3(pred: Any, frame_indices: Sequence[int] | None = None, validate: bool = False) -> ChunkPrediction:
    """A DA3 ``Prediction`` (ours or the package's) as a :class:`ChunkPrediction`.

    ``world_points`` unprojected by the host's rule; ``conf`` and ``depth_conf`` the stored
    ``conf`` (minus 1 already); ``cam_to_world`` the float64 inverse of the world-to-camera
    extrinsics (as the host's ``save_camera_poses``); ``images`` ``processed_images`` / 255 as
    (N,3,H,W) float32 in [0, 1]; no mask.
    """
    depth = np.asarray(pred.depth, dtype=np.float32)
    if depth.ndim == 4 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    E = np.asarray(pred.extrinsics, dtype=np.float64)
    N = depth.shape[0] if depth.ndim == 3 else 0
    w2c = np.broadcast_to(np.eye(4), (N, 4, 4)).copy()
    w2c[:, :3, :] = E[:, :3, :4]
    images = getattr(pred, "processed_images", None)
    if images is not None:
        images = np.asarray(images)
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"processed_images: expected shape (N,H,W,3), got {images.shape}")
        images = np.ascontiguousarray(images.transpose(0, 3, 1, 2), dtype=np.float32)
        images /= 255.0
    conf = np.asarray(pred.conf, dtype=np.float32)
    idx = np.arange(N) if frame_indices is None else np.asarray(list(frame_indices), dtype=np.int64)
    chunk = ChunkPrediction(world_points=depth_to_points(depth, pred.intrinsics, pred.extrinsics), conf=conf,
                            cam_to_world=np.linalg.inv(w2c), frame_indices=idx,
                            intrinsics=np.asarray(pred.intrinsics), depth=depth, depth_conf=conf, images=images)
    return chunk.validate() if validate else chunk


def load_da3_chunk_dict(path: Any) -> dict:
    """A DA3-Streaming chunk file as a VGGT-Long-style chunk dict (what realign's scan reads),
    with the stored ``Prediction`` itself under ``'da3'``."""
    pred = load_da3_chunk_file(path)
    c = chunk_from_da3(pred)
    return {"world_points": c.world_points, "world_points_conf": c.conf, "extrinsic": c.cam_to_world,
            "intrinsic": c.intrinsics, "depth": c.depth, "depth_conf": c.depth_conf, "images": c.images,
            "mask": None, "da3": pred}


# --------------------------------------------------------------------------- depth scale
def _valid_depth_pairs(depth1, depth2, conf1, conf2, ratio: float = 0.1):
    d1, d2 = np.asarray(depth1).reshape(-1), np.asarray(depth2).reshape(-1)
    c1, c2 = np.asarray(conf1).reshape(-1), np.asarray(conf2).reshape(-1)
    thr = max(np.median(c1) * ratio, np.median(c2) * ratio, 1e-6)
    valid = (c1 > thr) & (c2 > thr) & (d1 > 1e-3) & (d2 > 1e-3) & (d1 < 100) & (d2 < 100)
    return d1, d2, c1, c2, valid


def _scale_ransac(depth1, depth2, conf1, conf2, rng: np.random.RandomState, max_samples: int = 10000):
    """The host's ``compute_scale_ransac``: depth1 ~ k depth2 by scikit-learn's RANSACRegressor
    (no intercept, 1000 trials, min_samples max(10, n//100), residual 0.1, random_state 42) on at
    most ``max_samples`` valid pixels drawn without replacement by ``rng.choice`` (the host draws
    from numpy's unseeded global generator).  (scale, inlier ratio); scale 1.0 outside (0.1, 10)."""
    d1, d2, _, _, valid = _valid_depth_pairs(depth1, depth2, conf1, conf2)
    if int(valid.sum()) < 100:
        return 1.0, 0.0
    v1, v2 = d1[valid], d2[valid]
    if len(v1) > max_samples:
        idx = rng.choice(len(v1), max_samples, replace=False)
        v1, v2 = v1[idx], v2[idx]
    try:
        from sklearn.linear_model import LinearRegression, RANSACRegressor
    except ImportError:
        raise RuntimeError("scale_compute_method 'ransac' / 'auto' runs scikit-learn's RANSACRegressor, as "
                           "DA3-Streaming does: pip install scikit-learn (or '.[da3]' from a checkout of this "
                           "repository), or use "
                           "scale_compute_method 'weighted'") from None
    ransac = RANSACRegressor(estimator=LinearRegression(fit_intercept=False), max_trials=1000,
                             min_samples=max(10, len(v2) // 100), residual_threshold=0.1, random_state=42)
    ransac.fit(v2.reshape(-1, 1), v1)
    scale = ransac.estimator_.coef_[0]
    inliers = float(np.sum(ransac.inlier_mask_) / len(ransac.inlier_mask_))
    return (scale if 0.1 < scale < 10.0 else 1.0), inliers


def _scale_weighted(depth1, depth2, conf1, conf2, weight_power: float = 2.0, robust_quantile: float = 0.9):
    """The host's ``compute_scale_weighted``: the ``robust_quantile`` of the ratios
    depth1/depth2 under weights ``(conf1 conf2)^2`` (in the inputs' float32), and a confidence
    1 - entropy/max entropy of the weights; scale 1.0 outside (0.1, 10)."""
    d1, d2, c1, c2, valid = _valid_depth_pairs(depth1, depth2, conf1, conf2)
    if int(valid.sum()) < 100:
        return 1.0, 0.0
    w = (c1[valid] * c2[valid]) ** weight_power
    w = w / (np.sum(w) + 1e-8)
    ratios = d1[valid] / (d2[valid] + 1e-8)
    order = np.argsort(ratios)
    r_sorted, w_sorted = ratios[order], w[order]
    cum = np.cumsum(w_sorted)
    i_med = np.searchsorted(cum, 0.5)
    median = r_sorted[i_med] if i_med < len(r_sorted) else 1.0
    i_q = np.searchsorted(cum, robust_quantile)
    scale = r_sorted[i_q] if i_q < len(r_sorted) else median
    entropy = -np.sum(w * np.log(w + 1e-8))
    max_entropy = np.log(len(w))
    confidence = 1.0 - (entropy / max_entropy) if max_entropy > 0 else 0.0
    return (scale if 0.1 < scale < 10.0 else 1.0), confidence


def depth_scale(depth1: np.ndarray, conf1: np.ndarray, depth2: np.ndarray, conf2: np.ndarray, method: str = "auto",
                rng: np.random.RandomState | None = None) -> tuple[float, float, str]:
    """The host's ``precompute_scale_chunks_with_depth``: chunk b's depth -> chunk a's units.

    :param depth1, conf1: (O,H,W) chunk a's overlap depths and confidences.
    :param depth2, conf2: (O,H,W) chunk b's.
    :param method: 'ransac', 'weighted' or 'auto' (both; their mean when both qualities
        exceed 0.7, else the one of higher quality).
    :param rng: the generator of RANSAC's subsample (``np.random.RandomState``); None: seed 0.
    :return: (scale, quality, method used: 'ransac' | 'weighted' | 'average').
    """
    if method not in SCALE_METHODS:
        raise ValueError(f"scale_compute_method {method!r}: supported are {', '.join(SCALE_METHODS)}")
    rng = np.random.RandomState(0) if rng is None else rng
    if method == "ransac":
        s, q = _scale_ransac(depth1, depth2, conf1, conf2, rng)
        return float(s), float(q), "ransac"
    if method == "weighted":
        s, q = _scale_weighted(depth1, depth2, conf1, conf2)
        return float(s), float(q), "weighted"
    s_r, q_r = _scale_ransac(depth1, depth2, conf1, conf2, rng)
    s_w, q_w = _scale_weighted(depth1, depth2, conf1, conf2)
    if q_r > 0.7 and q_w > 0.7:
        return float((s_r + s_w) / 2), float(max(q_r, q_w)), "average"
    if q_r > q_w:
        return float(s_r), float(max(q_r, q_w)), "ransac"
    return float(s_w), float(max(q_r, q_w)), "weighted"


# --------------------------------------------------------------------------- the pair fit
def weighted_align_point_maps(point_map1: np.ndarray, conf1: np.ndarray, point_map2: np.ndarray, conf2: np.ndarray,
                              conf_threshold: float, cfg: Da3Config, precompute_scale: float | None = None) -> Sim3:
    """DA3-Streaming's ``weighted_align_point_maps``: chunk b's (B,H,W,3) points onto chunk a's.

    With ``precompute_scale`` (scale+se3) chunk b's points are scaled by it first and the fit's
    scale is replaced by it.  :return: the Sim3 ``x_a = s R x_b + t``.
    """
    p2 = np.asarray(point_map2)
    if precompute_scale is not None:
        p2 = p2 * np.float32(precompute_scale) if p2.dtype == np.float32 else p2 * float(precompute_scale)
    pts1, pts2, w = overlap_correspondences(point_map1, conf1, p2, conf2, conf_threshold)
    first, iterate = cfg.fits()
    s, R, t = robust_weighted_estimate_sim3(pts2, pts1, w, delta=cfg.irls_delta, max_iters=int(cfg.irls_max_iters),
                                            tol=cfg.irls_tol, using_sim3=first, align_method=cfg.irls_path,
                                            iterate_sim3=iterate)
    if precompute_scale is not None:
        s = float(precompute_scale)
    return Sim3(s, R, t)


def align_2pcds(point_map1: np.ndarray, conf1: np.ndarray, point_map2: np.ndarray, conf2: np.ndarray,
                depth1: np.ndarray | None, depth2: np.ndarray | None, cfg: Da3Config,
                rng: np.random.RandomState | None = None) -> tuple[Sim3, dict]:
    """The host's ``align_2pcds`` (its depth confidences are the chunks' ``conf``).

    :param point_map1, conf1: chunk a's (O,H,W,3) overlap points and (O,H,W) confidences.
    :param point_map2, conf2: chunk b's.  :param depth1, depth2: (O,H,W) depths (scale+se3 only).
    :return: (the Sim3 chunk b -> chunk a, ``{'depth_scale', 'quality', 'method'}`` or {}).
    """
    thr = conf_threshold_rule(conf1, conf2)
    info: dict = {}
    scale = None
    if cfg.align_method == "scale+se3":
        if depth1 is None or depth2 is None:
            raise ValueError("align_method 'scale+se3' needs the overlap depths of both chunks")
        scale, quality, used = depth_scale(depth1, conf1, depth2, conf2, cfg.scale_compute_method, rng)
        info = {"depth_scale": scale, "quality": quality, "method": used}
    return weighted_align_point_maps(point_map1, conf1, point_map2, conf2, thr, cfg, scale), info

