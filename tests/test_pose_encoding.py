"""VGGT's pose encoding (chunk_adapters.core.pose_encoding): numpy and torch give the same
numbers, encode/decode round-trip, torch keeps its gradients, numpy needs no torch."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from chunk_adapters.core.pose_encoding import (extri_intri_to_pose_encoding, mat_to_quat, pose_encoding_to_extri_intri,
                                               quat_to_mat)

HW = (294, 518)


def random_cameras(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` world-to-camera extrinsics (n,3,4) and intrinsics (n,3,3), seeded."""
    rng = np.random.default_rng(seed)
    E = np.concatenate([Rotation.random(n, random_state=seed).as_matrix(), rng.normal(0, 5, (n, 3, 1))], -1)
    K = np.zeros((n, 3, 3))
    K[:, 0, 0] = rng.uniform(100, 900, n)
    K[:, 1, 1] = rng.uniform(100, 900, n)
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = HW[1] / 2, HW[0] / 2, 1.0
    return E, K


def random_encodings(n: int, seed: int = 1) -> np.ndarray:
    """(n,9) encodings with unnormalised quaternions and FoVs in (0.2, 2.5) rad, seeded."""
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.normal(0, 3, (n, 3)), rng.normal(0, 2, (n, 4)), rng.uniform(0.2, 2.5, (n, 2))], -1)


def test_numpy_round_trip_encode_decode():
    E, K = random_cameras(500)
    enc = extri_intri_to_pose_encoding(E, K, HW)
    assert enc.shape == (500, 9) and enc.dtype == np.float64
    assert np.all(enc[:, 6] >= 0)                                   # w >= 0
    assert np.allclose(np.linalg.norm(enc[:, 3:7], axis=1), 1.0, atol=1e-14)
    E2, K2 = pose_encoding_to_extri_intri(enc, HW)
    assert np.abs(E2 - E).max() < 1e-12 and np.abs(K2 - K).max() < 1e-9
    assert np.all(K2[:, 0, 2] == HW[1] / 2) and np.all(K2[:, 1, 2] == HW[0] / 2)
    # 4x4 extrinsics encode the same, and batched shapes are kept
    E4 = np.concatenate([E, np.tile([[[0, 0, 0, 1.0]]], (500, 1, 1))], 1)
    assert np.array_equal(extri_intri_to_pose_encoding(E4, K, HW), enc)
    assert pose_encoding_to_extri_intri(enc.reshape(5, 100, 9), HW)[0].shape == (5, 100, 3, 4)


def test_vggt_conventions():
    # 90 degrees about z, scalar last: x maps to y; fy from the vertical FoV, fx from the horizontal
    enc = np.array([0.1, -0.2, 0.3, 0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4), 0.8, 1.2])
    E, K = pose_encoding_to_extri_intri(enc, (28, 56))
    assert np.allclose(E[:, :3] @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-15) and np.array_equal(E[:, 3], enc[:3])
    assert K[1, 1] == pytest.approx(14 / math.tan(0.4)) and K[0, 0] == pytest.approx(28 / math.tan(0.6))
    # an unnormalised quaternion still gives an exact rotation
    R = quat_to_mat(random_encodings(200)[:, 3:7])
    assert np.abs(np.einsum("nij,nkj->nik", R, R) - np.eye(3)).max() < 1e-14
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-14)
    # every branch of Shepperd's method (each diagonal entry largest, and the trace) round-trips
    for rotvec in ([math.pi - 1e-3, 0, 0], [0, math.pi - 1e-3, 0], [0, 0, math.pi - 1e-3], [0.1, 0.2, 0.3]):
        Rm = Rotation.from_rotvec(rotvec).as_matrix()
        assert np.abs(quat_to_mat(mat_to_quat(Rm)) - Rm).max() < 1e-14


