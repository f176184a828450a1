"""TTAPlugin: the pre_chunk_inference hook, the protocols, model lookup, install/uninstall."""

from __future__ import annotations

import gc

import numpy as np
import pytest
import torch
from tta_fixtures import CHUNK, RES, FakePipeline, FakeVGGTLongModel, random_model, sequence, tensor

import tta_plugin
from chunk_adapters.core.guards import make_plugin_manager
from chunk_adapters.hosts.base import resolve_torch_model
from tta_plugin.plugin import TTAPlugin
from tta_plugin.testing.synthetic import write_images

pytestmark = pytest.mark.usefixtures("torch_one_thread")


LR = 3e-3


def run_chunks(pm, pipeline, n_chunks: int, images_of, model=None) -> None:
    """Fire the hook as the host adapters do: ``model`` defaults to the module behind
    ``pipeline.model``, found at each call."""
    for k in range(n_chunks):
        idx = list(range(k * CHUNK, (k + 1) * CHUNK))
        hook_model = model if model is not None else resolve_torch_model(getattr(pipeline, "model", None))
        pm.hook.pre_chunk_inference(pipeline=pipeline, chunk_index=k, frame_indices=idx, images=images_of(k),
                                    model=hook_model)


def tensor_chunk(k: int) -> torch.Tensor:
    return tensor(sequence().images[k * CHUNK:(k + 1) * CHUNK])


def test_previous_protocol_adapts_on_the_previous_chunk_through_pluggy():
    model = random_model(20)
    plugin = TTAPlugin(resolution=RES, lr=LR)
    pm = make_plugin_manager()
    pm.register(plugin)
    pipeline = FakePipeline(FakeVGGTLongModel(model))
    run_chunks(pm, pipeline, 4, tensor_chunk)
    st = plugin.stats
    assert [s.chunk for s in st] == [0, 1, 2, 3]
    assert st[0].skip_reason == "no previous chunk" and st[0].steps == 0
    assert [s.source_chunk for s in st[1:]] == [0, 1, 2]
    assert [s.steps for s in st[1:]] == [3, 3, 3]
    assert st[2].frame_indices == [CHUNK + 1, CHUNK + 2, CHUNK + 3]   # centre frames of chunk 1
    assert plugin.adapter.model is model and plugin.adapter.optimizer_steps() == 9
    assert plugin.summary()["adapted"] == 3


def test_current_protocol_adapts_on_the_chunk_about_to_be_inferred(tmp_path):
    paths = write_images(sequence().images[:2 * CHUNK], str(tmp_path))
    model = random_model(21)
    plugin = TTAPlugin(resolution=RES, lr=LR, source="current")
    run_chunks_direct = [plugin.pre_chunk_inference(pipeline=None, chunk_index=k,
                                                    frame_indices=list(range(k * CHUNK, (k + 1) * CHUNK)),
                                                    images=paths[k * CHUNK:(k + 1) * CHUNK], model=model)
                         for k in range(2)]
    assert run_chunks_direct == [None, None]
    assert [(s.chunk, s.source_chunk, s.steps) for s in plugin.stats] == [(0, 0, 3), (1, 1, 3)]
    assert plugin.stats[1].frame_indices == [CHUNK + 1, CHUNK + 2, CHUNK + 3]


def test_host_tensor_is_not_modified_and_is_reduced_when_kept():
    model = random_model(22)
    plugin = TTAPlugin(resolution=28, lr=LR)
    imgs = tensor_chunk(0)
    before = imgs.clone()
    plugin.pre_chunk_inference(pipeline=None, chunk_index=0, frame_indices=range(CHUNK), images=imgs, model=model)
    assert torch.equal(imgs, before)
    held = plugin._held.images
    assert tuple(held.shape) == (3, 3, 14, 28)       # only the n frames, at the TTA resolution
    plugin.pre_chunk_inference(pipeline=None, chunk_index=1, frame_indices=range(CHUNK, 2 * CHUNK),
                               images=tensor_chunk(1), model=model)
    assert plugin.stats[1].steps == 3 and plugin.stats[1].image_hw == (14, 28)


