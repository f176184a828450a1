"""The adapters against mimics of the *real* hosts (tests/host_mimics.py): VGGT-Long with
loop closure, model loaded in run(), ``del self.model``, chunk files or cpu_memory; and
SwiftVGGT with loop-centric chunks.  Hooks fire once per sequential chunk / pair with the
right indices, loop-closure calls are left alone, camera_poses.txt changes exactly as the
plugin decided, and install/uninstall leaves object and module as they were."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import host_mimics as hm  # noqa: E402

from chunk_adapters import hookimpl  # noqa: E402
from chunk_adapters.core.overlap import Overlap  # noqa: E402
from chunk_adapters.core.prediction import ChunkPrediction  # noqa: E402
from chunk_adapters.core.sim3 import Sim3  # noqa: E402
from chunk_adapters.hosts.registry import AlreadyInstalledError, attach, detach, get_attachment  # noqa: E402
from chunk_adapters.sim.model import SimConfig, SimulatedModel  # noqa: E402

N, CHUNK, OVERLAP = 70, 20, 5          # chunks (0,20) (15,35) (30,50) (45,65) (60,70): 5 chunks, 4 pairs
WINDOWS = [(0, 20), (15, 35), (30, 50), (45, 65), (60, 70)]
LOOPS = [(65, 5), (50, 10)]


@pytest.fixture(scope="module")
def sim(kitti07_gt):
    return SimulatedModel(kitti07_gt[:N], SimConfig(height=12, width=40))


class Recorder:
    """Records every hook call; optionally replaces each pair's scale by a constant."""

    def __init__(self, scale=None):
        self.scale = scale
        self.chunks, self.pairs, self.sequential = [], [], []

    @hookimpl
    def pre_chunk_inference(self, pipeline, chunk_index, frame_indices, images, model):
        host_model = getattr(pipeline, "model", None)
        self.chunks.append({"index": chunk_index, "frames": list(frame_indices), "images": images, "model": model,
                            "host_model": host_model, "grad": torch.is_grad_enabled()})

    @hookimpl
    def post_irls_alignment(self, pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):
        self.pairs.append({"index": pair_index, "alignment": alignment, "a": chunk_a, "b": chunk_b, "overlap": overlap,
                           "aligner": getattr(hm, "weighted_align_point_maps"),
                           "n_loop_sim3": len(pipeline.loop_sim3_list)})
        if self.scale is not None:
            return Sim3(self.scale, alignment.R, alignment.t)
        return None

    @hookimpl
    def post_sequential_alignment(self, pipeline, alignments, chunk_store):
        self.sequential.append({"alignments": list(alignments), "n_loop_sim3": len(pipeline.loop_sim3_list),
                                "n_loop_pred": len(getattr(pipeline, "loop_prediction_list", []) or []),
                                "n_optimised": len(pipeline.loop_optimizer.inputs),
                                "chunk3": chunk_store.get(3)})
        return None


# =========================================================================== VGGT-Long
def make_vggt_long(tmp_path, sim, name, loops=LOOPS, location="disk"):
    img_dir = hm.make_image_dir(tmp_path / "images", N)
    return hm.VGGT_Long(str(img_dir), str(tmp_path / name), hm.vggt_long_config(sim, CHUNK, OVERLAP, loops, location))


