"""SGIA's global and online modes through the hooks: the in-tree VGGT-Long and SwiftVGGT
loops, realign, diagnostics, a corrupted invariant, and every fallback path."""

from __future__ import annotations

import json
import logging
import math
from dataclasses import replace

import numpy as np
import pytest
from conftest import run_in_tree_vggt_long

import sgia_plugin
from chunk_adapters.core.guards import call_guarded, make_plugin_manager
from chunk_adapters.core.records import Ledger
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.reference_hosts.swiftvggt import SwiftVGGT
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory
from chunk_adapters.sim.run import simulate_chunks
from chunk_adapters.sim.simulated_swift import SimulatedSwiftModel
from sgia_plugin import SGIAConfig, SGIAPlugin
from sgia_plugin.solve.chain import solve_chain
from sgia_plugin.solve.settings import GlobalSettings
from vggt_align import evaluation
from vggt_align.realign import realign

N_FRAMES, CHUNK, OVERLAP = 330, 40, 20                        # 15 chunks
SIM = SimConfig(height=28, width=92)


class Corrupt(SGIAPlugin):
    """SGIA with one chunk's ground height multiplied by ``factor`` (a wrong ground plane)."""

    def __init__(self, chunk: int, factor: float, **kw):
        super().__init__(**kw)
        self._bad, self._factor = chunk, factor

    def invariants_for(self, chunk, index):
        inv = super().invariants_for(chunk, index)
        if index == self._bad and inv.ok:
            inv = replace(inv, g=inv.g * self._factor)
            self.chunk_invariants[int(index)] = inv
        return inv


def _run(root, plugin, sim=SIM):
    install = plugin.install if plugin is not None else None  # returns the plugin
    ev, poses, p, _ = run_in_tree_vggt_long(root, sim, N_FRAMES, CHUNK, OVERLAP, install)
    return ev, poses, p


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    cache = {}

    def get(name):
        if name not in cache:
            root = tmp_path_factory.mktemp(name)
            plugin = {
                "irls": None,
                "sequential": SGIAPlugin(mode="sequential"),
                "global": SGIAPlugin(mode="global", camera_height=1.65),
                "online": SGIAPlugin(mode="online", online_window=8),
                "bad_sequential": Corrupt(7, 2.0, mode="sequential", max_host_deviation=None),
                "bad_global": Corrupt(7, 2.0, mode="global", max_host_deviation=None),
            }[name]
            cache[name] = _run(root, plugin) + (plugin,)
        return cache[name]

    return get


def test_global_mode_beats_the_pairwise_rule_on_the_in_tree_loop(runs):
    irls = runs("irls")[0]
    seq = runs("sequential")[0]
    glob, poses, p, plugin = runs("global")
    assert np.all(np.isfinite(poses))
    assert glob["ate_rmse"] < seq["ate_rmse"] < irls["ate_rmse"]
    sol = plugin.global_solution
    assert sol is not None and sol.status == "global" and sol.n_chunks == len(p.chunk_indices)
    # computed from the HOST's scales (not the per-pair answers), pair k = chunk k+1 -> chunk k
    s_host = np.array([r["s_host"] for r in plugin.diagnostics])
    again = solve_chain(np.log(s_host), np.array([[math.log(plugin.chunk_invariants[k].g)]
                                                  if plugin.chunk_invariants[k].ok else [np.nan]
                                                  for k in range(sol.n_chunks)]),
                        np.array([[plugin.chunk_invariants[k].conf_g] if plugin.chunk_invariants[k].ok else [0.0]
                                  for k in range(sol.n_chunks)]),
                        GlobalSettings())
    np.testing.assert_allclose(again.pair_scales, sol.pair_scales, rtol=1e-12)
    used = np.array([s for s, _, _ in p.sim3_list])          # the host accumulates them in place
    np.testing.assert_allclose(used, np.cumprod(sol.pair_scales), rtol=1e-10)
    # the host's per-step bias: the simulator's scale bias across each chunk (~4 %) -> ~2 % per pair
    assert 0.005 < sol.bias < 0.05 and sol.bias_se < 0.01


