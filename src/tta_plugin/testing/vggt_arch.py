"""A VGGT-architecture model of our own, for testing and benchmarking TTA.

Written from the VGGT paper (Wang et al., CVPR 2025) and the *structure* of its public
code (facebookresearch/vggt: ``models/aggregator.py``, ``heads/camera_head.py``,
``heads/dpt_head.py``, ``heads/head_act.py``, ``layers/block.py``); no code is copied.
Randomly initialised (no trained VGGT weights can be loaded here), configurable in depth
and width, and real-sized at VGGT-1B's published sizes (:func:`vggt_1b_config`).

Structure (names follow VGGT's, so that norm selection and checkpointing see what they
would see in the real model):

- ``aggregator.patch_embed``: a DINOv2-style ViT/14 (conv patch embedding, class and 4
  register tokens, a learned position table for a 518 px square interpolated to the input
  grid, pre-norm blocks with LayerScale, a final LayerNorm); its normalised patch tokens
  (B*S, h*w, C) are the aggregator's input.
- ``aggregator``: per frame one camera token and ``num_register_tokens`` register tokens
  (the first frame's differ from the others', as in VGGT), then ``depth`` pairs of blocks
  alternating *frame* attention (within each frame, (B*S, P, C)) and *global* attention
  (over all frames, (B, S*P, C)).  Blocks: pre-LayerNorm, multi-head attention with
  qk-norm (LayerNorm over the head dimension) and 2-D rotary position embedding of the
  patch positions (special tokens at position 0), LayerScale, a GELU MLP.  Output: for
  each pair the concatenation [frame, global] (B, S, P, 2C).
- ``camera_head``: the camera tokens of the last layer, refined in ``camera_iters``
  iterations: the current encoding (detached) modulates the normalised tokens (adaLN
  shift/scale/gate), a trunk of ``camera_trunk_depth`` blocks, an MLP predicts a delta of
  ``pose_enc`` (absT (3), quaternion xyzw (4), FoV h/w (2)); activations: linear T and
  quaternion, ReLU FoV (VGGT's ``fl_act='relu'``).
- ``depth_head`` / ``point_head``: DPT heads on 4 intermediate layers (1x1 projections,
  resampling to 4x, 2x, 1x, 1/2x the patch grid, 3x3 convs to ``dpt_features``, residual
  fusion blocks with bilinear upsampling, two output convs at full resolution), with
  VGGT's activations: depth ``exp``, points ``inv_log`` (sign(x)(e^|x| - 1)), confidences
  ``expp1`` (1 + e^x).

``forward(images)`` takes (S,3,H,W) or (B,S,3,H,W) in [0,1], H and W multiples of 14,
and returns VGGT's dict: ``pose_enc`` (B,S,9), ``pose_enc_list``, ``depth`` (B,S,H,W,1),
``depth_conf`` (B,S,H,W), ``world_points`` (B,S,H,W,3), ``world_points_conf`` (B,S,H,W)
and, in eval mode, ``images``.  As VGGT, the heads run with autocast disabled (in the
parameters' own dtype); the aggregator runs under whatever autocast the caller set.

Not built: VGGT's track head (TTA does not use it).  At :func:`vggt_1b_config` the model
has 1.19 B parameters (aggregator 909 M, of which the ViT-L/14 patch embedding 304 M;
camera head 216 M; each DPT head 33 M): 0.8 % below the paper's "1.2 billion"
(:data:`VGGT_1B_PARAMS`; ``tests/test_tta_vggt_arch.py`` counts it on the meta device,
allocating nothing).  VGGT-1B's released checkpoint (about 5 GB of float32, so about
1.26 B) also holds the track head, which is the rest of the difference.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from tta_plugin.testing.image_input import batched_images

__all__ = ["VGGTArchConfig", "VGGTArch", "vggt_1b_config", "small_config", "trained_config", "load_trained_small",
           "VGGT_1B_PARAMS", "TRAINED_WEIGHTS", "count_parameters"]

#: VGGT-1B's parameter count as the paper states it ("1.2 billion parameters").
VGGT_1B_PARAMS = 1.2e9

_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


@dataclass
class VGGTArchConfig:
    """Sizes of a :class:`VGGTArch`.  Defaults: a small CPU test size.

    :param embed_dim: aggregator width C (VGGT-1B: 1024); the heads see 2C.
    :param depth: frame/global block pairs (VGGT-1B: 24).
    :param num_heads: attention heads of the aggregator (16).
    :param patch_dim, patch_depth, patch_heads: the DINOv2 patch-embedding ViT (ViT-L/14:
        1024, 24, 16; ViT-S/14: 384, 12, 6).  ``patch_dim`` must equal ``embed_dim``.
    :param camera_trunk_depth, camera_heads, camera_iters: camera head (4, 16, 4).
    :param dpt_features: DPT fusion width (256); ``dpt_out_channels`` of the 4 projections
        ((256, 512, 1024, 1024)); ``intermediate_layers``: which aggregator layers feed
        them (VGGT: (4, 11, 17, 23); None: the same fractions of ``depth``).
    :param img_size: square size the patch ViT's position table is built for (VGGT: 518;
        the small default 56 keeps the table small; it is interpolated to any input).
    """

    embed_dim: int = 32
    depth: int = 2
    num_heads: int = 2
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    patch_dim: int = 32
    patch_depth: int = 1
    patch_heads: int = 2
    camera_trunk_depth: int = 1
    camera_heads: int = 2
    camera_iters: int = 4
    dpt_features: int = 16
    dpt_out_channels: tuple[int, ...] = (16, 16, 32, 32)
    intermediate_layers: tuple[int, ...] | None = None
    img_size: int = 56
    rope_freq: float = 100.0
    init_values: float = 0.01

    def layers(self) -> tuple[int, ...]:
        if self.intermediate_layers is not None:
            return tuple(int(i) for i in self.intermediate_layers)
        return tuple(int(round(v * (self.depth - 1) / 23)) for v in (4, 11, 17, 23))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def vggt_1b_config() -> VGGTArchConfig:
    """VGGT-1B's published sizes (ViT-L/14 patch embedding, 24 AA pairs at 1024, heads at 2048)."""
    return VGGTArchConfig(embed_dim=1024, depth=24, num_heads=16, patch_dim=1024, patch_depth=24, patch_heads=16,
                          camera_trunk_depth=4, camera_heads=16, dpt_features=256,
                          dpt_out_channels=(256, 512, 1024, 1024), intermediate_layers=(4, 11, 17, 23), img_size=518)