def test_the_hook_model_is_adapted_and_an_explicit_model_wins():
    a, b, c = random_model(1), random_model(2), random_model(3)
    # the adapters' lookup, whose result the hook passes: pipeline.model.model, then pipeline.model
    assert resolve_torch_model(FakePipeline(FakeVGGTLongModel(a)).model) is a
    assert resolve_torch_model(FakePipeline(b).model) is b
    assert resolve_torch_model(FakePipeline(object()).model) is None
    plugin = TTAPlugin(resolution=RES, source="current", steps=1)
    plugin.pre_chunk_inference(pipeline=FakePipeline(FakeVGGTLongModel(a)), chunk_index=0, frame_indices=range(CHUNK),
                               images=tensor_chunk(0), model=c)
    assert plugin.stats[0].steps == 1 and plugin.adapter.model is c       # the hook's model, not pipeline.model's
    explicit = TTAPlugin(model=b, resolution=RES, source="current", steps=1)
    explicit.pre_chunk_inference(pipeline=None, chunk_index=0, frame_indices=range(CHUNK), images=tensor_chunk(0),
                                 model=c)
    assert explicit.stats[0].steps == 1 and explicit.adapter.model is b   # TTAPlugin(model=...) wins
    plugin = TTAPlugin(resolution=RES)
    plugin.pre_chunk_inference(pipeline=FakePipeline(None), chunk_index=0, frame_indices=[0], images=[], model=None)
    plugin.pre_chunk_inference(pipeline=FakePipeline(a), chunk_index=1, frame_indices=[0], images=[], model=object())
    assert [s.skip_reason for s in plugin.stats] == ["no model found", "no model found"]


def test_model_loaded_late_and_deleted_by_the_host_is_not_kept_alive():
    plugin = TTAPlugin(resolution=RES, lr=LR)
    pipeline = FakePipeline(None)                 # VGGT-Long loads the model inside run()
    pipeline.model = FakeVGGTLongModel(random_model(23))
    run_chunks(plugin_manager(plugin), pipeline, 2, tensor_chunk)
    assert plugin.stats[1].steps == 3
    del pipeline.model                            # ... and deletes it before alignment
    gc.collect()
    assert plugin.adapter is None                 # only a weak reference was held
    plugin.uninstall()                            # nothing to restore, and no error


def plugin_manager(plugin):
    pm = make_plugin_manager()
    pm.register(plugin)
    return pm


def test_plugin_never_raises_into_the_host():
    model = random_model(24)
    plugin = TTAPlugin(resolution=RES, lr=LR, source="current")
    pm = plugin_manager(plugin)
    pm.hook.pre_chunk_inference(pipeline=None, chunk_index=0, frame_indices=[0, 1], images=12345, model=model)
    pm.hook.pre_chunk_inference(pipeline=None, chunk_index=1, frame_indices=None, images=tensor_chunk(0),
                                model=model)
    assert plugin.stats[0].skip_reason.startswith("error: TypeError")
    assert plugin.stats[1].steps == 3


def test_nan_model_output_through_the_hook_keeps_parameters_finite():
    model = random_model(25)

    def nan_forward(m, x):
        out = dict(m(x))
        out["depth"] = out["depth"] * float("nan")
        return out

    plugin = TTAPlugin(resolution=RES, lr=LR, source="current", forward=nan_forward)
    plugin_manager(plugin).hook.pre_chunk_inference(pipeline=None, chunk_index=0, frame_indices=range(CHUNK),
                                                    images=tensor_chunk(0), model=model)
    st = plugin.stats[0]
    # the losses mask the NaN depth (the total stays finite: geo and smooth still step); the
    # NaN reaches the gradient through the forward's own ``depth * nan`` and is zeroed there
    assert st.steps == 3 and st.skipped_steps == 0 and st.grad_repairs == 3
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert not plugin.adapter.original.equals_current()


