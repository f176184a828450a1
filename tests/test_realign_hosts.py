"""realign for both hosts: ``--host vggt-long|swiftvggt`` and the host options that change
the result; pinned to the real hosts' own outputs where ../shared has them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from chunk_adapters.core.pose_encoding import extri_intri_to_pose_encoding, pose_encoding_to_extri_intri
from chunk_adapters.io.chunk_run import scan_chunk_run
from chunk_adapters.io.pose_io import read_poses
from chunk_adapters.reference_hosts.swift_cache import CachedSwiftModel
from vggt_align.cli import main
from vggt_align.realign import realign

SIM = ["--max-frames", "130", "--chunk-size", "30", "--overlap", "10", "--height", "16", "--width", "52"]
REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "host_reference" / "vggt_long_kitti04"


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim") / "chunks"
    assert main(["-q", "simulate", "--out", str(d), *SIM]) == 0
    return d


def reference() -> Path:
    if not (REFERENCE / "chunks" / "chunk_0.npy").is_file():
        pytest.skip(f"host reference {REFERENCE} not found (expected ../shared/data/host_reference beside the project)")
    return REFERENCE


def path_length(P: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1).sum())


def max_rotation_rad(A: np.ndarray, B: np.ndarray) -> float:
    return float((Rotation.from_matrix(A[:, :3, :3]).inv() * Rotation.from_matrix(B[:, :3, :3])).magnitude().max())


# ----------------------------------------------------------------------------- the real hosts' numbers
@pytest.mark.parametrize("host,options,ref_name", [
    ("vggt-long", {"align_method": "numpy"}, "camera_poses_numpy.txt"),
    ("vggt-long", {"align_method": "numba"}, "camera_poses_numba.txt"),
    ("swiftvggt", {}, "camera_poses_swiftvggt.txt"),
])
def test_realign_reproduces_each_hosts_own_camera_poses(tmp_path, host, options, ref_name):
    """Translation within 1e-4 of the trajectory length, rotation within 1e-5 rad."""
    ref = reference()
    res = realign(ref / "chunks", tmp_path / "o", host=host, host_options=options)
    assert res.overlap == 20 and res.overlap_source == "images"
    R = read_poses(ref / ref_name)
    assert res.poses.shape == R.shape == (271, 4, 4)
    length = path_length(R)
    assert 19.0 < length < 20.0
    assert np.abs(res.poses[:, :3, 3] - R[:, :3, 3]).max() < 1e-4 * length
    assert max_rotation_rad(res.poses, R) < 1e-5
    # the host's own layout: 16 numbers a line for VGGT-Long, 12 for SwiftVGGT
    cols = {len(line.split()) for line in (tmp_path / "o" / "camera_poses.txt").read_text().splitlines()}
    assert cols == ({16} if host == "vggt-long" else {12})


def test_cli_host_swiftvggt_on_the_reference(tmp_path):
    ref = reference()
    out = tmp_path / "swift"
    r = subprocess.run([sys.executable, "-m", "vggt_align.cli", "-q", "realign", str(ref / "chunks"), "--host",
                        "swiftvggt", "--out", str(out)], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("swiftvggt: aligned 6 pairs (271 frames, overlap 20, read from the cached images)")
    P, R = read_poses(out / "camera_poses.txt"), read_poses(ref / "camera_poses_swiftvggt.txt")
    assert np.abs(P[:, :3, 3] - R[:, :3, 3]).max() < 1e-4 * path_length(R)
    diag = json.loads((out / "diagnostics.json").read_text())
    assert diag["host"] == "swiftvggt" and {p["host_method"] for p in diag["pairs"]} == {"umeyama"}


# ----------------------------------------------------------------------------- SwiftVGGT's model outputs
def test_pose_encoding_round_trip_puts_the_principal_point_at_the_centre(cache):
    run = scan_chunk_run(cache)
    d = run.storage["chunk_1"]
    w2c = np.linalg.inv(np.asarray(d["extrinsic"]))
    H, W = run.image_shape
    enc = extri_intri_to_pose_encoding(w2c[:, :3, :4], d["intrinsic"], (H, W))
    assert enc.shape == (30, 9)
    E, K = pose_encoding_to_extri_intri(enc, (H, W))
    assert np.abs(E - w2c[:, :3, :4]).max() < 1e-5
    K0 = np.asarray(d["intrinsic"])
    assert np.allclose(K[:, 0, 0], K0[:, 0, 0], rtol=1e-5) and np.allclose(K[:, 1, 1], K0[:, 1, 1], rtol=1e-5)
    assert np.all(K[:, 0, 2] == W / 2) and np.all(K[:, 1, 2] == H / 2)


def test_cached_swift_model_reads_the_scan_not_the_files(cache):
    """realign's SwiftVGGT model takes the chunks from the scan's storage: no file is read again."""
    run = scan_chunk_run(cache)
    model = CachedSwiftModel(run.storage, run.chunk_size, run.overlap, run.n_frames)
    out = model.infer_temporal_chunk(model.patch_tokens(None, range(20, 50)), None)
    d = run.storage["chunk_1"]
    assert np.array_equal(out["depth"][0, ..., 0], d["depth"]) and np.array_equal(out["depth_conf"][0], d["depth_conf"])
    assert out["extrinsic"].shape == (1, 30, 3, 4) and np.all(out["intrinsic"][0, :, 0, 2] == 26.0)
    assert run.reads == [1] * 6


# ----------------------------------------------------------------------------- host options
def test_host_options_change_the_result_and_are_recorded(cache, tmp_path):
    base = realign(cache, tmp_path / "base")
    numpy_ = realign(cache, tmp_path / "numpy", host_options={"align_method": "numpy"})
    one_iter = realign(cache, tmp_path / "iter1", host_options={"irls_max_iters": 1})
    delta = realign(cache, tmp_path / "delta", host_options={"irls_delta": 0.01})
    se3 = realign(cache, tmp_path / "se3", se3=True)
    scale = path_length(base.poses)
    def moved(res):  # largest translation change, in units of the path length
        return np.abs(res.poses[:, :3, 3] - base.poses[:, :3, 3]).max() / scale

    # numba and numpy are the same mathematics (float32 vs float64 rounding only; the host
    # reference has them 7e-6 apart on a 19.5-unit path)
    assert moved(numpy_) < 1e-5
    # one Huber iteration instead of five moves little (the IRLS converges fast), a 10x
    # smaller Huber threshold more, SE(3) (unit scale) a lot
    assert 1e-6 < moved(one_iter) < 1e-3
    assert 1e-4 < moved(delta) < 1e-2
    assert moved(se3) > 0.05
    assert all(p["s_host"] == 1.0 for p in se3.pairs) and all(p["s_host"] != 1.0 for p in base.pairs)
    diag = json.loads((tmp_path / "iter1" / "diagnostics.json").read_text())
    assert diag["host"] == "vggt-long" and diag["host_options"]["irls_max_iters"] == 1


def test_swiftvggt_options_change_the_result(cache, tmp_path):
    base = realign(cache, tmp_path / "base", host="swiftvggt")
    strict = realign(cache, tmp_path / "strict", host="swiftvggt", host_options={"depth_diff_threshold": 0.02,
                                                                                 "conf_threshold": 1.2})
    assert np.abs(strict.poses[:, :3, 3] - base.poses[:, :3, 3]).max() > 1e-4 * path_length(base.poses)
    vl = realign(cache, tmp_path / "vl")
    # two hosts, two rules, one cache: different trajectories of the same length scale
    assert np.abs(vl.poses[:, :3, 3] - base.poses[:, :3, 3]).max() > 1e-4 * path_length(vl.poses)
    assert 0.8 < path_length(base.poses) / path_length(vl.poses) < 1.25


def test_swiftvggt_with_sgia_records_every_pair(cache, tmp_path):
    res = realign(cache, tmp_path / "sgia", host="swiftvggt", sgia=True, sgia_options={"mode": "sequential"})
    assert [p["pair"] for p in res.pairs] == [0, 1, 2, 3, 4]
    assert all(p["host_method"] == "umeyama" for p in res.pairs)
    used = [p for p in res.pairs if p["sgia"]["source"] in ("ground", "ground+width")]
    assert len(used) >= 3 and all(p["s_final"] != p["s_host"] for p in used)
    assert res.chunk_reads == [1] * 6


def test_swiftvggt_reads_each_file_once_more_above_the_memory_budget(cache, tmp_path):
    kept = realign(cache, tmp_path / "kept", host="swiftvggt")
    low = realign(cache, tmp_path / "low", host="swiftvggt", max_cache_bytes=0)
    assert kept.chunk_reads == [1] * 6 and low.chunk_reads == [2] * 6
    assert np.array_equal(kept.poses, low.poses)


def test_swiftvggt_needs_depth_and_names_the_file(cache, tmp_path, capsys):
    d = tmp_path / "nodepth"
    d.mkdir()
    for p in cache.glob("chunk_*.npy"):
        data = np.load(p, allow_pickle=True).item()
        if p.name == "chunk_3.npy":
            data["depth"] = None
        np.save(d / p.name, data, allow_pickle=True)
    assert main(["realign", str(d), "--host", "swiftvggt", "--out", str(tmp_path / "o")]) == 2
    assert f"chunk file {d / 'chunk_3.npy'} has no depth: --host swiftvggt forms" in capsys.readouterr().err
    assert not (tmp_path / "o" / "camera_poses.txt").exists()
    # VGGT-Long's rule does not need depth
    assert realign(d, tmp_path / "vl").poses.shape == (130, 4, 4)


@pytest.mark.parametrize("argv,text", [
    (["--host", "swiftvggt", "--se3"], "--se3: SwiftVGGT always fits a Sim(3)"),
    (["--host", "swiftvggt", "--align-method", "numpy"], "--align-method is a VGGT-Long option"),
    (["--host", "swiftvggt", "--irls-delta", "0.2"], "--irls-delta is a VGGT-Long option"),
    (["--depth-diff-threshold", "0.1"], "--depth-diff-threshold is a SwiftVGGT option; --host vggt-long"),
    (["--conf-threshold", "0.3"], "--conf-threshold is a SwiftVGGT option"),
])
def test_options_of_the_other_host_are_refused(cache, tmp_path, capsys, argv, text):
    assert main(["realign", str(cache), "--out", str(tmp_path / "o"), *argv]) == 2
    assert text in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_unknown_host_is_refused(cache, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["realign", str(cache), "--out", str(tmp_path / "o"), "--host", "colmap"])
    assert "invalid choice: 'colmap'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--host 'colmap': supported are vggt-long, swiftvggt"):
        realign(cache, tmp_path / "o", host="colmap")


def test_in_tree_loop_keeps_chunks_in_memory_with_cpu_memory(tmp_path):
    """VGGT-Long's ``temp_files_location: cpu_memory``, the seam realign hands its scanned
    chunks through: no chunk file is written, the poses equal the disk mode's."""
    from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
    from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory

    gt = load_trajectory(max_frames=50)
    poses = {}
    for where in ("disk", "cpu_memory"):
        model = SimulatedModel(gt, SimConfig(height=12, width=40, seed=2))
        p = VGGT_Long(None, tmp_path / where, default_config(20, 5, temp_files_location=where), model=model,
                      img_list=model.image_paths())
        p.run()
        poses[where] = p.camera_poses()
        files = list((tmp_path / where / "_tmp_results_unaligned").glob("chunk_*.npy"))
        assert len(files) == (3 if where == "disk" else 0)
        assert (p.temp_storage is None) == (where == "disk")
    assert sorted(p.temp_storage) == ["chunk_0", "chunk_1", "chunk_2"]
    assert np.array_equal(poses["disk"], poses["cpu_memory"])
    with pytest.raises(ValueError, match="temp_files_location'] must be 'disk' or 'cpu_memory', got 'gpu'"):
        VGGT_Long(None, tmp_path / "x", default_config(20, 5, temp_files_location="gpu"), img_list=["a.png"])
