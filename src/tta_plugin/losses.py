"""The three self-supervised TTA losses, all differentiable, on decoded model outputs.

- photometric: each frame is reconstructed from each neighbour by inverse warping the
  neighbour with the frame's predicted depth, the predicted relative pose and intrinsics
  (``grid_sample``); the error is ``a (1 - SSIM) / 2 + (1 - a) |I - I_warped|`` with
  a = 0.85, averaged over pixels whose projection lands inside the neighbour in front of
  its camera.
- geometric: confidence-weighted centroid discrepancy of neighbouring frames' point
  clouds in the world (first-camera) frame.
- smoothness: mean squared second difference of the camera centres (camera-to-world
  translations) along the frames.

Frames: ``cam_from_world`` is world-to-camera, ``world_from_cam`` camera-to-world; the
relative pose that maps target-camera points into the source camera is
``cam_from_world[s] @ world_from_cam[t]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .decoding import DecodedOutputs, pixel_rays, unproject_depth
from .ssim import ssim_map

__all__ = [
    "LossTerms",
    "inverse_warp",
    "photometric_loss",
    "geometric_loss",
    "smoothness_loss",
    "compute_losses",
]


@dataclass
class LossTerms:
    """Weighted total and the three unweighted terms (0-dim tensors), plus diagnostics."""

    total: torch.Tensor
    photo: torch.Tensor
    geo: torch.Tensor
    smooth: torch.Tensor
    valid_fraction: float = 0.0

    def is_finite(self) -> bool:
        return bool(torch.isfinite(self.total).item())

    def as_floats(self) -> dict[str, float]:
        return {"total": float(self.total.detach()), "photo": float(self.photo.detach()),
                "geo": float(self.geo.detach()), "smooth": float(self.smooth.detach()),
                "valid_fraction": float(self.valid_fraction)}


def _project(depth_t: torch.Tensor, K_t: torch.Tensor, K_s: torch.Tensor, s_from_t: torch.Tensor,
             hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Projection of the target's pixels into the source: (proj (N,H,W,3) = K_s X_s, z (N,H,W))."""
    pts_t = pixel_rays(K_t, hw) * depth_t[..., None]                              # (N,H,W,3)
    R = s_from_t[:, None, None, :3, :3]
    t = s_from_t[:, None, None, :3, 3]
    pts_s = (R @ pts_t[..., None])[..., 0] + t                                    # (N,H,W,3)
    proj = (K_s[:, None, None] @ pts_s[..., None])[..., 0]
    return proj, pts_s[..., 2]