def test_global_diagnostics_per_chunk_and_per_pair(runs):
    _, _, p, plugin = runs("global")
    gd = plugin.global_diagnostics
    json.dumps(gd)                                          # JSON-ready
    assert gd["mode"] == "global" and gd["status"] == "global"
    assert set(gd["summary"]) >= {"bias", "bias_se", "sigma_host", "sigma_invariant", "offsets", "iterations", "ms"}
    chunks = gd["chunks"]
    assert [c["chunk"] for c in chunks] == list(range(len(p.chunk_indices)))
    for c in chunks:
        assert c["scale"] > 0 and c["log_scale_se"] is not None
        assert (c["ground_residual"] is None) == (c["g"] is None or c["invariant_reason"] is not None)
        if c["ground_residual"] is not None:
            assert 0.0 <= c["ground_weight"] <= 1.0
    assert chunks[0]["host_residual_in"] is None and chunks[1]["host_residual_in"] is not None
    for rec in plugin.diagnostics:
        assert rec["mode"] == "global" and rec["s_final"] == rec["s_global"]
        assert rec["s_sequential"] is not None and rec["global_bias"] == gd["summary"]["bias"]
    summary = plugin.summary()
    assert summary["mode"] == "global" and summary["global"]["status"] == "global"


def test_global_metric_scale_comes_from_the_solved_offset(runs):
    gt = load_trajectory(max_frames=N_FRAMES)
    _, poses, _, plugin = runs("global")
    m = plugin.metric_scale()
    assert m == pytest.approx(1.65 / math.exp(plugin.global_solution.offsets[0]))
    ev = evaluation.evaluate_trajectory(gt, plugin.to_metric(poses))
    assert ev["alignment_scale"] == pytest.approx(1.0, abs=0.06)


def test_online_mode_answers_each_pair_as_it_arrives(runs):
    irls = runs("irls")[0]
    seq = runs("sequential")[0]
    ev, poses, p, plugin = runs("online")
    assert np.all(np.isfinite(poses))
    assert all(r["source"] == "online" and r["online_ms"] >= 0 for r in plugin.diagnostics)
    assert plugin.global_diagnostics["mode"] == "online"
    assert ev["ate_rmse"] < irls["ate_rmse"] and ev["ate_rmse"] < 1.5 * seq["ate_rmse"]
    used = np.array([s for s, _, _ in p.sim3_list])          # accumulated by the host
    np.testing.assert_allclose(used, np.cumprod([r["s_final"] for r in plugin.diagnostics]), rtol=1e-10)


def test_corrupted_invariant_is_overruled_in_global_mode(runs):
    bad_seq = runs("bad_sequential")[0]
    bad_glob, _, _, plugin = runs("bad_global")
    clean = runs("global")[0]
    r_seq = np.array([r for r in bad_seq["scale_ratios"] if r is not None])
    r_glob = np.array([r for r in bad_glob["scale_ratios"] if r is not None])
    assert np.max(np.abs(r_seq - 1.0)) > 0.10                 # the pairwise rule obeys the wrong plane
    assert np.max(np.abs(r_glob - 1.0)) < 0.10
    assert bad_glob["ate_rmse"] < 1.5 * clean["ate_rmse"] + 0.05
    chunk7 = plugin.global_diagnostics["chunks"][7]
    assert chunk7["ground_weight"] < 0.05 and abs(chunk7["ground_residual"]) > 0.5


def test_swiftvggt_loop_gets_the_global_solution(tmp_path, kitti07_gt):
    sim = SimulatedModel(kitti07_gt[:200], SimConfig(height=20, width=64))
    args = {"output_path": str(tmp_path / "swift"), "chunk_size": 40, "overlap_size": 20}
    p = SwiftVGGT(args, model=SimulatedSwiftModel(sim), image_paths=sim.image_paths())
    plugin = sgia_plugin.install(p, mode="global")
    try:
        p.run()
    finally:
        plugin.uninstall()
    sol = plugin.global_solution
    assert sol is not None and sol.n_chunks == len(p.chunk_list)
    np.testing.assert_allclose([s for s, _, _ in p.sim3_list], sol.pair_scales, rtol=1e-12)
    assert np.all(np.isfinite(p.camera_poses()))