def small_config(width: int = 32, depth: int = 2, heads: int = 2, img_size: int = 518) -> VGGTArchConfig:
    """A CPU-sized model of ``width`` (a multiple of 4 * heads) and ``depth`` pairs, with
    VGGT's proportions (one patch-ViT block, a one-block camera trunk, DPT heads at width/2)."""
    return VGGTArchConfig(embed_dim=width, depth=depth, num_heads=heads, patch_dim=width, patch_depth=1,
                          patch_heads=heads, camera_trunk_depth=1, camera_heads=heads,
                          dpt_features=max(8, width // 2), dpt_out_channels=(width // 2, width, 2 * width, 2 * width),
                          img_size=img_size)


#: package-data file of the small model trained on the rendered drive (float16 state dict)
TRAINED_WEIGHTS = "weights/vggt_arch_small.pt"


def trained_config() -> VGGTArchConfig:
    """The size of the shipped trained model: :class:`VGGTArchConfig`'s defaults."""
    return VGGTArchConfig()


def load_trained_small(dtype: torch.dtype = torch.float32) -> "VGGTArch":
    """The small model briefly trained (supervised) on the clean rendered drive, in eval mode.

    Weights: ``tta_plugin/testing/weights/vggt_arch_small.pt`` (float16, written by
    ``benchmarks/bench_tta_domain_shift.py --train``); returned in ``dtype``.
    """
    from importlib import resources

    ref = resources.files("tta_plugin.testing").joinpath(TRAINED_WEIGHTS)
    with resources.as_file(ref) as path:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    model = VGGTArch(VGGTArchConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in blob["config"].items()}))
    model.load_state_dict({k: v.float() for k, v in blob["state_dict"].items()})
    return model.to(dtype).eval()


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# ============================================================================ layers
class RoPE2D(nn.Module):
    """2-D rotary embedding: the first half of each head's channels rotates with the row
    index, the second half with the column index (frequencies ``base^(-2k/d)``)."""

    def __init__(self, base: float = 100.0) -> None:
        super().__init__()
        self.base = float(base)

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """:param x: (B,heads,N,d); :param pos: (B,N,2) integer (row, col) positions."""
        d = x.shape[-1]
        half = d // 2
        out = []
        for axis, part in enumerate((x[..., :half], x[..., half:2 * half])):
            n = part.shape[-1] // 2
            inv = self.base ** (-torch.arange(n, device=x.device, dtype=torch.float32) / max(n, 1))
            ang = pos[..., axis].float()[:, None, :, None] * inv                      # (B,1,N,n)
            cos, sin = ang.cos().to(x.dtype), ang.sin().to(x.dtype)
            a, b = part[..., :n], part[..., n:2 * n]
            out.append(torch.cat((a * cos - b * sin, a * sin + b * cos), dim=-1))
        if d > 2 * half:
            out.append(x[..., 2 * half:])
        return torch.cat(out, dim=-1)