def inverse_warp(source: torch.Tensor, depth_t: torch.Tensor, K_t: torch.Tensor, K_s: torch.Tensor,
                 s_from_t: torch.Tensor, min_depth: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample the source image at the projections of the target's pixels.

    :param source: (N,C,H,W) source images.
    :param depth_t: (N,H,W) target z-depth.
    :param K_t, K_s: (N,3,3) intrinsics of target and source, pixels of H x W.
    :param s_from_t: (N,4,4) rigid transform from target-camera to source-camera coordinates.
    :return: warped (N,C,H,W) (the source as seen from the target) and valid (N,H,W) bool:
        finite positive target depth, projection in front of the source camera and inside
        its image.  ``valid`` carries no gradient.

    Gradient safety ("double where"): validity is decided first, without gradients, from
    the same operations; the differentiable pass then replaces the depth and the
    projective division of every invalid pixel by safe values *before* those operations.
    A masked division whose discarded branch is infinite would otherwise turn the zero
    gradient of the mask into 0 * inf = NaN (zero valid pixels must give a zero, finite
    gradient).  For the valid pixels, |u/W|, |v/H| <= 1 and z > ``min_depth``, so the
    derivatives of the division are bounded.
    """
    N, C, H, W = source.shape
    with torch.no_grad():
        good = torch.isfinite(depth_t) & (depth_t > min_depth)
        proj0, z0 = _project(torch.where(good, depth_t, torch.ones_like(depth_t)), K_t, K_s, s_from_t, (H, W))
        in_front = torch.isfinite(z0) & (z0 > min_depth)
        z_div = torch.where(in_front, z0, torch.ones_like(z0))
        gx0 = 2.0 * proj0[..., 0] / z_div / W - 1.0
        gy0 = 2.0 * proj0[..., 1] / z_div / H - 1.0
        inside = (gx0 > -1) & (gx0 < 1) & (gy0 > -1) & (gy0 < 1)                  # False for NaN
        valid = good & in_front & inside
    depth_safe = torch.where(valid, depth_t, torch.ones_like(depth_t))
    proj, z = _project(depth_safe, K_t, K_s, s_from_t, (H, W))
    z_safe = torch.where(valid, z, torch.ones_like(z))
    proj_safe = torch.where(valid[..., None], proj, torch.zeros_like(proj))
    # align_corners=False: normalised -1 / +1 are the outer edges of the border pixels.
    gx = 2.0 * (proj_safe[..., 0] / z_safe) / W - 1.0
    gy = 2.0 * (proj_safe[..., 1] / z_safe) / H - 1.0
    grid = torch.where(valid[..., None], torch.stack((gx, gy), dim=-1), torch.zeros(1, dtype=gx.dtype,
                                                                                      device=gx.device))
    warped = F.grid_sample(source, grid.to(source.dtype), mode="bilinear", padding_mode="border",
                           align_corners=False)
    return warped, valid


def _neighbour_pairs(S: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Target and source indices of every ordered pair of neighbouring frames."""
    a = torch.arange(S - 1, device=device)
    return torch.cat((a, a + 1)), torch.cat((a + 1, a))


def photometric_loss(images: torch.Tensor, out: DecodedOutputs, ssim_weight: float = 0.85,
                     ssim_window: str = "uniform", ssim_win_size: int = 3, ssim_sigma: float = 1.5
                     ) -> tuple[torch.Tensor, float]:
    """Masked SSIM + L1 reconstruction error between neighbouring frames.

    :param images: (B,S,3,H,W) in [0, 1], the frames the model saw.  Resized to the
        depth maps' size if that differs.
    :param out: decoded outputs with depth (B,S,H,W), poses and intrinsics.
    :return: (loss, valid fraction).  Both warping directions of every neighbouring pair
        are used; invalid pixels are zeroed in both images before SSIM, so they add no
        error to their neighbours' windows, and are left out of the mean.
    """
    B, S = images.shape[:2]
    if S < 2:
        return images.new_zeros(()), 0.0
    H, W = out.image_hw
    if images.shape[-2:] != (H, W):
        images = F.interpolate(images.flatten(0, 1), size=(H, W), mode="bilinear", align_corners=False,
                               antialias=True).unflatten(0, (B, S))
    tgt, src = _neighbour_pairs(S, images.device)
    P = tgt.numel()
    target = images[:, tgt].flatten(0, 1)                                        # (B*P,3,H,W)
    source = images[:, src].flatten(0, 1)
    depth_t = out.depth[:, tgt].flatten(0, 1)
    K_t = out.intrinsics[:, tgt].flatten(0, 1)
    K_s = out.intrinsics[:, src].flatten(0, 1)
    s_from_t = (out.cam_from_world[:, src] @ out.world_from_cam[:, tgt]).flatten(0, 1)
    warped, valid = inverse_warp(source, depth_t, K_t, K_s, s_from_t)
    m = valid[:, None].to(target.dtype)
    t_m, w_m = target * m, warped * m
    dssim = ((1.0 - ssim_map(t_m, w_m, window=ssim_window, win_size=ssim_win_size, sigma=ssim_sigma)) / 2.0
             ).clamp(0.0, 1.0)
    l1 = (t_m - w_m).abs()
    err = (ssim_weight * dssim + (1.0 - ssim_weight) * l1).mean(dim=1)            # (B*P,H,W)
    n_valid = m[:, 0].sum()
    loss = (err * m[:, 0]).sum() / n_valid.clamp_min(1.0)
    frac = float(n_valid.detach()) / float(B * P * H * W)
    return loss, frac


def _frame_points(out: DecodedOutputs) -> tuple[torch.Tensor, torch.Tensor]:
    """World-frame points (B,S,H,W,3) and detached weights (B,S,H,W) of every frame."""
    if out.world_points is not None:
        pts = out.world_points
        conf = out.world_points_conf
    else:
        pts = unproject_depth(out.depth, out.intrinsics, out.world_from_cam)
        conf = out.depth_conf
    w = torch.ones(pts.shape[:-1], dtype=pts.dtype, device=pts.device) if conf is None else conf.detach().to(pts.dtype)
    ok = torch.isfinite(pts).all(-1) & torch.isfinite(w) & (w > 0)
    w = torch.where(ok, w, torch.zeros_like(w))
    pts = torch.where(ok[..., None], pts, torch.zeros_like(pts))
    return pts, w


def geometric_loss(out: DecodedOutputs, normalise_scale: bool = True, eps: float = 1e-8) -> torch.Tensor:
    """Confidence-weighted centroid discrepancy of neighbouring frames' point clouds.

    c_i = sum_p w_p x_p / sum_p w_p over frame i's points (world frame; ``world_points``
    when the model gives them, else depth unprojected with the predicted pose), weights =
    confidences (detached, so the model cannot lower the loss by moving confidence).
    Loss = mean_i |c_i - c_{i+1}|^2, divided by the frames' mean weighted squared spread
    about their centroids when ``normalise_scale`` (scale-invariant).
    """
    pts, w = _frame_points(out)
    S = pts.shape[1]
    if S < 2:
        return pts.new_zeros(())
    pts = pts.flatten(2, 3)                                                       # (B,S,HW,3)
    w = w.flatten(2, 3)[..., None]
    wsum = w.sum(2).clamp_min(eps)                                               # (B,S,1)
    c = (w * pts).sum(2) / wsum                                                  # (B,S,3)
    d2 = ((c[:, 1:] - c[:, :-1]) ** 2).sum(-1)                                   # (B,S-1)
    if normalise_scale:
        spread = (w * (pts - c[:, :, None]) ** 2).sum((2, 3)) / wsum[..., 0]     # (B,S)
        d2 = d2 / (0.5 * (spread[:, 1:] + spread[:, :-1]) + eps)
    return d2.mean()


def smoothness_loss(out: DecodedOutputs, normalise_scale: bool = True, eps: float = 1e-8) -> torch.Tensor:
    """Mean squared second difference of camera centres (camera-to-world translations).

    With ``normalise_scale`` divided by the mean squared first difference (the squared
    step length), which makes it scale-invariant and at most 4.  Zero for fewer than 3
    frames.
    """
    c = out.camera_centers                                                       # (B,S,3)
    if c.shape[1] < 3:
        return c.new_zeros(())
    d2 = c[:, 2:] - 2 * c[:, 1:-1] + c[:, :-2]
    loss = (d2 ** 2).sum(-1).mean()
    if normalise_scale:
        d1 = c[:, 1:] - c[:, :-1]
        loss = loss / ((d1 ** 2).sum(-1).mean() + eps)
    return loss


def compute_losses(images: torch.Tensor, out: DecodedOutputs, w_photo: float = 1.0, w_geo: float = 0.5,
                   w_smooth: float = 0.1, ssim_weight: float = 0.85, ssim_window: str = "uniform",
                   ssim_win_size: int = 3, ssim_sigma: float = 1.5, normalise_scale: bool = True) -> LossTerms:
    """Total = w_photo photo + w_geo geo + w_smooth smooth, in float32.

    :param images: (B,S,3,H,W) in [0, 1].
    :param out: decoded outputs (any float dtype; cast to float32 here).
    """
    out = out.float()
    images = images.float()
    photo, frac = photometric_loss(images, out, ssim_weight, ssim_window, ssim_win_size, ssim_sigma)
    geo = geometric_loss(out, normalise_scale)
    smooth = smoothness_loss(out, normalise_scale)
    total = w_photo * photo + w_geo * geo + w_smooth * smooth
    return LossTerms(total=total, photo=photo, geo=geo, smooth=smooth, valid_fraction=frac)
