"""The SwiftVGGT adapter on the in-tree SwiftVGGT-style loop: hook arguments, replacement,
a global solve, robustness to the host's append order, SGIA's drift reduction on simulated
KITTI sequences, and TTA on the temporal chunks."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from conftest import kitti_path

from chunk_adapters import hookimpl
from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.hosts.registry import attach, detach, get_attachment
from chunk_adapters.reference_hosts.swiftvggt import SwiftVGGT
from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory
from chunk_adapters.sim.simulated_swift import SimulatedSwiftModel
from vggt_align.evaluation import evaluate_trajectory

log = logging.getLogger(__name__)

N, CHUNK, OVERLAP = 80, 30, 10     # chunks [0,30] [20,50] [40,70] [60,80]


def make(tmp_path, gt, n=N, cfg=None, torch_module=None, name="out", chunk=CHUNK, overlap=OVERLAP):
    sim = SimulatedModel(gt[:n], cfg or SimConfig(height=16, width=52))
    args = {"output_path": str(tmp_path / name), "chunk_size": chunk, "overlap_size": overlap}
    return SwiftVGGT(args, model=SimulatedSwiftModel(sim, torch_module), image_paths=sim.image_paths())


class Recorder:
    def __init__(self, scale=None, global_scale=None):
        self.scale, self.global_scale = scale, global_scale
        self.chunks, self.pairs, self.sequential = [], [], []

    @hookimpl
    def pre_chunk_inference(self, pipeline, chunk_index, frame_indices, images, model):
        self.chunks.append((chunk_index, list(frame_indices), images, model, len(pipeline.temporal_chunk_list)))

    @hookimpl
    def post_irls_alignment(self, pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):
        self.pairs.append((pair_index, alignment, chunk_a, chunk_b, overlap))
        return None if self.scale is None else Sim3(self.scale, alignment.R, alignment.t)

    @hookimpl
    def post_sequential_alignment(self, pipeline, alignments, chunk_store):
        self.sequential.append(list(alignments))
        if self.global_scale is None:
            return None
        return [Sim3(self.global_scale, T.R, T.t) for T in alignments]


def test_hooks_on_the_in_tree_loop(tmp_path, kitti07_gt):
    p = make(tmp_path, kitti07_gt)
    rec = Recorder(scale=0.9)
    att = attach(p, rec)
    assert att.host == "SwiftVGGT"
    p.run()
    assert [c[0] for c in rec.chunks] == [0, 1, 2, 3]
    for (i, frames, images, model, n_before), (a, b) in zip(rec.chunks, p.chunk_list):
        assert frames == list(range(a, b)) and n_before == i          # before the chunk is inferred
        assert np.array_equal(np.asarray(images), np.asarray(p.vgg_input[a:b]))
        assert model is None                                          # no torch module in the simulator
    assert [q[0] for q in rec.pairs] == [0, 1, 2]
    for i, T, ca, cb, ov in rec.pairs:
        assert isinstance(ca, ChunkPrediction) and list(cb.frame_indices) == list(range(*p.chunk_list[i + 1]))
        assert ov.num_frames == OVERLAP and ov.mask is not None
        np.testing.assert_array_equal(ov.points_b, p.temporal_chunk_list[i + 1][1]["points_3d"][:OVERLAP])
    assert [s for s, _, _ in p.sim3_list] == [0.9] * 3
    assert [round(s, 12) for s, _, _ in p.aligned_sim3_list] == [0.9, 0.81, 0.729]
    assert len(rec.sequential) == 1 and [T.s for T in rec.sequential[0]] == [0.9] * 3
    assert [r.source.value == "plugin" for r in att.ledger.pair_list()] == [True] * 3
    detach(p, rec)
    assert "run_single_temporal_chunk" not in vars(p)


def test_global_solve_replaces_every_pair(tmp_path, kitti07_gt):
    p = make(tmp_path, kitti07_gt)
    rec = Recorder(global_scale=1.0)
    attach(p, rec)
    p.run()
    detach(p, rec)
    assert [s for s, _, _ in p.aligned_sim3_list] == [1.0, 1.0, 1.0]


def test_torch_module_is_found_at_each_chunk(tmp_path, kitti07_gt):
    torch = pytest.importorskip("torch")
    net = torch.nn.LayerNorm(3)
    p = make(tmp_path, kitti07_gt, torch_module=net)
    rec = Recorder()
    attach(p, rec)
    p.run()
    detach(p, rec)
    assert all(c[3] is net for c in rec.chunks)
    assert all(isinstance(c[2], torch.Tensor) and c[2].shape[1:] == (3, 16, 52) for c in rec.chunks)


class SwapOrderHost:
    """A SwiftVGGT variant that appends the chunk dict *before* the transform, and runs twice."""

    def __init__(self, ref: SwiftVGGT):
        self.ref = ref
        self.args = ref.args
        self.chunk_list = ref.chunk_list
        self.num_chunks = ref.num_chunks
        self.temporal_chunk_list, self.sim3_list = [], []
        self.model = None

    def run_single_temporal_chunk(self, patch_tokens_chunk, images_chunk, chunk_idx, start_idx, end_idx):
        self.temporal_chunk_list.append(self.ref.temporal_chunk_list[chunk_idx])
        if chunk_idx:
            self.sim3_list.append(self.ref.sim3_list[chunk_idx - 1])

    def run(self):
        for k, (a, b) in enumerate(self.chunk_list):
            self.run_single_temporal_chunk(None, None, k, a, b)


def test_seam_is_indifferent_to_append_order_and_reruns(tmp_path, kitti07_gt):
    ref = make(tmp_path, kitti07_gt)
    ref.run()
    host = SwapOrderHost(ref)
    rec = Recorder(scale=2.0)
    attach(host, rec)
    host.run()
    host.run()                                    # the lists keep growing, as the real host's would
    detach(host, rec)
    assert [q[0] for q in rec.pairs] == [0, 1, 2, 0, 1, 2]
    assert [s for s, _, _ in host.sim3_list] == [2.0] * 6
    assert len(rec.sequential) == 2
    first, second = rec.pairs[0], rec.pairs[3]
    assert list(first[3].frame_indices) == list(second[3].frame_indices) == list(range(20, 50))


def test_install_uninstall_leaves_loop_and_module_untouched(tmp_path, kitti07_gt):
    from chunk_adapters.reference_hosts import swiftvggt as swiftvggt_loop

    p = make(tmp_path, kitti07_gt)
    before, module_before = dict(vars(p)), dict(vars(swiftvggt_loop))
    rec = Recorder()
    attach(p, rec)
    detach(p, rec)
    assert get_attachment(p) is None
    assert vars(p).keys() == before.keys() and all(vars(p)[k] is v for k, v in before.items())
    assert vars(swiftvggt_loop).keys() == module_before.keys()
    assert all(vars(swiftvggt_loop)[k] is v for k, v in module_before.items())


# ------------------------------------------------------------------ SGIA on SwiftVGGT
def _ate_with_and_without_sgia(tmp_path, gt, label, sim_options=None, sgia_options=None):
    import sgia_plugin

    cfg = SimConfig(height=28, width=91, **(sim_options or {}))
    out = {}
    for use in (False, True):
        sim = SimulatedModel(gt, cfg)
        p = SwiftVGGT({"output_path": str(tmp_path / f"{label}_{use}"), "chunk_size": 75, "overlap_size": 30},
                      model=SimulatedSwiftModel(sim), image_paths=sim.image_paths())
        plugin = sgia_plugin.install(p, camera_height=1.65, **(sgia_options or {})) if use else None
        p.run()
        ev = evaluate_trajectory(gt, p.camera_poses(), chunk_ranges=p.chunk_windows())
        out[use] = ev
        if plugin is not None:
            out["sources"] = plugin.summary()["sources"]
            out["metric_scale"] = plugin.metric_scale()
            plugin.uninstall()
    return out


@pytest.mark.parametrize("seq,frames,sim_options,sgia_options", [
    ("04", None, {}, {}),                                     # simulator and SGIA defaults
    ("07", 600, {"scale_jitter": 0.1}, {}),                   # VGGT-like normalised chunk scales
    # the default simulator draws neighbouring chunk scales up to ~2x apart; SwiftVGGT's
    # absolute depth-difference mask then biases its Umeyama scale by >30 % on some pairs,
    # which SGIA's default host-agreement guard (30 %) takes for an SGIA failure
    ("07", 600, {}, {"max_host_deviation": None}),
])
def test_sgia_reduces_swiftvggt_drift_on_simulated_kitti(tmp_path, seq, frames, sim_options, sgia_options):
    gt = load_trajectory(kitti_path(seq), max_frames=frames)
    r = _ate_with_and_without_sgia(tmp_path, gt, seq, sim_options, sgia_options)
    host, sgia = r[False], r[True]
    log.info("KITTI %s (%d frames) SwiftVGGT-style: ATE %.2f m -> %.2f m with SGIA; scale sigma %.3f -> %.3f; %s",
             seq, len(gt), host["ate_rmse"], sgia["ate_rmse"], host["scale_ratio_std"], sgia["scale_ratio_std"],
             r["sources"])
    assert sgia["ate_rmse"] < 0.5 * host["ate_rmse"]
    assert sgia["scale_ratio_std"] < 0.5 * host["scale_ratio_std"]
    assert r["metric_scale"] is not None and r["metric_scale"] > 0


# ------------------------------------------------------------------ TTA on SwiftVGGT
def test_tta_adapts_before_temporal_chunks(tmp_path, kitti07_gt):
    torch = pytest.importorskip("torch")
    import tta_plugin
    from tta_plugin.testing.tiny_model import TinyVGGT

    torch.manual_seed(0)
    net = TinyVGGT(embed_dim=16, depth=2, num_heads=2).eval()
    original = {k: v.clone() for k, v in net.state_dict().items()}
    ref = make(tmp_path, kitti07_gt, n=60, chunk=20, overlap=5, name="ref")
    ref.run()
    p = make(tmp_path, kitti07_gt, n=60, chunk=20, overlap=5, torch_module=net, name="tta")
    plugin = tta_plugin.install(p, steps=1, n_frames=2, resolution=56, lr=1e-3)
    p.run()
    stats = list(plugin.stats)
    changed = any(not torch.equal(v, original[k]) for k, v in net.state_dict().items())
    plugin.uninstall()
    assert len(stats) == p.num_chunks
    assert any(getattr(s, "adapted", False) for s in stats), [getattr(s, "skip_reason", None) for s in stats]
    assert changed
    assert all(torch.equal(v, original[k]) for k, v in net.state_dict().items())        # restored
    assert "run_single_temporal_chunk" not in vars(p)
    # the simulated predictions do not depend on the torch module: same poses as without TTA
    np.testing.assert_allclose(p.camera_poses(), ref.camera_poses(), atol=1e-9)


def test_adapter_errors_never_reach_the_host(tmp_path, kitti07_gt, monkeypatch, caplog):
    """The adapter's own code failing around every temporal chunk leaves the host's run as it
    would be without plugins, with each failure counted."""
    ref = make(tmp_path, kitti07_gt, name="ref")
    ref.run()
    p = make(tmp_path, kitti07_gt, name="broken")
    att = attach(p, Recorder(scale=0.5))

    def boom(*a, **k):
        raise RuntimeError("adapter bug")

    monkeypatch.setattr(att.adapter, "before_temporal_chunk", boom)
    monkeypatch.setattr(att.adapter, "after_temporal_chunk", boom)
    with caplog.at_level(logging.WARNING):
        p.run()
    assert att.ledger.fallbacks == {"pre_chunk_inference": 4, "post_irls_alignment": 4}
    assert "adapter error (RuntimeError: adapter bug)" in caplog.text
    for (s1, R1, t1), (s2, R2, t2) in zip(ref.sim3_list, p.sim3_list):
        assert s1 == s2 and np.array_equal(R1, R2) and np.array_equal(t1, t2)
