"""TTA on the VGGT-architecture model through both in-tree loops and both host mimics, in
every precision, at a random seed and at the shipped trained weights.

For every run: 3 steps on every adapted chunk with finite losses; every parameter that
changed belongs to a normalisation module (by module type) and at least one did; after
``uninstall()`` the model is bit-identical to what it was, in its own dtype."""

from __future__ import annotations

import math

import host_mimics as hm
import numpy as np
import pytest
import torch
from tta_fixtures import DTYPES, changed_parameters, norm_module_params, sequence, trained_vggt_arch, vggt_arch

import tta_plugin
from chunk_adapters.reference_hosts.swiftvggt import SwiftVGGT
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory
from tta_plugin.testing.chunk_model import TorchChunkModel
from tta_plugin.testing.synthetic import write_images
from tta_plugin.testing.torch_swift import TorchSwiftModel

pytestmark = pytest.mark.usefixtures("torch_one_thread")

N, CHUNK, OVERLAP = 14, 6, 2            # chunks (0,6) (4,10) (8,14): chunks 1 and 2 are adapted


def model_for(weights: str, dtype: str) -> torch.nn.Module:
    return trained_vggt_arch(DTYPES[dtype]) if weights == "trained" else vggt_arch(11, DTYPES[dtype])


class Snapshot:
    """The model's parameters and dtypes before the run."""

    def __init__(self, model: torch.nn.Module) -> None:
        self.model = model
        self.params = {n: p.detach().clone() for n, p in model.named_parameters()}
        self.state = {k: v.clone() for k, v in model.state_dict().items()}

    def check_adapted(self, plugin, adapted_chunks: list[int]) -> list[str]:
        st = {s.chunk: s for s in plugin.stats}
        for k in adapted_chunks:
            s = st[k]
            assert (s.steps, s.skipped_steps, s.grad_repairs) == (3, 0, 0), s.to_dict()
            assert math.isfinite(s.loss_before) and math.isfinite(s.loss_after)
            assert s.model_dtype == str(next(self.model.parameters()).dtype).replace("torch.", "")
        changed = changed_parameters(self.model, self.params)
        assert changed, "no parameter changed"
        assert set(changed) <= norm_module_params(self.model)          # by module type
        return changed

    def check_restored(self) -> None:
        for k, v in self.model.state_dict().items():
            assert v.dtype == self.state[k].dtype and torch.equal(v, self.state[k]), k


@pytest.fixture(scope="module")
def image_paths(tmp_path_factory):
    return write_images(sequence().images[:N], str(tmp_path_factory.mktemp("tta_host_images")))


@pytest.mark.parametrize("weights,dtype", [("random", "float32"), ("random", "bfloat16"), ("random", "float16"),
                                           ("trained", "float32"), ("trained", "bfloat16")])
def test_in_tree_vggt_long_loop(tmp_path, image_paths, weights, dtype):
    """VGGT-Long-style: the host infers under no_grad + bf16 autocast (as its
    ``VGGTAdapter.infer_chunk``) at 56 px; TTA adapts at min(336, 56) = 56 px."""
    model = model_for(weights, dtype)
    snap = Snapshot(model)
    host_model = TorchChunkModel(model, resolution=56, autocast=True)
    p = VGGT_Long(None, tmp_path / "out", default_config(CHUNK, OVERLAP), model=host_model, img_list=image_paths)
    plugin = tta_plugin.install(p)                          # paper defaults: lr 1e-4, 3 steps, 3 frames
    p.run()
    assert host_model.calls == 3
    assert [s.skip_reason for s in plugin.stats][0] == "no previous chunk"
    assert all(s.image_hw == (28, 56) for s in plugin.stats[1:])
    snap.check_adapted(plugin, [1, 2])
    plugin.uninstall()
    snap.check_restored()
    assert np.isfinite(np.loadtxt(tmp_path / "out" / "camera_poses.txt")).all()


@pytest.mark.parametrize("weights,dtype", [("random", "float32"), ("trained", "float32"), ("trained", "bfloat16"),
                                           ("trained", "float16")])
def test_in_tree_swiftvggt_loop(tmp_path, weights, dtype):
    """SwiftVGGT-style: the model is held in the run's dtype (``model.to(dtype)``) and the
    hook gets the host's (F,3,28,56) model-input tensor."""
    model = model_for(weights, dtype)
    snap = Snapshot(model)
    swift_model = TorchSwiftModel(model, sequence().images[:N])
    p = SwiftVGGT({"output_path": str(tmp_path / "out"), "chunk_size": CHUNK, "overlap_size": OVERLAP},
                  model=swift_model, image_paths=swift_model.image_paths(), dtype=DTYPES[dtype])
    plugin = tta_plugin.install(p, lr=1e-3)
    p.run()
    assert swift_model.calls == 3 and len(plugin.stats) == 3
    snap.check_adapted(plugin, [1, 2])
    plugin.uninstall()
    snap.check_restored()
    assert np.isfinite(p.camera_poses()).all()


def _png_dir(path, images: np.ndarray):
    """Frames as ``000000.png ...`` (the mimics read the frame number from the name)."""
    path.mkdir(parents=True, exist_ok=True)
    for i, src in enumerate(write_images(images, str(path / "tmp"))):
        (path / "tmp" / src.rsplit("/", 1)[-1]).rename(path / f"{i:06d}.png")
    return path


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_vggt_long_host_mimic(tmp_path, dtype):
    """The mimic of the real ``VGGT_Long`` (its model loaded lazily inside ``run()``): TTA is
    given our model explicitly and adapts it on the host's image files."""
    img_dir = _png_dir(tmp_path / "images", sequence().images[:N])
    sim = SimulatedModel(load_trajectory(max_frames=N), SimConfig(height=12, width=40))
    p = hm.VGGT_Long(str(img_dir), str(tmp_path / "out"), hm.vggt_long_config(sim, CHUNK, OVERLAP))
    model = trained_vggt_arch(DTYPES[dtype])
    snap = Snapshot(model)
    plugin = tta_plugin.install(p, model=model, lr=1e-3)
    p.run()
    assert len(plugin.stats) == 3 and all(s.image_hw == (28, 56) for s in plugin.stats[1:])
    snap.check_adapted(plugin, [1, 2])
    plugin.uninstall()
    snap.check_restored()
    assert "process_single_chunk" not in vars(p)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16", "float16"])
def test_swiftvggt_host_mimic(tmp_path, dtype):
    """The mimic of the real ``SwiftVGGT`` (``run()`` under ``torch.no_grad``): the hook's
    images are the host's (F,3,28,56) input tensor; TTA adapts at its width, 56 px."""
    img_dir = hm.make_image_dir(tmp_path / "images", N)
    sim = SimulatedModel(load_trajectory(max_frames=N), SimConfig(height=28, width=56))
    out = tmp_path / "out"
    out.mkdir()
    p = hm.SwiftVGGT(hm.swiftvggt_args(sim, img_dir, out, CHUNK, OVERLAP), "cpu", DTYPES[dtype])
    model = vggt_arch(12, DTYPES[dtype])
    snap = Snapshot(model)
    plugin = tta_plugin.install(p, model=model, lr=1e-3)
    p.run()
    assert len(plugin.stats) == 3 and all(s.image_hw == (28, 56) for s in plugin.stats[1:])
    snap.check_adapted(plugin, [1, 2])
    plugin.uninstall()
    snap.check_restored()
    assert "run_single_temporal_chunk" not in vars(p)
