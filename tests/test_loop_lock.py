"""Scale-locked loop closure: the pose graph with held degrees of freedom, the seam around each
host's ``loop_optimizer`` (install, restore, fallback), SGIA's answer to ``loop_optimizer_locks``,
and the in-tree loops end to end (docs/sgia.md, "Loop closure")."""

from __future__ import annotations

import logging
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import sgia_plugin
from chunk_adapters.align.posegraph import Sim3LoopOptimizer, edge_residuals, optimize_pose_graph
from chunk_adapters.core.hookspecs import hookimpl
from chunk_adapters.core.loop_locks import LoopLocks, loop_locks_problem
from chunk_adapters.core.sim3 import Sim3, accumulate
from chunk_adapters.hosts.loop_lock import LoopOptimizerSeam
from chunk_adapters.hosts.registry import attach, detach, get_attachment
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.loop_model import LoopSimulatedModel, far_pair
from chunk_adapters.sim.model import SimConfig, SimulatedModel
from sgia_plugin.config import SGIAConfig
from sgia_plugin.loop_lock import decide_locks
from vggt_align import evaluation

UP = np.array([0.0, -1.0, 0.0])          # the cameras' up (OpenCV: y down), chunk 0's frame


def _ring(n: int = 12, seed: int = 0, loop_scale: float = 1.0):
    """A drifted chain of ``n`` chunks around a ring (scales about 1, tilts of a few degrees)
    and one loop edge from the last chunk to chunk 0 made from the true poses."""
    rng = np.random.default_rng(seed)
    true = [Sim3()]
    for k in range(1, n):
        yaw = 2 * np.pi * k / n
        R = Rotation.from_rotvec(UP * yaw).as_matrix()
        true.append(Sim3(1.0, R, np.array([np.sin(yaw), 0.0, 1 - np.cos(yaw)]) * 5.0))
    seq = []
    for k in range(n - 1):
        rel = true[k].inverse().compose(true[k + 1])
        noise = Rotation.from_rotvec(rng.normal(0, 0.02, 3)).as_matrix()
        seq.append((float(np.exp(rng.normal(0, 0.03))), noise @ rel.R, rel.t + rng.normal(0, 0.05, 3)))
    edge = true[0].inverse().compose(true[n - 1])           # chunk n-1 into chunk 0: the host's (a, b) = (n-1, 0)
    return seq, [(n - 1, 0, (loop_scale * edge.s, edge.R, edge.t))]


def _loop_rows(seq, loops):
    r = edge_residuals(seq, loops)[len(seq):]
    return np.linalg.norm(r[:, :3], axis=1), np.linalg.norm(r[:, 3:6], axis=1)


# --------------------------------------------------------------------------- the pose graph
@pytest.mark.parametrize("loop_scale", [1.0, 1.3])
def test_scale_held_graph_keeps_every_relative_scale_and_closes_the_loop(loop_scale):
    seq, loops = _ring(loop_scale=loop_scale)
    res = optimize_pose_graph(seq, loops, max_nfev=50, hold="scale")
    for (s0, _, _), (s1, R1, _) in zip(seq, res.sequential):
        assert abs(s1 / s0 - 1.0) <= 1e-12
        assert np.allclose(R1.T @ R1, np.eye(3), atol=1e-9)
    rot0, tr0 = _loop_rows(seq, loops)
    rot1, tr1 = _loop_rows(res.sequential, loops)
    assert tr1[0] < 0.3 * tr0[0] and rot1[0] < 0.3 * rot0[0], (rot0, tr0, rot1, tr1)
    assert res.cost < res.cost0 and res.hold == "scale"
    free = optimize_pose_graph(seq, loops, max_nfev=50)           # the Sim(3) graph moves the scales
    assert max(abs(a[0] / b[0] - 1.0) for a, b in zip(free.sequential, seq)) > 1e-3