def test_uninstall_restores_values_and_requires_grad_flags_exactly():
    model = random_model(26)
    # a host with its own flags: part of the model frozen, one norm layer frozen too
    model.patch_embed.weight.requires_grad_(False)
    model.blocks[0].norm1.weight.requires_grad_(False)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    flags = {n: p.requires_grad for n, p in model.named_parameters()}
    plugin = TTAPlugin(resolution=RES, lr=LR)
    run_chunks(plugin_manager(plugin), FakePipeline(model), 3, tensor_chunk)
    assert plugin.stats[2].steps == 3
    assert not all(torch.equal(state[k], v) for k, v in model.state_dict().items())
    plugin.uninstall()
    assert all(torch.equal(state[k], v) for k, v in model.state_dict().items())
    assert {n: p.requires_grad for n, p in model.named_parameters()} == flags


def test_install_rejects_an_unsupported_pipeline_and_bad_config():
    with pytest.raises(TypeError):
        tta_plugin.install(object())
    with pytest.raises(ValueError, match="TTAConfig.steps"):
        tta_plugin.install(FakePipeline(), steps=-1)


def test_install_end_to_end_on_the_in_tree_vggt_long_loop(tmp_path):
    import chunk_adapters.reference_hosts.vggt_long as loop
    from tta_plugin.testing.chunk_model import TorchChunkModel

    n, chunk, overlap = 14, 6, 2
    paths = write_images(sequence().images[:n], str(tmp_path / "images"))
    model = random_model(27)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    flags = {name: p.requires_grad for name, p in model.named_parameters()}
    host_model = TorchChunkModel(model, resolution=RES)
    pipeline = loop.VGGT_Long(None, tmp_path / "out", loop.default_config(chunk, overlap), model=host_model,
                              img_list=paths)
    plugin = tta_plugin.install(pipeline, resolution=RES, lr=LR)
    pipeline.run()
    st = plugin.stats
    assert host_model.calls == 3 and len(st) == 3
    assert st[0].skip_reason == "no previous chunk"
    assert [(s.chunk, s.source_chunk, s.steps) for s in st[1:]] == [(1, 0, 3), (2, 1, 3)]
    assert st[1].frame_indices == [1, 2, 3]                    # centre of chunk 0 = frames 0..5
    assert not all(torch.equal(state[k], v) for k, v in model.state_dict().items())
    assert (tmp_path / "out" / "camera_poses.txt").is_file()
    plugin.uninstall()
    assert "process_single_chunk" not in vars(pipeline)       # the host object is as it was
    assert all(torch.equal(state[k], v) for k, v in model.state_dict().items())
    assert {name: p.requires_grad for name, p in model.named_parameters()} == flags
    assert np.isfinite(np.loadtxt(tmp_path / "out" / "camera_poses.txt")).all()


def test_unusable_images_under_the_previous_protocol_skip_the_next_chunk_only():
    model = random_model(28)
    plugin = TTAPlugin(resolution=RES, lr=LR)
    pm = plugin_manager(plugin)
    pm.hook.pre_chunk_inference(pipeline=None, chunk_index=0, frame_indices=[0], images=12345, model=model)
    pm.hook.pre_chunk_inference(pipeline=None, chunk_index=1, frame_indices=range(CHUNK), images=tensor_chunk(1),
                                model=model)
    pm.hook.pre_chunk_inference(pipeline=None, chunk_index=2, frame_indices=range(CHUNK), images=tensor_chunk(2),
                                model=model)
    assert [(s.chunk, s.skip_reason, s.steps) for s in plugin.stats] == [
        (0, "no previous chunk", 0), (1, "no previous chunk", 0), (2, None, 3)]
