"""A tiny VGGT-format model: same input, same output dict, small enough for a CPU test.

Architecture (a miniature of VGGT's): a 14 x 14 patch embedding, one camera token per
frame (the first frame's differs from the others', as in VGGT), transformer blocks with
pre-LayerNorm that alternate frame attention and global attention, a pose-encoding head on
the camera tokens and two dense heads (depth + confidence, world points + confidence).

``forward(images)`` takes (S,3,H,W) or (B,S,3,H,W) RGB in [0,1] with H and W multiples of
14 and returns VGGT's keys and shapes (batch axis always present):

- ``pose_enc`` (B,S,9): T (3), quaternion xyzw (4), fov_h, fov_w (radians) of the
  world-to-camera extrinsic, world = first camera;
- ``pose_enc_list``: [pose_enc] (VGGT returns one entry per refinement iteration);
- ``depth`` (B,S,H,W,1), ``depth_conf`` (B,S,H,W);
- ``world_points`` (B,S,H,W,3), ``world_points_conf`` (B,S,H,W);
- ``images`` (B,S,3,H,W) in eval mode, as VGGT.

Activations follow VGGT: depth = exp, points = inverse log (sign(x)(e^|x| - 1)),
confidence = 1 + exp.  ``fit_to_scene`` trains it briefly on rendered frames so that its
predictions are good enough for the self-supervised losses to be informative.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from tta_plugin.testing.image_input import batched_images

__all__ = ["TinyVGGT", "Block", "fit_to_scene", "supervised_targets"]

_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(LN(x)), then x + mlp(LN(x))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 2.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class DenseHead(nn.Module):
    """LayerNorm + linear map from each patch token to its 14 x 14 pixels x channels."""

    def __init__(self, dim: int, channels: int, patch: int) -> None:
        super().__init__()
        self.patch = patch
        self.channels = channels
        self.norm = nn.LayerNorm(dim)
        self.hidden = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, channels * patch * patch)

    def forward(self, tokens: torch.Tensor, hw_patches: tuple[int, int]) -> torch.Tensor:
        """(N, h*w, D) -> (N, channels, h*14, w*14)."""
        N = tokens.shape[0]
        h, w = hw_patches
        x = self.out(F.gelu(self.hidden(self.norm(tokens))))                     # (N, h*w, C*p*p)
        x = x.reshape(N, h, w, self.channels, self.patch, self.patch)
        return x.permute(0, 3, 1, 4, 2, 5).reshape(N, self.channels, h * self.patch, w * self.patch)


def _sincos_2d(h: int, w: int, dim: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """(h*w, dim) fixed 2-D sine-cosine position embedding."""
    quarter = dim // 4
    omega = 1.0 / (100.0 ** (torch.arange(quarter, device=device, dtype=torch.float32) / max(quarter, 1)))
    yy, xx = torch.meshgrid(torch.arange(h, device=device, dtype=torch.float32),
                            torch.arange(w, device=device, dtype=torch.float32), indexing="ij")
    parts = []
    for coord in (yy.reshape(-1), xx.reshape(-1)):
        arg = coord[:, None] * omega[None]
        parts += [torch.sin(arg), torch.cos(arg)]
    pe = torch.cat(parts, dim=1)
    if pe.shape[1] < dim:
        pe = F.pad(pe, (0, dim - pe.shape[1]))
    return pe.to(dtype)


class TinyVGGT(nn.Module):
    """Miniature VGGT (see the module docstring for the output format).

    :param embed_dim: token width; ``depth``: number of blocks (even indices attend within
        a frame, odd ones across all frames); ``num_heads``: attention heads.
    :param init_depth: depth (m) the depth head predicts at initialisation.
    :param init_fov: field of view (radians) the pose head predicts at initialisation.
    :param max_frames: size of the learned frame-index embedding added to every token of a
        frame.  VGGT has no such embedding (only its first frame is special); a model this
        small cannot learn frame order from content in a few hundred steps, so the tiny
        model gets the hint.  Frames beyond ``max_frames`` reuse the last embedding.
    """

    patch_size = 14

    def __init__(self, embed_dim: int = 48, depth: int = 4, num_heads: int = 4, mlp_ratio: float = 2.0,
                 init_depth: float = 10.0, init_fov: float = 1.0, max_frames: int = 128) -> None:
        super().__init__()
        D = embed_dim
        p = self.patch_size
        self.patch_embed = nn.Conv2d(3, D, kernel_size=p, stride=p)
        self.embed_norm = nn.LayerNorm(D)
        self.camera_token = nn.Parameter(torch.zeros(2, D))
        nn.init.normal_(self.camera_token, std=0.02)
        self.frame_embed = nn.Parameter(torch.zeros(max_frames, D))
        nn.init.normal_(self.frame_embed, std=0.02)
        self.blocks = nn.ModuleList([Block(D, num_heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(D)
        self.camera_head = nn.Sequential(nn.LayerNorm(D), nn.Linear(D, D), nn.GELU(), nn.Linear(D, 9))
        self.depth_head = DenseHead(D, 2, p)
        self.point_head = DenseHead(D, 4, p)
        with torch.no_grad():
            last = self.camera_head[-1]
            last.weight.mul_(0.1)
            last.bias.copy_(torch.tensor([0, 0, 0, 0, 0, 0, 1.0, init_fov, init_fov]))
            self.depth_head.out.weight.mul_(0.1)
            self.depth_head.out.bias.view(2, -1)[0].fill_(math.log(init_depth))
            self.depth_head.out.bias.view(2, -1)[1].zero_()
            self.point_head.out.weight.mul_(0.1)
            self.point_head.out.bias.zero_()
        self.register_buffer("_mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> dict[str, Any]:
        images = batched_images(images, "TinyVGGT", self.patch_size)
        B, S, _, H, W = images.shape
        p = self.patch_size
        h, w = H // p, W // p
        x = (images.flatten(0, 1) - self._mean) / self._std
        tok = self.patch_embed(x).flatten(2).transpose(1, 2)                      # (B*S, h*w, D)
        tok = self.embed_norm(tok) + _sincos_2d(h, w, tok.shape[-1], tok.device, tok.dtype)
        cam = torch.cat((self.camera_token[:1].expand(1, -1), self.camera_token[1:].expand(S - 1, -1)), 0)
        cam = cam[None].expand(B, S, -1).reshape(B * S, 1, -1).to(tok.dtype)
        tok = torch.cat((cam, tok), dim=1)                                        # (B*S, 1+h*w, D)
        idx = torch.arange(S, device=tok.device).clamp_max(self.frame_embed.shape[0] - 1)
        tok = tok + self.frame_embed[idx].to(tok.dtype).repeat(B, 1)[:, None]
        N = tok.shape[1]
        for i, blk in enumerate(self.blocks):
            if i % 2 == 0:
                tok = blk(tok)                                                    # frame attention
            else:
                tok = blk(tok.reshape(B, S * N, -1)).reshape(B * S, N, -1)        # global attention
        tok = self.norm(tok)
        pose_enc = self.camera_head(tok[:, 0]).reshape(B, S, 9)
        dense = tok[:, 1:]
        d = self.depth_head(dense, (h, w)).reshape(B, S, 2, H, W)
        pts = self.point_head(dense, (h, w)).reshape(B, S, 4, H, W)
        xyz = pts[:, :, :3].permute(0, 1, 3, 4, 2)
        out: dict[str, Any] = {
            "pose_enc": pose_enc,
            "pose_enc_list": [pose_enc],
            "depth": torch.exp(d[:, :, 0])[..., None],
            "depth_conf": 1.0 + torch.exp(d[:, :, 1]),
            "world_points": torch.sign(xyz) * torch.expm1(xyz.abs()),
            "world_points_conf": 1.0 + torch.exp(pts[:, :, 3]),
        }
        if not self.training:
            out["images"] = images
        return out


# ------------------------------------------------------------------------ supervised fit
def supervised_targets(cam_from_world: torch.Tensor, intrinsics: torch.Tensor, depth: torch.Tensor
                       ) -> dict[str, torch.Tensor]:
    """VGGT-convention targets for one clip.

    :param cam_from_world: (S,4,4) world-to-camera poses in any world frame.
    :param intrinsics: (S,3,3).
    :param depth: (S,H,W) z-depth.
    :return: ``pose_enc`` (S,9) relative to the first camera (VGGT's world frame) and
        ``world_points`` (S,H,W,3) in that frame.
    """
    from ..decoding import extri_intri_to_pose_encoding, invert_rigid, unproject_depth

    rel = cam_from_world @ invert_rigid(cam_from_world[:1])
    hw = tuple(depth.shape[-2:])
    enc = extri_intri_to_pose_encoding(rel, intrinsics, hw)
    pts = unproject_depth(depth, intrinsics, invert_rigid(rel))
    return {"pose_enc": enc, "world_points": pts}


def fit_to_scene(model: TinyVGGT, images: torch.Tensor, depth: torch.Tensor, cam_from_world: torch.Tensor,
                 intrinsics: torch.Tensor, clip_len: int = 3, steps: int = 200, lr: float = 3e-3,
                 seed: int = 0, clip_starts: Sequence[int] | None = None) -> list[float]:
    """Train ``model`` briefly, with supervision, on clips of a rendered sequence.

    :param images: (N,3,H,W) in [0,1]; ``depth`` (N,H,W); ``cam_from_world`` (N,4,4)
        world-to-camera; ``intrinsics`` (N,3,3).
    :param clip_len: frames per training clip (random contiguous clips, seeded).
    :return: the training losses, one per step.  The model is left in eval mode.
    """
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    N = images.shape[0]
    starts = list(clip_starts) if clip_starts is not None else list(range(N - clip_len + 1))
    losses = []
    model.train()
    for step in range(steps):
        s = starts[int(torch.randint(len(starts), (1,), generator=gen))]
        sl = slice(s, s + clip_len)
        tgt = supervised_targets(cam_from_world[sl].double(), intrinsics[sl].double(), depth[sl].double())
        out = model(images[sl][None])
        d_pred = out["depth"][0, ..., 0]
        loss_depth = (torch.log(d_pred) - torch.log(depth[sl])).abs().mean()
        loss_pose = (out["pose_enc"][0] - tgt["pose_enc"].float()).abs().mean()
        pts_t = tgt["world_points"].float()
        scale = depth[sl][..., None].clamp_min(1.0)
        loss_pts = ((out["world_points"][0] - pts_t).abs() / scale).mean()
        loss = loss_depth + 5.0 * loss_pose + loss_pts
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    model.eval()
    return losses