def test_four_dof_graph_keeps_roll_and_pitch_of_every_chunk():
    seq, loops = _ring(seed=3)
    res = optimize_pose_graph(seq, loops, max_nfev=50, hold="scale+attitude", up=2.0 * UP)
    before = [Sim3()] + accumulate([Sim3.from_tuple(x) for x in seq])
    after = [Sim3()] + accumulate([Sim3.from_tuple(x) for x in res.sequential])
    for A, B in zip(before, after):                      # each chunk's tilt against up: the same
        assert np.allclose(A.R.T @ UP, B.R.T @ UP, atol=1e-9)
    assert all(abs(a[0] / b[0] - 1.0) <= 1e-12 for a, b in zip(res.sequential, seq))
    _, tr0 = _loop_rows(seq, loops)
    _, tr1 = _loop_rows(res.sequential, loops)
    assert tr1[0] < 0.5 * tr0[0], (tr0, tr1)
    six = optimize_pose_graph(seq, loops, max_nfev=50, hold="scale")     # SE(3) does tilt the chunks
    tilted = [Sim3()] + accumulate([Sim3.from_tuple(x) for x in six.sequential])
    assert max(float(np.linalg.norm(A.R.T @ UP - B.R.T @ UP)) for A, B in zip(before, tilted)) > 1e-4


def test_pose_graph_refuses_a_bad_hold():
    seq, loops = _ring()
    with pytest.raises(ValueError, match="hold must be one of"):
        optimize_pose_graph(seq, loops, hold="yaw")
    with pytest.raises(ValueError, match="up vector"):
        optimize_pose_graph(seq, loops, hold="scale+attitude")
    with pytest.raises(ValueError, match="up vector"):
        optimize_pose_graph(seq, loops, hold="scale+attitude", up=[0.0, 0.0, 0.0])


def test_loop_locks_validation():
    assert loop_locks_problem(LoopLocks()) is None
    assert "expected a LoopLocks" in loop_locks_problem("scale")
    assert "must be True" in loop_locks_problem(LoopLocks(scale=False))
    assert "up" in loop_locks_problem(LoopLocks(attitude=True))
    assert "finite non-zero" in loop_locks_problem(LoopLocks(attitude=True, up=(0.0, float("nan"), 0.0)))
    assert LoopLocks(attitude=True, up=(0, -1, 0)).held == ["scale", "roll", "pitch"]


# --------------------------------------------------------------------------- the seam on the mimics
class Locker:
    """A plugin that always asks to hold the scales."""

    def __init__(self, locks=LoopLocks(reason="test")):
        self.locks = locks
        self.calls = []

    @hookimpl
    def loop_optimizer_locks(self, pipeline, sequential, loop_edges, ledger):
        self.calls.append((list(sequential), list(loop_edges)))
        return self.locks


class Passive:
    """A plugin with no loop_optimizer_locks (as TTA): the host's optimiser must run untouched."""

    @hookimpl
    def post_irls_alignment(self, pipeline, pair_index, alignment):
        return None


def _mimic_vggt_long(tmp_path, gt, optimise=True):
    import host_mimics as hm

    sim = SimulatedModel(gt[:70], SimConfig(height=12, width=40))
    img_dir = hm.make_image_dir(tmp_path / "images", 70)
    return hm.VGGT_Long(str(img_dir), str(tmp_path / "run"),
                        hm.vggt_long_config(sim, 20, 5, [(65, 5)], optimise=optimise))


def test_seam_installs_around_the_mimics_optimiser_and_uninstall_restores_the_object(tmp_path, kitti07_gt):
    import inspect

    import host_mimics as hm

    p = _mimic_vggt_long(tmp_path, kitti07_gt)
    original = p.loop_optimizer
    # the mimic keeps the real class's call signature: (sequential_transforms, loop_constraints, max_iterations, lambda_init)
    assert list(inspect.signature(hm.Sim3LoopOptimizer.optimize).parameters) == [
        "self", "sequential_transforms", "loop_constraints", "max_iterations", "lambda_init"]
    plugin = Locker()
    attach(p, plugin)
    seam = p.loop_optimizer
    assert isinstance(seam, LoopOptimizerSeam) and seam.original is original
    assert seam.config is original.config and seam.sequential_to_absolute_poses == original.sequential_to_absolute_poses
    p.run()
    graph = get_attachment(p).ledger.loop_graph
    detach(p, plugin)
    assert p.loop_optimizer is original and vars(p)["loop_optimizer"] is original
    assert original.inputs == []                           # locked: the host's optimiser was not asked
    assert graph["optimizer"] == "locked" and graph["held"] == ["scale"] and graph["by"] == "Locker"
    assert graph["loop_translation_after"] < graph["loop_translation_before"]
    seq_in, edges = plugin.calls[0]
    assert len(edges) == 1 and all(isinstance(T, Sim3) for T in seq_in)


