"""TTA decoding of VGGT outputs, SSIM against scikit-image, and the three losses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tta_fixtures import HW, random_model, sequence, tensor, truth_outputs

from tta_plugin.decoding import (decode_vggt_outputs, extri_intri_to_pose_encoding, invert_rigid, mat_to_quat,
                                 matrix_output_adapter, pose_encoding_to_extri_intri, quat_to_mat, unproject_depth)
from tta_plugin.losses import compute_losses, geometric_loss, inverse_warp, photometric_loss, smoothness_loss
from tta_plugin.ssim import ssim, ssim_map
from tta_plugin.testing.synthetic import relative_to_first

pytestmark = pytest.mark.usefixtures("torch_one_thread")



def random_rotations(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    return quat_to_mat(q)


# ------------------------------------------------------------------------------ decoding
def test_quat_to_mat_is_vggt_convention_xyzw_scalar_last():
    # 90 degrees about z: q = (0, 0, sin 45, cos 45) maps x to y.
    q = torch.tensor([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)], dtype=torch.float64)
    R = quat_to_mat(q)
    assert torch.allclose(R @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                          torch.tensor([0, 1.0, 0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(quat_to_mat(torch.tensor([0, 0, 0, 1.0])), torch.eye(3))
    # unnormalised quaternions still give exact rotations
    R = quat_to_mat(3.7 * torch.randn(50, 4, generator=torch.Generator().manual_seed(1), dtype=torch.float64))
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(50, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(50, dtype=torch.float64), atol=1e-12)


def test_mat_to_quat_round_trip():
    R = random_rotations(200)
    q = mat_to_quat(R)
    assert torch.all(q[:, 3] >= 0)
    assert torch.allclose(quat_to_mat(q), R, atol=1e-12)


def test_pose_encoding_decodes_intrinsics_from_fov_and_round_trips():
    H, W = HW
    enc = torch.tensor([[[0.1, -0.2, 0.3, 0.0, 0.0, 0.0, 1.0, 0.8, 1.2]]], dtype=torch.float64)
    extri, K = pose_encoding_to_extri_intri(enc, (H, W))
    assert extri.shape == (1, 1, 3, 4) and K.shape == (1, 1, 3, 3)
    assert torch.allclose(extri[0, 0, :, :3], torch.eye(3, dtype=torch.float64))
    assert torch.allclose(extri[0, 0, :, 3], torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64))
    assert K[0, 0, 1, 1].item() == pytest.approx((H / 2) / math.tan(0.4))
    assert K[0, 0, 0, 0].item() == pytest.approx((W / 2) / math.tan(0.6))
    assert (K[0, 0, 0, 2].item(), K[0, 0, 1, 2].item()) == (W / 2, H / 2)
    # encode(decode(x)) == x for rendered truth
    seq = sequence()
    rel = tensor(relative_to_first(seq.cam_from_world[:5]), torch.float64)
    Ks = tensor(seq.intrinsics[:5], torch.float64)
    enc = extri_intri_to_pose_encoding(rel, Ks, seq.image_hw)
    extri2, K2 = pose_encoding_to_extri_intri(enc, seq.image_hw)
    assert torch.allclose(extri2, rel[:, :3], atol=1e-10)
    assert torch.allclose(K2, Ks, atol=1e-9)


def test_decode_vggt_outputs_shapes_frames_and_unbatched_input():
    seq = sequence()
    out = truth_outputs(seq, slice(0, 4))
    dec = decode_vggt_outputs(out)
    H, W = seq.image_hw
    assert dec.depth.shape == (1, 4, H, W)
    assert dec.cam_from_world.shape == (1, 4, 4, 4) and dec.intrinsics.shape == (1, 4, 3, 3)
    eye = torch.eye(4).expand(1, 4, 4, 4)
    assert torch.allclose(dec.cam_from_world @ dec.world_from_cam, eye, atol=1e-5)
    # camera centres of the truth: forward motion along +z from the first camera
    cz = dec.camera_centers[0, :, 2]
    assert torch.all(cz[1:] - cz[:-1] > 0.7)
    # world points from depth + decoded pose agree with the truth's world points
    pts = unproject_depth(dec.depth, dec.intrinsics, dec.world_from_cam)
    assert torch.allclose(pts, out["world_points"], atol=2e-3 * float(out["depth"].max()))
    # VGGT-Long's squeezed (unbatched) dicts decode the same
    unb = {k: v[0] for k, v in out.items()}
    dec2 = decode_vggt_outputs(unb)
    assert torch.equal(dec2.depth, dec.depth) and torch.equal(dec2.cam_from_world, dec.cam_from_world)
    with pytest.raises(KeyError, match="pose_enc"):
        decode_vggt_outputs({"extrinsic": torch.zeros(1, 4, 3, 4), "depth": out["depth"]})


def test_matrix_output_adapter_for_other_models():
    seq = sequence()
    out = truth_outputs(seq, slice(0, 3))
    ref = decode_vggt_outputs(out)
    other = {"extrinsic": ref.world_from_cam, "intrinsic": ref.intrinsics, "depth": out["depth"]}
    dec = matrix_output_adapter(camera_to_world=True, points_key=None)(other, seq.image_hw)
    assert torch.allclose(dec.cam_from_world, ref.cam_from_world, atol=1e-5)
    assert torch.equal(dec.depth, ref.depth) and dec.world_points is None


def test_decoding_is_differentiable():
    enc = torch.tensor([[[0.1, 0.2, 0.3, 0.1, 0.2, 0.3, 0.9, 0.8, 1.1]]], dtype=torch.float64, requires_grad=True)

    def f(e):
        extri, K = pose_encoding_to_extri_intri(e, (28, 56))
        return invert_rigid(torch.cat((extri, torch.tensor([[[[0, 0, 0, 1.0]]]], dtype=e.dtype)), -2)).sum() + K.sum()

    assert torch.autograd.gradcheck(f, (enc,))


# ---------------------------------------------------------------------------------- SSIM
@pytest.mark.parametrize("window,kw,sk_kw", [
    ("gaussian", {"sigma": 1.5}, {"gaussian_weights": True, "sigma": 1.5, "use_sample_covariance": False}),
    ("uniform", {"win_size": 7}, {"win_size": 7}),
    ("uniform", {"win_size": 3}, {"win_size": 3}),
])
def test_ssim_matches_scikit_image(window, kw, sk_kw):
    skm = pytest.importorskip("skimage.metrics")
    seq = sequence()
    a = seq.images[3].astype(np.float64)
    rng = np.random.default_rng(0)
    b = np.clip(0.8 * seq.images[4] + 0.05 + 0.03 * rng.standard_normal(a.shape), 0, 1)
    ref = skm.structural_similarity(a, b, data_range=1.0, channel_axis=0, **sk_kw)
    ours64 = ssim(torch.tensor(a)[None], torch.tensor(b)[None], window=window, **kw).item()
    ours32 = ssim(torch.tensor(a).float()[None], torch.tensor(b).float()[None], window=window, **kw).item()
    assert 0.2 < ref < 0.99
    assert abs(ours64 - ref) < 1e-10   # float64: same algorithm, same window and padding
    assert abs(ours32 - ref) < 1e-5    # float32 rounding only


def test_ssim_map_is_one_for_identical_images_and_differentiable():
    x = torch.rand(1, 3, 20, 30, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert torch.allclose(ssim_map(x, x), torch.ones_like(x))
    noise = torch.rand(x.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    y = (x + 0.1 * noise).requires_grad_()
    ssim(x, y, window="uniform", win_size=3).sum().backward()
    assert torch.isfinite(y.grad).all() and y.grad.abs().sum() > 0


# ---------------------------------------------------------------------------- photometric
def test_inverse_warp_identity_reproduces_the_image():
    seq = sequence()
    img = tensor(seq.images[:1])
    K = tensor(seq.intrinsics[:1])
    warped, valid = inverse_warp(img, tensor(seq.depth[:1]), K, K, torch.eye(4)[None])
    assert valid.all()
    assert torch.allclose(warped, img, atol=1e-5)


def test_photometric_loss_near_zero_with_true_depth_and_pose_and_larger_with_wrong_pose():
    seq = sequence()
    imgs = tensor(seq.images[:3])[None]
    out = truth_outputs(seq, slice(0, 3))
    true_loss, frac = photometric_loss(imgs, decode_vggt_outputs(out))
    wrong_pose = seq.cam_from_world[:3].copy()
    wrong_pose[1:, 0, 3] += 0.5          # 0.5 m lateral error on frames 1, 2
    bad = dict(out)
    enc = extri_intri_to_pose_encoding(tensor(relative_to_first(wrong_pose), torch.float64),
                                       tensor(seq.intrinsics[:3], torch.float64), seq.image_hw)
    bad["pose_enc"] = enc.float()[None]
    wrong_loss, _ = photometric_loss(imgs, decode_vggt_outputs(bad))
    wrong_depth = dict(out, depth=out["depth"] * 1.4)
    wrong_d_loss, _ = photometric_loss(imgs, decode_vggt_outputs(wrong_depth))
    assert frac > 0.8                                 # most pixels project into the neighbour
    assert float(true_loss) < 0.02                    # residual: anti-aliased texture, bilinear sampling
    assert float(wrong_loss) > 4 * float(true_loss)
    assert float(wrong_d_loss) > 2 * float(true_loss)


# ------------------------------------------------------------------- geometric, smoothness
def test_geometric_loss_zero_for_identical_clouds_and_scale_invariant():
    seq = sequence()
    out = decode_vggt_outputs(truth_outputs(seq, slice(0, 3)))
    same = decode_vggt_outputs({**truth_outputs(seq, slice(0, 3)),
                                "world_points": truth_outputs(seq, [0, 0, 0])["world_points"]})
    assert float(geometric_loss(same)) == pytest.approx(0.0, abs=1e-10)
    g = float(geometric_loss(out))
    assert g > 0
    scaled = decode_vggt_outputs({**truth_outputs(seq, slice(0, 3)),
                                  "world_points": 3.0 * truth_outputs(seq, slice(0, 3))["world_points"]})
    assert float(geometric_loss(scaled)) == pytest.approx(g, rel=1e-4)
    assert float(geometric_loss(scaled, normalise_scale=False)) == pytest.approx(
        9 * float(geometric_loss(out, normalise_scale=False)), rel=1e-4)


def _dec_with_centres(c: torch.Tensor):
    S = c.shape[0]
    wc = torch.eye(4).repeat(1, S, 1, 1)
    wc[0, :, :3, 3] = c
    from tta_plugin.decoding import DecodedOutputs
    return DecodedOutputs(depth=torch.ones(1, S, 2, 2), cam_from_world=invert_rigid(wc), world_from_cam=wc,
                          intrinsics=torch.eye(3).repeat(1, S, 1, 1))


def test_smoothness_is_mean_squared_second_difference_of_camera_centres():
    straight = torch.tensor([[0, 0, 0.0], [0, 0, 1], [0, 0, 2], [0, 0, 3]])
    assert float(smoothness_loss(_dec_with_centres(straight))) == pytest.approx(0.0, abs=1e-12)
    zigzag = torch.tensor([[0, 0, 0.0], [1, 0, 1], [0, 0, 2]])
    # second difference (-2, 0, 0): squared norm 4; mean squared step 2 -> normalised 2
    assert float(smoothness_loss(_dec_with_centres(zigzag), normalise_scale=False)) == pytest.approx(4.0)
    assert float(smoothness_loss(_dec_with_centres(zigzag))) == pytest.approx(2.0, rel=1e-6)
    assert float(smoothness_loss(_dec_with_centres(5 * zigzag))) == pytest.approx(2.0, rel=1e-6)
    assert float(smoothness_loss(_dec_with_centres(zigzag[:2]))) == 0.0


def test_every_loss_finite_and_nonzero_on_vggt_format_outputs_of_a_model():
    seq = sequence()
    model = random_model(3)
    imgs = tensor(seq.images[:3])[None]
    out = model(imgs)
    # VGGT's keys and shapes, with the batch axis
    H, W = seq.image_hw
    assert out["pose_enc"].shape == (1, 3, 9)
    assert out["depth"].shape == (1, 3, H, W, 1) and out["depth_conf"].shape == (1, 3, H, W)
    assert out["world_points"].shape == (1, 3, H, W, 3) and out["world_points_conf"].shape == (1, 3, H, W)
    assert "extrinsic" not in out
    terms = compute_losses(imgs, decode_vggt_outputs(out))
    for name in ("photo", "geo", "smooth", "total"):
        v = float(getattr(terms, name).detach())
        assert math.isfinite(v) and v > 1e-6, (name, v)
    t = terms.as_floats()
    assert t["total"] == pytest.approx(t["photo"] + 0.5 * t["geo"] + 0.1 * t["smooth"], rel=1e-6)
    terms.total.backward()
    assert all(p.grad is not None for n, p in model.named_parameters() if "norm" in n)
