"""Loop closure end to end: both in-tree loops on the shipped KITTI 07 (which returns to its
start; every other frame, to keep the tests short), with and without SGIA, an injected false loop, the hook contract at the loop seams,
the mimics of the real hosts, and uninstall."""

from __future__ import annotations

import logging

import numpy as np
import pytest

import sgia_plugin
from chunk_adapters.core.hookspecs import hookimpl
from chunk_adapters.core.loop_edges import LoopEdge
from chunk_adapters.core.overlap import Overlap
from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.hosts.registry import attach, detach
from chunk_adapters.reference_hosts.swiftvggt import SwiftVGGT
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.loop_model import LoopSimulatedModel, far_pair
from chunk_adapters.sim.model import SimConfig, SimulatedModel
from chunk_adapters.sim.simulated_swift import SimulatedSwiftModel
from vggt_align import evaluation

SIM = SimConfig(height=14, width=46)
CHUNK, OVERLAP = 60, 30


def _model(gt, false=False):
    base = SimulatedModel(gt, SIM)
    return base, LoopSimulatedModel(base, false_loops=[far_pair(gt)] if false else [])


def run_vggt_long(root, gt, loops=True, plugin=None, false=False):
    base, model = _model(gt, false)
    p = VGGT_Long(None, root, default_config(CHUNK, OVERLAP, loop_enable=loops), model=model,
                  img_list=base.image_paths())
    installed = plugin(p) if plugin is not None else None
    try:
        p.run()
    finally:
        if installed is not None:
            installed.uninstall()
    return evaluation.evaluate_trajectory(gt, p.camera_poses())["ate_rmse"], p, installed


@pytest.fixture(scope="module")
def runs(tmp_path_factory, kitti07_gt):
    cache = {}
    plugins = {
        "host": (False, None, False), "host_lc": (True, None, False), "host_lc_false": (True, None, True),
        "sgia": (False, lambda p: sgia_plugin.install(p, mode="sequential"), False),
        "sgia_lc": (True, lambda p: sgia_plugin.install(p, mode="sequential"), False),
        "sgia_lc_hostedges": (True, lambda p: sgia_plugin.install(p, mode="sequential", loop_edges=False), False),
        "sgia_lc_false": (True, lambda p: sgia_plugin.install(p, mode="sequential"), True),
        "global_lc": (True, lambda p: sgia_plugin.install(p, mode="global"), False),
        "global_lc_false": (True, lambda p: sgia_plugin.install(p, mode="global"), True),
    }

    def get(name):
        if name not in cache:
            loops, plugin, false = plugins[name]
            cache[name] = run_vggt_long(tmp_path_factory.mktemp(name), kitti07_gt[::2], loops, plugin, false)
        return cache[name]

    return get


def test_host_loop_closure_follows_the_hosts_order_and_files(runs):
    ate_host, _, _ = runs("host")
    ate, p, _ = runs("host_lc")
    assert len(p.loop_list) >= 1 and len(p.loop_sim3_list) == len(p.loop_predict_list) >= 1
    for (item, pred), (a, b, (s, R, t)) in zip(p.loop_predict_list, p.loop_sim3_list):
        assert (a, b) == (item[0], item[2]) and s > 0
        (ra, rb) = item[1], item[3]
        assert ra[1] - ra[0] == rb[1] - rb[0] == 20                       # loop_chunk_size frames per place
        assert pred["world_points"].shape[0] == 40
        name = f"loop_{ra[0]}_{ra[1]}_{rb[0]}_{rb[1]}.npy"
        assert (p.result_loop_dir and __import__("os").path.isfile(f"{p.result_loop_dir}/{name}"))
    assert p.loop_optimizer.last is not None and p.loop_optimizer.last.cost < p.loop_optimizer.last.cost0
    assert ate < ate_host / 5, (ate_host, ate)              # KITTI 07 returns to its start: the loop closes it


def test_sgia_loop_edges_keep_sgia_at_or_below_sgia_alone(runs):
    ate_sgia, _, _ = runs("sgia")
    ate_lc, _, plugin = runs("sgia_lc")
    ate_hostedges, _, _ = runs("sgia_lc_hostedges")
    assert ate_lc <= ate_sgia, (ate_sgia, ate_lc)
    recs = plugin.loop_diagnostics
    assert recs and all(r["source"] in ("ground", "ground+width", "rejected") for r in recs)
    for r in recs:
        if r["source"] != "rejected":                        # the invariant ratio, b into a (ground + width)
            assert r["s_final"] == r["s_sgia"] and r["s_final"] == pytest.approx(r["g_a"] / r["g_b"], rel=0.03)
    assert ate_hostedges > 0 and np.isfinite(ate_hostedges)


