"""The in-tree host loops reproduce the real hosts number for number.

* Against the real hosts' own outputs on seven known chunk files
  (``../shared/data/host_reference/vggt_long_kitti04``, README there): VGGT-Long's
  ``camera_poses.txt`` for ``align_method`` numpy and numba, SwiftVGGT's for its temporal loop.
* Against the test mimics of the hosts (tests/host_mimics.py, whose alignment is the
  benchmark's straightforward reference code) on other simulated sequences.
* The vectorised IRLS against the reference procedures, fit by fit.

Tolerances: translation within 1e-4 of the trajectory length, rotation within 1e-5 rad
(rotations compared after dividing out the scale a host leaves in the rotation block).
"""

from __future__ import annotations

from pathlib import Path

import host_mimics as hm
import irls_reference as ref
import numpy as np
import pytest

from chunk_adapters.align.irls import (IRLS_DEFAULTS, IRLSConfig, irls_config_from_host, robust_weighted_estimate_sim3,
                                       weighted_align_point_maps)
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.reference_hosts.swift_cache import CachedSwiftModel, swift_outputs_from_chunk
from chunk_adapters.reference_hosts.swiftvggt import SwiftVGGT, make_args
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.model import SimConfig, SimulatedModel

REF = Path(__file__).resolve().parents[2] / "shared" / "data" / "host_reference" / "vggt_long_kitti04"
N_REF, CHUNK_REF, OVERLAP_REF = 271, 60, 20
TRANS_TOL, ROT_TOL = 1e-4, 1e-5


def _ref_dir() -> Path:
    if not (REF / "chunks" / "chunk_0.npy").is_file():
        pytest.skip(f"host reference outputs not found at {REF}")
    return REF


def _poses(path: Path) -> np.ndarray:
    """(N,4,4) from a camera_poses.txt with 12 or 16 numbers a line."""
    a = np.loadtxt(path)
    out = np.tile(np.eye(4), (len(a), 1, 1))
    out[:, :3, :] = a[:, :12].reshape(-1, 3, 4)
    return out


def _deviation(P: np.ndarray, Q: np.ndarray) -> tuple[float, float, float]:
    """(max translation error / path length of Q, max rotation angle (rad), path length)."""
    length = float(np.linalg.norm(np.diff(Q[:, :3, 3], axis=0), axis=1).sum())
    trans = float(np.abs(P[:, :3, 3] - Q[:, :3, 3]).max()) / length

    def rigid(M):
        R = M[:, :3, :3]
        return R / np.cbrt(np.linalg.det(R))[:, None, None]

    D = np.einsum("nji,njk->nik", rigid(P), rigid(Q))                 # R_P^T R_Q
    skew = np.stack([D[:, 2, 1] - D[:, 1, 2], D[:, 0, 2] - D[:, 2, 0], D[:, 1, 0] - D[:, 0, 1]], -1)
    angle = np.arctan2(np.linalg.norm(skew, axis=1) / 2, (np.trace(D, axis1=1, axis2=2) - 1) / 2)
    return trans, float(angle.max()), length


def _frames(n):
    return [f"{i:06d}.png" for i in range(n)]


# =========================================================================== the real hosts' outputs
@pytest.mark.parametrize("method", ["numpy", "numba"])
def test_vggt_long_loop_reproduces_the_real_hosts_camera_poses(tmp_path, method):
    d = _ref_dir()
    p = VGGT_Long(None, tmp_path, default_config(CHUNK_REF, OVERLAP_REF, align_method=method), model=None,
                  img_list=_frames(N_REF), unaligned_dir=d / "chunks")
    p.run()
    trans, rot, length = _deviation(p.camera_poses(), _poses(d / f"camera_poses_{method}.txt"))
    assert 19.0 < length < 20.0                                   # the README's ~19.5 chunk units
    assert trans < TRANS_TOL and rot < ROT_TOL
    written = _poses(tmp_path / "camera_poses.txt")               # the file says the same
    assert _deviation(written, _poses(d / f"camera_poses_{method}.txt"))[0] < TRANS_TOL


def test_former_umeyama_scale_is_off_the_host_by_far_more_than_the_tolerance(tmp_path):
    """The named option is a different method: its poses leave the host's by ~0.067 chunk units (the
    issue's figure), over 30x the tolerance."""
    d = _ref_dir()
    cfg = default_config(CHUNK_REF, OVERLAP_REF, align_method="numpy")
    cfg["Model"]["IRLS"]["scale_rule"] = "umeyama"
    p = VGGT_Long(None, tmp_path, cfg, model=None, img_list=_frames(N_REF), unaligned_dir=d / "chunks")
    p.run()
    trans, _, length = _deviation(p.camera_poses(), _poses(d / "camera_poses_numpy.txt"))
    assert trans > 30 * TRANS_TOL and 0.06 < trans * length < 0.075


