"""Loop closure, part by part: the hosts' bookkeeping, the edge conventions, the pose graph,
the simulator's loop pairs and false loops, the global solve with loop edges, SGIA's gate."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from chunk_adapters.align.loop_closure import (compute_sim3_ab, get_frame_range, loop_chunk_filename, process_loop_list,
                                               read_loop_closures, remove_duplicates, write_loop_closures)
from chunk_adapters.align.posegraph import Sim3LoopOptimizer, optimize_pose_graph
from chunk_adapters.core.chunking import chunk_windows
from chunk_adapters.core.loop_edges import chain_between, hook_from_host, host_from_hook
from chunk_adapters.core.sim3 import Sim3, accumulate
from chunk_adapters.sim.loop_model import LoopSimulatedModel, far_pair, loop_pairs_from_trajectory
from chunk_adapters.sim.model import SimConfig, SimulatedModel
from sgia_plugin import SGIAConfig
from sgia_plugin.solve.chain import solve_chain
from sgia_plugin.solve.loop_gate import gate_loop
from sgia_plugin.solve.settings import GlobalSettings
from sgia_plugin.solve.with_loops import solve_with_loops


def _random_sim3(rng, yaw=0.1, scale=0.05):
    R = Rotation.from_rotvec([rng.normal(0, 0.01), rng.normal(0, yaw), rng.normal(0, 0.01)]).as_matrix()
    return Sim3(float(np.exp(rng.normal(0, scale))), R, rng.normal(0, 1, 3))


# --------------------------------------------------------------------------- host bookkeeping
def test_process_loop_list_windows_and_duplicates():
    chunks = chunk_windows(200, 60, 30)                          # (0,60) (30,90) (60,120) ...
    items = process_loop_list(chunks, [(185, 4), (150, 45), (186, 14), (999, 3)], half_window=10)
    assert len(items) == 3                                        # frame 999 is in no chunk
    a, ra, b, rb = items[0]
    assert (a, b) == (5, 0) and ra == (175, 195) and rb == (0, 20)   # 20 frames, shifted inside chunk 0
    assert items[2][1] == (176, 196) and items[2][3] == (4, 24)
    assert get_frame_range((30, 90), 60, 10) == (50, 70)
    assert remove_duplicates(items + [(3, (90, 110), 3, (95, 115))]) == [items[0], items[1]]
    assert loop_chunk_filename((150, 170), (0, 20)) == "loop_150_170_0_20.npy"


def test_compute_sim3_ab_maps_a_into_b_and_hooks_see_b_into_a():
    rng = np.random.default_rng(1)
    S_a, S_b = _random_sim3(rng), _random_sim3(rng)              # loop chunk -> a, loop chunk -> b
    x_loop = rng.normal(0, 1, (5, 3))
    ab = Sim3.from_tuple(compute_sim3_ab(S_a.as_tuple(), S_b.as_tuple()))
    np.testing.assert_allclose(ab.apply(S_a.apply(x_loop)), S_b.apply(x_loop), atol=1e-12)
    ba = hook_from_host(ab.as_tuple())
    np.testing.assert_allclose(ba.apply(S_b.apply(x_loop)), S_a.apply(x_loop), atol=1e-12)
    assert Sim3.from_tuple(host_from_hook(ba)).allclose(ab, atol=1e-12)


def test_chain_between_composes_the_sequential_transforms():
    rng = np.random.default_rng(2)
    seq = [_random_sim3(rng) for _ in range(6)]
    acc = [Sim3()] + accumulate(seq)
    for a, b in ((1, 5), (5, 1), (0, 6), (3, 3)):
        expected = acc[a].inverse().compose(acc[b])
        assert chain_between(seq, a, b).allclose(expected, atol=1e-9)
    with pytest.raises(ValueError, match="outside a chain"):
        chain_between(seq, 0, 9)


def test_loop_closures_file_round_trip_and_errors(tmp_path):
    path = write_loop_closures(tmp_path / "loop_closures.txt", [(12, 900, 0.91), (1500, 40)])
    assert read_loop_closures(path) == [(900, 12), (1500, 40)]            # later frame first, as VGGT-Long
    (tmp_path / "bad.txt").write_text("# comment\n10, 20\n10 twenty\n")
    with pytest.raises(ValueError, match=r"bad.txt:3: expected 'i, j\[, similarity\]'"):
        read_loop_closures(tmp_path / "bad.txt")
    with pytest.raises(FileNotFoundError, match="loop file not found"):
        read_loop_closures(tmp_path / "missing.txt")


# --------------------------------------------------------------------------- pose graph
def test_pose_graph_closes_a_drifted_chain():
    rng = np.random.default_rng(0)
    n = 40
    truth = [_random_sim3(rng, yaw=0.1, scale=0.02) for _ in range(n - 1)]
    drift = Rotation.from_rotvec([0.0, 0.004, 0.0]).as_matrix()           # a per-step yaw drift and 1 % scale
    noisy = [Sim3(T.s * 1.01, T.R @ drift, T.t + rng.normal(0, 0.003, 3)) for T in truth]
    loops = [(a, b, chain_between(truth, a, b).inverse().as_tuple()) for a, b in ((35, 2), (25, 5), (39, 10))]
    opt = Sim3LoopOptimizer({})
    out = opt.optimize([T.as_tuple() for T in noisy], loops)
    err = lambda seq: math.sqrt(np.mean([np.sum((x.t - y.t) ** 2)                         # noqa: E731
                                         for x, y in zip(accumulate(seq), accumulate(truth))]))
    before, after = err(noisy), err([Sim3.from_tuple(x) for x in out])
    assert after < before / 5, (before, after)
    assert opt.last.cost < 0.05 * opt.last.cost0 and opt.last.ms > 0
    # no loop: the sequential transforms come back unchanged
    same = optimize_pose_graph([T.as_tuple() for T in noisy], []).sequential
    assert all(Sim3.from_tuple(x).allclose(T, atol=0) for x, T in zip(same, noisy))


# --------------------------------------------------------------------------- simulator
def test_loop_pairs_from_the_trajectory_are_revisits(kitti07_gt):
    pairs = loop_pairs_from_trajectory(kitti07_gt)
    assert len(pairs) >= 1
    c = kitti07_gt[:, :3, 3]
    for i, j in pairs:
        assert i - j >= 100 and np.linalg.norm(c[i] - c[j]) < 5.0
    i, j = far_pair(kitti07_gt)
    assert i - j >= 200 and np.linalg.norm(c[i] - c[j]) >= 150.0


def test_false_loop_chunk_shows_the_first_place_twice(kitti07_gt):
    base = SimulatedModel(kitti07_gt[:400], SimConfig(height=12, width=40))
    i, j = 350, 40
    m = LoopSimulatedModel(base, loop_pairs=[], false_loops=[(i, j)])
    assert m.loop_pairs() == [(350, 40)]
    frames = list(range(340, 360)) + list(range(30, 50))
    fake = m.predict_chunk(frames)
    real = base.predict_chunk(list(range(340, 360)) + list(range(340, 360)))
    # the second half is predicted at place A: its cameras repeat the first half's
    np.testing.assert_allclose(fake["extrinsic"][20:, :3, 3], fake["extrinsic"][:20, :3, 3], atol=0.05)
    assert np.linalg.norm(real["extrinsic"][25, :3, 3] - fake["extrinsic"][25, :3, 3]) < 0.05
    # sequential chunks are untouched, and a two-place chunk has its own draws
    np.testing.assert_array_equal(m.predict_chunk(list(range(0, 20)))["world_points"],
                                  base.predict_chunk(list(range(0, 20)))["world_points"])
    two = base.predict_chunk(list(range(0, 20)) + list(range(300, 320)))
    assert two["sim_meta"]["scale"] != base.predict_chunk(list(range(0, 40)))["sim_meta"]["scale"]


# --------------------------------------------------------------------------- global solve with loops
def _chain_problem(n=40, seed=0):
    rng = np.random.default_rng(seed)
    y = np.concatenate([[0.0], np.cumsum(rng.normal(0, 0.1, n - 1))])
    h = y[:-1] - y[1:] + 0.02 + rng.normal(0, 0.005, n - 1)              # host: +2 % bias per step
    g = (y + math.log(0.08) + rng.normal(0, 0.01, n))[:, None]
    return y, h, g, np.full((n, 1), 0.9)


def test_solve_with_loops_without_loops_is_the_chain_solve():
    y, h, g, c = _chain_problem()
    a = solve_chain(h, g, c, GlobalSettings())
    b, fit = solve_with_loops(h, g, c, [], [], [], GlobalSettings())
    np.testing.assert_array_equal(a.log_scales, b.log_scales)
    assert fit.weights.size == 0


def test_a_false_loop_is_down_weighted_not_obeyed():
    y, h, g, c = _chain_problem()
    la, lb = [30, 35, 38], [2, 5, 1]
    true_loops = [y[a] - y[b] for a, b in zip(la, lb)]
    clean, fit0 = solve_with_loops(h, g, c, la, lb, true_loops, GlobalSettings())
    wrong = list(true_loops)
    wrong[1] += math.log(1.4)                                              # a 40 % wrong loop scale
    bad, fit = solve_with_loops(h, g, c, la, lb, wrong, GlobalSettings())
    assert fit.weights[1] < 0.1 and fit.weights[0] > 0.5 and fit.weights[2] > 0.5
    assert abs(fit.residuals[1] - math.log(1.4)) < 0.05                   # the solve says by how much
    assert np.max(np.abs(bad.log_scales - clean.log_scales)) < 0.01       # and is barely moved by it
    assert np.max(np.abs(clean.log_scales - y)) < 0.03                    # the true scales, to 3 %
    with pytest.raises(ValueError, match="outside"):
        solve_with_loops(h, g, c, [50], [1], [0.0], GlobalSettings())


def test_sgia_config_solve_is_the_global_settings():
    cfg = SGIAConfig()
    st = GlobalSettings()
    assert cfg.solve == st
    for knob in ("loss", "bias_prior", "iterations", "host_sigma0", "invariant_sigma0", "loop_sigma0"):
        assert getattr(st, knob) == getattr(cfg.solve, knob)
    with pytest.raises(ValueError, match=r"GlobalSettings\.loop_sigma0=0\.0: must be > 0"):
        GlobalSettings(loop_sigma0=0.0)
    with pytest.raises(ValueError, match=r"GlobalSettings\.loop_sigma0=-1: must be > 0"):
        SGIAConfig(solve={"loop_sigma0": -1})
    with pytest.raises(ValueError, match=r"SGIAConfig\.loop_max_rotation_deg"):
        SGIAConfig(loop_max_rotation_deg=0)


# --------------------------------------------------------------------------- the gate
def test_gate_accepts_the_chain_and_rejects_a_turned_or_moved_edge():
    rng = np.random.default_rng(3)
    seq = [Sim3(1.0, Rotation.from_rotvec([0, 0.05, 0]).as_matrix(), [0.0, 0.0, 1.0]) for _ in range(20)]
    a, b = 18, 2
    chain = chain_between(seq, a, b)
    pivot = rng.normal(0, 1, 3)
    assert gate_loop(chain, seq, a, b, pivot, 10.0, 0.1).ok
    turned = Sim3(chain.s, Rotation.from_rotvec([0, 0.5, 0]).as_matrix() @ chain.R, chain.t)
    res = gate_loop(turned, seq, a, b, pivot, 10.0, 0.1)
    assert not res.ok and res.rotation_deg == pytest.approx(math.degrees(0.5), abs=0.1) and "rotation" in res.reason
    moved = Sim3(chain.s, chain.R, chain.t + np.array([5.0, 0.0, 0.0]))
    res = gate_loop(moved, seq, a, b, pivot, 10.0, 0.1)
    path = 16 + 2 + 2 * np.linalg.norm(pivot)          # 16 steps, a step at each end, twice the pivot's depth
    assert not res.ok and res.translation_ratio == pytest.approx(5.0 / path, rel=1e-6) and "pivot" in res.reason