def test_numpy_and_torch_agree_in_float64():
    torch = pytest.importorskip("torch")
    E, K = random_cameras(300, seed=3)
    enc_np = extri_intri_to_pose_encoding(E, K, HW)
    enc_t = extri_intri_to_pose_encoding(torch.from_numpy(E), torch.from_numpy(K), HW)
    assert isinstance(enc_t, torch.Tensor) and enc_t.dtype == torch.float64
    assert np.abs(enc_t.numpy() - enc_np).max() < 1e-12
    dec = random_encodings(300, seed=4)
    E_np, K_np = pose_encoding_to_extri_intri(dec, HW)
    E_t, K_t = pose_encoding_to_extri_intri(torch.from_numpy(dec), HW)
    assert np.abs(E_t.numpy() - E_np).max() < 1e-12 and np.abs(K_t.numpy() - K_np).max() < 1e-12
    R = quat_to_mat(dec[:, 3:7])
    assert np.abs(mat_to_quat(torch.from_numpy(R)).numpy() - mat_to_quat(R)).max() < 1e-12
    # a torch round trip, and a tensor keeps its dtype
    E2, K2 = pose_encoding_to_extri_intri(enc_t, HW)
    assert (E2 - torch.from_numpy(E)).abs().max() < 1e-12 and (K2 - torch.from_numpy(K)).abs().max() < 1e-9
    assert pose_encoding_to_extri_intri(enc_t.float(), HW)[1].dtype == torch.float32


def test_gradients_flow_through_the_torch_decode():
    torch = pytest.importorskip("torch")
    enc = torch.tensor(random_encodings(3, seed=5)[None], requires_grad=True)
    wE, wK = torch.rand(3, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(7)), torch.ones(3, 3)

    def f(e):
        E, K = pose_encoding_to_extri_intri(e, (28, 56))
        return (E * wE).sum() + (K * wK).sum()

    assert torch.autograd.gradcheck(f, (enc,))
    f(enc).backward()
    assert torch.isfinite(enc.grad).all() and (enc.grad.abs() > 0).all()   # T, the quaternion and both FoVs


def test_numpy_needs_no_torch():
    code = ("import sys; sys.modules['torch'] = None\n"
            "import numpy as np\n"
            "from chunk_adapters.core.pose_encoding import extri_intri_to_pose_encoding, pose_encoding_to_extri_intri\n"
            "E, K = pose_encoding_to_extri_intri(np.array([0, 0, 0, 0, 0, 0, 1, 1.0, 1.0]), (10, 20))\n"
            "print(extri_intri_to_pose_encoding(E, K, (10, 20)).round(6).tolist())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0]"


def test_bad_input_names_the_problem():
    with pytest.raises(ValueError, match=r"pose_encoding: expected shape \(\.\.\., 9\), got \(2, 8\)"):
        pose_encoding_to_extri_intri(np.zeros((2, 8)), HW)
    with pytest.raises(ValueError, match=r"extrinsics: expected shape \(\.\.\., 3, 4\) or \(\.\.\., 4, 4\)"):
        extri_intri_to_pose_encoding(np.zeros((2, 3, 3)), np.eye(3), HW)
    with pytest.raises(ValueError, match="intrinsics"):
        extri_intri_to_pose_encoding(np.zeros((2, 3, 4)), np.zeros((2, 3)), HW)
    with pytest.raises(ValueError, match="image_hw: H and W must be positive"):
        pose_encoding_to_extri_intri(np.zeros(9), (0, 10))
    with pytest.raises(ValueError, match="image_hw: expected"):
        pose_encoding_to_extri_intri(np.zeros(9), 518)


def test_tta_decoding_clamps_the_fov_around_the_shared_decode():
    torch = pytest.importorskip("torch")
    from tta_plugin.decoding import FOV_MAX, FOV_MIN
    from tta_plugin.decoding import pose_encoding_to_extri_intri as tta_decode

    enc = torch.tensor(random_encodings(4, seed=6))
    enc[0, 7], enc[1, 8], enc[2, 7] = 0.0, math.pi, -1.0
    E, K = tta_decode(enc, HW)
    clamped = enc.clone()
    clamped[:, 7:9] = clamped[:, 7:9].clamp(FOV_MIN, FOV_MAX)
    E_ref, K_ref = pose_encoding_to_extri_intri(clamped, HW)
    assert torch.isfinite(K).all() and torch.equal(K, K_ref) and torch.equal(E, E_ref)
    assert not torch.isfinite(pose_encoding_to_extri_intri(enc, HW)[1]).all()   # the shared decode does not clamp
