"""The VGGT-architecture test model: real-sized parameter count (meta device), VGGT's
output format and activations, what TTA selects and checkpoints in it."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from tta_fixtures import norm_module_params, vggt_arch

from tta_plugin.checkpointing import checkpointable_blocks
from tta_plugin.params import select_norm_parameters
from tta_plugin.testing.vggt_arch import VGGT_1B_PARAMS, VGGTArch, count_parameters, small_config, vggt_1b_config

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def test_real_sized_model_is_within_5_percent_of_vggt_1b_counted_on_the_meta_device():
    with torch.device("meta"):
        model = VGGTArch(vggt_1b_config())
    assert all(p.is_meta for p in model.parameters())                 # nothing was allocated
    n = count_parameters(model)
    assert abs(n / VGGT_1B_PARAMS - 1) < 0.05                          # 1.1906e9 vs the paper's 1.2e9
    assert n == 1_190_596_120
    parts = {k: count_parameters(getattr(model, k)) for k in ("aggregator", "camera_head", "depth_head")}
    assert 300e6 < count_parameters(model.aggregator.patch_embed) < 310e6   # ViT-L/14 with registers
    assert 900e6 < parts["aggregator"] < 920e6 and 210e6 < parts["camera_head"] < 220e6
    assert 30e6 < parts["depth_head"] < 35e6
    assert len(model.aggregator.frame_blocks) == len(model.aggregator.global_blocks) == 24
    # the size: embed_dim 384 over a ViT-S/14 patch embedding
    with torch.device("meta"):
        vits = VGGTArch(small_config(384, 24, 6), patch_depth=12, patch_heads=6)
    assert 140e6 < count_parameters(vits) < 160e6


def test_outputs_follow_vggt_format_and_activations():
    model = vggt_arch(0)
    x = torch.rand(1, 3, 3, 28, 56, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = model(x)
    assert tuple(out["pose_enc"].shape) == (1, 3, 9) and len(out["pose_enc_list"]) == 4
    assert torch.equal(out["pose_enc"], out["pose_enc_list"][-1])
    assert tuple(out["depth"].shape) == (1, 3, 28, 56, 1) and tuple(out["depth_conf"].shape) == (1, 3, 28, 56)
    assert tuple(out["world_points"].shape) == (1, 3, 28, 56, 3)
    assert (out["depth"] > 0).all()                                        # exp
    assert (out["depth_conf"] > 1).all() and (out["world_points_conf"] > 1).all()  # expp1
    assert (out["pose_enc"][..., 7:] >= 0).all()                           # ReLU FoV
    assert torch.equal(out["images"], x)
    # each refinement iteration changes the encoding
    assert not torch.equal(out["pose_enc_list"][0], out["pose_enc_list"][1])
    # the first frame's camera/register tokens differ from the others' (initialised 1e-6 apart,
    # as VGGT's; set apart here): swapping frames 1 and 2 permutes their outputs, 0 and 1 not
    with torch.no_grad():
        model.aggregator.camera_token[:, 0] += 1.0
        out = model(x)
        sw = model(x[:, [0, 2, 1]])
        sw0 = model(x[:, [1, 0, 2]])
    torch.testing.assert_close(sw["depth"][:, 1], out["depth"][:, 2], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(sw["pose_enc"][:, 1], out["pose_enc"][:, 2], rtol=1e-4, atol=1e-5)
    assert (sw0["pose_enc"][:, 0] - out["pose_enc"][:, 1]).abs().max() > 1e-3       # 100x the tolerance above


def test_tta_selects_exactly_the_layernorms_and_checkpoints_every_block_list():
    model = vggt_arch(0, depth=3)
    norm = select_norm_parameters(model)
    assert set(norm.names) == norm_module_params(model)
    n_ln = sum(isinstance(m, nn.LayerNorm) and m.elementwise_affine for m in model.modules())
    assert len(norm) == 2 * n_ln                                            # weight + bias each
    assert any(".attn.q_norm." in n for n in norm.names) and any(".attn.k_norm." in n for n in norm.names)
    assert not any("adaln_norm" in n for n in norm.names)                  # no affine parameters
    assert not any(n.endswith("gamma") for n in norm.names)                # LayerScale is not a norm
    names = [n for n, _ in checkpointable_blocks(model)]
    assert sum(n.startswith("aggregator.frame_blocks.") for n in names) == 3
    assert sum(n.startswith("aggregator.global_blocks.") for n in names) == 3
    assert "aggregator.patch_embed.blocks.0" in names
