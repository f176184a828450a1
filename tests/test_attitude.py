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


def test_random_walk_drift_accumulates_frame_by_frame_and_is_seeded():
    walk = AttitudeDrift(walk_pitch_std_deg=0.05, walk_roll_std_deg=0.025)
    F = list(range(60))
    R, drawn = attitude_errors(walk, F, seed=0)
    rv = np.degrees(Rotation.from_matrix(R).as_rotvec())
    assert np.allclose(rv[0], 0.0)                                      # the reference frame is not turned
    steps = np.diff(rv, axis=0)
    assert abs(np.degrees(np.linalg.norm(Rotation.from_matrix(R[-1]).as_rotvec())) - np.linalg.norm(
        drawn["walk_end_deg"])) < 1e-9
    assert np.abs(steps[:, 1]).max() < 1e-9                             # no yaw in this walk
    ends = np.array([attitude_errors(walk, list(range(f, f + 60)), seed=0)[1]["walk_end_deg"] for f in range(300)])
    assert np.std(ends[:, 0]) == pytest.approx(0.05 * np.sqrt(59), rel=0.15)     # a random walk of 59 steps
    assert np.std(ends[:, 1]) == pytest.approx(0.025 * np.sqrt(59), rel=0.15)    # roll: half
    assert abs(np.mean(ends[:, 0])) < 0.1
    R2, _ = attitude_errors(walk, F, seed=0)
    assert np.array_equal(R, R2)                                        # seeded
    yaw = attitude_errors(AttitudeDrift(walk_yaw_std_deg=0.1), F, seed=0)[0]
    rv = Rotation.from_matrix(yaw).as_rotvec()
    assert np.abs(rv[:, [0, 2]]).max() < 1e-12 and np.abs(rv[:, 1]).max() > 1e-3
    assert "walk_pitch_std_deg" not in AttitudeDrift(pitch_bend_deg=0.3).to_dict()   # records as before
    assert AttitudeDrift(walk_yaw_std_deg=0.1).to_dict()["walk_yaw_std_deg"] == 0.1
    with pytest.raises(ValueError, match="walk_roll_std_deg"):
        AttitudeDrift(walk_roll_std_deg=-0.1).validate()


def test_a_loop_chunk_draws_its_attitude_errors_independently():
    """The same model at another time: a loop chunk (two places) shares no draw with the sequential
    chunk that starts at the same frame, nor with another loop chunk."""
    drift = AttitudeDrift(pitch_bend_deg=0.0, bend_std_deg=0.3, walk_pitch_std_deg=0.05)
    seq_chunk = list(range(100, 120))
    loop_a = list(range(100, 110)) + list(range(500, 510))
    loop_b = list(range(100, 110)) + list(range(600, 610))
    draws = [attitude_errors(drift, f, seed=0)[1] for f in (seq_chunk, loop_a, loop_b)]
    bends = [d["pitch_bend_deg"] for d in draws]
    assert len(set(bends)) == 3
    assert len({tuple(d["walk_end_deg"]) for d in draws}) == 3
    # a sequential chunk's draws are what they were before loop chunks had their own
    rng = np.random.default_rng([0, 100, 20, 52361])
    assert draws[0]["pitch_bend_deg"] == pytest.approx(float(rng.normal(0.0, 0.3)))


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


# ----------------------------------------------------------------------------- the chunk's own turn
def _turning_chunk(turn_deg: float, F: int = 60, step: float = 0.8, height: float = 1.65, offset_deg: float = 0.0,
                   noise: float = 0.0, seed: int = 0, grade: float = 0.0):
    """One chunk (chunk frame = its first camera's; KITTI axes, y down) on a road of constant
    ``grade`` whose frames turn in pitch linearly by ``turn_deg`` over the chunk: frame j's
    pose and its road rotated together about the origin.  Returns (road normals (F,3) up,
    camera centres (F,3), camera x axes (F,3), height, true pitch per frame in radians)."""
    rng = np.random.default_rng(seed)
    t = np.arange(F) * step
    climb = Rotation.from_rotvec([math.atan(grade), 0.0, 0.0]).as_matrix()
    c0 = (climb @ np.stack([np.zeros(F), np.zeros(F), t], 1).T).T
    up0 = climb @ np.array([0.0, -1.0, 0.0])
    up0 = Rotation.from_rotvec([math.radians(offset_deg), 0, 0]).as_matrix() @ up0   # road tilted against the path
    phi = np.radians(turn_deg) * np.arange(F) / (F - 1)
    R = Rotation.from_rotvec(np.stack([phi, np.zeros(F), np.zeros(F)], 1)).as_matrix()
    c = np.einsum("fij,fj->fi", R, c0) + noise * rng.standard_normal((F, 3))
    m = np.einsum("fij,j->fi", R, up0)
    x = np.einsum("fij,j->fi", R, np.array([1.0, 0.0, 0.0]))
    return m, c, x, height, phi