def test_realign_carries_the_global_fields(tmp_path, kitti07_gt):
    chunk_dir = tmp_path / "chunks"
    simulate_chunks(chunk_dir, chunk_size=CHUNK, overlap=OVERLAP, config=SimConfig(height=20, width=64),
                    max_frames=200)
    seq = realign(chunk_dir, tmp_path / "seq", overlap=OVERLAP, sgia=True, sgia_options={"mode": "sequential"})
    glob = realign(chunk_dir, tmp_path / "glob", overlap=OVERLAP, sgia=True, camera_height=1.65,
                   sgia_options={"mode": "global"})
    assert np.all(np.isfinite(glob.poses)) and not np.allclose(glob.poses, seq.poses)
    diag = json.loads((tmp_path / "glob" / "diagnostics.json").read_text())
    assert all("s_global" in r["sgia"] and r["s_final"] == pytest.approx(r["sgia"]["s_global"]) for r in diag["pairs"])
    assert all(r["source"] == "solve" and r["answered_by"] == "sgia" for r in diag["pairs"])
    assert glob.metric_scale is not None


# --------------------------------------------------------------------------- fallbacks
class FakeOverlap:
    def __init__(self, c):
        self._c = np.asarray(c, dtype=np.float64)
        self.num_frames = 1

    def centroid_b(self):
        return self._c


def _fed_plugin(n_pairs=6, mode="global", **kw):
    """A plugin whose post_irls_alignment saw n_pairs host transforms (invariants injected)."""
    plugin = SGIAPlugin(mode=mode, **kw)
    rng = np.random.default_rng(0)
    y = np.concatenate([[0.0], np.cumsum(rng.normal(0, 0.1, n_pairs))])
    host = [Sim3(float(np.exp(y[i] - y[i + 1] + 0.02)), np.eye(3), rng.normal(0, 1, 3)) for i in range(n_pairs)]
    from sgia_plugin.geometry.invariants import Invariants
    invs = [Invariants(g=float(0.08 * np.exp(y[k])), conf_g=0.9) for k in range(n_pairs + 1)]
    plugin.invariants_for = lambda chunk, index: plugin.chunk_invariants.__setitem__(index, invs[index]) or invs[index]
    out = []
    for i, T in enumerate(host):
        r = plugin.post_irls_alignment(pipeline=None, pair_index=i, alignment=T, chunk_a=None, chunk_b=None,
                                       overlap=FakeOverlap([0.0, 0.0, 5.0]), record=None)
        out.append(T if r is None else r)
    return plugin, host, out


def test_global_mode_writes_no_pairwise_answer():
    plugin, host, out = _fed_plugin()
    assert all(a is b for a, b in zip(out, host))              # post_irls_alignment answered None
    assert all(r["s_pairwise"] is not None and r["s_final"] == r["s_host"] for r in plugin.diagnostics)
    assert not hasattr(plugin, "_host") and not hasattr(plugin, "_returned")   # no shadow of the host's list


def test_hook_level_global_solve_uses_the_host_transforms():
    plugin, host, seq = _fed_plugin()
    # what the host holds now does not matter: the hook hands over its own transforms
    other = [Sim3(2.0 * T.s, T.R, T.t) for T in host]
    res = plugin.post_sequential_alignment(pipeline=None, alignments=other, host_alignments=host, chunk_store=None,
                                           loop_edges=[], ledger=None)
    assert isinstance(res, list) and len(res) == len(host)
    for T, R, s in zip(host, res, plugin.global_solution.pair_scales):
        assert R.s == pytest.approx(s)
        np.testing.assert_array_equal(R.R, T.R)
        # the pivot lands where the host put it
        c2 = np.array([0.0, 0.0, 5.0])
        np.testing.assert_allclose(R.apply(c2[None])[0], T.apply(c2[None])[0], atol=1e-12)
    # deterministic: the same call again gives bit-identical transforms
    res2 = plugin.post_sequential_alignment(pipeline=None, alignments=seq, host_alignments=host, chunk_store=None,
                                            loop_edges=[], ledger=None)
    assert all(a.s == b.s and np.array_equal(a.t, b.t) for a, b in zip(res, res2))