@pytest.mark.parametrize("location", ["disk", "cpu_memory"])
def test_vggt_long_hooks_fire_once_per_sequential_chunk_and_pair(tmp_path, sim, location):
    p = make_vggt_long(tmp_path, sim, "run", location=location)
    model_adapter = p.model
    assert model_adapter.model is None                        # loaded only inside run()
    rec = Recorder()
    att = attach(p, rec)
    p.run()
    assert [c["index"] for c in rec.chunks] == [0, 1, 2, 3, 4]
    for c, (a, b) in zip(rec.chunks, WINDOWS):
        assert c["frames"] == list(range(a, b))
        assert c["images"] == p.img_list[a:b]
        assert isinstance(c["model"], torch.nn.Module) and c["model"] is c["host_model"].model  # found lazily
    assert all(c["model"] is rec.chunks[0]["model"] for c in rec.chunks)
    # the loop-closure chunks were inferred too, without the hook
    assert len(model_adapter.inferred) == 5 + 2
    assert [q["index"] for q in rec.pairs] == [0, 1, 2, 3]
    for q in rec.pairs:
        i = q["index"]
        assert isinstance(q["a"], ChunkPrediction) and isinstance(q["overlap"], Overlap)
        assert list(q["a"].frame_indices) == list(range(*WINDOWS[i]))
        assert list(q["b"].frame_indices) == list(range(*WINDOWS[i + 1]))
        assert q["overlap"].num_frames == OVERLAP
        assert q["n_loop_sim3"] == 0                           # sequential pairs come before loop pairs
    assert len(rec.sequential) == 1 and len(rec.sequential[0]["alignments"]) == 4
    # with loop closure: after the loop edges (which it receives), before loop optimisation
    assert rec.sequential[0]["n_loop_sim3"] == 2 and rec.sequential[0]["n_optimised"] == 0
    assert list(rec.sequential[0]["chunk3"].frame_indices) == list(range(*WINDOWS[3]))
    assert att.ledger.fallbacks == {}
    assert len(p.loop_sim3_list) == 2 and "model" not in vars(p)   # the host deleted its model
    detach(p, rec)


def test_vggt_long_loop_closure_calls_are_left_alone(tmp_path, sim):
    hm.CALLS.clear()
    ref = make_vggt_long(tmp_path, sim, "ref")
    ref.run()
    ref_calls = list(hm.CALLS)
    hm.CALLS.clear()
    p = make_vggt_long(tmp_path, sim, "plug")
    original_aligner = hm.weighted_align_point_maps
    rec = Recorder(scale=0.5)
    attach(p, rec)
    p.run()
    assert hm.CALLS == ref_calls                               # 4 sequential + 2 x 2 loop alignments
    assert [c for c, _ in ref_calls].count("weighted_align_point_maps") == 8
    assert all(q["aligner"] is original_aligner for q in rec.pairs)   # module global never rebound
    for (ia, ib, T), (ja, jb, U) in zip(ref.loop_sim3_list, p.loop_sim3_list):
        assert (ia, ib) == (ja, jb) and T[0] == U[0] and np.array_equal(T[1], U[1]) and np.array_equal(T[2], U[2])
    # the loop optimiser got the plugin's sequential transforms and the host's loop transforms
    seq_in, loops_in = p.loop_optimizer.inputs[0]
    assert [s for s, _, _ in seq_in] == [0.5] * 4
    ref_seq_in, _ = ref.loop_optimizer.inputs[0]
    assert [s for s, _, _ in ref_seq_in] != [0.5] * 4
    detach(p, rec)


def _expected_vggt_long_poses(p, relative):
    acc = hm.accumulate_sim3_transforms(relative)
    out = []
    for k, (rng, c2w) in enumerate(p.all_camera_poses):
        for i in range(rng[1] - rng[0]):
            if k == 0:
                out.append((rng[0] + i, c2w[i]))
            else:
                s, R, t = acc[k - 1]
                S = np.eye(4)
                S[:3, :3] = s * R
                S[:3, 3] = t
                T = S @ c2w[i]
                T[:3, :3] /= s
                out.append((rng[0] + i, T))
    poses = {}
    for f, T in out:
        poses[f] = T
    return np.array([poses[f].reshape(-1) for f in sorted(poses)])


