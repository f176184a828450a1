"""The hook contract on the in-tree VGGT-Long-style loop: arguments, replacement, guards,
install/uninstall, entry points."""

import logging
import sys

import numpy as np
import pytest

from chunk_adapters import hookimpl
from chunk_adapters.core.guards import load_entry_point_plugins, make_plugin_manager
from chunk_adapters.core.overlap import Overlap
from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.hosts.registry import attach, detach, get_attachment
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.model import SimConfig, SimulatedModel

N_FRAMES, CHUNK, OVERLAP = 70, 20, 5   # chunks (0,20) (15,35) (30,50) (45,65) (60,70)


@pytest.fixture
def pipeline(tmp_path, kitti07_gt):
    model = SimulatedModel(kitti07_gt[:N_FRAMES], SimConfig(height=12, width=40))
    return VGGT_Long(None, tmp_path, default_config(CHUNK, OVERLAP), model=model, img_list=model.image_paths())


class Recorder:
    def __init__(self, replace_scale=None):
        self.chunks, self.pairs, self.sequential = [], [], []
        self.replace_scale = replace_scale

    @hookimpl
    def pre_chunk_inference(self, pipeline, chunk_index, frame_indices, images, model):
        self.chunks.append((chunk_index, list(frame_indices), list(images), model))

    @hookimpl
    def post_irls_alignment(self, pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):
        self.pairs.append((pair_index, alignment, chunk_a, chunk_b, overlap))
        if self.replace_scale is not None:
            return Sim3(self.replace_scale, alignment.R, alignment.t)
        return None

    @hookimpl
    def post_sequential_alignment(self, pipeline, alignments, chunk_store):
        self.sequential.append(list(alignments))
        return None


def test_plugin_receives_both_hooks_with_documented_arguments(pipeline):
    rec = Recorder()
    attach(pipeline, rec)
    pipeline.run()
    windows = pipeline.chunk_indices
    assert len(windows) == 5
    assert [c[0] for c in rec.chunks] == [0, 1, 2, 3, 4]
    for (idx, frames, images, model), (a, b) in zip(rec.chunks, windows):
        assert frames == list(range(a, b))
        assert images == pipeline.img_list[a:b]
        assert model is None  # the simulated model has no torch module
    assert [p[0] for p in rec.pairs] == [0, 1, 2, 3]
    for i, alignment, ca, cb, ov in rec.pairs:
        assert isinstance(alignment, Sim3) and isinstance(ca, ChunkPrediction) and isinstance(cb, ChunkPrediction)
        assert list(ca.frame_indices) == list(range(*windows[i]))
        assert list(cb.frame_indices) == list(range(*windows[i + 1]))
        assert isinstance(ov, Overlap) and ov.num_frames == OVERLAP
        assert np.array_equal(ov.points_a, ca.world_points[-OVERLAP:])
        assert np.array_equal(ov.points_b, cb.world_points[:OVERLAP])
        assert list(ov.frame_indices) == list(range(windows[i + 1][0], windows[i + 1][0] + OVERLAP))
    assert len(rec.sequential) == 1 and len(rec.sequential[0]) == 4
    detach(pipeline, rec)


def test_returned_alignment_replaces_the_hosts(pipeline, tmp_path):
    rec = Recorder(replace_scale=0.5)
    attach(pipeline, rec)
    pipeline.run()
    # accumulated scales are products of the replaced relative scales
    assert [round(s, 12) for s, _, _ in pipeline.sim3_list] == [0.5, 0.25, 0.125, 0.0625]
    host_R = [p[1].R for p in rec.pairs]
    acc_R = np.eye(3)
    for R_rel, (_, R, _) in zip(host_R, pipeline.sim3_list):
        acc_R = acc_R @ R_rel
        assert np.allclose(R, acc_R)


class Raiser:
    @hookimpl
    def post_irls_alignment(self, pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):
        if pair_index == 1:
            raise RuntimeError("boom")
        if pair_index == 2:
            return Sim3.__new__(Sim3)  # an invalid object: no attributes
        return None

    @hookimpl
    def pre_chunk_inference(self, pipeline, chunk_index, frame_indices, images, model):
        raise MemoryError("no memory")


def test_failing_plugin_falls_back_to_host(tmp_path, kitti07_gt, caplog):
    def make(sub):
        m = SimulatedModel(kitti07_gt[:N_FRAMES], SimConfig(height=12, width=40))
        return VGGT_Long(None, tmp_path / sub, default_config(CHUNK, OVERLAP), model=m, img_list=m.image_paths())

    ref = make("ref")
    ref.run()
    p = make("guarded")
    plugin = Raiser()
    att = attach(p, plugin)
    with caplog.at_level(logging.WARNING):
        p.run()
    assert att.ledger.fallbacks == {"pre_chunk_inference": 5, "post_irls_alignment": 2}
    assert "post_irls_alignment failed at index 1" in caplog.text
    for (s1, R1, t1), (s2, R2, t2) in zip(ref.sim3_list, p.sim3_list):
        assert s1 == s2 and np.array_equal(R1, R2) and np.array_equal(t1, t2)
    assert np.isfinite(p.camera_poses()).all()
    detach(p, plugin)


def test_uninstall_restores_pipeline_exactly(pipeline):
    before = dict(vars(pipeline))
    rec = Recorder()
    att = attach(pipeline, rec)
    assert "process_single_chunk" in vars(pipeline)
    assert attach(pipeline, rec) is att and len(att.plugins) == 1  # idempotent
    assert att.pm.get_plugins() == {rec}
    detach(pipeline, rec)
    assert get_attachment(pipeline) is None
    after = dict(vars(pipeline))
    assert after.keys() == before.keys()
    assert all(after[k] is before[k] for k in before)


def test_uninstall_after_run_leaves_plain_methods(pipeline):
    rec = Recorder()
    attach(pipeline, rec)
    pipeline.run()
    detach(pipeline, rec)
    assert "process_single_chunk" not in vars(pipeline) and "process_long_sequence" not in vars(pipeline)
    assert type(pipeline.sim3_list) is list


def test_unsupported_object_gives_clear_error():
    class NotAHost:
        sim3_list = []

    with pytest.raises(TypeError, match="missing attribute 'process_long_sequence'"):
        attach(NotAHost(), Recorder())


def test_entry_point_plugins_are_loaded(tmp_path, monkeypatch):
    dist = tmp_path / "thirdparty_plugin-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: thirdparty-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[vggt_align.plugins]\nthird = thirdparty_mod\n")
    (tmp_path / "thirdparty_mod.py").write_text(
        "from chunk_adapters import hookimpl\n"
        "@hookimpl\n"
        "def post_irls_alignment(pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):\n"
        "    return 'third'\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    pm = make_plugin_manager()
    assert load_entry_point_plugins(pm) >= 1
    assert pm.hook.post_irls_alignment(pipeline=None, pair_index=0, alignment=None, chunk_a=None, chunk_b=None,
                                       overlap=None, record=None) == "third"
    sys.modules.pop("thirdparty_mod", None)


def test_hookspecs_are_documented():
    from chunk_adapters.core import hookspecs
    for name in ("pre_chunk_inference", "post_irls_alignment", "post_loop_alignment", "post_sequential_alignment"):
        doc = getattr(hookspecs, name).__doc__
        assert doc and ":param" in doc
    for name in ("post_irls_alignment", "post_loop_alignment", "post_sequential_alignment"):
        assert ":return:" in getattr(hookspecs, name).__doc__
        assert getattr(hookspecs, name).vggt_align_spec["firstresult"] is True