def _profile(m, c, x, g, **kw):
    from sgia_plugin.geometry.tilt_profile import pitch_profile

    a = AttitudeSettings()
    args = dict(neighbours=a.profile_neighbours, reach=a.profile_reach, knot_frames=a.profile_knot_frames,
                min_path=a.min_path_heights, prior_deg=a.profile_prior_deg)
    args.update(kw)
    return pitch_profile(m, np.ones(len(c), bool), c, x, g, **args)


@pytest.mark.parametrize("grade", [0.0, 0.06])
def test_a_chunks_turn_is_measured_from_its_path_over_its_own_road(grade):
    """A chunk that turns 0.6 deg in pitch from its first to its last frame: the mean of its last
    30 frames against its first 30 is about 0.3 deg; on a steady 6 % climb too (a slope is not
    a turn); a chunk that does not turn measures about 0, whatever the grade."""
    for turn in (0.6, 0.0):
        m, c, x, g, phi = _turning_chunk(turn, noise=0.005, grade=grade, seed=3)
        prof = _profile(m, c, x, g)
        value, se = prof.change(30, 30, offset=0.0)
        truth = phi[30:].mean() - phi[:30].mean()
        assert 0 < se < math.radians(0.05)
        assert abs(value - truth) < 4 * se + math.radians(0.01), (turn, math.degrees(value), math.degrees(truth))


def test_a_constant_road_against_path_tilt_is_pooled_and_taken_out():
    """Every frame's road 0.4 deg off its path (a model whose points sit a little off its poses):
    read at the run's pooled tilt, a chunk that does not turn measures no turn."""
    from sgia_plugin.geometry.tilt_profile import pooled_offset

    profs = [_profile(*_turning_chunk(0.0, noise=0.005, offset_deg=0.4, seed=s)[:4]) for s in range(8)]
    a, var = pooled_offset(profs)
    assert abs(math.degrees(a)) == pytest.approx(0.4, abs=0.05) and var > 0
    for p in profs:
        value, se = p.change(30, 30, offset=a)
        assert abs(value) < 4 * se + math.radians(0.01)
        biased, _ = p.change(30, 30, offset=0.0)                       # without the pooled tilt: a false turn
        assert abs(biased) > 3 * abs(value)


def test_no_profile_without_a_lever():
    m, c, x, g, _ = _turning_chunk(0.5, step=0.01)                   # a car standing still
    assert _profile(m, c, x, g) is None
    m, c, x, g, _ = _turning_chunk(0.5)
    assert _profile(m, c, x, g, min_path=1e6) is None


# ----------------------------------------------------------------------------- the solve over the chunks
def test_solve_corrects_nothing_when_the_chunks_do_not_turn():
    rng = np.random.default_rng(0)
    se = np.radians(rng.uniform(0.03, 0.1, 80))
    turns = [(float(rng.normal(0.0, s)), float(s)) for s in se]
    sol = solve_attitude(turns, AttitudeSettings(enabled=True))
    assert sol.p_value > 0.01 and sol.mu_applied == 0.0
    assert np.degrees(np.abs(sol.corrections)).max() < 0.03          # measurement noise is shrunk away
    assert abs(np.degrees(np.sum(sol.corrections))) < 0.3


def test_solve_recovers_a_systematic_turn_and_leaves_out_a_wrong_chunk():
    rng = np.random.default_rng(1)
    se = np.radians(rng.uniform(0.03, 0.1, 40))
    true = math.radians(0.15) + rng.normal(0.0, math.radians(0.05), 40)
    turns = [(float(t + rng.normal(0.0, s)), float(s)) for t, s in zip(true, se)]
    turns[7] = (math.radians(5.0), math.radians(0.05))                # a chunk whose road was not the road
    sol = solve_attitude(turns, AttitudeSettings(enabled=True))
    assert sol.p_value < 1e-10 and not sol.used[7] and sol.n_used == 39
    assert math.degrees(sol.mu) == pytest.approx(0.15, abs=0.03)
    assert math.degrees(sol.tau) == pytest.approx(0.05, abs=0.04)
    err_before = np.abs(np.cumsum(true))
    err_after = np.abs(np.cumsum(true - sol.corrections))
    assert err_after.max() < 0.15 * err_before.max()
    assert math.degrees(sol.corrections[7]) == pytest.approx(math.degrees(sol.mu_applied))
    assert sol.chunk_records()[7]["used"] is False and sol.summary()["n_used"] == 39