@pytest.mark.parametrize("location", ["disk", "cpu_memory"])
def test_vggt_long_camera_poses_change_exactly_as_plugin_decided(tmp_path, sim, location):
    c = 0.8
    p = make_vggt_long(tmp_path, sim, "plug", location=location)
    rec = Recorder(scale=c)
    attach(p, rec)
    p.run()
    detach(p, rec)
    written = hm.read_pose_lines(tmp_path / "plug" / "camera_poses.txt")
    relative = [(c, q["alignment"].R, q["alignment"].t) for q in rec.pairs]
    expected = _expected_vggt_long_poses(p, relative)
    assert written.shape == (N, 16)
    np.testing.assert_allclose(written, expected, rtol=0, atol=1e-12)
    # and the scales are what the plugin decided: cumulative c^k
    assert [round(s, 12) for s, _, _ in p.sim3_list] == [round(c ** k, 12) for k in range(1, 5)]
    # a run without the plugin differs (the plugin really changed the output)
    ref = make_vggt_long(tmp_path, sim, "ref", location=location)
    ref.run()
    assert not np.allclose(hm.read_pose_lines(tmp_path / "ref" / "camera_poses.txt"), written)


def test_vggt_long_install_uninstall_restores_object_and_module(tmp_path, sim):
    p = make_vggt_long(tmp_path, sim, "run")
    before = dict(vars(p))
    module_before = dict(vars(hm))
    class_before = dict(vars(hm.VGGT_Long))
    rec = Recorder()
    att = attach(p, rec)
    assert {"process_single_chunk", "process_long_sequence"} <= set(vars(p))
    assert attach(p, rec) is att and att.pm.get_plugins() == {rec}      # idempotent
    detach(p, rec)
    assert get_attachment(p) is None
    after = dict(vars(p))
    assert after.keys() == before.keys() and all(after[k] is before[k] for k in before)
    assert vars(hm).keys() == module_before.keys() and all(vars(hm)[k] is v for k, v in module_before.items())
    assert dict(vars(hm.VGGT_Long)) == class_before
    # a full run with a plugin installed leaves no trace on the module or the instance's keys
    ref = make_vggt_long(tmp_path, sim, "ref")
    ref.run()
    q = make_vggt_long(tmp_path, sim, "again")
    rec2 = Recorder()
    attach(q, rec2)
    q.run()
    detach(q, rec2)
    assert set(vars(q)) == set(vars(ref))
    assert type(q.sim3_list) is list
    assert all(vars(hm)[k] is v for k, v in module_before.items())


def test_installing_twice_is_idempotent_or_refused(tmp_path, sim):
    p = make_vggt_long(tmp_path, sim, "run", loops=())
    rec = Recorder()
    attach(p, rec)
    attach(p, rec)                                             # same object: no-op
    with pytest.raises(AlreadyInstalledError, match="already installed"):
        attach(p, Recorder())                                  # a second one of the same class: refused
    p.run()
    assert [q["index"] for q in rec.pairs] == [0, 1, 2, 3]      # once per pair, not twice
    assert [c["index"] for c in rec.chunks] == [0, 1, 2, 3, 4]
    detach(p, rec)
    attach(p, Recorder())                                      # after uninstall a new one is fine
    detach(p, get_attachment(p).plugins[0])


def test_unsupported_object_names_every_hosts_missing_attribute():
    class NotAHost:
        sim3_list = []

    with pytest.raises(TypeError) as exc:
        attach(NotAHost(), Recorder())
    msg = str(exc.value)
    assert "not a VGGT-Long pipeline (missing attribute 'process_long_sequence')" in msg
    assert "not a SwiftVGGT pipeline (missing attribute 'run_single_temporal_chunk')" in msg

    class AlmostSwift:
        def run_single_temporal_chunk(self, *a):
            pass
        temporal_chunk_list, sim3_list, chunk_list = [], [], []

    with pytest.raises(TypeError, match="missing attribute 'args'"):
        attach(AlmostSwift(), Recorder())


# =========================================================================== SwiftVGGT
SWIFT_LOOPS = [(65, 5)]