def test_without_a_lock_the_hosts_optimiser_runs_bit_identically(tmp_path, kitti07_gt):
    runs = {}
    for name, plugin in (("bare", None), ("passive", Passive())):
        p = _mimic_vggt_long(tmp_path / name, kitti07_gt)
        if plugin is not None:
            attach(p, plugin)
        p.run()
        graph = get_attachment(p).ledger.loop_graph if plugin is not None else None
        if plugin is not None:
            detach(p, plugin)
        runs[name] = (p, graph)
    (bare, _), (passive, graph) = runs["bare"], runs["passive"]
    assert graph["optimizer"] == "host" and graph["held"] == []
    assert len(passive.loop_optimizer.inputs) == len(bare.loop_optimizer.inputs) == 1
    for (a, b) in zip(bare.loop_optimizer.inputs[0][0], passive.loop_optimizer.inputs[0][0]):
        assert a[0] == b[0] and np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])
    assert np.array_equal(np.loadtxt(f"{bare.output_dir}/camera_poses.txt"),
                          np.loadtxt(f"{passive.output_dir}/camera_poses.txt"))


def test_a_failed_locked_solve_falls_back_to_the_hosts_optimiser_with_a_warning(tmp_path, kitti07_gt, caplog):
    p = _mimic_vggt_long(tmp_path, kitti07_gt, optimise=False)
    original = p.loop_optimizer
    plugin = Locker()
    att = attach(p, plugin)
    seq, loops = _ring(n=4)
    bad = [(9, 0, loops[0][2])]                           # a loop edge to a chunk the chain does not have
    with caplog.at_level(logging.WARNING):
        out = p.loop_optimizer.optimize(seq, bad)
    assert "scale-locked pose graph failed" in caplog.text
    assert len(original.inputs) == 1 and [x[0] for x in out] == [x[0] for x in seq]   # the host's answer
    assert att.ledger.loop_graph["optimizer"] == "fallback" and att.ledger.fallbacks == {"loop_optimizer_locks": 1}
    nan = [(3, 0, (1.0, np.eye(3), np.array([np.nan, 0.0, 0.0])))]       # unreadable: the plugin is not asked
    with caplog.at_level(logging.WARNING):
        p.loop_optimizer.optimize(seq, nan)
    assert "loop_optimizer_locks at index None: adapter error" in caplog.text and len(original.inputs) == 2
    assert att.ledger.loop_graph["optimizer"] == "host"
    good = p.loop_optimizer.optimize(seq, loops)
    assert att.ledger.loop_graph["optimizer"] == "locked" and len(original.inputs) == 2
    assert all(abs(a[0] / b[0] - 1) <= 1e-12 for a, b in zip(good, seq))
    detach(p, plugin)
    assert p.loop_optimizer is original


def test_swiftvggt_and_da3_seams_are_restored(tmp_path, kitti07_gt):
    import host_mimics as hm
    from chunk_adapters.align.da3 import default_config as da3_config
    from chunk_adapters.reference_hosts.da3_streaming import DA3_Streaming

    sim = SimulatedModel(kitti07_gt[:70], SimConfig(height=12, width=40))
    img_dir = hm.make_image_dir(tmp_path / "img", 70)
    (tmp_path / "out").mkdir()
    p = hm.SwiftVGGT(hm.swiftvggt_args(sim, img_dir, tmp_path / "out", 20, 5, [(65, 5)], optimise=True), "cpu", None)
    original = p.loop_optimizer
    plugin = sgia_plugin.install(p)
    assert isinstance(p.loop_optimizer, LoopOptimizerSeam) and p.loop_optimizer.original is original
    plugin.uninstall()
    assert p.loop_optimizer is original
    d = DA3_Streaming(None, tmp_path / "da3", da3_config(60, 30, align_lib="numpy"), model=None, img_list=["a.png"])
    d.loop_optimizer = Sim3LoopOptimizer(d.config)       # as the real host's __init__ makes it
    original = d.loop_optimizer
    plugin = sgia_plugin.install(d)
    assert isinstance(d.loop_optimizer, LoopOptimizerSeam) and d.loop_optimizer.original is original
    plugin.uninstall()
    assert d.loop_optimizer is original and vars(d)["loop_optimizer"] is original