def test_a_false_loop_ruins_the_host_but_not_sgia(runs, caplog):
    ate_host, _, _ = runs("host_lc")
    ate_host_false, _, _ = runs("host_lc_false")
    ate_sgia, _, _ = runs("sgia_lc")
    ate_sgia_false, _, plugin = runs("sgia_lc_false")
    assert ate_host_false > 10 * ate_host, (ate_host, ate_host_false)
    assert abs(ate_sgia_false - ate_sgia) < 0.15 * ate_sgia, (ate_sgia, ate_sgia_false)
    rejected = [r for r in plugin.loop_diagnostics if r["source"] == "rejected"]
    assert len(rejected) == 1 and "rotation" in rejected[0]["reason"]
    _, p, _ = runs("sgia_lc_false")
    assert len(p.loop_sim3_list) == len(p.loop_predict_list) - 1       # dropped before the pose graph


def test_global_mode_solves_with_the_loop_edges(runs):
    ate_sgia, _, _ = runs("sgia")
    ate, p, plugin = runs("global_lc")
    gd = plugin.global_diagnostics
    assert gd["status"] == "global" and len(gd["loops"]) == len(p.loop_sim3_list)
    assert all(0.0 <= r["weight"] <= 1.0 for r in gd["loops"]) and gd["sigma_loop"] > 0
    assert ate <= ate_sgia
    ate_false, _, plugin_f = runs("global_lc_false")
    assert abs(ate_false - ate) < 0.15 * ate
    assert sum(r["source"] == "rejected" for r in plugin_f.global_diagnostics["loops"]) == 1


# --------------------------------------------------------------------------- the hook contract
class LoopRecorder:
    def __init__(self):
        self.loops, self.sequential = [], []

    @hookimpl
    def post_loop_alignment(self, pipeline, loop_index, chunk_a_index, chunk_b_index, alignment, chunk_a, chunk_b,
                            loop_chunk, overlap_a, overlap_b, sequential):
        self.loops.append(dict(index=loop_index, a=chunk_a_index, b=chunk_b_index, alignment=alignment,
                               chunk_a=chunk_a, chunk_b=chunk_b, loop_chunk=loop_chunk, overlap_a=overlap_a,
                               overlap_b=overlap_b, n_sequential=len(sequential),
                               optimised=len(getattr(pipeline.loop_optimizer, "inputs", [])) or
                               int(pipeline.loop_optimizer.last is not None)))
        return Sim3(2.0 * alignment.s, alignment.R, alignment.t)

    @hookimpl
    def post_sequential_alignment(self, pipeline, alignments, host_alignments, loop_edges):
        self.sequential.append(dict(alignments=list(alignments), host=list(host_alignments),
                                    loop_edges=list(loop_edges)))
        return None


def test_vggt_long_loop_seam_hands_over_b_into_a_and_writes_back(tmp_path, kitti07_gt):
    gt = kitti07_gt[::2]                                   # every other frame: 18 chunks, the loop is kept
    base, model = _model(gt)
    p = VGGT_Long(None, tmp_path, default_config(CHUNK, OVERLAP, loop_enable=True), model=model,
                  img_list=base.image_paths())
    rec = LoopRecorder()
    att = attach(p, rec)
    plain = p.loop_sim3_list
    p.run()
    detach(p, rec)
    assert type(p.loop_sim3_list) is list and att.ledger.fallbacks == {}
    assert len(rec.loops) == len(p.loop_sim3_list) >= 1
    for q, (a, b, srt) in zip(rec.loops, p.loop_sim3_list):
        assert (q["a"], q["b"]) == (a, b) and q["n_sequential"] == len(p.chunk_indices) - 1
        assert isinstance(q["chunk_a"], ChunkPrediction) and isinstance(q["loop_chunk"], ChunkPrediction)
        assert isinstance(q["overlap_a"], Overlap) and q["overlap_a"].num_frames == 20
        assert q["loop_chunk"].num_frames == 40
        stored = Sim3.from_tuple(srt)                        # the host keeps a into b: the answer, inverted
        assert stored.inverse().s == pytest.approx(2.0 * q["alignment"].s, rel=1e-12)
    assert len(rec.sequential) == 1
    edges = rec.sequential[0]["loop_edges"]
    assert [e.index for e in edges] == list(range(len(rec.loops))) and all(isinstance(e, LoopEdge) for e in edges)
    assert all(e.alignment.s == pytest.approx(2.0 * e.host.s) for e in edges)
    assert len(rec.sequential[0]["host"]) == len(p.chunk_indices) - 1
    assert plain is p.loop_sim3_list or plain == []