def make_swift(tmp_path, sim, name, loops=SWIFT_LOOPS):
    img_dir = hm.make_image_dir(tmp_path / "images", N)
    out = tmp_path / name
    out.mkdir(parents=True, exist_ok=True)
    return hm.SwiftVGGT(hm.swiftvggt_args(sim, img_dir, out, CHUNK, OVERLAP, loops), "cpu", torch.float32)


def test_swiftvggt_hooks_fire_once_per_temporal_chunk_and_pair(tmp_path, sim):
    ref = make_swift(tmp_path, sim, "ref")
    ref.run()
    p = make_swift(tmp_path, sim, "run")
    rec = Recorder()
    att = attach(p, rec)
    p.run()
    assert p.chunk_list == [list(w) for w in WINDOWS]
    assert [c["index"] for c in rec.chunks] == [0, 1, 2, 3, 4]
    for c, (a, b) in zip(rec.chunks, WINDOWS):
        assert c["frames"] == list(range(a, b))
        assert isinstance(c["images"], torch.Tensor) and torch.equal(c["images"], p.vgg_input[a:b])
        assert c["model"] is p.model and isinstance(c["model"], torch.nn.Module)
        assert c["grad"]                  # autograd on for the hook, although run() is @torch.no_grad()
    assert [q["index"] for q in rec.pairs] == [0, 1, 2, 3]
    for q, (s, R, t) in zip(rec.pairs, ref.sim3_list):
        i = q["index"]
        assert q["alignment"].allclose(Sim3(s, R, t), atol=1e-12)            # the host's own umeyama
        assert list(q["a"].frame_indices) == list(range(*WINDOWS[i]))
        assert list(q["b"].frame_indices) == list(range(*WINDOWS[i + 1]))
        w2c = np.eye(4)
        w2c[:3] = p.temporal_chunk_list[i + 1][1]["extrinsic"][0]
        np.testing.assert_allclose(q["b"].cam_to_world[0], np.linalg.inv(w2c), atol=1e-6)   # converted
        assert q["overlap"].mask is not None and q["overlap"].mask.shape == (OVERLAP, 12, 40)
        assert q["overlap"].valid_mask().sum() == q["overlap"].mask.sum()
    assert len(rec.sequential) == 1 and len(rec.sequential[0]["alignments"]) == 4
    # the run has a loop: after get_sim3_for_loops (it receives the edge), before loop optimisation
    assert rec.sequential[0]["n_loop_pred"] == 1 and rec.sequential[0]["n_loop_sim3"] == 1
    assert rec.sequential[0]["n_optimised"] == 0
    assert att.ledger.fallbacks == {}
    assert len(p.loop_sim3_list) == 1
    detach(p, rec)


def test_swiftvggt_loop_calls_left_alone_and_poses_as_decided(tmp_path, sim):
    hm.CALLS.clear()
    ref = make_swift(tmp_path, sim, "ref")
    ref.run()
    ref_calls = list(hm.CALLS)
    hm.CALLS.clear()
    c = 1.25
    p = make_swift(tmp_path, sim, "plug")
    rec = Recorder(scale=c)
    attach(p, rec)
    p.run()
    detach(p, rec)
    assert hm.CALLS == ref_calls and [n for n, _ in ref_calls].count("umeyama_sim3") == 4 + 2
    (ia, ib, T), (ja, jb, U) = ref.loop_sim3_list[0], p.loop_sim3_list[0]
    assert (ia, ib) == (ja, jb) and T[0] == U[0] and np.array_equal(T[1], U[1])
    assert [s for s, _, _ in p.sim3_list] == [c] * 4                # replaced in place, before optimisation
    assert [s for s, _, _ in p.loop_optimizer.inputs[0][0]] == [c] * 4
    # camera_poses.txt: SwiftVGGT writes (S_k @ c2w)[:3] with S_k the accumulated transforms
    acc = hm.accumulate_sim3_transforms([(c, q["alignment"].R, q["alignment"].t) for q in rec.pairs])
    expected = {}
    for k, (rng, ext) in enumerate(p.camera_extrinsics):
        for i in range(rng[1] - rng[0]):
            w2c = np.eye(4)
            w2c[:3] = ext[i]
            S = np.eye(4)
            if k:
                s, R, t = acc[k - 1]
                S[:3, :3], S[:3, 3] = s * R, t
            expected[rng[0] + i] = (S @ np.linalg.inv(w2c)).reshape(-1)[:12]
    written = hm.read_pose_lines(tmp_path / "plug" / "camera_poses.txt")
    np.testing.assert_allclose(written, np.array([expected[f] for f in range(N)]), rtol=0, atol=1e-12)
    assert not np.allclose(written, hm.read_pose_lines(tmp_path / "ref" / "camera_poses.txt"))


