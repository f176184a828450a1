"""VGGT-Long's overlap alignment, vectorised: confidence-weighted Huber IRLS Sim(3)/SE(3).

Semantics follow VGGT-Long's ``weighted_align_point_maps``: pixel (f, i, j) of the two
point maps is a correspondence; pixels where both confidences exceed the threshold are
used, weighted by ``sqrt(conf1 * conf2)``; a weighted fit is refined by iteratively
reweighted least squares with Huber weights ``min(1, delta / |r|)`` (delta 0.1 in chunk
units, 5 iterations, tolerance 1e-9).  The transform maps ``point_map2`` onto
``point_map1`` (chunk b into chunk a).

The scale is Umeyama's least-squares optimum (VGGT-Long's own numpy path uses the ratio
of point spreads instead; both agree on clean data).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from chunk_adapters.core.prediction import finite_points
from chunk_adapters.core.sim3 import Sim3, _umeyama_from_moments, _weighted_moments

log = logging.getLogger(__name__)

__all__ = ["IRLSConfig", "irls_config_from_host", "overlap_correspondences", "robust_sim3", "weighted_align_point_maps"]


@dataclass(frozen=True)
class IRLSConfig:
    """Huber IRLS settings (VGGT-Long defaults)."""

    delta: float = 0.1
    max_iters: int = 5
    tol: float = 1e-9
    with_scale: bool = True


def irls_config_from_host(config: Mapping[str, Any] | None) -> IRLSConfig:
    """Read a VGGT-Long config dict: ``Model.IRLS.{delta,max_iters,tol}`` and either
    ``Model.align_method`` ('sim3' | 'se3') or the older ``Model.using_sim3`` flag."""
    if config is not None and not isinstance(config, Mapping):
        raise ValueError(f"config: expected a VGGT-Long config dict, got {type(config).__name__}")
    model = (config or {}).get("Model", {})
    if not isinstance(model, Mapping):
        raise ValueError(f"config['Model']: expected a mapping, got {type(model).__name__}")
    model = dict(model)
    irls = model.get("IRLS", {})
    if irls is None:
        irls = {}
    if not isinstance(irls, Mapping):
        raise ValueError(f"config['Model']['IRLS']: expected a mapping, got {type(irls).__name__}")
    irls = dict(irls)
    # VGGT-Long's YAML stores tol as the string '1e-9': parsed as a number, never evaluated
    tol = _config_number(irls, "tol", 1e-9, lambda v: v >= 0, ">= 0")
    delta = _config_number(irls, "delta", 0.1, lambda v: v > 0, "> 0")
    max_iters = _config_number(irls, "max_iters", 5, lambda v: v >= 0 and v == int(v), "an integer >= 0")
    if "align_method" in model:
        method = str(model["align_method"])
        if method not in ("sim3", "se3"):
            raise ValueError(f"config['Model']['align_method'] = {method!r}: supported are 'sim3' and 'se3'")
        with_scale = method == "sim3"
    else:
        with_scale = bool(model.get("using_sim3", True))
    return IRLSConfig(delta=delta, max_iters=int(max_iters), tol=tol, with_scale=with_scale)


def _config_number(section: Mapping[str, Any], key: str, default: float, ok, rule: str) -> float:
    """``config['Model']['IRLS'][key]`` as a finite float (numbers and numeric strings)."""
    raw = section.get(key, default)
    try:
        if isinstance(raw, bool):
            raise TypeError
        v = float(raw.strip()) if isinstance(raw, str) else float(raw)
    except (TypeError, ValueError):
        raise ValueError(f"config['Model']['IRLS']['{key}'] must be a number, got {raw!r}") from None
    if not np.isfinite(v) or not ok(v):
        raise ValueError(f"config['Model']['IRLS']['{key}'] must be {rule}, got {raw!r}")
    return v


def overlap_correspondences(point_map1: np.ndarray, conf1: np.ndarray, point_map2: np.ndarray, conf2: np.ndarray,
                            conf_threshold: float):
    """Per-pixel correspondences of two (B,H,W,3) point maps.

    :return: (pts1 (N,3) float64, pts2 (N,3) float64, weights (N,) float64)
    :raises ValueError: on shape mismatch or when no pixel passes the threshold.
    """
    p1 = np.asarray(point_map1)
    p2 = np.asarray(point_map2)
    c1 = np.asarray(conf1)
    c2 = np.asarray(conf2)
    if p1.ndim != 4 or p1.shape[-1] != 3 or p2.ndim != 4 or p2.shape[-1] != 3:
        raise ValueError(f"point maps must be (B,H,W,3), got {p1.shape} and {p2.shape}")
    b = min(p1.shape[0], p2.shape[0])
    if p1.shape[1:3] != p2.shape[1:3]:
        raise ValueError(f"point maps differ in image size: {p1.shape[1:3]} vs {p2.shape[1:3]}")
    if c1.shape[:3] != p1.shape[:3] or c2.shape[:3] != p2.shape[:3]:
        raise ValueError(f"confidence shapes {c1.shape}, {c2.shape} do not match point maps {p1.shape}, {p2.shape}")
    p1, p2, c1, c2 = p1[:b], p2[:b], c1[:b].reshape(p1[:b].shape[:3]), c2[:b].reshape(p2[:b].shape[:3])
    mask = (c1 > conf_threshold) & (c2 > conf_threshold)
    mask &= finite_points(p1) & finite_points(p2)
    if not mask.any():
        raise ValueError("No matching point pairs were found!")
    pts1 = p1[mask].astype(np.float64)
    pts2 = p2[mask].astype(np.float64)
    w = np.sqrt(c1[mask].astype(np.float64) * c2[mask].astype(np.float64))
    return pts1, pts2, w


def robust_sim3(src: np.ndarray, dst: np.ndarray, weights: np.ndarray, cfg: IRLSConfig = IRLSConfig()) -> Sim3:
    """Huber-IRLS similarity (or rigid, ``cfg.with_scale=False``) mapping ``src`` onto ``dst``.

    :param src: (N,3) source points (chunk b).
    :param dst: (N,3) target points (chunk a).
    :param weights: (N,) non-negative prior weights (VGGT-Long: sqrt(conf1*conf2)).
    """
    w0 = np.asarray(weights, dtype=np.float64)
    total = w0.sum()
    if not np.isfinite(total) or total <= 1e-12:
        raise ValueError("Total weight too small for meaningful estimation")
    w = w0 / total
    T = _umeyama_from_moments(*_weighted_moments(src, dst, w), with_scale=cfg.with_scale)
    prev_err = np.inf
    for _ in range(cfg.max_iters):
        A = T.s * T.R
        r = np.sqrt(np.einsum("ij,ij->i", d := (dst - src @ A.T - T.t), d))
        hub = np.minimum(1.0, cfg.delta / np.maximum(r, 1e-300))
        cw = w0 * hub
        cw /= cw.sum() + 1e-300
        T_new = _umeyama_from_moments(*_weighted_moments(src, dst, cw), with_scale=cfg.with_scale)
        loss = np.where(r <= cfg.delta, 0.5 * r * r, cfg.delta * (r - 0.5 * cfg.delta))
        err = float(loss @ w0)
        change = abs(T_new.s - T.s) + float(np.linalg.norm(T_new.t - T.t))
        cos = np.clip((np.trace(T_new.R @ T.R.T) - 1.0) / 2.0, -1.0, 1.0)
        if (change < cfg.tol and np.arccos(cos) < np.radians(0.1)) or abs(prev_err - err) < cfg.tol * prev_err:
            break
        T, prev_err = T_new, err
    return T


def weighted_align_point_maps(point_map1, conf1, point_map2, conf2, conf_threshold, config=None,
                              precompute_scale=None):
    """VGGT-Long's module-level alignment call: ``point_map2 -> point_map1``.

    :param point_map1: (B,H,W,3) chunk a's overlap frames (chunk a units).
    :param point_map2: (B,H,W,3) chunk b's overlap frames (chunk b units).
    :param conf_threshold: pixels with both confidences above it are used.
    :param config: VGGT-Long config dict (``Model.IRLS``, ``Model.align_method`` or
        ``Model.using_sim3``), or None for the defaults.
    :param precompute_scale: optional scale applied to ``point_map2`` first (not in place).
    :return: ``(s, R, t)`` with ``x_a = s R x_b + t``.
    """
    cfg = irls_config_from_host(config)
    p2 = np.asarray(point_map2)
    if precompute_scale is not None:
        p2 = p2 * float(precompute_scale)
    pts1, pts2, w = overlap_correspondences(point_map1, conf1, p2, conf2, conf_threshold)
    log.debug("overlap alignment on %d correspondences", pts1.shape[0])
    T = robust_sim3(pts2, pts1, w, cfg)
    return T.s, T.R, T.t