def test_global_solve_reads_what_it_lacks_from_the_chunk_store(runs):
    """A plugin that saw no post_irls_alignment call reads invariants and pivots from
    chunk_store and gets the run's solution."""
    from chunk_adapters.align.irls import conf_threshold_rule
    from chunk_adapters.core.overlap import Overlap
    from chunk_adapters.hosts.base import PairStore
    from chunk_adapters.io.chunk_io import ChunkStore

    _, _, p_irls, _ = runs("irls")
    _, _, _, seen = runs("global")
    acc = [Sim3()] + [Sim3.from_tuple(x) for x in p_irls.sim3_list]      # accumulated by the host
    host = [acc[i].inverse().compose(acc[i + 1]) for i in range(len(acc) - 1)]
    fresh = SGIAPlugin(mode="global", camera_height=1.65)
    store = PairStore(ChunkStore(p_irls.result_unaligned_dir, p_irls.chunk_indices),   # what the adapter hands over
                      lambda a, b: Overlap.between(a, b, p_irls.overlap, conf_threshold_rule))
    res = fresh.post_sequential_alignment(None, None, host, store, [], ledger=None)
    assert res is not None and fresh.global_solution.status == "global"
    np.testing.assert_allclose([T.s for T in res], seen.global_solution.pair_scales, rtol=1e-9)


def test_no_invariant_at_all_returns_the_host_transforms_exactly():
    plugin, host, seq = _fed_plugin()
    from sgia_plugin.geometry.invariants import Invariants
    plugin.chunk_invariants = {k: Invariants(reason="no plane") for k in range(len(host) + 1)}
    res = plugin.post_sequential_alignment(pipeline=None, alignments=seq, host_alignments=host, chunk_store=None,
                                           loop_edges=[], ledger=None)
    assert plugin.global_solution.status == "host chain (no invariant)"
    assert all(a is b for a, b in zip(res, host))


@pytest.mark.parametrize("break_it", ["no_host", "missing_pair", "nan_host", "solver"])
def test_global_solve_falls_back_to_the_host_transforms(break_it, caplog, monkeypatch):
    plugin, host, seq = _fed_plugin()
    host_alignments = list(host)
    if break_it == "no_host":
        host_alignments = None
    elif break_it == "missing_pair":
        del plugin.run_state.pivots[3]                          # and no chunk_store to read it from
    elif break_it == "nan_host":
        plugin.run_state.pivots[1] = np.array([np.nan, 0.0, 0.0])  # a pivot that cannot be injected
    elif break_it == "solver":
        import sgia_plugin.global_mode as global_mode

        def boom(*a, **k):
            raise np.linalg.LinAlgError("not positive definite")
        monkeypatch.setattr(global_mode, "solve_chain", boom)
    with pytest.raises(Exception) as exc:                     # recorded, then re-raised for the hook's guard
        plugin.post_sequential_alignment(pipeline=None, alignments=seq, host_alignments=host_alignments,
                                         chunk_store=None, loop_edges=[], ledger=None)
    gd = plugin.global_diagnostics
    assert plugin.global_solution is None and gd["status"] == "error"
    assert gd["reason"] == f"{type(exc.value).__name__}: {exc.value}" and gd["chunks"] is None
    # through the guard: the host's transforms are kept, the failure is counted on the run
    pm, ledger = make_plugin_manager(), Ledger()
    pm.register(plugin, name="sgia")
    with caplog.at_level(logging.WARNING):
        res = call_guarded(pm, ledger, "post_sequential_alignment", None, pipeline=None, alignments=seq,
                           host_alignments=host_alignments, chunk_store=None, loop_edges=[], ledger=ledger)
    assert res is None and ledger.fallbacks == {"post_sequential_alignment": 1}
    assert any("keeping the host's result" in r.message for r in caplog.records)


