"""Pitch and roll: the simulator's drift model, the vertical error, SGIA's attitude solve and its hooks."""

from __future__ import annotations

import json
import logging
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.sim.attitude_drift import AttitudeDrift, attitude_errors
from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory
from sgia_plugin import SGIAConfig
from sgia_plugin.attitude_mode import correct_attitude
from sgia_plugin.solve.attitude import apply_attitude, solve_attitude
from sgia_plugin.solve.attitude_settings import AttitudeSettings
from vggt_align import evaluation
from vggt_align.cli import main

SIM = SimConfig(height=16, width=52)
FRAMES = list(range(0, 30))


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())))


# ----------------------------------------------------------------------------- the drift model
@pytest.fixture(scope="module")
def model_pair():
    gt = load_trajectory(max_frames=60)
    drift = AttitudeDrift(pitch_bend_deg=0.6, roll_bend_deg=-0.4, seam_pitch_std_deg=0.2, seam_roll_std_deg=0.1)
    return SimulatedModel(gt, SIM), SimulatedModel(gt, replace(SIM, attitude_drift=drift)), drift


def test_drift_off_by_default_and_records_nothing(model_pair):
    off, _, _ = model_pair
    assert SimConfig().attitude_drift is None
    assert "attitude_drift" not in off.describe()
    assert "attitude" not in off.predict_chunk(FRAMES)["sim_meta"]
    # an explicit all-zero drift is the default, bit for bit
    explicit = SimulatedModel(off.gt, replace(SIM, attitude_drift=AttitudeDrift()))
    a, b = off.predict_chunk(FRAMES), explicit.predict_chunk(FRAMES)
    for key in ("world_points", "extrinsic", "world_points_conf", "depth", "images"):
        assert np.array_equal(a[key], b[key]), key


def test_drift_is_seeded_and_turns_poses_and_points_together(model_pair):
    off, on, drift = model_pair
    a, b, c = off.predict_chunk(FRAMES), on.predict_chunk(FRAMES), on.predict_chunk(FRAMES)
    for key in ("world_points", "extrinsic"):
        assert np.array_equal(b[key], c[key])                           # seeded: bit-identical twice
    for key in ("world_points_conf", "depth", "images"):
        assert np.array_equal(a[key], b[key]), key                      # only the attitude changes
    R_att, drawn = attitude_errors(drift, FRAMES, SIM.seed)
    assert b["sim_meta"]["attitude"] == drawn
    for j in (0, 7, 14, 15, 29):
        assert np.allclose(b["extrinsic"][j, :3, :3], R_att[j] @ a["extrinsic"][j, :3, :3], atol=1e-12)
        assert np.allclose(b["extrinsic"][j, :3, 3], R_att[j] @ a["extrinsic"][j, :3, 3], atol=1e-9)
        assert np.allclose(b["world_points"][j], a["world_points"][j].astype(np.float64) @ R_att[j].T, atol=2e-5)


def test_drift_amounts_are_the_configured_ones():
    drift = AttitudeDrift(pitch_bend_deg=0.6, roll_bend_deg=-0.4)     # no spread: exactly these bends
    R, drawn = attitude_errors(drift, FRAMES, seed=3)
    rel = Rotation.from_matrix(R[-1] @ R[0].T).as_rotvec()              # first to last frame of the chunk
    assert np.degrees(rel[0]) == pytest.approx(0.6, abs=1e-3)           # pitch: about the chunk's x axis
    assert np.degrees(rel[2]) == pytest.approx(-0.4, abs=1e-3)          # roll: about its z axis
    assert abs(np.degrees(rel[1])) < 1e-3                               # no yaw
    seam = AttitudeDrift(seam_pitch_std_deg=0.5)
    draws = [attitude_errors(seam, [f, f + 1, f + 2, f + 3], seed=0)[1]["seam_pitch_deg"] for f in range(400)]
    assert np.std(draws) == pytest.approx(0.5, rel=0.15) and abs(np.mean(draws)) < 0.1
    R, drawn = attitude_errors(seam, FRAMES, seed=0)
    step = Rotation.from_matrix(R[14] @ R[15].T).as_rotvec()            # the leading half is turned by the seam error
    assert np.degrees(step[0]) == pytest.approx(drawn["seam_pitch_deg"], abs=1e-9)


def test_drift_validation():
    with pytest.raises(ValueError, match="AttitudeDrift.bend_std_deg"):
        replace(SIM, attitude_drift=AttitudeDrift(bend_std_deg=-1.0)).validate()
    with pytest.raises(ValueError, match="AttitudeDrift.pitch_bend_deg"):
        AttitudeDrift(pitch_bend_deg=float("nan")).validate()
    with pytest.raises(ValueError, match="attitude_drift must be None or an AttitudeDrift"):
        replace(SIM, attitude_drift={"pitch_bend_deg": 1.0}).validate()