# --------------------------------------------------------------------------- SGIA's answer
def test_sgia_decides_from_its_own_scales_and_holds_attitude_only_when_anchored():
    seq = [Sim3(1.0, np.eye(3), np.array([0.0, 0.0, 1.0]))] * 3
    diags = [{"pair": i, "source": "ground"} for i in range(3)]
    off = SGIAConfig(mode="sequential", loop_lock=False)
    locks, why, _ = decide_locks(off, seq, diags, None, {})
    assert locks is None and why == "loop_lock is off"
    cfg = SGIAConfig(mode="sequential", loop_lock=True)
    locks, _, _ = decide_locks(cfg, seq, diags, None, {})
    assert locks == LoopLocks(scale=True, reason=locks.reason) and not locks.attitude
    locks, why, _ = decide_locks(cfg, seq, diags[:2] + [{"pair": 2, "source": "fallback"}], None, {})
    assert locks is None and "1 of 3 pairs keep the host's scale" in why
    locks, why, _ = decide_locks(SGIAConfig(loop_lock=True), seq, diags, None, {})   # global mode, no solve
    assert locks is None and "global solve did not answer" in why
    # auto (the default): held when the kept edges agree with the chain's scales, not when they disagree
    auto = SGIAConfig(mode="sequential")
    assert auto.loop_lock == "auto"
    agree = [{"loop": k, "source": "global", "check_scale_z": z} for k, z in enumerate((0.5, -1.2, 0.8))]
    locks, why, ev = decide_locks(auto, seq, diags, None, {}, agree)
    assert locks is not None and locks.held == ["scale"] and "agree" in why and ev["df"] == 3
    assert ev["chi2"] == pytest.approx(0.25 + 1.44 + 0.64) and ev["chi2"] <= ev["limit_99"]
    disagree = agree + [{"loop": 3, "source": "global", "check_scale_z": 3.9},
                        {"loop": 4, "source": "global", "check_scale_z": -3.8}]
    locks, why, ev = decide_locks(auto, seq, diags, None, {}, disagree)
    assert locks is None and "disagree" in why and ev["chi2"] > ev["limit_99"]
    rejected = agree + [{"loop": 3, "source": "rejected", "check_scale_z": 9.0}]   # a dropped edge does not count
    assert decide_locks(auto, seq, diags, None, {}, rejected)[0] is not None
    locks, why, ev = decide_locks(auto, seq, diags, None, {})                     # nothing checked: held
    assert locks is not None and ev is None and "no loop edge" in why
    # loop_lock=True and the attitude corrected in this run: 4-DoF about chunk 1's ground normal
    tilt = Rotation.from_rotvec([0.1, 0.0, 0.0]).as_matrix()
    seq = [Sim3(1.0, tilt, np.zeros(3))] * 3
    inv = {1: SimpleNamespace(normal=np.array([0.0, -2.0, 0.0]))}
    locks, _, _ = decide_locks(cfg, seq, diags, None, inv, attitude_on=True)
    assert locks.attitude and np.allclose(locks.up, tilt @ np.array([0.0, -1.0, 0.0]), atol=1e-12)
    assert not decide_locks(cfg, seq, diags, None, inv, attitude_on=False)[0].attitude
    assert not decide_locks(auto, seq, diags, None, inv, attitude_on=True)[0].attitude   # auto: scales only
    locks, _, _ = decide_locks(cfg, seq, diags, None, {}, attitude_on=True)
    assert not locks.attitude and "no ground normal" in locks.reason


# --------------------------------------------------------------------------- the in-tree loops end to end
def _run(root, gt, sgia=None, loops=True, false=False, sim=None):
    base = SimulatedModel(gt, sim or SimConfig(height=14, width=46))
    model = LoopSimulatedModel(base, false_loops=[far_pair(gt)] if false else [])
    p = VGGT_Long(None, root, default_config(60, 30, loop_enable=loops), model=model, img_list=base.image_paths())
    plugin = sgia_plugin.install(p, **sgia) if sgia is not None else None
    graph = None
    try:
        p.run()
        graph = get_attachment(p).ledger.loop_graph if plugin is not None else None
    finally:
        if plugin is not None:
            plugin.uninstall()
    return evaluation.evaluate_trajectory(gt, p.camera_poses())["ate_rmse"], graph, plugin


