"""Steps always happen: fuzzed / degenerate model outputs in every precision, zero valid
pixels, float32 master copies for half-precision norm parameters, bit-exact restore, and
the adaptation resolution never above the host's."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tta_fixtures import CHUNK, DTYPES, sequence, tensor, vggt_arch

from tta_plugin.adapter import TestTimeAdapter
from tta_plugin.config import TTAConfig
from tta_plugin.decoding import decode_vggt_outputs
from tta_plugin.losses import compute_losses, photometric_loss
from tta_plugin.testing.synthetic import write_images

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def frames(k: int = 0) -> torch.Tensor:
    return tensor(sequence().images[k * CHUNK:(k + 1) * CHUNK])


def _rand_like(t: torch.Tensor, seed: int, scale: float = 1.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(t.shape, generator=g) * scale).to(t.dtype)


def _fov(pe: torch.Tensor, value: float) -> torch.Tensor:
    return torch.cat((pe[..., :7], pe[..., 7:] * 0 + value), -1)


# each case maps the model's outputs to degenerate ones *through* differentiable ops, so the
# gradient still reaches the norm layers
DEGENERATE = {
    "random": lambda o: {**o, "pose_enc": o["pose_enc"] + _rand_like(o["pose_enc"], 1, 3.0),
                         "depth": o["depth"] * torch.exp(_rand_like(o["depth"], 2, 2.0)),
                         "world_points": o["world_points"] + _rand_like(o["world_points"], 3, 5.0)},
    "all_depth_equal": lambda o: {**o, "depth": o["depth"].mean() * torch.ones_like(o["depth"])},
    "identical_poses": lambda o: {**o, "pose_enc": o["pose_enc"][:, :1].expand_as(o["pose_enc"]),
                                  "world_points": o["world_points"][:, :1].expand_as(o["world_points"])},
    "fov_zero": lambda o: {**o, "pose_enc": _fov(o["pose_enc"], 0.0)},          # VGGT's ReLU FoV at 0
    "fov_tiny": lambda o: {**o, "pose_enc": _fov(o["pose_enc"], 1e-7)},
    "fov_pi": lambda o: {**o, "pose_enc": _fov(o["pose_enc"], math.pi)},
    "half_behind_camera": lambda o: {**o, "depth": o["depth"] * torch.tensor([1.0, -1.0, 1.0]).view(
        1, 3, 1, 1, 1).to(o["depth"].dtype)},
    "far_translation": lambda o: {**o, "pose_enc": torch.cat((o["pose_enc"][..., :3] * 1e3, o["pose_enc"][..., 3:]),
                                                             -1)},
}


@pytest.mark.parametrize("dtype", list(DTYPES))
@pytest.mark.parametrize("case", list(DEGENERATE))
def test_degenerate_outputs_in_every_precision_still_take_every_step(case, dtype):
    """T steps, none skipped, and no gradient entry needed repair: every non-finite
    gradient source of the decoding and the losses is fixed where it arises."""
    model = vggt_arch(3, DTYPES[dtype])
    bend = DEGENERATE[case]
    ad = TestTimeAdapter(model, TTAConfig(resolution=56, lr=1e-3, revert_on_divergence=False),
                         forward=lambda m, x: bend(m(x)))
    before = ad.norm.snapshot()
    st = ad.adapt(frames(0), chunk_index=1)
    assert (st.steps, st.skipped_steps, st.grad_repairs, st.skip_reason) == (3, 0, 0, None), st.to_dict()
    assert math.isfinite(st.loss_before) and math.isfinite(st.grad_norm)
    assert st.model_dtype == dtype
    assert ad.norm.all_finite() and not before.equals_current()
    ad.restore()
    assert before.equals_current()


def test_zero_valid_pixels_give_an_exact_zero_photometric_term_with_a_zero_finite_gradient():
    """Every projection lands outside the neighbour (a 1e6 m translation, a FoV of 0):
    photo = 0 exactly, its gradient is exactly 0 everywhere, and the total still has a
    finite, non-zero gradient from the geometric and smoothness terms."""
    model = vggt_arch(2)
    x = frames(0)[1:4][None]
    out = model(x)
    pe = out["pose_enc"]
    pe = torch.cat((pe[..., :3] * 1e6, pe[..., 3:7], pe[..., 7:] * 0), -1)
    dec = decode_vggt_outputs({**out, "pose_enc": pe}, (28, 56))
    photo, frac = photometric_loss(x, dec.float())
    assert frac == 0.0 and float(photo.detach()) == 0.0
    leaves = [p for p in model.parameters()]
    grads = torch.autograd.grad(photo, leaves, allow_unused=True, retain_graph=True)
    assert all(g is None or (torch.isfinite(g).all() and not g.any()) for g in grads)
    terms = compute_losses(x, dec)
    assert float(terms.photo.detach()) == 0.0 and math.isfinite(float(terms.total.detach()))
    terms.total.backward()
    ln = model.aggregator.frame_blocks[0].norm1.weight.grad
    assert ln is not None and torch.isfinite(ln).all() and ln.abs().sum() > 0


def test_bfloat16_norm_parameters_move_through_float32_master_copies():
    """bf16's spacing at 1.0 is 2^-7 above and 2^-8 below: an Adam step of lr 1.5e-3 applied
    to a bf16 LayerNorm weight of 1.0 rounds back to 1.0 in either direction (checked
    directly below), so three such steps taken in bf16 never move it.  Through float32
    masters the three steps accumulate (up to 4.5e-3, more than half a spacing) and the
    weights really change."""
    for sign in (1.0, -1.0):
        w = torch.ones(8, dtype=torch.bfloat16, requires_grad=True)
        opt = torch.optim.Adam([w], lr=1.5e-3)
        for _ in range(3):
            w.grad = torch.full_like(w, sign)
            opt.step()
        assert torch.equal(w.detach(), torch.ones_like(w))                # bf16 Adam: no change at all

    model = vggt_arch(4, torch.bfloat16)
    ad = TestTimeAdapter(model, TTAConfig(resolution=56, lr=1.5e-3, grad_clip=None, revert_on_divergence=False))
    assert all(m is not None and m.dtype == torch.float32 for m in ad.masters.masters)
    weights = [(n, p) for n, p in zip(ad.norm.names, ad.norm.params) if n.endswith("weight")]
    ones = [n for n, p in weights if bool((p == 1).all())]
    before = {n: p.detach().clone() for n, p in weights}
    st = ad.adapt(frames(0), chunk_index=1)
    assert st.steps == 3 and st.model_dtype == "bfloat16"
    moved = [n for n in ones if not torch.equal(before[n], dict(weights)[n].detach())]
    assert len(ones) > 10 and len(moved) >= len(ones) // 2, (len(moved), len(ones))
    for p, m in zip(ad.norm.params, ad.masters.masters):                         # written back = rounded master
        assert torch.equal(p.detach(), m.to(torch.bfloat16))
    assert all(p.dtype == torch.bfloat16 for p in model.parameters())


@pytest.mark.parametrize("dtype", list(DTYPES))
@pytest.mark.parametrize("autocast", [False, True])
def test_every_dtype_with_and_without_autocast_adapts_and_restores_bit_exactly(dtype, autocast):
    model = vggt_arch(5, DTYPES[dtype])
    state = {k: v.clone() for k, v in model.state_dict().items()}
    ad = TestTimeAdapter(model, TTAConfig(resolution=56, lr=1e-4, mixed_precision=autocast))
    st1 = ad.adapt(frames(0), chunk_index=1)
    st2 = ad.adapt(frames(1), chunk_index=2)
    assert (st1.steps, st2.steps, st1.skipped_steps + st2.skipped_steps) == (3, 3, 0)
    assert st1.autocast == ({"float32": "bfloat16"}.get(dtype, dtype) if autocast else None)
    changed = [k for k, v in model.state_dict().items() if not torch.equal(v, state[k])]
    assert changed and set(changed) <= set(ad.norm.names)
    ad.restore()
    assert all(torch.equal(v, state[k]) and v.dtype == state[k].dtype for k, v in model.state_dict().items())


def test_a_host_autocast_region_is_used_when_ours_is_off():
    model = vggt_arch(6)
    ad = TestTimeAdapter(model, TTAConfig(resolution=56, mixed_precision=False))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        st = ad.adapt(frames(0), chunk_index=1)
    assert st.steps == 3 and st.autocast == "bfloat16"


def test_adaptation_never_runs_above_the_hosts_resolution(tmp_path):
    model = vggt_arch(7)
    # host frames of 98 x 182 (a tensor host hands over its model input): adapted at 98 x 182, not 336
    small = torch.nn.functional.interpolate(frames(0), size=(98, 182), mode="bilinear", align_corners=False)
    st = TestTimeAdapter(model, TTAConfig(steps=1)).adapt(small, chunk_index=1)
    assert st.steps == 1 and st.image_hw == (98, 182)
    # full-size files of a 518 px host: the paper's 336 px
    big = torch.nn.functional.interpolate(frames(0), size=(112, 560), mode="bilinear", align_corners=False)
    paths = write_images(big.numpy(), str(tmp_path / "big"))
    st = TestTimeAdapter(model, TTAConfig(steps=1), host_resolution=518).adapt(paths, chunk_index=1)
    assert st.image_hw == (70, 336)
    # the same files under a host that infers at 182 px
    st = TestTimeAdapter(model, TTAConfig(steps=1), host_resolution=182).adapt(paths, chunk_index=1)
    assert st.image_hw == (42, 182)
    assert np.all([s % 14 == 0 for s in st.image_hw])
