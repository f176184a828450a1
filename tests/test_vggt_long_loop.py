"""The in-tree VGGT-Long-style loop on the simulated model."""

import numpy as np
import pytest

from chunk_adapters.core.sim3 import umeyama
from chunk_adapters.io.chunk_io import ChunkFileError, chunk_path, load_chunk_file
from chunk_adapters.io.pose_io import read_poses
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.model import SimConfig, SimulatedModel, chunk_windows, road_model


def ate(gt, est):
    S = umeyama(est[:, :3, 3], gt[:, :3, 3])
    return float(np.sqrt(np.mean(np.sum((S.apply(est[:, :3, 3]) - gt[:, :3, 3]) ** 2, axis=1))))


def run_loop(tmp_path, gt, cfg, chunk=30, overlap=10):
    model = SimulatedModel(gt, cfg)
    p = VGGT_Long(None, tmp_path, default_config(chunk, overlap), model=model, img_list=model.image_paths())
    p.run()
    return p, model


def test_chunking_rule_matches_host():
    assert chunk_windows(100, 60, 30) == [(0, 60), (30, 90), (60, 100)]
    assert chunk_windows(50, 60, 30) == [(0, 50)]
    assert chunk_windows(91, 60, 30) == [(0, 60), (30, 90), (60, 91)]
    with pytest.raises(ValueError, match="overlap"):
        chunk_windows(100, 30, 30)


def test_noiseless_loop_reproduces_ground_truth(tmp_path, kitti07_gt):
    gt = kitti07_gt[:200]
    p, _ = run_loop(tmp_path, gt, SimConfig(height=24, width=78).noiseless())
    est = p.camera_poses()
    assert est.shape == (200, 4, 4)
    assert ate(gt, est) < 0.01  # metres
    lines = (tmp_path / "camera_poses.txt").read_text().strip().splitlines()
    assert len(lines) == 200 and all(len(l.split()) == 16 for l in lines)
    assert np.allclose(read_poses(tmp_path / "camera_poses.txt"), est)
    # chunk files in VGGT-Long's format
    d = load_chunk_file(chunk_path(p.result_unaligned_dir, 0))
    assert d["world_points"].shape == (30, 24, 78, 3) and d["world_points"].dtype == np.float32
    assert d["extrinsic"].shape == (30, 4, 4) and np.allclose(d["extrinsic"][0], np.eye(4))
    assert d["world_points_conf"].shape == (30, 24, 78) and d["intrinsic"].shape == (30, 3, 3)
    assert d["images"].shape == (30, 3, 24, 78) and d["depth"].shape == (30, 24, 78)


def test_scale_bias_makes_chunk_scale_drift(tmp_path, kitti07_gt):
    gt = kitti07_gt[:400]
    cfg = SimConfig(height=24, width=78, scale_bias_mean=0.04, scale_bias_std=0.0)
    p, model = run_loop(tmp_path, gt, cfg)
    windows = p.chunk_indices
    true_scales = model.true_chunk_scales(windows)
    cum = [1.0] + [srt[0] for srt in p.sim3_list]  # chunk k units -> chunk 0 units
    # per-chunk scale ratio (estimated / true), 1 everywhere without drift
    ratio = np.array([c * s / true_scales[0] for c, s in zip(cum, true_scales)])
    assert ratio[-1] > 1.25  # ~2 % per step over 19 steps
    assert np.all(np.diff(ratio) > 0)  # drifts monotonically
    # without the bias the same run has no drift
    p2, model2 = run_loop(tmp_path / "nobias", gt, SimConfig(height=24, width=78).noiseless())
    ts2 = model2.true_chunk_scales(p2.chunk_indices)
    cum2 = [1.0] + [srt[0] for srt in p2.sim3_list]
    ratio2 = np.array([c * s / ts2[0] for c, s in zip(cum2, ts2)])
    assert np.abs(ratio2 - 1).max() < 1e-4


def test_simulated_model_is_deterministic(kitti07_gt):
    m = SimulatedModel(kitti07_gt[:100], SimConfig(height=16, width=40, seed=3))
    a = m.predict_chunk(range(20, 50))
    b = m.predict_chunk(range(20, 50))
    assert np.array_equal(a["world_points"], b["world_points"])
    c = SimulatedModel(kitti07_gt[:100], SimConfig(height=16, width=40, seed=4)).predict_chunk(range(20, 50))
    assert not np.array_equal(a["world_points"], c["world_points"])


def test_simulated_scene_has_ground_at_camera_height(kitti07_gt):
    m = SimulatedModel(kitti07_gt[:50], SimConfig(height=32, width=96).noiseless())
    depth, label = m.render_frame(10)
    ground = label == 0
    assert ground[-1].all() and not ground[0].any()  # bottom row road, top row not
    P = m._rays * depth[..., None]
    down, height = road_model(kitti07_gt[:50], 1.65)
    assert np.allclose(P[ground] @ down[10], height[10])  # on the road plane of frame 10
    assert abs(height[10] - 1.65) < 0.05 and np.degrees(np.arccos(down[10][1])) < 3.0
    d = m.predict_chunk(range(0, 10))
    assert (label == 2).any() and d["world_points_conf"][0][label == 2].max() < 1.2  # low-confidence sky
    occ = SimulatedModel(kitti07_gt[:50], SimConfig(height=32, width=96, occluded_frames=((0, 50),)))
    _, lab = occ.render_frame(10)
    assert not (lab[-8:] == 0).any()  # the obstacle hides the ground in the bottom rows


def test_bad_settings_and_missing_files(tmp_path, kitti07_gt):
    with pytest.raises(ValueError, match="Overlap \\(30\\) must be less than chunk size \\(30\\)"):
        VGGT_Long(None, tmp_path, default_config(30, 30), img_list=["a.png"])
    with pytest.raises(ValueError, match="missing 'overlap'"):
        VGGT_Long(None, tmp_path, {"Model": {"chunk_size": 10}})
    p = VGGT_Long(None, tmp_path, default_config(10, 5), model=None, img_list=[f"{i:06d}.png" for i in range(20)])
    with pytest.raises(FileNotFoundError, match="chunk_0.npy"):
        p.run()
    bad = tmp_path / "chunk_0.npy"
    bad.write_bytes(b"\x93NUMPY\x01\x00trunc")
    with pytest.raises(ChunkFileError, match="truncated"):
        load_chunk_file(bad)
    with pytest.raises(ValueError, match="empty"):
        SimulatedModel(kitti07_gt[:20]).predict_chunk([])