class Attention(nn.Module):
    """Multi-head self-attention with optional qk-norm and 2-D RoPE."""

    def __init__(self, dim: int, num_heads: int, qk_norm: bool = True, rope: RoPE2D | None = None) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = self.q_norm(q).to(v.dtype), self.k_norm(k).to(v.dtype)
        if self.rope is not None and pos is not None:
            q, k = self.rope(q, pos), self.rope(k, pos)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_values: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int, out: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, out or dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block: x + ls1(attn(norm1(x))), then x + ls2(mlp(norm2(x)))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, init_values: float = 0.01,
                 qk_norm: bool = True, rope: RoPE2D | None = None, eps: float = 1e-6) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm, rope=rope)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchViT(nn.Module):
    """DINOv2-style ViT/14 with register tokens; returns the normalised patch tokens."""

    patch = 14

    def __init__(self, dim: int, depth: int, heads: int, img_size: int = 518, num_register_tokens: int = 4,
                 mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=self.patch, stride=self.patch)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))        # DINOv2's (unused at inference)
        self.grid = img_size // self.patch
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.grid * self.grid, dim))
        self.blocks = nn.ModuleList([Block(dim, heads, mlp_ratio, init_values=1.0, qk_norm=False)
                                     for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.num_register_tokens = num_register_tokens
        if not self.pos_embed.is_meta:
            nn.init.trunc_normal_(self.pos_embed, std=0.02)
            nn.init.normal_(self.cls_token, std=1e-6)
            nn.init.normal_(self.register_tokens, std=1e-6)

    def _pos(self, h: int, w: int, dtype: torch.dtype) -> torch.Tensor:
        table = self.pos_embed[:, 1:].reshape(1, self.grid, self.grid, -1).permute(0, 3, 1, 2)
        if (h, w) != (self.grid, self.grid):
            table = F.interpolate(table.float(), size=(h, w), mode="bicubic", align_corners=False,
                                  antialias=True)
        return table.permute(0, 2, 3, 1).reshape(1, h * w, -1).to(dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N,3,H,W) normalised images -> (N, h*w, dim)."""
        tok = self.proj(x)
        h, w = tok.shape[-2:]
        tok = tok.flatten(2).transpose(1, 2)
        tok = tok + self._pos(h, w, tok.dtype)
        cls = (self.cls_token + self.pos_embed[:, :1]).to(tok.dtype).expand(tok.shape[0], -1, -1)
        reg = self.register_tokens.to(tok.dtype).expand(tok.shape[0], -1, -1)
        tok = torch.cat((cls, reg, tok), dim=1)
        for blk in self.blocks:
            tok = blk(tok)
        return self.norm(tok)[:, 1 + self.num_register_tokens:]


def _special(token: torch.Tensor, B: int, S: int) -> torch.Tensor:
    """(1,2,n,C) -> (B*S,n,C): index 0 for each sequence's first frame, 1 for the others."""
    first = token[:, :1].expand(B, 1, -1, -1)
    rest = token[:, 1:].expand(B, S - 1, -1, -1)
    return torch.cat((first, rest), dim=1).reshape(B * S, token.shape[2], token.shape[3])


class Aggregator(nn.Module):
    """Patch ViT + camera/register tokens + alternating frame/global attention."""

    def __init__(self, cfg: VGGTArchConfig) -> None:
        super().__init__()
        C = cfg.embed_dim
        if cfg.patch_dim != C:
            raise ValueError(f"patch_dim ({cfg.patch_dim}) must equal embed_dim ({C})")
        self.patch_embed = PatchViT(cfg.patch_dim, cfg.patch_depth, cfg.patch_heads, cfg.img_size,
                                    cfg.num_register_tokens, cfg.mlp_ratio)
        self.rope = RoPE2D(cfg.rope_freq) if cfg.rope_freq > 0 else None
        self.frame_blocks = nn.ModuleList([Block(C, cfg.num_heads, cfg.mlp_ratio, cfg.init_values, True, self.rope)
                                           for _ in range(cfg.depth)])
        self.global_blocks = nn.ModuleList([Block(C, cfg.num_heads, cfg.mlp_ratio, cfg.init_values, True, self.rope)
                                            for _ in range(cfg.depth)])
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, C))
        self.register_token = nn.Parameter(torch.zeros(1, 2, cfg.num_register_tokens, C))
        if not self.camera_token.is_meta:
            nn.init.normal_(self.camera_token, std=1e-6)
            nn.init.normal_(self.register_token, std=1e-6)
        self.patch_start_idx = 1 + cfg.num_register_tokens
        self.register_buffer("_mean", torch.tensor(_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(_STD).view(1, 1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> tuple[list[torch.Tensor], int]:
        """(B,S,3,H,W) in [0,1] -> ([(B,S,P,2C)] per pair, patch_start_idx)."""
        B, S, _, H, W = images.shape
        x = ((images - self._mean.to(images.dtype)) / self._std.to(images.dtype)).reshape(B * S, 3, H, W)
        patches = self.patch_embed(x)
        dtype = patches.dtype
        tokens = torch.cat((_special(self.camera_token, B, S).to(dtype), _special(self.register_token, B, S).to(dtype),
                            patches), dim=1)
        h, w = H // 14, W // 14
        rows, cols = torch.meshgrid(torch.arange(h, device=images.device), torch.arange(w, device=images.device),
                                    indexing="ij")
        pos = torch.stack((rows.reshape(-1), cols.reshape(-1)), -1) + 1
        pos = torch.cat((torch.zeros(self.patch_start_idx, 2, dtype=pos.dtype, device=pos.device), pos), 0)
        P, C = tokens.shape[1:]
        pos_frame = pos[None].expand(B * S, -1, -1)
        pos_global = pos[None].expand(B, -1, -1).repeat(1, S, 1)
        outputs = []
        for fb, gb in zip(self.frame_blocks, self.global_blocks):
            tokens = fb(tokens.reshape(B * S, P, C), pos_frame)
            frame_out = tokens.reshape(B, S, P, C)
            tokens = gb(tokens.reshape(B, S * P, C), pos_global)
            outputs.append(torch.cat((frame_out, tokens.reshape(B, S, P, C)), dim=-1))
        return outputs, self.patch_start_idx


# ============================================================================ heads
class CameraHead(nn.Module):
    """Iterative pose-encoding refinement from the camera tokens (see the module docstring)."""

    target_dim = 9

    def __init__(self, dim_in: int, trunk_depth: int, num_heads: int, iters: int = 4, mlp_ratio: float = 4.0,
                 init_values: float = 0.01) -> None:
        super().__init__()
        D = dim_in
        self.iters = iters
        self.trunk = nn.Sequential(*[Block(D, num_heads, mlp_ratio, init_values, qk_norm=False)
                                     for _ in range(trunk_depth)])
        self.token_norm = nn.LayerNorm(D)
        self.trunk_norm = nn.LayerNorm(D)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, self.target_dim))
        self.embed_pose = nn.Linear(self.target_dim, D)
        self.pose_modulation = nn.Sequential(nn.SiLU(), nn.Linear(D, 3 * D))
        self.adaln_norm = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(D, D // 2, self.target_dim)

    def forward(self, tokens: torch.Tensor) -> list[torch.Tensor]:
        """(B,S,D) camera tokens -> [pose_enc (B,S,9)] per iteration (activated)."""
        B, S, _ = tokens.shape
        tok = self.token_norm(tokens)
        pred = None
        out = []
        for _ in range(self.iters):
            inp = self.embed_pose(self.empty_pose_tokens.expand(B, S, -1) if pred is None else pred.detach())
            shift, scale, gate = self.pose_modulation(inp).chunk(3, dim=-1)
            mod = gate * (self.adaln_norm(tok) * (1 + scale) + shift) + tok
            delta = self.pose_branch(self.trunk_norm(self.trunk(mod)))
            pred = delta if pred is None else pred + delta
            out.append(torch.cat((pred[..., :7], F.relu(pred[..., 7:])), dim=-1))   # FoV: ReLU
        return out


def _uv_embed(channels: int, h: int, w: int, ref: torch.Tensor, ratio: float = 0.1) -> torch.Tensor:
    """(1,channels,h,w) fixed sine-cosine embedding of the pixel grid (aspect-normalised)."""
    quarter = channels // 4
    if quarter == 0:
        return ref.new_zeros(1, channels, h, w)
    diag = math.hypot(h, w)
    ys = torch.linspace(-h / diag, h / diag, h, device=ref.device)
    xs = torch.linspace(-w / diag, w / diag, w, device=ref.device)
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    omega = 1.0 / (100.0 ** (torch.arange(quarter, device=ref.device, dtype=torch.float32) / quarter))
    parts = []
    for g in (xx, yy):
        arg = g[..., None] * omega * 100.0
        parts += [arg.sin(), arg.cos()]
    emb = torch.cat(parts, -1).permute(2, 0, 1)[None]
    if emb.shape[1] < channels:
        emb = F.pad(emb, (0, 0, 0, 0, 0, channels - emb.shape[1]))
    return (emb * ratio).to(ref.dtype)


class ResidualConvUnit(nn.Module):
    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """DPT feature fusion: (+ residual unit of the skip), residual unit, upsample, 1x1 conv."""

    def __init__(self, features: int, has_residual: bool = True) -> None:
        super().__init__()
        self.res1 = ResidualConvUnit(features) if has_residual else None
        self.res2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None, size: Sequence[int] | None = None
                ) -> torch.Tensor:
        if skip is not None and self.res1 is not None:
            x = x + self.res1(skip)
        x = self.res2(x)
        if size is None:
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        else:
            x = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=True)
        return self.out_conv(x)