# ----------------------------------------------------------------------------- vertical error
def _kitti_like(n: int = 50) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = np.arange(n) * 1.0              # forward along z, 1 m per frame; y points down
    return T


def test_up_axis_is_minus_y_for_kitti_and_turns_with_the_world():
    gt = _kitti_like()
    assert np.allclose(evaluation.gt_up_axis(gt), [0.0, -1.0, 0.0])
    W = Rotation.from_rotvec([0.3, 0.2, -0.1]).as_matrix()
    turned = gt.copy()
    turned[:, :3, :3] = W @ gt[:, :3, :3]
    assert np.allclose(evaluation.gt_up_axis(turned), W @ [0.0, -1.0, 0.0])


def test_vertical_error_of_a_hand_built_case():
    gt = _kitti_like()
    est = gt.copy()
    dh = 0.002 * (np.arange(50) - 20.0) ** 2     # metres above the truth
    est[:, 1, 3] -= dh                           # up is -y
    out = evaluation.vertical_errors(gt, est, alignment=Sim3(1.0, np.eye(3), np.zeros(3)))
    assert out["vertical_rmse"] == pytest.approx(float(np.sqrt(np.mean(dh ** 2))), rel=1e-12)
    assert out["final_height_error"] == pytest.approx(dh[-1], rel=1e-12)
    assert out["final_height_error_pct"] == pytest.approx(100.0 * dh[-1] / 49.0, rel=1e-12)
    # a similarity of the truth has no vertical error after the alignment
    S = Sim3(0.3, Rotation.from_rotvec([0.1, 0.5, 0.2]).as_matrix(), np.array([1.0, 2.0, 3.0]))
    moved = S.apply_to_poses(gt)
    res = evaluation.evaluate_trajectory(gt, moved)
    assert res["vertical_rmse"] < 1e-9 and res["final_height_error_pct"] < 1e-9
    assert "vertical rmse" in evaluation.format_metrics(res)


# ----------------------------------------------------------------------------- the solve
def _synthetic_chain(n: int, rng: np.random.Generator, bias_deg=(0.15, -0.1), step_std_deg=0.05,
                     normal_noise=1e-3):
    """(host pair rotations, chunk normals, true world attitude errors) of a chain with yaw turns."""
    yaw = np.concatenate([[0.0], np.cumsum(rng.normal(0.0, 0.2, n - 1))])
    truth = [Rotation.from_rotvec([0.0, y, 0.0]).as_matrix() for y in yaw]
    err = [np.eye(3)]
    for k in range(1, n):
        local = np.radians([bias_deg[0] + rng.normal(0, step_std_deg), 0.0, bias_deg[1] + rng.normal(0, step_std_deg)])
        err.append(Rotation.from_rotvec(truth[k - 1] @ local).as_matrix() @ err[-1])
    est = [err[k] @ truth[k] for k in range(n)]
    pairs = [est[i].T @ est[i + 1] for i in range(n - 1)]
    normals = [truth[k].T @ np.array([0.0, -1.0, 0.0]) + rng.normal(0.0, normal_noise, 3) for k in range(n)]
    return pairs, normals, err


def test_solve_recovers_known_pitch_and_roll_and_ignores_outlier_normals():
    rng = np.random.default_rng(0)
    pairs, normals, err = _synthetic_chain(40, rng)
    for bad, deg in ((7, 10.0), (25, 8.0)):                             # two wrong ground planes
        normals[bad] = Rotation.from_rotvec([math.radians(deg), 0, 0]).as_matrix() @ normals[bad]
    # a loose bias prior (this chain's road is level: every change of the normal is drift)
    sol = solve_attitude(pairs, normals, [1.0] * 40, AttitudeSettings(enabled=True, bias_prior_deg=1.0))
    before = max(_angle_deg(e) for e in err)
    after = [_angle_deg(sol.corrections[k] @ err[k]) for k in range(40)]
    assert before > 5.0
    assert max(after) < 1.0                                            # 6.5 deg of drift -> < 1 deg left
    # the defaults' tight bias prior (real grades look like a bias over short stretches) still removes most
    default = solve_attitude(pairs, normals, [1.0] * 40, AttitudeSettings(enabled=True))
    assert max(_angle_deg(default.corrections[k] @ err[k]) for k in range(40)) < 0.5 * before
    assert sol.ground_weights[7] < 0.05 and sol.ground_weights[25] < 0.05
    assert np.median(sol.ground_weights[np.isfinite(sol.ground_weights)]) > 0.5
    assert sol.bias_deg == pytest.approx([0.15, -0.1], abs=0.05)