def test_swiftvggt_loop_on_cached_chunks_reproduces_the_real_hosts_camera_poses(tmp_path):
    d = _ref_dir()
    model = CachedSwiftModel(d / "chunks", CHUNK_REF, OVERLAP_REF, N_REF)
    p = SwiftVGGT(make_args(output_path=tmp_path, chunk_size=CHUNK_REF, overlap_size=OVERLAP_REF,
                            depth_diff_threshold=0.2, conf_threshold=0.5), model=model, image_paths=_frames(N_REF))
    p.run()
    host = _poses(d / "camera_poses_swiftvggt.txt")
    trans, rot, _ = _deviation(p.camera_poses(), host)
    assert trans < TRANS_TOL and rot < ROT_TOL
    assert _deviation(_poses(tmp_path / "camera_poses.txt"), host)[0] < TRANS_TOL
    assert model.reads == {i: 1 for i in range(7)}                # each chunk file read once


def test_swift_outputs_follow_vggts_pose_decoding():
    d = _ref_dir()
    chunk = np.load(d / "chunks" / "chunk_1.npy", allow_pickle=True).item()
    out = swift_outputs_from_chunk(chunk)
    F, H, W = chunk["depth"].shape
    assert out["extrinsic"].shape == (1, F, 3, 4) and out["depth"].shape == (1, F, H, W, 1)
    assert all(v.dtype == np.float32 for v in out.values())
    w2c = np.linalg.inv(chunk["extrinsic"])[:, :3, :4]
    assert np.abs(out["extrinsic"][0] - w2c).max() < 1e-6          # the encoding round trip keeps the pose
    K = out["intrinsic"][0]
    assert np.allclose(K[:, 0, 2], W / 2) and np.allclose(K[:, 1, 2], H / 2)   # principal point: image centre
    assert np.allclose(K[:, 0, 0], chunk["intrinsic"][:, 0, 0], rtol=1e-6)
    with pytest.raises(ValueError, match="missing 'depth_conf'"):
        swift_outputs_from_chunk({k: v for k, v in chunk.items() if k != "depth_conf"})


# =========================================================================== the host mimics
def _sim(seq_frames, seed, kitti07_gt):
    return SimulatedModel(kitti07_gt[:seq_frames], SimConfig(height=14, width=36, seed=seed))


@pytest.mark.parametrize("seed,method,using_sim3", [(1, "numba", True), (2, "numpy", True), (3, "numpy", False)])
def test_vggt_long_loop_equals_the_host_mimic_on_other_sequences(tmp_path, kitti07_gt, seed, method, using_sim3):
    n, cs, ov = 150, 30, 12
    sim = _sim(n, seed, kitti07_gt)
    mimic = hm.VGGT_Long(str(hm.make_image_dir(tmp_path / "img", n)), str(tmp_path / "mimic"),
                         hm.vggt_long_config(sim, cs, ov, align_method=method, using_sim3=using_sim3))
    mimic.run()
    ours = VGGT_Long(None, tmp_path / "ours", default_config(cs, ov, using_sim3=using_sim3, align_method=method),
                     model=sim, img_list=sim.image_paths()[:n])
    ours.run()
    trans, rot, _ = _deviation(ours.camera_poses(), _poses(tmp_path / "mimic" / "camera_poses.txt"))
    assert trans < TRANS_TOL and rot < ROT_TOL


def test_swiftvggt_loop_equals_the_host_mimic(tmp_path, kitti07_gt):
    from chunk_adapters.sim.simulated_swift import SimulatedSwiftModel

    n, cs, ov = 150, 30, 12
    sim = _sim(n, 4, kitti07_gt)
    img = hm.make_image_dir(tmp_path / "img", n)
    (tmp_path / "mimic").mkdir()
    mimic = hm.SwiftVGGT(hm.swiftvggt_args(sim, img, tmp_path / "mimic", cs, ov), "cpu", None)
    mimic.run()
    ours = SwiftVGGT(make_args(output_path=tmp_path / "ours", chunk_size=cs, overlap_size=ov),
                     model=SimulatedSwiftModel(sim), image_paths=sim.image_paths()[:n])
    ours.run()
    trans, rot, _ = _deviation(ours.camera_poses(), _poses(tmp_path / "mimic" / "camera_poses.txt"))
    assert trans < TRANS_TOL and rot < ROT_TOL


