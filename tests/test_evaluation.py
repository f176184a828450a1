"""Metrics: ATE (against evo), RPE, per-chunk scale ratio, chunking, file evaluation, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import drifted
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.io.atomic import atomic_write_json
from chunk_adapters.io.pose_io import write_poses
from chunk_adapters.sim.model import load_trajectory
from vggt_align.evaluation import (KITTI_SEGMENT_LENGTHS, EvaluationError, align_trajectory, ate_rmse, chunk_ranges,
                                   chunk_scale_ratios, evaluate_files, evaluate_trajectory, evo_ate_rmse,
                                   format_metrics, path_length, rpe, scale_ratio_std)


@pytest.fixture(scope="module")
def kitti() -> np.ndarray:
    """First 300 poses of KITTI odometry sequence 07 (camera-to-world, metres), the
    trajectory shipped in the package."""
    return load_trajectory(max_frames=300)


def _random_sim3(seed: int, scale: float = 3.7) -> Sim3:
    rng = np.random.default_rng(seed)
    return Sim3(scale, Rotation.random(random_state=seed).as_matrix(), rng.normal(0, 50, 3))


def _noisy(T: np.ndarray, seed: int, sigma_t: float = 0.3, sigma_r_deg: float = 0.5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = T.copy()
    out[:, :3, 3] += rng.normal(0, sigma_t, (T.shape[0], 3))
    dR = Rotation.from_rotvec(np.radians(sigma_r_deg) * rng.normal(size=(T.shape[0], 3))).as_matrix()
    out[:, :3, :3] = T[:, :3, :3] @ dR
    return out


# ------------------------------------------------------------------------------ ATE
def test_ate_zero_for_identical(kitti):
    assert ate_rmse(kitti, kitti) < 1e-9
    assert ate_rmse(kitti, kitti, with_scale=False) < 1e-9


def test_ate_invariant_to_sim3_of_estimate(kitti):
    est = _noisy(kitti, 1)
    base = ate_rmse(kitti, est)
    assert base > 0.1
    for seed, scale in ((2, 3.7), (3, 0.013), (4, 250.0)):
        moved = _random_sim3(seed, scale).apply_to_poses(est)
        assert ate_rmse(kitti, moved) == pytest.approx(base, rel=1e-9)


def test_ate_of_sim3_copy_is_zero(kitti):
    moved = _random_sim3(5, 0.2).apply_to_poses(kitti)
    assert ate_rmse(kitti, moved) < 1e-8


def test_ate_matches_evo(kitti):
    pytest.importorskip("evo", reason="evo not installed (pip install evo)")
    for seed in (11, 12):
        est = _random_sim3(seed, 0.37).apply_to_poses(_noisy(kitti, seed, sigma_t=0.8))
        ours, theirs = ate_rmse(kitti, est), evo_ate_rmse(kitti, est)
        assert ours > 0.1
        assert ours == pytest.approx(theirs, rel=1e-6)


def test_align_trajectory_recovers_known_sim3(kitti):
    S = _random_sim3(7, 4.2)
    est_pos = S.inverse().apply(kitti[:, :3, 3])
    A = align_trajectory(kitti[:, :3, 3], est_pos)
    assert A.allclose(S, atol=1e-6)
    assert align_trajectory(kitti[:, :3, 3], kitti[:, :3, 3], with_scale=False).s == 1.0


def test_ate_se3_penalises_wrong_scale(kitti):
    half = Sim3(0.5).apply_to_poses(kitti)
    assert ate_rmse(kitti, half) < 1e-9
    assert ate_rmse(kitti, half, with_scale=False) > 1.0


# ------------------------------------------------------------------------------ RPE
def test_rpe_zero_for_identical_and_sim3_copy(kitti):
    for est in (kitti, _random_sim3(8, 0.05).apply_to_poses(kitti)):
        r = rpe(kitti, est, delta_m=[50.0, 100.0])
        assert r["n_segments"] > 0
        assert r["trans_pct"] < 1e-6
        assert r["rot_deg_per_100m"] < 1e-6


def test_rpe_known_rotation_drift(kitti):
    """A constant yaw-rate error of 1 deg per 100 m of path shows up as ~1 deg/100m."""
    P = kitti[:, :3, 3]
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    # Rotate each camera about its own y axis by 1 deg per 100 m travelled, keeping the centres.
    yaw = Rotation.from_rotvec(np.outer(np.radians(dist / 100.0), [0.0, 1.0, 0.0])).as_matrix()
    est = kitti.copy()
    est[:, :3, :3] = kitti[:, :3, :3] @ yaw
    r = rpe(kitti, est, delta_m=100.0, step=1)
    # Segments end at the first frame past 100 m, so they are a little longer than 100 m.
    assert r["rot_deg_per_100m"] == pytest.approx(1.0, rel=0.03)
    # KITTI measures the relative translation in the start camera's frame: the centres are
    # kept while the cameras turn, so it is off by about the start camera's heading error.
    assert 0.0 < r["trans_pct"] < 100.0 * np.radians(dist[-1] / 100.0)


def test_rpe_translation_scale_error(kitti):
    """Doubling the path in the second half gives a clear translation error; identical gives none."""
    est = drifted(kitti, 150, 2.0)
    r = rpe(kitti, est, delta_m=KITTI_SEGMENT_LENGTHS)
    assert r["trans_pct"] > 5.0
    assert r["per_length"]["100"]["n_segments"] > 0
    assert r["per_length"]["800"]["n_segments"] == 0 and r["per_length"]["800"]["trans_pct"] is None


def test_rpe_too_short_path_gives_none(kitti):
    r = rpe(kitti[:20], kitti[:20], delta_m=100.0)
    assert r["n_segments"] == 0 and r["trans_pct"] is None and r["rot_deg_per_100m"] is None


# ---------------------------------------------------------------------- scale ratio
def test_scale_ratio_sigma_zero_for_perfect_scale(kitti):
    est = _random_sim3(9, 0.031).apply_to_poses(kitti)
    ratios = chunk_scale_ratios(kitti, est, chunk_ranges(len(kitti), 60, 30))
    assert np.allclose(ratios, 1.0, atol=1e-9)
    assert scale_ratio_std(ratios) < 1e-9


def test_scale_ratio_detects_two_percent_drift(kitti):
    step = 50
    est = _random_sim3(10, 0.3).apply_to_poses(drifted(kitti, step, 1.02))
    # Non-overlapping chunks aligned with the drift: each ratio is exactly 1.02 x the previous.
    r0 = chunk_scale_ratios(kitti, est, chunk_ranges(len(kitti), step, 0))
    assert len(r0) == 6
    assert np.allclose(r0[1:] / r0[:-1], 1.02, rtol=1e-9)
    assert scale_ratio_std(r0) > 0.01
    # VGGT-Long-style overlapping chunks see the same drift.
    r1 = chunk_scale_ratios(kitti, est, chunk_ranges(len(kitti), 2 * step, step))
    assert np.all(np.diff(r1) > 0)
    assert scale_ratio_std(r1) > 0.01


def test_scale_ratio_displacement_method(kitti):
    step = 50
    perfect = _random_sim3(15, 0.7).apply_to_poses(kitti)
    r = chunk_scale_ratios(kitti, perfect, chunk_ranges(len(kitti), 60, 30), method="displacement")
    assert np.allclose(r, 1.0, atol=1e-9)
    drift = chunk_scale_ratios(kitti, drifted(kitti, step, 1.02), chunk_ranges(len(kitti), step, 0),
                               method="displacement")
    assert np.allclose(drift[1:] / drift[:-1], 1.02, rtol=1e-9)
    assert scale_ratio_std(drift) > 0.01
    with pytest.raises(EvaluationError, match="method"):
        chunk_scale_ratios(kitti, kitti, [(0, 100)], method="median")


def test_jitter_near_a_stop_inflates_path_ratio_not_displacement_ratio(kitti):
    """Slow chunks: centre jitter adds to the path length, not to the displacement fit."""
    gt = kitti.copy()
    P = gt[:, :3, 3].copy()
    slow = np.concatenate([P[:100], P[100] + 0.02 * (P[100:200] - P[100]), P[200:] - 0.98 * (P[200] - P[100])])
    gt[:, :3, 3] = slow
    est = gt.copy()
    est[:, :3, 3] += np.random.default_rng(1).normal(0, 0.02, (len(gt), 3))
    ranges = [(0, 100), (100, 200), (200, 300)]
    path = chunk_scale_ratios(gt, est, ranges, min_path_fraction=0.0)
    disp = chunk_scale_ratios(gt, est, ranges, min_path_fraction=0.0, method="displacement")
    assert path[1] > 1.5
    assert abs(disp[1] - 1.0) < 0.1 and np.allclose(disp[[0, 2]], 1.0, atol=0.01)
    res = evaluate_trajectory(gt, est, ranges, scale_ratio_method="displacement")
    assert res["scale_ratio_method"] == "displacement"


def test_scale_ratio_stationary_chunk_is_nan(kitti):
    gt = kitti.copy()
    gt[100:160, :3, 3] = gt[100, :3, 3]  # the car stops for 60 frames
    est = gt.copy()
    est[100:160, :3, 3] += np.random.default_rng(0).normal(0, 0.01, (60, 3))
    ranges = [(0, 50), (50, 100), (100, 160), (160, 220)]
    r = chunk_scale_ratios(gt, est, ranges)
    assert np.isnan(r[2]) and np.all(np.isfinite(r[[0, 1, 3]]))
    assert np.isfinite(scale_ratio_std(r))
    res = evaluate_trajectory(gt, est, chunk_ranges=ranges)
    assert res["scale_ratios"][2] is None
    json.dumps(res, allow_nan=False)


def test_scale_ratio_std_handles_none_and_empty():
    assert scale_ratio_std([1.0, None, 1.0]) == 0.0
    assert np.isnan(scale_ratio_std([None, float("nan")]))
    assert scale_ratio_std([0.9, 1.1]) == pytest.approx(0.1)


def test_path_length():
    P = np.array([[0, 0, 0], [3, 4, 0], [3, 4, 12.0]])
    assert path_length(P) == pytest.approx(17.0)
    assert path_length(P[:1]) == 0.0


# ------------------------------------------------------------------------- chunking
def test_chunk_ranges_examples():
    assert chunk_ranges(50, 60, 30) == [(0, 50)]
    assert chunk_ranges(60, 60, 30) == [(0, 60)]
    assert chunk_ranges(61, 60, 30) == [(0, 60), (30, 61)]
    assert chunk_ranges(150, 60, 30) == [(0, 60), (30, 90), (60, 120), (90, 150)]
    assert chunk_ranges(100, 50, 0) == [(0, 50), (50, 100)]


@settings(max_examples=200, deadline=None)
@given(n=st.integers(1, 3000), size=st.integers(2, 200), data=st.data())
def test_chunk_ranges_properties(n, size, data):
    overlap = data.draw(st.integers(0, size - 1))
    rs = chunk_ranges(n, size, overlap)
    assert rs[0][0] == 0 and rs[-1][1] == n
    for a, b in rs:
        assert 0 <= a < b <= n and b - a <= size
    for (a0, b0), (a1, b1) in zip(rs, rs[1:]):
        assert a1 - a0 == size - overlap  # the step
        assert b0 - a1 >= overlap  # consecutive chunks share at least the overlap
    if n > size:
        assert len(rs) == (n - overlap + size - overlap - 1) // (size - overlap)


def test_chunk_ranges_rejects_bad_arguments():
    with pytest.raises(EvaluationError, match="overlap"):
        chunk_ranges(100, 60, 60)
    with pytest.raises(EvaluationError, match="chunk_size"):
        chunk_ranges(100, 0, 0)
    with pytest.raises(EvaluationError, match="n_frames"):
        chunk_ranges(0, 60, 30)


# -------------------------------------------------------------------------- reports
def test_evaluate_trajectory_report(kitti):
    est = _random_sim3(13, 0.4).apply_to_poses(_noisy(kitti, 13, sigma_t=0.05, sigma_r_deg=0.05))
    res = evaluate_trajectory(kitti, est, chunk_ranges=chunk_ranges(len(kitti), 60, 30))
    for key in ("ate_rmse", "ate_mean", "ate_median", "rpe_trans_pct", "rpe_rot_deg_per_100m",
                "scale_ratios", "scale_ratio_std", "n_frames", "alignment_scale"):
        assert key in res
    assert res["n_frames"] == 300 and res["n_chunks"] == 9 and len(res["scale_ratios"]) == 9
    assert res["alignment_scale"] == pytest.approx(1 / 0.4, rel=1e-3)
    assert res["ate_median"] <= res["ate_rmse"] <= res["ate_max"]
    assert 0 < res["ate_rmse"] < 0.2
    assert res["rpe_trans_pct"] is not None and res["rpe_segments"] > 0
    json.dumps(res, allow_nan=False)
    text = format_metrics(res)
    assert "ATE rmse" in text and "sigma" in text
    no_chunks = evaluate_trajectory(kitti, est)
    assert no_chunks["scale_ratios"] is None and no_chunks["scale_ratio_std"] is None


@pytest.mark.parametrize("fmt", ["kitti", "vggt_long", "tum"])
def test_evaluate_files_all_formats(kitti, tmp_path, fmt):
    gt_path = write_poses(tmp_path / "gt.txt", kitti, "kitti")
    est = _random_sim3(14, 2.0).apply_to_poses(drifted(kitti, 60, 1.02))
    est_path = write_poses(tmp_path / f"est_{fmt}.txt", est, fmt)
    res = evaluate_files(gt_path, est_path, chunk_size=60, overlap=0)
    assert res["est_format"] == fmt and res["gt_format"] == "kitti"
    assert res["n_chunks"] == 5 and res["scale_ratio_std"] > 0.01
    direct = evaluate_trajectory(kitti, est, chunk_ranges(300, 60, 0))
    assert res["ate_rmse"] == pytest.approx(direct["ate_rmse"], rel=1e-5, abs=1e-6)
    atomic_write_json(tmp_path / "m.json", res)
    assert json.loads((tmp_path / "m.json").read_text())["n_chunks"] == 5
    assert evaluate_files(gt_path, est_path)["scale_ratios"] is None


# --------------------------------------------------------------------------- errors
def test_errors_name_the_problem(kitti, tmp_path):
    with pytest.raises(EvaluationError, match="gt has 300 poses, est has 299"):
        ate_rmse(kitti, kitti[:299])
    bad = kitti.copy()
    bad[17, 0, 3] = np.nan
    with pytest.raises(EvaluationError, match="est: pose 17 contains NaN"):
        ate_rmse(kitti, bad)
    with pytest.raises(EvaluationError, match="gt: pose 17 contains NaN"):
        rpe(bad, kitti)
    with pytest.raises(EvaluationError, match="at least 3 frames"):
        ate_rmse(kitti[:2], kitti[:2])
    with pytest.raises(EvaluationError, match=r"\(N,4,4\)"):
        ate_rmse(kitti[:, :3, :], kitti[:, :3, :])
    still = np.tile(np.eye(4), (300, 1, 1))
    with pytest.raises(EvaluationError, match="move"):
        ate_rmse(kitti, still)
    with pytest.raises(EvaluationError, match="chunk 1: range"):
        chunk_scale_ratios(kitti, kitti, [(0, 100), (250, 400)])
    with pytest.raises(EvaluationError, match="segment lengths"):
        rpe(kitti, kitti, delta_m=[-1.0])
    with pytest.raises(EvaluationError, match=r"\(N,3\) positions"):
        align_trajectory(kitti[:, :3, 3], kitti[:, :2, 3])
    g = write_poses(tmp_path / "g.txt", kitti, "kitti")
    e = write_poses(tmp_path / "e.txt", kitti[:250], "kitti")
    with pytest.raises(EvaluationError, match="250"):
        evaluate_files(g, e)


def test_modules_import_without_evo_or_matplotlib():
    """evo and matplotlib are optional: importing the modules must not pull them in."""
    import subprocess
    import sys

    code = ("import sys, vggt_align.evaluation, vggt_align.plots, vggt_align.pointcloud; "
            "bad = [m for m in ('evo', 'matplotlib') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