def test_swiftvggt_install_uninstall_restores_object_and_module(tmp_path, sim):
    p = make_swift(tmp_path, sim, "run")
    before = dict(vars(p))
    module_before = dict(vars(hm))
    rec = Recorder()
    att = attach(p, rec)
    assert att.host == "SwiftVGGT" and "run_single_temporal_chunk" in vars(p)
    assert attach(p, rec) is att
    with pytest.raises(AlreadyInstalledError):
        attach(p, Recorder())
    detach(p, rec)
    after = dict(vars(p))
    assert after.keys() == before.keys() and all(after[k] is before[k] for k in before)
    assert all(vars(hm)[k] is v for k, v in module_before.items()) and vars(hm).keys() == module_before.keys()
    # after a run with the plugin, the instance has exactly the attributes of a plain run
    ref = make_swift(tmp_path, sim, "ref")
    ref.run()
    q = make_swift(tmp_path, sim, "again")
    rec2 = Recorder()
    attach(q, rec2)
    q.run()
    detach(q, rec2)
    assert set(vars(q)) == set(vars(ref)) and "run_single_temporal_chunk" not in vars(q)


class Failing:
    @hookimpl
    def pre_chunk_inference(self, pipeline, chunk_index, frame_indices, images, model):
        raise RuntimeError("adaptation failed")

    @hookimpl
    def post_irls_alignment(self, pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):
        if pair_index == 0:
            raise ValueError("boom")
        return Sim3.__new__(Sim3)  # invalid answer


def test_swiftvggt_failing_plugin_keeps_host_result(tmp_path, sim):
    ref = make_swift(tmp_path, sim, "ref", loops=())
    ref.run()
    p = make_swift(tmp_path, sim, "fail", loops=())
    plugin = Failing()
    att = attach(p, plugin)
    p.run()
    detach(p, plugin)
    assert att.ledger.fallbacks == {"pre_chunk_inference": 5, "post_irls_alignment": 4}
    for (s1, R1, t1), (s2, R2, t2) in zip(ref.sim3_list, p.sim3_list):
        assert s1 == s2 and np.array_equal(R1, R2) and np.array_equal(t1, t2)
    assert (tmp_path / "fail" / "camera_poses.txt").read_text() == (tmp_path / "ref" / "camera_poses.txt").read_text()


# =========================================================================== the real TTA plugin
def test_tta_plugin_finds_the_lazily_loaded_model_and_never_breaks_the_host(tmp_path, sim):
    import tta_plugin
    ref = make_vggt_long(tmp_path, sim, "ref")
    ref.run()
    p = make_vggt_long(tmp_path, sim, "tta")
    plugin = tta_plugin.install(p, steps=1, n_frames=2, resolution=56)
    p.run()                                  # the mimic's files are empty and its net is no VGGT: TTA must skip
    stats = list(plugin.stats)
    plugin.uninstall()
    assert len(stats) == 5
    assert not any("no model found" in str(getattr(s, "skip_reason", "")) for s in stats)
    assert (tmp_path / "tta" / "camera_poses.txt").read_text() == (tmp_path / "ref" / "camera_poses.txt").read_text()
    assert "process_single_chunk" not in vars(p)
