"""The simulator's LiDAR ground truth, and ``vggt-align eval --cloud --gt-cloud`` / ``vggt-align seams``
end to end on a simulated run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from chunk_adapters.sim.lidar import LidarConfig, lidar_cloud, lidar_directions, scan_frame
from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory
from chunk_adapters.sim.scene import FACADE, GROUND, SKY, cast_rays
from vggt_align.cli import main


@pytest.fixture(scope="module")
def model():
    return SimulatedModel(load_trajectory(max_frames=120), SimConfig(height=28, width=91))


def test_camera_rays_hit_the_surfaces_they_report(model):
    scene = model.frame_scene(40)
    t, label = cast_rays(scene, model._rays)
    with np.errstate(invalid="ignore"):
        P = model._rays * t[..., None]              # inf for the sky
    g = label == GROUND
    assert np.abs(P[g] @ scene.down - scene.road_height).max() < 1e-9
    f = label == FACADE
    x = P[f][:, 0]
    assert np.all(np.isclose(x, scene.right) | np.isclose(x, -scene.left))
    depth, lab = model.render_frame(40)
    assert np.array_equal(lab == SKY, ~np.isfinite(t) | (t > model.config.max_depth))


def test_a_lidar_scan_lies_on_the_true_surfaces_within_its_field_of_view(model):
    cfg = LidarConfig(azimuth_steps=256)
    d = lidar_directions(cfg)
    assert d.shape == (64 * 256, 3) and np.allclose(np.linalg.norm(d, axis=1), 1.0)
    el = np.degrees(np.arcsin(-d[:, 1]))
    assert el.min() == pytest.approx(-24.8) and el.max() == pytest.approx(2.0)
    W = scan_frame(model, 40, cfg, d)
    T = model.gt[40]
    P = (np.concatenate([W, np.ones((len(W), 1))], 1) @ np.linalg.inv(T).T)[:, :3]   # back into camera coordinates
    scene = model.frame_scene(40)
    on_ground = np.abs(P @ scene.down - scene.road_height) < 1e-6
    on_facade = np.isclose(P[:, 0], scene.right, atol=1e-6) | np.isclose(P[:, 0], -scene.left, atol=1e-6)
    assert np.all(on_ground | on_facade)
    rel = P - np.asarray(cfg.mount_offset)
    r = np.linalg.norm(rel, axis=1)
    assert r.min() >= cfg.min_range - 1e-9 and r.max() <= cfg.max_range + 1e-9
    assert np.degrees(np.arcsin(-rel[:, 1] / r)).max() <= 2.0 + 1e-6   # nothing above +2 deg: upper facades unseen
    assert (rel[:, 2] < 0).mean() > 0.3                                   # it sees behind the car too


def test_lidar_cloud_is_seeded_free_and_deterministic(model):
    cfg = LidarConfig(azimuth_steps=128, frame_stride=20)
    a, info = lidar_cloud(model, cfg)
    b, _ = lidar_cloud(model, cfg)
    assert np.array_equal(a, b) and info["n_scans"] == 7 and info["n_points"] == a.shape[0] > 1000
    with pytest.raises(ValueError, match="LidarConfig.n_beams"):
        LidarConfig(n_beams=0).validate()
    with pytest.raises(ValueError, match="elevation_min_deg"):
        LidarConfig(elevation_min_deg=5.0).validate()


def test_simulate_realign_eval_and_seams_end_to_end(tmp_path, capsys):
    sim = tmp_path / "sim"
    assert main(["-q", "simulate", "--out", str(sim), "--max-frames", "150", "--chunk-size", "40", "--overlap", "20",
                 "--height", "28", "--width", "91", "--lidar-stride", "10", "--noiseless"]) == 0
    assert (sim / "gt_cloud.ply").is_file()
    truth = json.loads((sim / "sim_truth.json").read_text())
    assert truth["gt_cloud"]["path"] == "gt_cloud.ply" and truth["gt_cloud"]["lidar"]["n_beams"] == 64
    runs = {}
    for name, extra in (("host", ["--no-sgia"]), ("sgia", ["--sgia", "--camera-height", "1.65"])):
        out = tmp_path / name
        assert main(["-q", "realign", str(sim), "--out", str(out), "--pcd-sample-ratio", "0.3", *extra]) == 0
        js = tmp_path / f"{name}.json"
        assert main(["-q", "eval", "--gt", str(sim / "gt_poses_kitti.txt"), "--est", str(out / "camera_poses.txt"),
                     "--cloud", str(out / "pcd" / "combined_pcd.ply"), "--gt-cloud", str(sim / "gt_cloud.ply"),
                     "--json", str(js), "--chunk-size", "40", "--overlap", "20"]) == 0
        runs[name] = json.loads(js.read_text())
    for name, res in runs.items():
        for key in ("accuracy", "completeness", "chamfer", "fscore", "n_est", "n_gt"):
            assert key in res, key
        # noiseless chunks: the cloud sits on the LiDAR's surfaces (the median is the GT's sampling:
        # a scan every 10 frames, 0.1 m cells)
        assert res["accuracy_median"] < 0.15 and res["fscore"] > 0.5, name
        diag = json.loads((tmp_path / name / "diagnostics.json").read_text())
        scale = res["alignment_scale"]
        assert res["seam_median_m"][0] == pytest.approx(diag["seams"]["pairs"][0]["median"] * scale)
        assert res["seam_median_m_overall"] < 0.05, name                 # noiseless: the chunks agree
    out = capsys.readouterr().out
    assert "dense: accuracy" in out and "F-score@0.5" in out
    png = tmp_path / "seams.png"
    assert main(["-q", "seams", str(tmp_path / "host"), str(tmp_path / "sgia"), "--labels", "host", "SGIA",
                 "--gt", str(sim / "gt_poses_kitti.txt"), "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000


def test_eval_refuses_bad_clouds_with_the_file_named(tmp_path, capsys):
    sim = tmp_path / "sim"
    assert main(["-q", "simulate", "--out", str(sim), "--max-frames", "80", "--chunk-size", "40", "--overlap", "20",
                 "--height", "21", "--width", "70", "--lidar-stride", "20"]) == 0
    out = tmp_path / "o"
    assert main(["-q", "realign", str(sim), "--out", str(out)]) == 0
    import trimesh
    gt = np.asarray(trimesh.load(sim / "gt_cloud.ply").vertices)
    np.save(tmp_path / "mm.npy", gt * 1000.0)
    np.save(tmp_path / "empty.npy", np.zeros((0, 3)))
    nan = gt.copy()
    nan[3] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    base = ["-q", "eval", "--gt", str(sim / "gt_poses_kitti.txt"), "--est", str(out / "camera_poses.txt"),
            "--cloud", str(out / "pcd" / "combined_pcd.ply"), "--gt-cloud"]
    for name, match in (("mm.npy", "another frame or unit"), ("empty.npy", "empty.npy: the cloud is empty"),
                        ("nan.npy", "nan.npy: 1 of")):
        assert main(base + [str(tmp_path / name)]) == 2
        err = capsys.readouterr().err
        assert match in err and "error" in err, (name, err)
    assert main(base[:-1]) == 2                                            # --cloud without --gt-cloud
    assert "--cloud and --gt-cloud go together" in capsys.readouterr().err