def test_solve_needs_enough_measured_chunks():
    with pytest.raises(ValueError, match="min_chunks"):
        solve_attitude([None, (0.01, 0.001), (0.02, 0.001), None], AttitudeSettings())
    sol = solve_attitude([(0.0, 0.001)] * 4 + [None], AttitudeSettings())
    assert sol.n_measured == 4 and np.all(sol.corrections == 0.0)


def test_apply_keeps_the_pivots_and_turns_each_pair_about_its_pitch_axis():
    rng = np.random.default_rng(1)
    T = [Sim3(0.9, Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix(), rng.normal(0, 1, 3)) for _ in range(6)]
    pivots = [rng.normal(0, 5, 3) for _ in T]
    axes = [np.array([1.0, 0.0, 0.0])] * 6
    c = np.radians([0.3, -0.2, 0.0, 0.1, 0.5, 0.2, 0.0])
    out = apply_attitude(T, c, axes, pivots)
    for k, (a, b, p) in enumerate(zip(T, out, pivots)):
        assert np.allclose(a.apply(p[None])[0], b.apply(p[None])[0], atol=1e-9)   # the pivot's image is kept
        assert b.s == a.s
        turn = Rotation.from_matrix(b.R @ a.R.T).as_rotvec()
        assert np.allclose(turn, [-c[k], 0.0, 0.0], atol=1e-12)
    assert out[2] is T[2]                                              # no correction: the same transform


class _Inv:
    ok, conf_g, normal = True, 1.0, None

    def __init__(self, profile):
        self.tilt_profile = profile


def test_failures_degrade_to_the_scale_solve_with_a_warning(caplog):
    profs = [_profile(*_turning_chunk(1.0, noise=0.002, seed=s)[:4]) for s in range(6)]
    T = [Sim3(1.0, np.eye(3), np.zeros(3))] * 5

    def no_pivot(i):
        raise ValueError("no pivot here")

    with caplog.at_level(logging.WARNING, logger="sgia_plugin.attitude_mode"):
        out, diag, sol = correct_attitude(T, [_Inv(p) for p in profs], no_pivot, lambda i: 30,
                                          AttitudeSettings(enabled=True))
    assert out == T and sol is None and diag["status"] == "fallback" and "no pivot here" in diag["reason"]
    assert "keeping the scale solve's rotations" in caplog.text
    tiny = AttitudeSettings(enabled=True, max_correction_deg=1e-6)
    out, diag, _ = correct_attitude(T, [_Inv(p) for p in profs], lambda i: np.zeros(3), lambda i: 30, tiny)
    assert out == T and "max_correction_deg" in diag["reason"]
    # auto: the same chunks turn (0.5 deg each), so it is on; chunks that do not turn: off, unchanged
    out, diag, _ = correct_attitude(T, [_Inv(p) for p in profs], lambda i: np.zeros(3), lambda i: 30,
                                    AttitudeSettings())
    assert diag["chosen"] == "on" and diag["evidence"]["p_value"] < 1e-3
    assert all(not np.allclose(a.R, b.R) for a, b in zip(out, T))
    still = [_profile(*_turning_chunk(0.0, noise=0.002, seed=s)[:4]) for s in range(6)]
    out, diag, _ = correct_attitude(T, [_Inv(p) for p in still], lambda i: np.zeros(3), lambda i: 30,
                                    AttitudeSettings())
    assert diag["chosen"] == "off" and diag["status"] == "measured" and all(a is b for a, b in zip(out, T))
    assert "no evidence" in diag["reason"]