class DPTHead(nn.Module):
    """Dense prediction from 4 intermediate aggregator layers (see the module docstring).

    :param output_dim: channels before activation (depth: 1 + conf; points: 3 + conf).
    :param activation: 'exp' (depth) or 'inv_log' (points); confidence always 'expp1'.
    """

    def __init__(self, dim_in: int, output_dim: int, activation: str, layers: Sequence[int], features: int,
                 out_channels: Sequence[int]) -> None:
        super().__init__()
        self.layers = tuple(layers)
        self.activation = activation
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList([nn.Conv2d(dim_in, oc, 1) for oc in out_channels])
        oc = list(out_channels)
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(oc[0], oc[0], kernel_size=4, stride=4),
            nn.ConvTranspose2d(oc[1], oc[1], kernel_size=2, stride=2),
            nn.Identity(),
            nn.Conv2d(oc[3], oc[3], kernel_size=3, stride=2, padding=1),
        ])
        self.layer_rn = nn.ModuleList([nn.Conv2d(c, features, 3, padding=1, bias=False) for c in oc])
        self.refine = nn.ModuleList([FusionBlock(features, has_residual=i < 3) for i in range(4)])
        self.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        self.output_conv2 = nn.Sequential(nn.Conv2d(features // 2, 32, 3, padding=1), nn.ReLU(),
                                          nn.Conv2d(32, output_dim, 1))

    def forward(self, tokens: list[torch.Tensor], patch_start_idx: int, hw: tuple[int, int]
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """:return: activated prediction (B,S,H,W,C-1) and confidence (B,S,H,W)."""
        H, W = hw
        h, w = H // 14, W // 14
        dtype = self.norm.weight.dtype
        feats = []
        for i, layer in enumerate(self.layers):
            x = tokens[layer][:, :, patch_start_idx:].to(dtype)
            B, S = x.shape[:2]
            x = self.norm(x.reshape(B * S, h * w, -1)).transpose(1, 2).reshape(B * S, -1, h, w)
            x = self.projects[i](x)
            x = x + _uv_embed(x.shape[1], h, w, x)
            feats.append(self.layer_rn[i](self.resize_layers[i](x)))
        l1, l2, l3, l4 = feats
        out = self.refine[3](l4, None, size=l3.shape[-2:])
        out = self.refine[2](out, l3, size=l2.shape[-2:])
        out = self.refine[1](out, l2, size=l1.shape[-2:])
        out = self.refine[0](out, l1, size=None)
        out = self.output_conv1(out)
        out = F.interpolate(out, size=(H, W), mode="bilinear", align_corners=True)
        out = out + _uv_embed(out.shape[1], H, W, out)
        out = self.output_conv2(out)                                            # (B*S, C, H, W)
        out = out.reshape(B, S, -1, H, W).permute(0, 1, 3, 4, 2)
        pred, conf = out[..., :-1], out[..., -1]
        if self.activation == "exp":
            pred = torch.exp(pred)
        elif self.activation == "inv_log":
            pred = torch.sign(pred) * torch.expm1(pred.abs())
        else:
            raise ValueError(f"activation: {self.activation!r}")
        return pred, 1.0 + torch.exp(conf)


# ============================================================================ model
class VGGTArch(nn.Module):
    """VGGT's architecture at configurable sizes (see the module docstring).

    :param config: :class:`VGGTArchConfig` (default: a small CPU size); keyword overrides
        replace its fields.
    """

    patch_size = 14

    def __init__(self, config: VGGTArchConfig | None = None, **overrides: Any) -> None:
        super().__init__()
        cfg = config or VGGTArchConfig()
        if overrides:
            cfg = VGGTArchConfig(**{**cfg.to_dict(), **overrides})
        self.config = cfg
        D = 2 * cfg.embed_dim
        layers = cfg.layers()
        if max(layers) >= cfg.depth:
            raise ValueError(f"intermediate layers {layers} exceed depth {cfg.depth}")
        self.aggregator = Aggregator(cfg)
        self.camera_head = CameraHead(D, cfg.camera_trunk_depth, cfg.camera_heads, cfg.camera_iters, cfg.mlp_ratio,
                                      cfg.init_values)
        self.depth_head = DPTHead(D, 2, "exp", layers, cfg.dpt_features, cfg.dpt_out_channels)
        self.point_head = DPTHead(D, 4, "inv_log", layers, cfg.dpt_features, cfg.dpt_out_channels)

    def forward(self, images: torch.Tensor) -> dict[str, Any]:
        images = batched_images(images, "VGGTArch", 14)
        B, S, _, H, W = images.shape
        tokens, start = self.aggregator(images)
        with torch.autocast(device_type=images.device.type, enabled=False):
            dtype = self.camera_head.token_norm.weight.dtype
            pose_list = self.camera_head(tokens[-1][:, :, 0].to(dtype))
            depth, depth_conf = self.depth_head(tokens, start, (H, W))
            points, points_conf = self.point_head(tokens, start, (H, W))
        out: dict[str, Any] = {"pose_enc": pose_list[-1], "pose_enc_list": pose_list, "depth": depth,
                               "depth_conf": depth_conf, "world_points": points, "world_points_conf": points_conf}
        if not self.training:
            out["images"] = images
        return out
