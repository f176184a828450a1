"""Dense metrics (Accuracy / Completeness / Chamfer / F-score), voxel grids, GT cloud readers and
their refusals of bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.core.voxels import VoxelAccumulator, voxel_centroids, voxel_keys
from vggt_align.dense.clouds import CloudError, accumulate_velodyne, read_cloud, read_kitti_calib, read_velodyne_scan
from vggt_align.dense.evaluate import DenseEvalConfig, DenseEvalError, evaluate_clouds
from vggt_align.dense.metrics import KD_ENGINES, dense_metrics

RNG = np.random.default_rng(7)


def _brute(est, gt, tau):
    D = cdist(est, gt)
    de, dg = D.min(axis=1), D.min(axis=0)
    p, r = np.mean(de < tau), np.mean(dg < tau)
    return {"accuracy": de.mean(), "completeness": dg.mean(), "chamfer": 0.5 * (de.mean() + dg.mean()),
            "accuracy_median": np.median(de), "completeness_median": np.median(dg), "precision": p, "recall": r,
            "fscore": 2 * p * r / (p + r)}


@pytest.mark.parametrize("engine", KD_ENGINES)
def test_metrics_agree_with_brute_force_to_1e9(engine):
    est = RNG.normal(size=(700, 3)) * [20, 2, 40]
    gt = RNG.normal(size=(900, 3)) * [20, 2, 40] + 0.3
    out, d_est, d_gt = dense_metrics(est, gt, threshold=0.8, engine=engine, batch=128)
    ref = _brute(est, gt, 0.8)
    for key, v in ref.items():
        assert abs(out[key] - v) <= 1e-9, key
    assert out["n_est"] == 700 and out["n_gt"] == 900 and 0 < out["fscore"] < 1


def test_the_definitions_on_a_hand_example():
    est = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    gt = np.array([[0.0, 0, 1], [0.0, 0, -3], [0.0, 0, 2]])
    out, _, _ = dense_metrics(est, gt, threshold=1.5)
    # est -> gt: 1, sqrt(101); gt -> est: 1, 3, 2
    assert out["accuracy"] == pytest.approx((1 + np.sqrt(101)) / 2)
    assert out["completeness"] == pytest.approx(2.0)
    assert out["chamfer"] == pytest.approx(((1 + np.sqrt(101)) / 2 + 2) / 2)
    assert out["precision"] == 0.5 and out["recall"] == pytest.approx(1 / 3)
    assert out["fscore"] == pytest.approx(2 * 0.5 / 3 / (0.5 + 1 / 3))


def test_evaluate_maps_the_estimate_by_the_ate_alignment():
    gt = RNG.uniform(-30, 30, (3000, 3))
    S = Sim3(0.05, np.eye(3), [1.0, 2.0, 3.0])          # gt -> chunk units
    est = S.apply(gt[:1500])
    out = evaluate_clouds(est, gt, S.inverse(), DenseEvalConfig(fscore_threshold=0.1))
    assert out["accuracy"] < 1e-9 and out["precision"] == 1.0 and out["n_est"] == 1500


def test_a_gt_cloud_in_another_unit_or_frame_is_reported_not_measured():
    gt = RNG.uniform(-30, 30, (2000, 3))
    est = gt[::2] + RNG.normal(0, 0.05, (1000, 3))
    ok = evaluate_clouds(est, gt, Sim3(), DenseEvalConfig())
    assert ok["far_fraction"] == 0.0
    with pytest.raises(DenseEvalError, match="another frame or unit|frame and unit"):
        evaluate_clouds(est, gt * 1000.0, Sim3(), DenseEvalConfig())      # millimetres
    with pytest.raises(DenseEvalError, match="more than 5 from every GT point"):
        shifted = gt.copy()
        shifted[:, 1] += 40.0                                            # overlapping extents, wrong frame
        evaluate_clouds(est, np.concatenate([shifted, gt[:10]]), Sim3(), DenseEvalConfig())
    out = evaluate_clouds(est, gt * 1000.0, Sim3(), DenseEvalConfig(frame_check=False))
    assert out["far_fraction"] > 0.9


def test_crops_and_voxels():
    gt = np.stack([np.linspace(0, 100, 1001), np.zeros(1001), np.zeros(1001)], 1)
    est = gt + [0, 0.2, 0]
    est = np.concatenate([est, [[0.0, 50.0, 0.0]]])            # one point far off the GT's extent
    centres = np.array([[0.0, 0, 0]])
    out = evaluate_clouds(est, gt, Sim3(), DenseEvalConfig(max_range=10.0), gt_centres=centres)
    assert out["n_gt"] == 101 and out["n_est"] == 100       # (10, 0.2, 0) is 10.002 from the centre
    out = evaluate_clouds(est, gt, Sim3(), DenseEvalConfig(crop_to_gt=True))
    assert out["n_est"] == 1001 and out["accuracy"] == pytest.approx(0.2)
    out = evaluate_clouds(est, gt, Sim3(), DenseEvalConfig(voxel=1.0, crop_to_gt=True))
    assert out["n_gt"] == 101
    with pytest.raises(ValueError, match="max-range"):
        evaluate_clouds(est, gt, Sim3(), DenseEvalConfig(max_range=1.0))
    with pytest.raises(DenseEvalError, match="no estimated point left"):
        evaluate_clouds(est + [0, 0, 500], gt, Sim3(), DenseEvalConfig(max_range=10.0), gt_centres=centres)


def test_voxel_centroids_and_the_streaming_accumulator_agree():
    P = RNG.uniform(-20, 20, (20000, 3))
    C = voxel_centroids(P, 0.5)
    keys = voxel_keys(P, 0.5)
    assert C.shape[0] == np.unique(keys).size
    acc = VoxelAccumulator(0.5, buffer_points=3000)
    for part in np.array_split(P, 17):
        acc.add(part)
    assert acc.n_added == 20000 and np.allclose(acc.centroids(), C, atol=1e-12)
    assert np.all(np.floor(C / 0.5) == np.floor(P[np.argsort(keys)][np.unique(np.sort(keys), return_index=True)[1]]
                                                 / 0.5))
    with pytest.raises(ValueError, match="larger voxel size"):
        voxel_keys(np.array([[1e7, 0, 0]]), 0.01)
    with pytest.raises(ValueError, match="positive"):
        voxel_centroids(P, 0.0)


# --------------------------------------------------------------------------- readers
def test_cloud_formats_read_the_same_points(tmp_path):
    P = RNG.uniform(-5, 5, (300, 3)).astype(np.float32).astype(np.float64)
    import trimesh
    (tmp_path / "c.ply").write_bytes(trimesh.PointCloud(P, colors=np.zeros((300, 3), np.uint8)).export(file_type="ply"))
    np.save(tmp_path / "c.npy", np.concatenate([P, np.ones((300, 1))], 1))
    rec = np.zeros(300, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    rec["x"], rec["y"], rec["z"] = P.T
    hdr = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
           "WIDTH 300\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 300\n")
    (tmp_path / "b.pcd").write_bytes((hdr + "DATA binary\n").encode() + rec.tobytes())
    (tmp_path / "a.pcd").write_text(hdr + "DATA ascii\n" + "\n".join(f"{float(x)!r} {float(y)!r} {float(z)!r} 1" for x, y, z in P) + "\n")
    laspy = pytest.importorskip("laspy")
    las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
    las.header.scales = [1e-4] * 3
    las.header.offsets = [0.0] * 3
    las.x, las.y, las.z = P[:, 0], P[:, 1], P[:, 2]
    las.write(tmp_path / "c.las")
    las.write(tmp_path / "c.laz")
    for name, tol in (("c.ply", 0), ("c.npy", 0), ("b.pcd", 0), ("a.pcd", 0), ("c.las", 1e-4), ("c.laz", 1e-4)):
        got = read_cloud(tmp_path / name)
        assert got.shape == (300, 3) and np.abs(got - P).max() <= tol, name


@pytest.mark.parametrize("case", ["empty", "nan", "format", "compressed", "missing"])
def test_bad_clouds_name_the_file(tmp_path, case):
    path = tmp_path / "gt.ply"
    if case == "empty":
        path = tmp_path / "gt.npy"
        np.save(path, np.zeros((0, 3)))
        match = "gt.npy: the cloud is empty"
    elif case == "nan":
        path = tmp_path / "gt.npy"
        a = np.ones((10, 3))
        a[4, 1] = np.nan
        np.save(path, a)
        match = r"gt.npy: 1 of 10 points are NaN/inf \(first: point 4"
    elif case == "format":
        path = tmp_path / "gt.xyz"
        path.write_text("1 2 3\n")
        match = "gt.xyz: unknown point-cloud format"
    elif case == "compressed":
        path = tmp_path / "gt.pcd"
        path.write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n"
                         b"POINTS 1\nDATA binary_compressed\n\x00\x00")
        match = "gt.pcd: PCD DATA 'binary_compressed' is not supported"
    else:
        match = "gt.ply: no such file"
    with pytest.raises(CloudError, match=match):
        read_cloud(path)


def _kitti_sequence(tmp_path, n_scans=4, poses=None):
    """A fake KITTI sequence: scans of a known world cloud seen from known poses through Tr."""
    seq = tmp_path / "seq"
    (seq / "velodyne").mkdir(parents=True)
    Tr = np.eye(4)
    Tr[:3, :3] = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]])   # velodyne x fwd, y left, z up -> camera
    Tr[:3, 3] = [0.0, -0.08, -0.27]
    tr = " ".join(str(float(v)) for v in Tr[:3].ravel())
    (seq / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " + tr + "\n")
    world = np.round(RNG.uniform(-20, 20, (500, 3)), 1) + 0.05       # one point per 0.1 m cell
    if poses is None:
        poses = np.tile(np.eye(4), (n_scans, 1, 1))
        poses[:, 2, 3] = np.arange(n_scans) * 2.0
    for i in range(n_scans):
        T = poses[i] @ Tr                                              # velodyne -> world
        P = (world - T[:3, 3]) @ T[:3, :3]
        scan = np.concatenate([P, np.ones((len(P), 1))], 1).astype("<f4")
        scan.tofile(seq / "velodyne" / f"{i:06d}.bin")
    return seq, poses, world


def test_a_velodyne_folder_accumulates_into_the_pose_frame(tmp_path):
    seq, poses, world = _kitti_sequence(tmp_path)
    assert np.allclose(read_kitti_calib(seq / "calib.txt")[:3, :3] @ [1, 0, 0], [0, 0, 1])
    cloud = accumulate_velodyne(seq / "velodyne", poses, voxel=0.1)
    assert cloud.shape == (500, 3)
    assert np.abs(np.sort(cloud, axis=0) - np.sort(world, axis=0)).max() < 1e-4
    assert accumulate_velodyne(seq, poses, voxel=0.1, stride=2).shape == (500, 3)


def test_bad_velodyne_input_names_the_file(tmp_path):
    seq, poses, _ = _kitti_sequence(tmp_path, n_scans=2)
    bad = seq / "velodyne" / "000001.bin"
    bad.write_bytes(bad.read_bytes()[:-3])
    with pytest.raises(CloudError, match=r"000001.bin: \d+ bytes is not a multiple of 16"):
        read_velodyne_scan(bad)
    with pytest.raises(CloudError, match="000001.bin: .* not a multiple of 16"):
        accumulate_velodyne(seq, poses)
    with pytest.raises(CloudError, match="has no pose"):
        accumulate_velodyne(seq, poses[:1])
    (seq / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(CloudError, match="calib.txt: no velodyne -> camera transform"):
        accumulate_velodyne(seq, poses)
    with pytest.raises(CloudError, match="no KITTI velodyne scans"):
        accumulate_velodyne(tmp_path / "nothing", poses)


def test_eval_cli_accumulates_a_velodyne_folder(tmp_path):
    import json

    from chunk_adapters.io.pose_io import write_poses
    from vggt_align.cli import main

    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 0, 3] = [0.0, 1.0, 3.0, 6.0]                      # a trajectory that moves (the ATE needs it)
    poses[:, 2, 3] = [0.0, 2.0, 3.0, 7.0]
    seq, poses, world = _kitti_sequence(tmp_path, 4, poses)
    gt_txt = write_poses(tmp_path / "gt.txt", poses, fmt="kitti")
    np.save(tmp_path / "est.npy", world)
    js = tmp_path / "m.json"
    assert main(["-q", "eval", "--gt", str(gt_txt), "--est", str(gt_txt), "--cloud", str(tmp_path / "est.npy"),
                 "--gt-cloud", str(seq / "velodyne"), "--voxel", "0.1", "--json", str(js)]) == 0
    res = json.loads(js.read_text())
    assert res["n_gt"] == 500 and res["accuracy"] < 1e-4 and res["completeness"] < 1e-4 and res["fscore"] == 1.0
