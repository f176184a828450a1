"""A Pi3-architecture model of our own, for testing TTA on VGGT-Long's Pi3 backbone.

Written from the structure of ``base_models/pi3/models/pi3.py`` and its ``layers/``
(camera_head, transformer_head, block) in DengKaiCQ/VGGT-Long at commit 6b9f61f; no code is
copied.  Randomly initialised (no Pi3 weights can be loaded here), configurable in width and
depth (Pi3 itself is fixed at a DINOv2 ViT-L/14 encoder and a 36-block decoder of width 1024).
The layers are those of :mod:`tta_plugin.testing.vggt_arch` (pre-norm blocks with LayerScale,
qk-norm, 2-D RoPE), which are the same building blocks.

Structure (Pi3's names):

- ``encoder``: a DINOv2-style ViT/14 with register tokens; its normalised patch tokens;
- ``decoder``: ``dec_depth`` blocks alternating frame attention (even index, (B*N, P, C)) and
  global attention (odd index, (B, N*P, C)), 2-D RoPE (frequency 100) with the patch positions
  + 1 and ``register_token`` (5 per frame, position 0) in front, qk-norm, LayerScale 0.01;
  the outputs of the last two blocks concatenated (2C);
- ``point_decoder`` / ``conf_decoder`` / ``camera_decoder``: ``TransformerDecoder`` (a linear
  projection, ``head_depth`` RoPE blocks without qk-norm or LayerScale, a linear output);
- ``point_head`` / ``conf_head``: ``LinearPts3d`` (a linear map to 14x14 values per patch and
  a pixel shuffle); local points ``(xy z, z)`` with ``z = exp``; the confidence a logit;
- ``camera_head``: two residual MLP blocks, mean over the patch grid, an MLP, ``fc_t`` (3) and
  ``fc_rot`` (9) made a rotation by SVD orthogonalisation: camera-to-world 4x4 poses;
- ``points = camera_poses @ local_points``.

``forward(imgs)`` takes (B,N,3,H,W) in [0,1] (H, W multiples of 14), normalises them with
ImageNet's mean and std and returns ``points``, ``local_points``, ``conf`` (B,N,H,W,1) and
``camera_poses`` (B,N,4,4).  As Pi3, the heads run in float32 with autocast disabled.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from tta_plugin.testing.vggt_arch import Block, PatchViT, RoPE2D

__all__ = ["Pi3ArchConfig", "Pi3Arch", "small_pi3_config"]


@dataclass(frozen=True)
class Pi3ArchConfig:
    """Sizes (Pi3's in brackets): encoder width/depth/heads [1024/24/16], decoder [1024/36/16],
    head decoders [1024 wide, 5 deep, 16 heads], camera head width [512], register tokens [5]."""

    enc_dim: int = 1024
    enc_depth: int = 24
    enc_heads: int = 16
    dec_dim: int = 1024
    dec_depth: int = 36
    dec_heads: int = 16
    head_dim: int = 1024
    head_depth: int = 5
    head_heads: int = 16
    camera_dim: int = 512
    num_register_tokens: int = 5
    img_size: int = 518

    def __post_init__(self) -> None:
        if self.dec_depth < 2 or self.dec_depth % 2:
            raise ValueError(f"dec_depth must be even and >= 2 (frame and global blocks alternate), got {self.dec_depth}")


def small_pi3_config(width: int = 32, depth: int = 2, heads: int = 2, img_size: int = 518) -> Pi3ArchConfig:
    """A test-sized configuration (a few hundred thousand parameters)."""
    return Pi3ArchConfig(enc_dim=width, enc_depth=depth, enc_heads=heads, dec_dim=width, dec_depth=max(2, depth),
                         dec_heads=heads, head_dim=width, head_depth=1, head_heads=heads, camera_dim=width,
                         img_size=img_size)


class TransformerDecoder(nn.Module):
    """Pi3's ``TransformerDecoder``: projection, RoPE blocks (no qk-norm, no LayerScale), linear out."""

    def __init__(self, in_dim: int, out_dim: int, dim: int, depth: int, heads: int, rope: RoPE2D) -> None:
        super().__init__()
        self.projects = nn.Linear(in_dim, dim)
        self.blocks = nn.ModuleList([Block(dim, heads, init_values=1.0, qk_norm=False, rope=rope)
                                     for _ in range(depth)])
        self.linear_out = nn.Linear(dim, out_dim)

    def forward(self, hidden: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        hidden = self.projects(hidden)
        for blk in self.blocks:
            hidden = blk(hidden, pos)
        return self.linear_out(hidden)


class LinearPts3d(nn.Module):
    """Pi3's ``LinearPts3d``: per patch token ``output_dim`` x 14 x 14 values, pixel-shuffled."""

    def __init__(self, dim: int, output_dim: int, patch: int = 14) -> None:
        super().__init__()
        self.patch = patch
        self.proj = nn.Linear(dim, output_dim * patch * patch)

    def forward(self, tokens: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
        """(BN, P, C) -> (BN, H, W, output_dim)."""
        H, W = hw
        feat = self.proj(tokens).transpose(-1, -2).reshape(tokens.shape[0], -1, H // self.patch, W // self.patch)
        return F.pixel_shuffle(feat, self.patch).permute(0, 2, 3, 1)


class ResConvBlock(nn.Module):
    """Pi3's camera-head residual block: three ReLU linears added to the input."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.res_conv1 = nn.Linear(dim, dim)
        self.res_conv2 = nn.Linear(dim, dim)
        self.res_conv3 = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + F.relu(self.res_conv3(F.relu(self.res_conv2(F.relu(self.res_conv1(x))))))


def svd_orthogonalize(m: torch.Tensor) -> torch.Tensor:
    """(N,9) -> (N,3,3) rotations: the rows normalised, the nearest rotation by SVD (det +1)."""
    m = F.normalize(m.reshape(-1, 3, 3), p=2, dim=-1).transpose(-1, -2)
    U, _, Vh = torch.linalg.svd(m)
    V = Vh.transpose(-1, -2)
    det = torch.det(V @ U.transpose(-1, -2))
    return torch.cat((V[..., :-1], V[..., -1:] * det[:, None, None]), dim=-1) @ U.transpose(-1, -2)


class CameraHead(nn.Module):
    """Pi3's ``CameraHead``: camera-to-world (N,4,4) from the camera decoder's patch tokens."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.res_conv = nn.ModuleList([ResConvBlock(dim) for _ in range(2)])
        self.more_mlps = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU())
        self.fc_t = nn.Linear(dim, 3)
        self.fc_rot = nn.Linear(dim, 9)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        for blk in self.res_conv:
            feat = blk(feat)
        feat = self.more_mlps(feat.mean(dim=1))                     # the average pool over the patch grid
        pose = torch.zeros(feat.shape[0], 4, 4, device=feat.device, dtype=torch.float32)
        pose[:, :3, :3] = svd_orthogonalize(self.fc_rot(feat.float()))
        pose[:, :3, 3] = self.fc_t(feat.float())
        pose[:, 3, 3] = 1.0
        return pose


class Pi3Arch(nn.Module):
    """Pi3's architecture at configurable sizes (see the module docstring)."""

    patch_size = 14

    def __init__(self, config: Pi3ArchConfig | None = None) -> None:
        super().__init__()
        c = self.config = config or Pi3ArchConfig()
        self.encoder = PatchViT(c.enc_dim, c.enc_depth, c.enc_heads, img_size=c.img_size)
        del self.encoder.mask_token                                 # Pi3 deletes it too
        self.rope = RoPE2D(100.0)
        self.decoder = nn.ModuleList([Block(c.dec_dim, c.dec_heads, init_values=0.01, qk_norm=True, rope=self.rope)
                                      for _ in range(c.dec_depth)])
        self.enc_proj = nn.Identity() if c.enc_dim == c.dec_dim else nn.Linear(c.enc_dim, c.dec_dim)
        self.patch_start_idx = c.num_register_tokens
        self.register_token = nn.Parameter(torch.randn(1, 1, c.num_register_tokens, c.dec_dim) * 1e-6)
        self.point_decoder = TransformerDecoder(2 * c.dec_dim, c.head_dim, c.head_dim, c.head_depth, c.head_heads,
                                                self.rope)
        self.point_head = LinearPts3d(c.head_dim, 3)
        self.conf_decoder = TransformerDecoder(2 * c.dec_dim, c.head_dim, c.head_dim, c.head_depth, c.head_heads,
                                               self.rope)
        self.conf_head = LinearPts3d(c.head_dim, 1)
        self.camera_decoder = TransformerDecoder(2 * c.dec_dim, c.camera_dim, c.head_dim, c.head_depth,
                                                 c.head_heads, self.rope)
        self.camera_head = CameraHead(c.camera_dim)
        self.register_buffer("image_mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def _positions(self, BN: int, h: int, w: int, device: torch.device) -> torch.Tensor:
        rows, cols = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
        pos = torch.stack((rows, cols), dim=-1).reshape(1, h * w, 2) + 1
        special = torch.zeros(1, self.patch_start_idx, 2, dtype=pos.dtype, device=device)
        return torch.cat((special, pos), dim=1).expand(BN, -1, -1)

    def decode(self, hidden: torch.Tensor, B: int, N: int, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
        reg = self.register_token.to(hidden.dtype).expand(B, N, -1, -1).reshape(B * N, self.patch_start_idx, -1)
        hidden = torch.cat((reg, hidden), dim=1)
        P = hidden.shape[1]
        pos = self._positions(B * N, h, w, hidden.device)
        outs = []
        for i, blk in enumerate(self.decoder):
            if i % 2 == 0:                                        # frame attention
                hidden = blk(hidden.reshape(B * N, P, -1), pos)
            else:                                                 # global attention over all frames
                hidden = blk(hidden.reshape(B, N * P, -1), pos.reshape(B, N * P, 2))
            if i + 1 >= len(self.decoder) - 1:
                outs.append(hidden.reshape(B * N, P, -1))
        return torch.cat(outs, dim=-1), pos

    def forward(self, imgs: torch.Tensor) -> dict[str, torch.Tensor]:
        if imgs.dim() != 5:
            raise ValueError(f"Pi3 expects (B,N,3,H,W) images, got shape {tuple(imgs.shape)}")
        B, N, _, H, W = imgs.shape
        h, w = H // self.patch_size, W // self.patch_size
        x = ((imgs - self.image_mean.to(imgs.dtype)) / self.image_std.to(imgs.dtype)).reshape(B * N, 3, H, W)
        hidden = self.enc_proj(self.encoder(x))
        hidden, pos = self.decode(hidden, B, N, h, w)
        point_hidden = self.point_decoder(hidden, pos)
        conf_hidden = self.conf_decoder(hidden, pos)
        camera_hidden = self.camera_decoder(hidden, pos)
        with torch.autocast(device_type=imgs.device.type, enabled=False):
            s = self.patch_start_idx
            ret = self.point_head(point_hidden[:, s:].float(), (H, W)).reshape(B, N, H, W, 3)
            xy, z = ret.split([2, 1], dim=-1)
            z = torch.exp(z)
            local_points = torch.cat((xy * z, z), dim=-1)
            conf = self.conf_head(conf_hidden[:, s:].float(), (H, W)).reshape(B, N, H, W, 1)
            poses = self.camera_head(camera_hidden[:, s:].float()).reshape(B, N, 4, 4)
            homog = torch.cat((local_points, torch.ones_like(local_points[..., :1])), dim=-1)
            points = torch.einsum("bnij,bnhwj->bnhwi", poses, homog)[..., :3]
        return {"points": points, "local_points": local_points, "conf": conf, "camera_poses": poses}