# =========================================================================== fit by fit
def _noisy_pair(seed, n=20000, outliers=0.1):
    rng = np.random.default_rng(seed)
    T = Sim3(1.3, np.linalg.qr(rng.normal(size=(3, 3)))[0] * np.array([1, 1, 1]), rng.normal(size=3))
    if np.linalg.det(T.R) < 0:
        T = Sim3(T.s, -T.R, T.t)
    src = (rng.normal(size=(n, 3)) * [3, 1, 5] + [0, 0, 8]).astype(np.float32)
    dst = T.apply(src) + rng.normal(scale=0.02, size=(n, 3))
    bad = rng.random(n) < outliers
    dst[bad] += rng.normal(scale=1.0, size=(int(bad.sum()), 3))
    w = np.sqrt(rng.uniform(1, 10, n) * rng.uniform(1, 10, n)).astype(np.float32)
    return src, dst.astype(np.float32), w


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("using_sim3", [True, False])
def test_vectorised_irls_equals_the_reference_procedures(seed, using_sim3):
    src, dst, w = _noisy_pair(seed)
    for method, proc, atol in (("numpy", ref.robust_numpy, 1e-9), ("numba", ref.robust_float32, 1e-6)):
        s, R, t = robust_weighted_estimate_sim3(src, dst, w, using_sim3=using_sim3, align_method=method)
        s_r, R_r, t_r = proc(src.astype(np.float64) if method == "numpy" else src,
                             dst.astype(np.float64) if method == "numpy" else dst, w, using_sim3=using_sim3)
        assert abs(s - float(s_r)) < atol and np.abs(R - R_r).max() < atol and np.abs(t - t_r).max() < 10 * atol
        if not using_sim3:
            assert s == 1.0


def test_spread_scale_is_not_umeyamas_on_noisy_points():
    """The host's scale (ratio of spreads) and Umeyama's differ on noisy points, as the issue said."""
    src, dst, w = _noisy_pair(5, outliers=0.0)
    rng = np.random.default_rng(5)
    dst = dst + rng.normal(scale=0.5, size=dst.shape).astype(np.float32)   # isotropic noise inflates the spread
    s_spread, _, _ = robust_weighted_estimate_sim3(src, dst, w, align_method="numpy", max_iters=0)
    s_umeyama, _, _ = robust_weighted_estimate_sim3(src, dst, w, align_method="numpy", max_iters=0,
                                                    scale_rule="umeyama")
    assert s_spread > s_umeyama * 1.005


def test_config_keys_and_defaults_are_the_hosts():
    cfg = irls_config_from_host(default_config())
    assert cfg == IRLSConfig() and cfg.align_method == "numba" and cfg.using_sim3 and cfg.scale_rule == "spread"
    m = default_config()["Model"]
    assert (m["align_method"], m["using_sim3"], m["IRLS"]) == ("numba", True, {"delta": 0.1, "max_iters": 5,
                                                                                "tol": "1e-9"})
    assert IRLS_DEFAULTS["delta"] == 0.1 and IRLS_DEFAULTS["max_iters"] == 5
    assert irls_config_from_host({"Model": {"align_method": "numpy", "using_sim3": False}}) == \
        IRLSConfig(align_method="numpy", using_sim3=False)
    later = irls_config_from_host({"Model": {"align_method": "se3", "align_lib": "numpy"}})   # the later layout
    assert (later.align_method, later.using_sim3) == ("numpy", False)
    with pytest.raises(ValueError, match=r"\['using_sim3'\] must be True or False, got 'yes'"):
        irls_config_from_host({"Model": {"using_sim3": "yes"}})
    with pytest.raises(ValueError, match=r"\['align_lib'\] = 'triton'"):
        irls_config_from_host({"Model": {"align_method": "sim3", "align_lib": "triton"}})
    with pytest.raises(ValueError, match="contradicts using_sim3"):
        irls_config_from_host({"Model": {"align_method": "sim3", "using_sim3": False}})
    with pytest.raises(ValueError, match=r"reference_frame_mid"):
        VGGT_Long(None, "unused", default_config(reference_frame_mid=True), img_list=_frames(3))


def test_float32_path_matches_the_float64_path_closely():
    rng = np.random.default_rng(7)
    pb = rng.normal(0, 3, size=(4, 10, 12, 3)).astype(np.float32)
    T = Sim3(0.8, np.eye(3), [1.0, 2.0, 3.0])
    pa = (T.apply(pb) + rng.normal(0, 0.01, pb.shape)).astype(np.float32)
    c = rng.uniform(1, 5, size=pb.shape[:3]).astype(np.float32)
    s32, R32, t32 = weighted_align_point_maps(pa, c, pb, c, None, 0.5, default_config(align_method="numba"))
    s64, R64, t64 = weighted_align_point_maps(pa, c, pb, c, None, 0.5, default_config(align_method="numpy"))
    assert abs(s32 - s64) < 1e-5 and np.abs(t32 - t64).max() < 1e-4 and abs(s64 - 0.8) < 1e-3