def test_swiftvggt_loop_seams_and_sgia_on_both_modes(tmp_path, kitti07_gt):
    gt = kitti07_gt[::2]
    out = {}
    for name, install in (("host", None), ("sgia", dict(mode="sequential")), ("global", dict(mode="global"))):
        base, model = _model(gt)
        p = SwiftVGGT({"output_path": str(tmp_path / name), "chunk_size": CHUNK, "overlap_size": OVERLAP,
                       "min_overlap_pixels": 1000}, model=SimulatedSwiftModel(model), image_paths=base.image_paths())
        saved = {k: vars(p).get(k) for k in ("run_loop_detection", "get_sim3_for_loops")}
        plugin = sgia_plugin.install(p, **install) if install else None
        p.run()
        if plugin is not None:
            plugin.uninstall()
        assert {k: vars(p).get(k) for k in saved} == saved           # restored exactly
        out[name] = (evaluation.evaluate_trajectory(gt, p.camera_poses())["ate_rmse"], p, plugin)
    ate_host, p, _ = out["host"]
    assert len(p.loop_sim3_list) >= 1
    ate_sgia, _, plugin = out["sgia"]
    assert all(r["source"] in ("ground", "ground+width", "rejected") for r in plugin.loop_diagnostics)
    ate_glob, p_glob, plugin_g = out["global"]
    assert len(plugin_g.global_diagnostics["loops"]) == len(p_glob.loop_sim3_list)
    assert ate_sgia < ate_host and ate_glob < ate_host


def test_mimics_optimise_with_sgia_loop_edges(tmp_path, kitti07_gt, caplog):
    import host_mimics as hm

    sim = SimulatedModel(kitti07_gt[:70], SimConfig(height=12, width=40))
    img_dir = hm.make_image_dir(tmp_path / "images", 70)
    p = hm.VGGT_Long(str(img_dir), str(tmp_path / "run"),
                     hm.vggt_long_config(sim, 20, 5, [(65, 5), (50, 10)], optimise=True))
    plugin = sgia_plugin.install(p, mode="sequential", loop_gate=False, loop_lock=False)   # the host's graph
    with caplog.at_level(logging.WARNING):
        p.run()
    plugin.uninstall()
    seq_in, loops_in = p.loop_optimizer.inputs[0]
    recs = plugin.loop_diagnostics
    assert len(loops_in) == 2 and len(recs) == 2
    for (a, b, srt), r in zip(loops_in, recs):
        if r["source"] != "rejected":                        # the optimiser got SGIA's scale (a into b: inverted)
            assert srt[0] == pytest.approx(1.0 / r["s_final"], rel=1e-9)
    assert any(r["source"] in ("ground", "ground+width") for r in recs)