# ----------------------------------------------------------------------------- config
def test_config_attitude_settings():
    assert SGIAConfig().attitude == AttitudeSettings() and SGIAConfig().attitude.enabled == "auto"
    assert SGIAConfig().loop_lock == "auto"
    c = SGIAConfig(attitude={"enabled": True})
    assert isinstance(c.attitude, AttitudeSettings) and c.attitude.enabled is True
    assert SGIAConfig(attitude=False).attitude.enabled is False and SGIAConfig(attitude="auto").attitude.measures
    assert c.with_(attitude={"auto_p": 0.01}).attitude == AttitudeSettings(enabled=True, auto_p=0.01)
    assert c.with_(attitude=False).attitude.enabled is False
    assert json.loads(json.dumps(c.to_dict()))["attitude"]["enabled"] is True
    with pytest.raises(TypeError, match="unknown field"):
        SGIAConfig(attitude={"enable": True})
    with pytest.raises(ValueError, match="profile_reach"):
        SGIAConfig(attitude={"profile_reach": 0})
    with pytest.raises(ValueError, match="enabled"):
        SGIAConfig(attitude={"enabled": "yes"})
    with pytest.raises(ValueError, match="loop_lock"):
        SGIAConfig(loop_lock="sometimes")
    with pytest.raises(ValueError, match="mode='global'"):
        SGIAConfig(mode="sequential", attitude={"enabled": True})
    assert SGIAConfig(mode="sequential").attitude.enabled == "auto"   # auto outside global mode: off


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


@pytest.fixture(scope="module")
def still_chunks(tmp_path_factory):
    d = tmp_path_factory.mktemp("att_still") / "chunks"
    assert main(["-q", "simulate", "--out", str(d), *SIM_ARGS]) == 0
    return d


def _realign_runs(chunks, tmp_path, flags):
    from chunk_adapters.io.pose_io import read_poses

    runs = {}
    for name, extra in flags.items():
        out = tmp_path / name
        assert main(["-q", "realign", str(chunks), "--overlap", "15", "--out", str(out), "--sgia", *extra]) == 0
        runs[name] = (read_poses(out / "camera_poses.txt"), json.loads((out / "diagnostics.json").read_text()))
    return runs


def test_realign_attitude_through_the_hooks(drift_chunks, tmp_path, capsys):
    from chunk_adapters.io.pose_io import read_poses

    runs = _realign_runs(drift_chunks, tmp_path, {"auto": [], "on": ["--attitude"], "off": ["--no-attitude"]})
    auto, on = runs["auto"][1]["sgia_global"]["attitude"], runs["on"][1]["sgia_global"]["attitude"]
    assert on["status"] == "solved" and on["chosen"] == "on" and on["setting"] is True
    assert auto["setting"] == "auto" and auto["chosen"] == "on" and auto["evidence"]["p_value"] < 1e-3
    assert "auto: on" in auto["reason"] and on["evidence"]["n_measured"] >= 10
    # the bend is 0.8 deg per chunk of 30 frames: 0.41 deg between its halves
    assert auto["evidence"]["mu_deg"] == pytest.approx(0.8 * 15 / 29, abs=0.1)
    assert np.array_equal(runs["auto"][0], runs["on"][0])
    assert "attitude" not in runs["off"][1]["sgia_global"]
    gt = read_poses(drift_chunks / "gt_poses_kitti.txt")
    v = {k: evaluation.evaluate_trajectory(gt, runs[k][0]) for k in ("off", "auto")}
    assert v["auto"]["vertical_rmse"] < 0.7 * v["off"]["vertical_rmse"]
    assert v["auto"]["ate_rmse"] < v["off"]["ate_rmse"]
    assert "attitude: on (auto: on" in capsys.readouterr().out          # the choice is printed
    assert main(["realign", str(drift_chunks), "--overlap", "15", "--out", str(tmp_path / "x"), "--attitude"]) == 2
    assert main(["realign", str(drift_chunks), "--overlap", "15", "--out", str(tmp_path / "x2"), "--no-attitude"]) == 2
    assert main(["realign", str(drift_chunks), "--overlap", "15", "--out", str(tmp_path / "y"), "--sgia",
                 "--sgia-mode", "sequential", "--attitude"]) == 2


def test_auto_attitude_changes_nothing_without_drift(still_chunks, tmp_path):
    runs = _realign_runs(still_chunks, tmp_path, {"auto": [], "off": ["--no-attitude"]})
    auto = runs["auto"][1]["sgia_global"]["attitude"]
    assert auto["chosen"] == "off" and auto["status"] == "measured" and auto["evidence"]["p_value"] >= 1e-3
    assert "no evidence" in auto["reason"]
    assert np.array_equal(runs["auto"][0], runs["off"][0])             # bit-identical to no attitude at all


def test_attitude_failure_in_the_hook_keeps_the_scale_solve(drift_chunks, tmp_path, monkeypatch, caplog):
    import sgia_plugin.attitude_mode as mode
    from vggt_align.realign import realign

    base = realign(drift_chunks, tmp_path / "g", overlap=15, sgia=True, progress_every=10 ** 9,
                   sgia_options={"attitude": False})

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
    for name, opts in (("global", {"attitude": False}), ("attitude", {}), ("again", {"attitude": False})):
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