def test_a_steady_climb_is_grade_not_drift():
    """A constant grade in every chunk's own axes, with the heading turning: nothing to correct."""
    rng = np.random.default_rng(4)
    n, grade = 36, math.radians(1.7)
    yaw = np.concatenate([[0.0], np.cumsum(rng.normal(0.0, 0.3, n - 1))])
    W = [Rotation.from_rotvec([0.0, y, 0.0]).as_matrix() @ Rotation.from_rotvec([-grade, 0.0, 0.0]).as_matrix()
         for y in yaw]
    W = [W[0].T @ w for w in W]                                        # world = chunk 0's frame
    pairs = [W[i].T @ W[i + 1] for i in range(n - 1)]
    normals = [np.array([0.0, -1.0, 0.0])] * n                         # the camera is pitched with the road
    sol = solve_attitude(pairs, normals, [1.0] * n, AttitudeSettings(enabled=True))
    assert np.abs(sol.errors_deg).max() < 0.05
    assert np.allclose(np.abs(sol.grade_deg[:, 0]), 1.7, atol=0.05) and np.abs(sol.grade_deg[:, 1]).max() < 0.05


def test_apply_keeps_the_pivots_and_corrects_the_chain():
    rng = np.random.default_rng(1)
    pairs, normals, err = _synthetic_chain(12, rng)
    T = [Sim3(0.9, R, rng.normal(0, 1, 3)) for R in pairs]
    pivots = [rng.normal(0, 5, 3) for _ in T]
    sol = solve_attitude([t.R for t in T], normals, [1.0] * 12, AttitudeSettings(enabled=True, bias_prior_deg=1.0))
    out = apply_attitude(T, sol.corrections, pivots)
    for a, b, p in zip(T, out, pivots):
        assert np.allclose(a.apply(p[None])[0], b.apply(p[None])[0], atol=1e-9)   # the pivot's image is kept
        assert b.s == a.s
    Rc, Rc_new = np.eye(3), np.eye(3)
    for k, (a, b) in enumerate(zip(T, out), start=1):
        Rc, Rc_new = Rc @ a.R, Rc_new @ b.R
        assert np.allclose(Rc_new, sol.corrections[k] @ Rc, atol=1e-9)


def test_solve_rejects_bad_input():
    with pytest.raises(ValueError, match="usable ground normal"):
        solve_attitude([np.eye(3)], [None, np.array([0, -1.0, 0])], [1, 1], AttitudeSettings())
    with pytest.raises(ValueError, match="normals and confidences"):
        solve_attitude([np.eye(3)], [None], [1], AttitudeSettings())


def test_failures_degrade_to_the_scale_solve_with_a_warning(caplog):
    rng = np.random.default_rng(2)
    pairs, normals, _ = _synthetic_chain(6, rng)
    T = [Sim3(1.0, R, np.zeros(3)) for R in pairs]

    class Inv:
        ok, conf_g = True, 1.0

        def __init__(self, n):
            self.normal = n

    def no_pivot(i):
        raise ValueError("no pivot here")

    with caplog.at_level(logging.WARNING, logger="sgia_plugin.attitude_mode"):
        out, diag, sol = correct_attitude(T, [Inv(n) for n in normals], no_pivot, AttitudeSettings(enabled=True))
    assert out == T and sol is None and diag["status"] == "fallback" and "no pivot here" in diag["reason"]
    assert "keeping the scale solve's rotations" in caplog.text
    tiny = AttitudeSettings(enabled=True, max_correction_deg=1e-6)
    out, diag, _ = correct_attitude(T, [Inv(n) for n in normals], lambda i: np.zeros(3), tiny)
    assert out == T and "max_correction_deg" in diag["reason"]


# ----------------------------------------------------------------------------- config
def test_config_attitude_settings():
    assert SGIAConfig().attitude == AttitudeSettings() and not SGIAConfig().attitude.enabled
    c = SGIAConfig(attitude={"enabled": True})
    assert isinstance(c.attitude, AttitudeSettings) and c.attitude.enabled
    assert c.with_(attitude={"loss": "huber"}).attitude == AttitudeSettings(enabled=True, loss="huber")
    assert json.loads(json.dumps(c.to_dict()))["attitude"]["enabled"] is True
    with pytest.raises(TypeError, match="unknown field"):
        SGIAConfig(attitude={"enable": True})
    with pytest.raises(ValueError, match="grade_step_deg"):
        SGIAConfig(attitude={"grade_step_deg": 0})
    with pytest.raises(ValueError, match="mode='global'"):
        SGIAConfig(mode="sequential", attitude={"enabled": True})


# ----------------------------------------------------------------------------- through the hooks
SIM_ARGS = ["--max-frames", "250", "--chunk-size", "30", "--overlap", "15", "--height", "20", "--width", "64"]