def test_sequential_mode_does_not_answer_the_second_hook():
    plugin, _, seq = _fed_plugin(mode="sequential")
    assert plugin.post_sequential_alignment(pipeline=None, alignments=seq, host_alignments=seq,
                                            chunk_store=None, loop_edges=[], ledger=None) is None
    assert plugin.global_diagnostics is None


def test_online_mode_hook_level_and_its_fallback(caplog):
    plugin, host, out = _fed_plugin(mode="online", online_window=4)
    assert all(r["source"] == "online" for r in plugin.diagnostics)
    assert all(np.isfinite(T.s) and T.s > 0 for T in out)
    assert plugin.post_sequential_alignment(pipeline=None, alignments=out, host_alignments=host,
                                            chunk_store=None, loop_edges=[], ledger=None) is None
    # a pair out of order: the online solve stops, the per-pair rule answers, nothing raises
    with caplog.at_level(logging.WARNING, logger="sgia_plugin"):
        r = plugin.post_irls_alignment(pipeline=None, pair_index=3, alignment=host[3], chunk_a=None, chunk_b=None,
                                       overlap=FakeOverlap([0.0, 0.0, 5.0]), record=None)
    assert r is None or r.is_finite()
    assert plugin.global_diagnostics["status"] == "error" and "pairs out of order" in plugin.global_diagnostics["reason"]


def test_config_validates_the_new_fields():
    assert SGIAConfig().mode in ("sequential", "global")
    for bad in ({"mode": "batch"}, {"solve": {"loss": "tukey"}}, {"online_window": 1}, {"solve": {"bias_prior": 0.0}},
                {"solve": {"iterations": 0}}, {"solve": {"robust_k": -1.0}}, {"solve": {"sigma_prior_obs": -1.0}}):
        with pytest.raises(ValueError):
            SGIAConfig(**bad)


def test_install_takes_the_solve_settings(tmp_path):
    gt = load_trajectory(max_frames=60)
    model = SimulatedModel(gt, SimConfig(height=16, width=52))
    p = VGGT_Long(None, tmp_path / "run", default_config(CHUNK, OVERLAP), model=model, img_list=model.image_paths())
    plugin = sgia_plugin.install(p, solve={"loss": "huber", "iterations": 9})
    try:
        assert plugin.config.solve == GlobalSettings(loss="huber", iterations=9)
    finally:
        plugin.uninstall()
    plugin = sgia_plugin.install(p, SGIAConfig(solve=GlobalSettings(loss="l2")), solve={"iterations": 9})
    try:
        assert plugin.config.solve == GlobalSettings(loss="l2", iterations=9)
    finally:
        plugin.uninstall()
    with pytest.raises(TypeError, match=r"global_loss"):
        sgia_plugin.install(p, global_loss="huber")
    assert SGIAPlugin(solve=GlobalSettings(iterations=4)).config.solve.iterations == 4


def test_only_global_mode_registers_the_second_hook(tmp_path):
    gt = load_trajectory(max_frames=60)
    model = SimulatedModel(gt, SimConfig(height=16, width=52))
    for mode, expected in (("sequential", False), ("online", False), ("global", True)):
        p = VGGT_Long(None, tmp_path / mode, default_config(CHUNK, OVERLAP), model=model, img_list=model.image_paths())
        plugin = sgia_plugin.install(p, mode=mode)
        try:
            from chunk_adapters.hosts.registry import get_attachment
            impls = get_attachment(p).pm.hook.post_sequential_alignment.get_hookimpls()
            assert any(h.plugin is plugin for h in impls) == expected, mode
        finally:
            plugin.uninstall()