def test_in_tree_vggt_long_with_sgia_locks_the_scales_and_stays_at_or_below_sgia_alone(tmp_path, kitti07_gt,
                                                                                          monkeypatch):
    import chunk_adapters.hosts.loop_lock as seam_module

    gt = kitti07_gt[::2]
    seen = []
    real = seam_module.optimize_pose_graph

    def spy(sequential, loops, **kw):
        res = real(sequential, loops, **kw)
        seen.append(([x[0] for x in sequential], [x[0] for x in res.sequential], kw["hold"]))
        return res

    monkeypatch.setattr(seam_module, "optimize_pose_graph", spy)
    ate_alone, _, _ = _run(tmp_path / "alone", gt, {"mode": "global"}, loops=False)
    ate_locked, graph, plugin = _run(tmp_path / "locked", gt, {"mode": "global", "loop_lock": True})
    assert graph["optimizer"] == "locked" and graph["held"] == ["scale"] and graph["by"] == "sgia"
    s_in, s_out, hold = seen[-1]
    assert hold == "scale" and all(abs(b / a - 1.0) <= 1e-12 for a, b in zip(s_in, s_out))
    assert graph["loop_translation_after"] < graph["loop_translation_before"]
    assert ate_locked <= ate_alone, (ate_alone, ate_locked)
    ate_open, graph_open, _ = _run(tmp_path / "open", gt, {"mode": "global", "loop_lock": False})
    assert graph_open["optimizer"] == "host" and len(seen) == 1
    ate_auto, graph_auto, plugin_auto = _run(tmp_path / "auto", gt, {"mode": "global"})   # the default: auto
    lock = plugin_auto.loop_lock_diagnostics
    assert lock["setting"] == "auto" and lock["chosen"] in ("scale", "off") and lock["evidence"]["df"] >= 1
    assert (graph_auto["optimizer"] == "locked") == (lock["chosen"] == "scale")
    assert ate_auto <= ate_alone, (ate_alone, ate_auto)
    # a false loop is still rejected, and the locked run does not move
    ate_false, graph_f, plugin_f = _run(tmp_path / "false", gt, {"mode": "global", "loop_lock": True}, false=True)
    assert sum(r["source"] == "rejected" for r in plugin_f.global_diagnostics["loops"]) == 1
    assert graph_f["optimizer"] == "locked" and abs(ate_false - ate_locked) < 0.15 * ate_locked


def test_in_tree_loop_with_the_attitude_anchored_runs_the_four_dof_graph(tmp_path, kitti07_gt, monkeypatch):
    """Attitude anchored + loop_lock: the graph holds scales, roll and pitch (4-DoF) end to end,
    and loop closure does not cost against the same anchored run without it."""
    import chunk_adapters.hosts.loop_lock as seam_module
    from chunk_adapters.sim.attitude_drift import AttitudeDrift

    gt = kitti07_gt[::2]
    sim = SimConfig(height=14, width=46, attitude_drift=AttitudeDrift(pitch_bend_deg=0.3, roll_bend_deg=-0.2,
                                                                      bend_std_deg=0.1, seam_pitch_std_deg=0.1,
                                                                      seam_roll_std_deg=0.1))
    seen = []
    real = seam_module.optimize_pose_graph

    def spy(sequential, loops, **kw):
        res = real(sequential, loops, **kw)
        seen.append((list(sequential), list(res.sequential), kw["hold"], kw.get("up")))
        return res

    monkeypatch.setattr(seam_module, "optimize_pose_graph", spy)
    opts = {"mode": "global", "attitude": {"enabled": True}}
    ate_alone, _, _ = _run(tmp_path / "alone", gt, opts, loops=False, sim=sim)
    ate_4dof, graph, _ = _run(tmp_path / "4dof", gt, {**opts, "loop_lock": True}, sim=sim)
    assert graph["optimizer"] == "locked" and graph["held"] == ["scale", "roll", "pitch"], graph
    before, after, hold, up = seen[-1]
    assert hold == "scale+attitude" and up is not None
    up = np.asarray(up, dtype=float) / np.linalg.norm(up)
    chain_in = [Sim3()] + accumulate([Sim3.from_tuple(T) for T in before])
    chain_out = [Sim3()] + accumulate([Sim3.from_tuple(T) for T in after])
    for a, b in zip(chain_in, chain_out):            # each chunk turned about the world's up only
        assert abs(b.s / a.s - 1.0) <= 1e-12
        assert np.linalg.norm(b.R.T @ up - a.R.T @ up) <= 1e-5       # 6e-4 deg: held (the yaw turns are degrees)
    assert ate_4dof <= ate_alone, (ate_alone, ate_4dof)


