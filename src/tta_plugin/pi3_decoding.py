"""Differentiable decoding of Pi3's outputs for the TTA losses (an ``OutputAdapter``).

Pi3's forward (``base_models/pi3/models/pi3.py`` in VGGT-Long) returns, for B batches of S
frames of H x W pixels:

- ``points`` (B,S,H,W,3): world points (Pi3's own frame: no camera is at the origin);
- ``local_points`` (B,S,H,W,3): the same points in each camera's frame (OpenCV axes; z > 0 is
  ``exp`` of the head's output);
- ``camera_poses`` (B,S,4,4): **camera-to-world** (rotation from an SVD orthogonalisation);
- ``conf`` (B,S,H,W,1): confidence *logits* (VGGT-Long's ``Pi3Adapter`` applies a sigmoid).

Pi3 predicts no intrinsics.  :func:`pinhole_from_local_points` fits them per frame from the
camera-frame points by weighted least squares on the pixel centres (j + 0.5, i + 0.5):
``u = fx x/z + cx``, ``v = fy y/z + cy``, differentiably (the weights, the sigmoid of the
confidence, are detached).  Depth is ``local_points[..., 2]``.
"""

from __future__ import annotations

from typing import Any, Mapping

import torch

from tta_plugin.decoding import DecodedOutputs, invert_rigid

__all__ = ["decode_pi3_outputs", "pinhole_from_local_points"]

_MIN_FOCAL = 1e-3   # pixels: a fit below it (a degenerate frame) is clamped


def _with_batch(t: torch.Tensor, ndim: int) -> torch.Tensor:
    return t.unsqueeze(0) if t.dim() == ndim - 1 else t


def pinhole_from_local_points(local_points: torch.Tensor, weights: torch.Tensor | None = None,
                              eps: float = 1e-6) -> torch.Tensor:
    """(...,3,3) pinhole intrinsics (pixels) that best project ``local_points`` onto their pixels.

    :param local_points: (...,H,W,3) camera-frame points (z forward).
    :param weights: optional (...,H,W) non-negative weights (detached here); points with
        z <= eps get weight 0.
    """
    H, W = local_points.shape[-3], local_points.shape[-2]
    z = local_points[..., 2]
    valid = (z > eps).to(local_points.dtype)
    w = valid if weights is None else valid * weights.detach().to(local_points.dtype).clamp_min(0)
    z_safe = torch.where(z > eps, z, torch.ones_like(z))
    a = local_points[..., 0] / z_safe
    b = local_points[..., 1] / z_safe
    dev, dt = local_points.device, local_points.dtype
    u = (torch.arange(W, device=dev, dtype=dt) + 0.5).expand(H, W)
    v = (torch.arange(H, device=dev, dtype=dt) + 0.5)[:, None].expand(H, W)
    total = w.sum(dim=(-2, -1)).clamp_min(eps)

    def fit(x: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mx = (w * x).sum(dim=(-2, -1)) / total
        mp = (w * p).sum(dim=(-2, -1)) / total
        var = (w * (x - mx[..., None, None]) ** 2).sum(dim=(-2, -1)) / total
        cov = (w * (x - mx[..., None, None]) * (p - mp[..., None, None])).sum(dim=(-2, -1)) / total
        f = (cov / var.clamp_min(eps)).clamp_min(_MIN_FOCAL)
        return f, mp - f * mx

    fx, cx = fit(a, u)
    fy, cy = fit(b, v)
    K = torch.zeros(*fx.shape, 3, 3, device=dev, dtype=dt)
    K[..., 0, 0], K[..., 0, 2], K[..., 1, 1], K[..., 1, 2], K[..., 2, 2] = fx, cx, fy, cy, 1.0
    return K


def decode_pi3_outputs(outputs: Mapping[str, Any], image_hw: tuple[int, int] | None = None) -> DecodedOutputs:
    """Pi3's output dict -> :class:`~tta_plugin.decoding.DecodedOutputs` (float32, batched).

    :raises KeyError: naming a missing output (``points``, ``local_points``, ``camera_poses``, ``conf``).
    """
    for key in ("points", "local_points", "camera_poses", "conf"):
        if key not in outputs:
            raise KeyError(f"Pi3 outputs: missing '{key}' (have {sorted(outputs)})")
    local = _with_batch(outputs["local_points"], 5).float()
    points = _with_batch(outputs["points"], 5).float()
    c2w = _with_batch(outputs["camera_poses"], 4).float()
    conf = _with_batch(outputs["conf"], 5 if outputs["conf"].shape[-1] == 1 else 4).float()
    if conf.shape[-1] == 1 and conf.dim() == 5:
        conf = conf[..., 0]
    conf = torch.sigmoid(conf)                                    # as VGGT-Long's Pi3Adapter
    K = pinhole_from_local_points(local, conf)
    return DecodedOutputs(depth=local[..., 2], cam_from_world=invert_rigid(c2w), world_from_cam=c2w, intrinsics=K,
                          depth_conf=conf, world_points=points, world_points_conf=conf)
