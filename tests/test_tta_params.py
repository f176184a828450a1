"""TTA config, parameter selection and restore, gradient checkpointing, frame preparation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn
from tta_fixtures import random_model, sequence, tensor

from tta_plugin.checkpointing import checkpointable_blocks, gradient_checkpointing
from tta_plugin.config import TTAConfig
from tta_plugin.frames import load_image, prepare_frames, select_frames, target_size
from tta_plugin.params import frozen_except, select_norm_parameters
from tta_plugin.testing.synthetic import write_images

pytestmark = pytest.mark.usefixtures("torch_one_thread")



# ---------------------------------------------------------------------------------- config
def test_config_defaults_are_the_papers():
    c = TTAConfig()
    assert (c.steps, c.lr, c.optimizer, c.grad_clip, c.n_frames, c.resolution) == (3, 1e-4, "adam", 1.0, 3, 336)
    assert (c.w_photo, c.w_geo, c.w_smooth, c.ssim_weight) == (1.0, 0.5, 0.1, 0.85)
    assert (c.warmup_chunks, c.accumulate, c.source) == (0, True, "previous")
    assert c.oom_min_frames == 2 and c.oom_resolutions == (252, 168)


@pytest.mark.parametrize("field,value", [("steps", -1), ("lr", 0.0), ("n_frames", 1), ("source", "next"),
                                         ("ssim_weight", 1.5), ("optimizer", "lbfgs"), ("ssim_win_size", 4),
                                         ("oom_min_frames", 5), ("mixed_precision", "yes")])
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"TTAConfig.{field}"):
        TTAConfig(**{field: value})


def test_config_replace_validates_and_rejects_unknown_fields():
    c = TTAConfig().replace(steps=5, lr=1e-3)
    assert (c.steps, c.lr) == (5, 1e-3)
    with pytest.raises(TypeError, match="unknown"):
        TTAConfig().replace(stepz=5)
    with pytest.raises(ValueError):
        TTAConfig().replace(n_frames=0)


# ------------------------------------------------------------------------------- selection
class Zoo(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(4, 4)
        self.conv = nn.Conv2d(4, 4, 3)
        self.ln = nn.LayerNorm(4)
        self.ln_nobias = nn.LayerNorm(4, bias=False)
        self.ln_plain = nn.LayerNorm(4, elementwise_affine=False)
        self.gn = nn.GroupNorm(2, 4)
        self.bn1 = nn.BatchNorm1d(4)
        self.bn2 = nn.BatchNorm2d(4)
        self.rms = nn.RMSNorm(4) if hasattr(nn, "RMSNorm") else nn.Identity()
        self.inner = nn.Sequential(nn.Linear(4, 4), nn.LayerNorm(4))
        self.scale = nn.Parameter(torch.ones(4))


def test_selects_only_affine_parameters_of_norm_layers():
    norm = select_norm_parameters(Zoo())
    expected = ["ln.weight", "ln.bias", "ln_nobias.weight", "gn.weight", "gn.bias", "bn1.weight", "bn1.bias",
                "bn2.weight", "bn2.bias"]
    if hasattr(nn, "RMSNorm"):
        expected.append("rms.weight")
    expected += ["inner.1.weight", "inner.1.bias"]
    assert norm.names == expected
    assert norm.numel() == 4 * len(expected)


def test_tiny_vggt_norm_parameters_are_all_its_layernorms():
    model = random_model()
    norm = select_norm_parameters(model)
    n_ln = sum(isinstance(m, nn.LayerNorm) for m in model.modules())
    assert len(norm) == 2 * n_ln and n_ln == 1 + 2 * 4 + 1 + 1 + 2   # embed, 4 blocks, final, 3 heads
    assert all("norm" in n or n.startswith("camera_head.0") for n in norm.names)


def test_snapshot_restore_is_bit_exact_and_frozen_except_restores_flags_and_modes():
    model = Zoo()
    model.lin.weight.requires_grad_(False)
    model.train()
    model.inner.eval()
    norm = select_norm_parameters(model)
    snap = norm.snapshot()
    flags = {n: p.requires_grad for n, p in model.named_parameters()}
    modes = {n: m.training for n, m in model.named_modules()}
    with frozen_except(model, norm.params):
        assert not model.training
        trainable = {n for n, p in model.named_parameters() if p.requires_grad}
        assert trainable == set(norm.names)
        with torch.no_grad():
            for p in norm.params:
                p.add_(torch.randn_like(p))
    assert {n: p.requires_grad for n, p in model.named_parameters()} == flags
    assert {n: m.training for n, m in model.named_modules()} == modes
    assert not snap.equals_current()
    snap.restore()
    assert snap.equals_current()


# --------------------------------------------------------------------------- checkpointing
def test_gradient_checkpointing_gives_the_same_gradients_and_unpatches():
    model = random_model(1)
    names = [n for n, _ in checkpointable_blocks(model)]
    assert names == ["blocks.0", "blocks.1", "blocks.2", "blocks.3"]
    x = tensor(sequence().images[:3])[None]

    def grads(enabled: bool) -> list[torch.Tensor]:
        model.zero_grad(set_to_none=True)
        with gradient_checkpointing(model, enabled) as n:
            assert n == (4 if enabled else 0)
            out = model(x)
            (out["depth"].mean() + out["pose_enc"].square().mean()).backward()
        return [p.grad.clone() for p in model.parameters() if p.grad is not None]

    plain, ckpt = grads(False), grads(True)
    assert len(plain) == len(ckpt) > 0
    assert all(torch.allclose(a, b, atol=1e-6, rtol=1e-5) for a, b in zip(plain, ckpt))
    assert all("forward" not in vars(m) for m in model.modules())


# ---------------------------------------------------------------------------------- frames
def test_select_frames():
    assert select_frames(10, 3) == [3, 4, 5]
    assert select_frames(10, 3, "start") == [0, 1, 2]
    assert select_frames(10, 3, "end") == [7, 8, 9]
    assert select_frames(10, 3, "uniform") == [0, 4, 9]
    assert select_frames(10, 3, "center", stride=2) == [2, 4, 6]
    assert select_frames(5, 3, "center", stride=4) == [0, 2, 4]       # stride shrunk to fit
    assert select_frames(2, 3) == [0, 1]
    assert select_frames(0, 3) == []


def test_target_size_is_vggt_crop_preprocessing():
    assert target_size(376, 1241, 518) == ((154, 518), 154)           # KITTI at 518
    assert target_size(376, 1241, 336) == ((98, 336), 98)             # KITTI at 336
    assert target_size(1000, 500, 336) == ((672, 336), 336)           # portrait: centre crop
    assert target_size(28, 56, 60) == ((28, 56), 28)                 # width rounded down to 14k


def test_prepare_frames_from_paths_and_tensors(tmp_path):
    seq = sequence()
    imgs = seq.images[:6]
    paths = write_images(imgs, str(tmp_path))
    loaded = load_image(paths[2])
    assert loaded.shape == (3, *seq.image_hw) and loaded.dtype == torch.float32
    assert float((loaded - tensor(imgs[2])).abs().max()) <= 0.5 / 255 + 1e-6      # 8-bit rounding only
    fp = prepare_frames(paths, 3, 56)
    assert fp.positions == [1, 2, 3] and tuple(fp.images.shape) == (3, 3, 28, 56)
    src = tensor(imgs)
    before = src.clone()
    ft = prepare_frames(src, 3, 28)          # half resolution
    assert tuple(ft.images.shape) == (3, 3, 14, 28)
    assert torch.equal(src, before)          # the host's tensor is not modified
    ft5 = prepare_frames(src[None], 2, 56, "end")
    assert ft5.positions == [4, 5] and torch.allclose(ft5.images, src[4:6], atol=1e-6)
    u8 = (src * 255).round().to(torch.uint8)
    assert torch.allclose(prepare_frames(u8, 3, 56).images, src[1:4], atol=0.51 / 255)
    with pytest.raises(TypeError):
        prepare_frames("not-a-list", 3, 56)
    # odd-sized frames are resized to multiples of 14 keeping the aspect ratio
    odd = torch.rand(4, 3, 33, 70, generator=torch.Generator().manual_seed(0))
    assert tuple(prepare_frames(odd, 3, 70).images.shape) == (3, 3, 28, 70)
    assert np.isfinite(prepare_frames(odd, 3, 70).images.numpy()).all()