@pytest.mark.parametrize("flag", ["--loop-lock", "--no-loop-lock"])
def test_realign_loop_lock_flags_need_sgia(tmp_path, capsys, flag):
    from vggt_align.cli import main as cli_main

    assert cli_main(["realign", str(tmp_path), "--out", str(tmp_path / "o"), flag]) != 0
    assert f"{flag} needs --sgia" in capsys.readouterr().err


# --------------------------------------------------------------------------- the real host's record
def _record_poses(name):
    rows = np.loadtxt(Path(__file__).parent / "data" / "vggt_long_loop_lock" / f"camera_poses_{name}_every8.txt")
    return rows[:, 0].astype(int), rows[:, 1:].reshape(-1, 3, 4)


def test_in_tree_locked_loop_closure_matches_the_real_vggt_long_with_sgia(tmp_path):
    """tests/data/vggt_long_loop_lock: the real VGGT-Long with ``sgia_plugin.install`` on KITTI 00's
    first 1600 frames (one loop edge).  The in-tree loop on the same simulated predictions, through
    the same seam, gives the real host's locked poses; the host's own Sim(3) graph gave others."""
    bench = str(Path(__file__).resolve().parents[1] / "benchmarks")
    if bench not in sys.path:
        sys.path.insert(0, bench)
    from kitti_data import trajectory_path

    from chunk_adapters.sim.loop_model import loop_pairs_from_trajectory
    from chunk_adapters.sim.model import load_trajectory

    path = trajectory_path("00")
    if path is None:
        pytest.skip("KITTI 00 ground truth (../shared/data/kitti_odometry_gt/00.txt) not present")
    gt = load_trajectory(path, max_frames=1600)
    pairs = loop_pairs_from_trajectory(gt)
    assert len(pairs) == 1
    base = SimulatedModel(gt, SimConfig(height=12, width=40, seed=0))
    model = LoopSimulatedModel(base, loop_pairs=pairs)
    p = VGGT_Long(None, tmp_path, default_config(60, 30, loop_enable=True, temp_files_location="cpu_memory"),
                  model=model, img_list=base.image_paths())
    plugin = sgia_plugin.install(p, loop_lock=True)
    p.run()
    graph = get_attachment(p).ledger.loop_graph
    plugin.uninstall()
    assert graph["optimizer"] == "locked" and graph["held"] == ["scale"] and graph["edges"] == 1
    frames, locked = _record_poses("locked")
    _, unlocked = _record_poses("host_sim3_graph")
    ours = p.camera_poses()[frames, :3, :4]
    path_length = float(np.sum(np.linalg.norm(np.diff(locked[:, :, 3], axis=0), axis=1)))
    # measured: 2.9e-6 of the path in translation, 2.1e-5 in rotation (the host's numba IRLS against ours)
    assert np.max(np.abs(ours[:, :, 3] - locked[:, :, 3])) < 1e-5 * path_length
    assert np.max(np.abs(ours[:, :, :3] - locked[:, :, :3])) < 1e-4
    # the lock moved the real host's answer by 5.7e-4 of the path: 50 times the bound above
    assert np.max(np.abs(unlocked[:, :, 3] - locked[:, :, 3])) > 2e-4 * path_length