@pytest.fixture(scope="module")
def drift_chunks(tmp_path_factory):
    d = tmp_path_factory.mktemp("att") / "chunks"
    assert main(["-q", "simulate", "--out", str(d), *SIM_ARGS, "--pitch-bend", "0.8", "--roll-bend", "-0.5",
                 "--seam-rotation-std", "0.1"]) == 0
    truth = json.loads((d / "sim_truth.json").read_text())
    assert truth["config"]["attitude_drift"]["pitch_bend_deg"] == 0.8
    return d


def test_realign_attitude_through_the_hooks(drift_chunks, tmp_path):
    from chunk_adapters.io.pose_io import read_poses

    runs = {}
    for name, extra in (("global", []), ("attitude", ["--attitude"]), ("off", [])):
        out = tmp_path / name
        assert main(["-q", "realign", str(drift_chunks), "--overlap", "15", "--out", str(out), "--sgia", *extra]) == 0
        runs[name] = (read_poses(out / "camera_poses.txt"), json.loads((out / "diagnostics.json").read_text()))
    att = runs["attitude"][1]["sgia_global"]["attitude"]
    assert att["status"] == "solved" and att["summary"]["n_normals"] >= 10
    assert "attitude" not in runs["global"][1]["sgia_global"]
    assert np.array_equal(runs["global"][0], runs["off"][0])            # attitude off: bit-identical
    gt = read_poses(drift_chunks / "gt_poses_kitti.txt")
    v = {k: evaluation.evaluate_trajectory(gt, runs[k][0]) for k in ("global", "attitude")}
    assert v["attitude"]["vertical_rmse"] < 0.9 * v["global"]["vertical_rmse"]
    assert v["attitude"]["ate_rmse"] < v["global"]["ate_rmse"]
    assert main(["realign", str(drift_chunks), "--overlap", "15", "--out", str(tmp_path / "x"), "--attitude"]) == 2
    assert main(["realign", str(drift_chunks), "--overlap", "15", "--out", str(tmp_path / "y"), "--sgia",
                 "--sgia-mode", "sequential", "--attitude"]) == 2


def test_attitude_failure_in_the_hook_keeps_the_scale_solve(drift_chunks, tmp_path, monkeypatch, caplog):
    import sgia_plugin.attitude_mode as mode
    from vggt_align.realign import realign

    base = realign(drift_chunks, tmp_path / "g", overlap=15, sgia=True, progress_every=10 ** 9)

    def broken(*a, **k):
        raise FloatingPointError("solver exploded")

    monkeypatch.setattr(mode, "solve_attitude", broken)
    with caplog.at_level(logging.WARNING, logger="sgia_plugin.attitude_mode"):
        res = realign(drift_chunks, tmp_path / "a", overlap=15, sgia=True, progress_every=10 ** 9,
                      sgia_options={"attitude": {"enabled": True}})
    assert np.array_equal(res.poses, base.poses)
    assert "solver exploded" in caplog.text
    diag = json.loads((tmp_path / "a" / "diagnostics.json").read_text())["sgia_global"]["attitude"]
    assert diag["status"] == "fallback" and "solver exploded" in diag["reason"]


def test_real_host_mimic_gets_the_attitude_through_install(tmp_path, kitti07_gt):
    """VGGT-Long's real loop shape (tests/host_mimics.py): ``sgia_plugin.install`` with the flag
    changes its camera_poses.txt through the global answer; off, it is the plain global run."""
    pytest.importorskip("torch")
    import host_mimics as hm

    import sgia_plugin

    n, chunk, overlap = 160, 40, 20
    sim = SimulatedModel(kitti07_gt[:n], SimConfig(height=20, width=64, attitude_drift=AttitudeDrift(
        pitch_bend_deg=1.0, roll_bend_deg=-0.6)))
    img = hm.make_image_dir(tmp_path / "images", n)
    written, diags = {}, {}
    for name, opts in (("global", {}), ("attitude", {"attitude": {"enabled": True}}), ("again", {})):
        p = hm.VGGT_Long(str(img), str(tmp_path / name), hm.vggt_long_config(sim, chunk, overlap, [], "disk"))
        sgia = sgia_plugin.install(p, **opts)
        p.run()
        diags[name] = sgia.global_diagnostics
        sgia.uninstall()
        written[name] = hm.read_pose_lines(tmp_path / name / "camera_poses.txt")
    assert diags["attitude"]["attitude"]["status"] == "solved"
    assert "attitude" not in diags["global"]
    assert np.array_equal(written["global"], written["again"])
    assert not np.allclose(written["global"], written["attitude"])
    gt = kitti07_gt[:n]
    est = {k: written[k].reshape(-1, 4, 4) for k in ("global", "attitude")}
    v = {k: evaluation.evaluate_trajectory(gt, e)["vertical_rmse"] for k, e in est.items()}
    assert v["attitude"] < v["global"]