# --------------------------------------------------------------------------- realign --loops
def test_realign_loops_reuses_the_cached_loop_chunks(tmp_path, kitti07_gt):
    from chunk_adapters.align.loop_closure import write_loop_closures
    from vggt_align.cli import main as cli_main
    from vggt_align.realign import realign

    gt = kitti07_gt[::2]                                   # 551 frames, 18 chunks; the loop is kept
    base, model = _model(gt)
    run_dir = tmp_path / "run"
    p = VGGT_Long(None, run_dir, default_config(CHUNK, OVERLAP, loop_enable=True), model=model,
                  img_list=base.image_paths())
    plugin = sgia_plugin.install(p, mode="sequential")
    p.run()
    plugin.uninstall()
    assert len(p.loop_sim3_list) >= 1
    loops_file = write_loop_closures(run_dir / "loop_closures.txt", model.loop_pairs())
    chunk_dir = run_dir / "_tmp_results_unaligned"
    plain = realign(chunk_dir, tmp_path / "plain", sgia=True, sgia_options={"mode": "sequential"})
    looped = realign(chunk_dir, tmp_path / "looped", sgia=True, sgia_options={"mode": "sequential"},
                     host_options={"loops": str(loops_file)})
    np.testing.assert_allclose(looped.poses, p.camera_poses(), atol=1e-8)     # the run's own loop closure
    ate = lambda poses: evaluation.evaluate_trajectory(gt, poses)["ate_rmse"]  # noqa: E731
    assert ate(looped.poses) < ate(plain.poses)
    import json
    diag = json.loads((tmp_path / "looped" / "diagnostics.json").read_text())
    assert len(diag["loops"]) == len(p.loop_sim3_list) and all("s_host" in r for r in diag["loops"])
    assert looped.loop_graph == diag["loop_graph"]
    # the default loop_lock='auto': sequential mode, every pair SGIA's, no scale check: held
    assert diag["sgia_loop_lock"]["setting"] == "auto" and diag["sgia_loop_lock"]["chosen"] == "scale"
    assert diag["loop_graph"]["optimizer"] == "locked" and "auto" in diag["loop_graph"]["reason"]
    unlocked = realign(chunk_dir, tmp_path / "unlocked", sgia=True,
                       sgia_options={"mode": "sequential", "loop_lock": False}, host_options={"loops": str(loops_file)})
    assert unlocked.loop_graph["optimizer"] == "host"
    locked = realign(chunk_dir, tmp_path / "locked", sgia=True, sgia_options={"mode": "sequential", "loop_lock": True},
                     host_options={"loops": str(loops_file)})
    assert locked.loop_graph["optimizer"] == "locked" and locked.loop_graph["by"] == "sgia"   # every pair SGIA's
    assert locked.loop_graph["loop_translation_after"] < locked.loop_graph["loop_translation_before"]
    assert np.max(np.abs(locked.poses[:, :3, 3] - unlocked.poses[:, :3, 3])) > 1e-6    # another graph ran
    assert diag["host_options"]["loops"] == str(loops_file) and json.loads(
        (tmp_path / "plain" / "diagnostics.json").read_text())["loops"] == []
    # the CLI flag, and the errors
    assert cli_main(["realign", str(chunk_dir), "--out", str(tmp_path / "cli"), "--loops", str(loops_file)]) == 0
    with pytest.raises(ValueError, match="--loops: realign closes loops with --host vggt-long only"):
        realign(chunk_dir, tmp_path / "swift", host="swiftvggt", host_options={"loops": str(loops_file)})
    with pytest.raises(FileNotFoundError, match="no folder of cached loop chunks"):
        realign(chunk_dir, tmp_path / "nodir", host_options={"loops": str(loops_file), "loop_dir": str(tmp_path / "x")})


# --------------------------------------------------------------------------- modes and guards at the loop hook
def test_online_mode_answers_a_loop_edge_with_the_committed_chain(tmp_path, kitti07_gt):
    ate, p, plugin = run_vggt_long(tmp_path / "online", kitti07_gt[::2], loops=True,
                                   plugin=lambda q: sgia_plugin.install(q, mode="online", online_window=8))
    recs = plugin.loop_diagnostics
    assert recs and all(r["source"] in ("committed chain", "rejected") for r in recs)
    kept = [r for r in recs if r["source"] != "rejected"]
    scales = [r["s_final"] for r in plugin.diagnostics]                        # the committed pair scales
    for r in kept:                                        # b into a: the product of the pair scales from a to b
        lo, hi = min(r["a"], r["b"]), max(r["a"], r["b"])
        chain = float(np.prod(scales[lo:hi]))
        assert r["s_final"] == pytest.approx(chain if r["a"] < r["b"] else 1.0 / chain, rel=1e-9)
    assert ate < 1.5                                      # metres (measured 0.97; the host without LC: ~19)


class BrokenLoopPlugin:
    @hookimpl
    def post_loop_alignment(self, pipeline, loop_index, alignment):
        if loop_index == 0:
            raise RuntimeError("boom")
        if loop_index == 1:
            return "not a transform"
        return None


def test_a_failing_loop_plugin_leaves_the_hosts_edges(tmp_path, kitti07_gt, caplog):
    gt = kitti07_gt[::2]
    _, ref, _ = run_vggt_long(tmp_path / "ref", gt, loops=True)
    base, model = _model(gt)
    p = VGGT_Long(None, tmp_path / "broken", default_config(CHUNK, OVERLAP, loop_enable=True), model=model,
                  img_list=base.image_paths())
    plugin = BrokenLoopPlugin()
    att = attach(p, plugin)
    with caplog.at_level(logging.WARNING):
        p.run()
    detach(p, plugin)
    assert att.ledger.fallbacks.get("post_loop_alignment", 0) >= 1
    assert any("post_loop_alignment failed at index 0" in r.message for r in caplog.records)
    np.testing.assert_allclose(p.camera_poses(), ref.camera_poses(), atol=1e-9)   # the host's result