# --------------------------------------------------------------------------- the edge against the chain
def test_edge_check_compares_scale_and_tilt_with_their_uncertainty():
    from sgia_plugin.solve.loop_gate import EdgeUncertainty, chi2_quantile, edge_check, edge_tilt

    unc = EdgeUncertainty(scale_sigma=0.02, tilt_per_seam=math.radians(0.1), tilt_floor=math.radians(0.5), z_max=4.0)
    # the tilt sd grows with the seams between the chunks: floor^2 + 2 (|b - a| + 1) per-seam^2
    assert math.degrees(unc.tilt_sigma(3, 13)) == pytest.approx(math.sqrt(0.25 + 2 * 11 * 0.01), rel=1e-12)
    assert EdgeUncertainty(0.02, None, 0.01, 4.0).tilt_sigma(0, 5) is None
    z_s, z_t, why = edge_check(0.03, 0.0, math.radians(0.6), 3, 13, unc)
    assert z_s == pytest.approx(1.5) and z_t == pytest.approx(0.6 / math.degrees(unc.tilt_sigma(3, 13)))
    assert why is None
    z_s, _, why = edge_check(0.1, 0.75, None, 3, 13, unc)              # 10 % off, leverage 0.75: 10 sd
    assert z_s == pytest.approx(10.0) and "scale +10.5 %" in why
    _, z_t, why = edge_check(0.0, 0.0, math.radians(5.0), 3, 13, unc)
    assert z_t > 4 and why.startswith("tilt 5.00 deg")
    # the tilt is the rotation between edge and chain about axes across chunk a's up
    up = np.array([0.0, -1.0, 0.0])
    yaw = Rotation.from_rotvec([0.0, 0.3, 0.0]).as_matrix()
    pitch = Rotation.from_rotvec([0.02, 0.0, 0.0]).as_matrix()
    chain = Sim3(1.0, np.eye(3), np.zeros(3))
    assert edge_tilt(Sim3(1.0, yaw, np.zeros(3)), chain, up) == pytest.approx(0.0, abs=1e-12)
    assert edge_tilt(Sim3(1.0, pitch @ yaw, np.zeros(3)), chain, up) == pytest.approx(0.02, rel=1e-2)
    # Wilson-Hilferty against scipy's quantiles
    from scipy.stats import chi2
    for df in (1, 3, 13, 40):
        assert chi2_quantile(0.99, df) == pytest.approx(chi2.ppf(0.99, df), rel=0.03)


def test_global_loop_answers_drop_an_edge_whose_scale_or_tilt_disagrees():
    """Three edges on a straight chain that agrees with them: one agrees, one is 30 % off in scale,
    one is tilted 5 deg; only the first is kept, and the records say why."""
    from chunk_adapters.core.loop_edges import REJECT_LOOP, LoopEdge
    from sgia_plugin.loop_answers import global_loop_answers
    from sgia_plugin.run_state import RunState
    from sgia_plugin.solve.loop_gate import EdgeUncertainty
    from sgia_plugin.solve.with_loops import LoopFit

    pairs = [Sim3(1.0, np.eye(3), np.array([0.0, 0.0, 1.0]))] * 12
    chain = Sim3()
    for T in pairs[2:10]:
        chain = chain.compose(T)                                   # chunk 10 into chunk 2
    tilt = Rotation.from_rotvec([math.radians(5.0), 0.0, 0.0]).as_matrix()
    edges = [LoopEdge(index=k, chunk_a=2, chunk_b=10, host=h, alignment=h)
             for k, h in enumerate((chain, chain, Sim3(1.0, tilt @ chain.R, chain.t)))]
    fit = LoopFit(residuals=np.array([0.0, math.log(1.3), 0.0]), weights=np.ones(3), leverage=np.zeros(3),
                  sigma_loop=0.02, log_scales=np.zeros(3))
    state = RunState(loop_pivots={k: np.zeros(3) for k in range(3)})
    unc = EdgeUncertainty(scale_sigma=0.02, tilt_per_seam=math.radians(0.05), tilt_floor=math.radians(0.5), z_max=4.0)
    answers, recs = global_loop_answers(edges, fit, pairs, False, state, None, SGIAConfig(), unc,
                                        lambda k: np.array([0.0, -1.0, 0.0]))
    assert isinstance(answers[0], Sim3) and answers[1] is REJECT_LOOP and answers[2] is REJECT_LOOP
    assert recs[0]["source"] == "global" and abs(recs[0]["check_scale_z"]) < 1e-9 and recs[0]["check_tilt_z"] < 1
    assert "scale +30.0 %" in recs[1]["reason"] and recs[1]["check_scale_z"] > 10
    assert recs[2]["reason"].startswith("tilt 5.00 deg") and recs[2]["check_tilt_deg"] == pytest.approx(5.0)
    # without the uncertainty (or with the gate off) nothing is checked: the tilted edge passes
    # the 10 deg rotation gate, the scale is only the solve's weight's business
    answers, recs = global_loop_answers(edges, fit, pairs, False, state, None, SGIAConfig())
    assert all(isinstance(a, Sim3) for a in answers) and "check_scale_z" not in recs[0]
