"""The in-tree SwiftVGGT-style loop: the host's data layout and arithmetic, driven by the
simulated model."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from chunk_adapters.align.swift import (align_intrinsics_and_depth, overlap_mask, umeyama_sim3,
                                        unproject_depth_map_to_point_map)
from chunk_adapters.core.chunking import chunk_windows
from chunk_adapters.io.pose_io import read_poses
from chunk_adapters.reference_hosts.swiftvggt import SwiftVGGT, make_args
from chunk_adapters.sim.model import SimConfig, SimulatedModel
from chunk_adapters.sim.simulated_swift import SimulatedSwiftModel
from vggt_align.evaluation import ate_rmse

N, CHUNK, OVERLAP = 80, 30, 10     # chunks [0,30] [20,50] [40,70] [60,80]


def make(tmp_path, gt, cfg=None, n=N, **args):
    sim = SimulatedModel(gt[:n], cfg or SimConfig(height=16, width=52))
    a = {"output_path": str(tmp_path / "out"), "chunk_size": CHUNK, "overlap_size": OVERLAP, **args}
    return SwiftVGGT(a, model=SimulatedSwiftModel(sim), image_paths=sim.image_paths()), sim


def test_noiseless_run_reproduces_the_trajectory(tmp_path, kitti07_gt):
    p, sim = make(tmp_path, kitti07_gt, SimConfig(height=16, width=52).noiseless())
    p.run()
    assert p.num_chunks == 4 and p.chunk_list == [[0, 30], [20, 50], [40, 70], [60, 80]]
    assert len(p.sim3_list) == 3 and len(p.temporal_chunk_list) == 4 and len(p.camera_extrinsics) == 4
    truth = sim.true_chunk_scales(p.chunk_windows())
    for k, (s, R, t) in enumerate(p.sim3_list):
        assert s == pytest.approx(truth[k] / truth[k + 1], rel=1e-5)       # maps chunk k+1 into chunk k
    assert ate_rmse(kitti07_gt[:N], p.camera_poses()) < 1e-4


def test_host_data_layout(tmp_path, kitti07_gt):
    p, sim = make(tmp_path, kitti07_gt)
    p.run()
    (rng, d) = p.temporal_chunk_list[1]
    assert rng == (20, 50)
    assert set(d) == {"extrinsic", "intrinsic", "depth_map", "depth_conf", "points_3d"}
    assert d["extrinsic"].shape == (30, 3, 4) and d["intrinsic"].shape == (30, 3, 3)
    assert d["depth_map"].shape == (30, 16, 52) and d["depth_conf"].shape == (30, 16, 52)
    assert d["points_3d"].shape == (30, 16, 52, 3)
    # extrinsics are world-to-camera with world = the chunk's first camera
    np.testing.assert_allclose(d["extrinsic"][0], np.hstack([np.eye(3), np.zeros((3, 1))]), atol=1e-2)
    c2w = np.linalg.inv(np.vstack([d["extrinsic"][5], [0, 0, 0, 1]]))
    np.testing.assert_allclose(c2w, sim.predict_chunk(range(20, 50))["extrinsic"][5], atol=1e-5)
    assert p.camera_extrinsics[1][0] == [20, 50] and p.camera_extrinsics[1][1] is d["extrinsic"]
    # every chunk's intrinsics are the first chunk's (depth rescaled to them)
    assert np.array_equal(p.camera_intrinsics[3][1][0], p.intrinsic_ref)
    tokens, loops = p.run_loop_detection(p.args)
    assert tokens.shape[0] == N and loops == []


def test_camera_poses_file(tmp_path, kitti07_gt):
    p, _ = make(tmp_path, kitti07_gt)
    p.run()
    lines = (tmp_path / "out" / "camera_poses.txt").read_text().splitlines()
    assert len(lines) == N and all(len(x.split()) == 12 for x in lines)
    np.testing.assert_allclose(read_poses(tmp_path / "out" / "camera_poses.txt"), p.camera_poses(), atol=1e-12)
    assert len((tmp_path / "out" / "intrinsic.txt").read_text().splitlines()) == N


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 400), size=st.integers(2, 90), ov_frac=st.floats(0.05, 0.9))
def test_chunking_matches_vggt_long_rule(n, size, ov_frac):
    ov = min(size - 1, max(1, int(size * ov_frac)))
    p = SwiftVGGT.__new__(SwiftVGGT)
    p.image_paths = [f"{i:06d}.png" for i in range(n)]
    num, lst = p.get_idx_list(size, ov)
    assert num == len(lst) and lst[-1][1] == n and lst[0][0] == 0
    assert [tuple(x) for x in lst] == chunk_windows(n, size, ov)


def test_umeyama_sim3_argument_order():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, 3))
    R = Rotation.from_rotvec([0.1, -0.3, 0.2]).as_matrix()
    Y = 1.7 * X @ R.T + np.array([1.0, 2.0, -3.0])
    s, R_est, t = umeyama_sim3(X, Y)                 # (cur, prev): Y = s R X + t
    assert s == pytest.approx(1.7) and np.allclose(R_est, R) and np.allclose(t, [1, 2, -3])
    with pytest.raises(ValueError):
        umeyama_sim3(X[:2], Y[:2])


def test_align_intrinsics_and_depth():
    K_ref = np.array([[100.0, 0, 20], [0, 110.0, 10], [0, 0, 1]])
    Ks = np.stack([K_ref, np.array([[50.0, 0, 21], [0, 55.0, 9], [0, 0, 1]])])
    depths = np.ones((2, 3, 4), dtype=np.float32)
    K2, d2 = align_intrinsics_and_depth(Ks, K_ref, depths)
    assert np.allclose(K2, K_ref) and d2.dtype == np.float32
    assert np.allclose(d2[0], 1.0) and np.allclose(d2[1], 2.0)


def test_unproject_inverts_projection():
    K = np.array([[[30.0, 0, 9.5], [0, 30.0, 5.5], [0, 0, 1]]])
    R = Rotation.from_rotvec([0.05, 0.2, -0.1]).as_matrix()
    E = np.hstack([R, [[0.3], [-0.2], [1.0]]])[None]
    depth = np.full((1, 12, 20, 1), 4.0)
    P = unproject_depth_map_to_point_map(depth, E, K)
    cam = P[0].reshape(-1, 3) @ R.T + E[0, :, 3]
    uv = cam[:, :2] / cam[:, 2:] * 30.0 + [9.5, 5.5]
    u, v = np.meshgrid(np.arange(20), np.arange(12))
    assert np.allclose(cam[:, 2], 4.0, atol=1e-5)
    assert np.allclose(uv, np.stack([u.ravel(), v.ravel()], 1), atol=1e-4)


def test_overlap_mask_rule_and_fallback():
    d_prev = np.ones((1, 2, 3))
    d_cur = d_prev + np.array([[[0.1, 0.22, 0.5], [0.0, 0.0, 0.0]]])
    c = np.ones((1, 2, 3))
    c[0, 1, 2] = 0.1                                    # below 0.5 x frame mean
    m = overlap_mask(d_prev, c, d_cur, c, 0.2, 0.5, min_pixels=3)
    assert m.tolist() == [[[True, False, False], [True, True, False]]]
    loose = overlap_mask(d_prev, c, d_cur, c, 0.2, 0.5, min_pixels=20000)   # too few: tolerance + 0.05
    assert loose.tolist() == [[[True, True, False], [True, True, False]]]


def test_invalid_settings_are_named(tmp_path, kitti07_gt):
    sim = SimulatedModel(kitti07_gt[:40], SimConfig(height=8, width=20))
    model = SimulatedSwiftModel(sim)
    with pytest.raises(ValueError, match="overlap_size"):
        SwiftVGGT({"output_path": str(tmp_path), "chunk_size": 10, "overlap_size": 10}, model=model,
                  image_paths=sim.image_paths())
    with pytest.raises(ValueError, match="output_path"):
        SwiftVGGT({"chunk_size": 10, "overlap_size": 3}, model=model, image_paths=sim.image_paths())
    with pytest.raises(TypeError, match="lacks .load_images"):
        SwiftVGGT({"output_path": str(tmp_path)}, model=object(), image_paths=sim.image_paths())
    with pytest.raises(FileNotFoundError):
        SwiftVGGT({"output_path": str(tmp_path), "image_dir": str(tmp_path / "nope")}, model=model)
    assert make_args(None).chunk_size == 75 and make_args({"chunk_size": 9}, overlap_size=2).overlap_size == 2
