"""Fault injection on TTA in the in-tree VGGT-Long loop: a loss that explodes, a learning
rate that diverges (the adapter reverts), plain adaptation (not reverted).  Needs torch;
the torch-free fault-injection tests are in ``test_fault_injection.py``."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="TTA tests need torch")

from test_fault_injection import assert_one_finite_pose_per_frame  # noqa: E402

from chunk_adapters.io.chunk_io import chunk_path  # noqa: E402
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config  # noqa: E402

try:
    from tta_fixtures import RES, random_model, sequence, single_thread
except ImportError:  # tests/ used as a package
    from tests.tta_fixtures import RES, random_model, sequence, single_thread

TTA_FRAMES, TTA_CHUNK, TTA_OVERLAP = 14, 6, 2        # chunks (0,6) (4,10) (8,14)


@pytest.fixture(scope="module")
def image_paths(tmp_path_factory):
    from tta_plugin.testing.synthetic import write_images
    return write_images(sequence().images[:TTA_FRAMES], str(tmp_path_factory.mktemp("tta_images")))


def tta_run(tmp_path, paths, name, seed=27, **tta):
    """The in-tree loop on the tiny VGGT, with TTA when ``tta`` is given; (poses, plugin, model, state)."""
    import tta_plugin
    from tta_plugin.testing.chunk_model import TorchChunkModel

    model = random_model(seed)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    p = VGGT_Long(None, tmp_path / name, default_config(TTA_CHUNK, TTA_OVERLAP),
                  model=TorchChunkModel(model, resolution=RES), img_list=paths)
    plugin = tta_plugin.install(p, resolution=RES, **tta) if tta else None
    with single_thread():
        p.run()
    if plugin is not None:
        plugin.uninstall()
    return p.camera_poses(), plugin, model, state


def test_tta_infinite_loss_skips_every_step_and_the_run_completes(image_paths, tmp_path, monkeypatch):
    """The loss is patched to return +inf: every step is skipped ('non-finite loss'), the
    model is never changed, the trajectory equals the run without TTA (14 finite poses for
    14 frames) and the skips are in the plugin's stats and summary."""
    import tta_plugin.adapter as adapter_mod

    real = adapter_mod.compute_losses

    def exploding(*args, **kwargs):
        terms = real(*args, **kwargs)
        terms.total = terms.total * math.inf
        return terms

    ref, _, _, _ = tta_run(tmp_path, image_paths, "ref")
    monkeypatch.setattr(adapter_mod, "compute_losses", exploding)
    poses, plugin, model, state = tta_run(tmp_path, image_paths, "inf", lr=3e-3)
    assert_one_finite_pose_per_frame(poses, TTA_FRAMES)
    assert np.array_equal(poses, ref)
    st = plugin.stats
    assert [(s.chunk, s.steps, s.skipped_steps) for s in st] == [(0, 0, 0), (1, 0, 3), (2, 0, 3)]
    assert st[1].skip_reason == "non-finite loss" and st[2].skip_reason == "non-finite loss"
    assert plugin.summary()["skips"] == {"no previous chunk": 1, "non-finite loss": 2}
    assert plugin.summary()["adapted"] == 0
    assert all(torch.equal(state[k], v) for k, v in model.state_dict().items())


def test_tta_diverging_learning_rate_is_reverted_and_the_run_completes(image_paths, tmp_path):
    """lr = 1e6 (a config error): each adaptation blows the predictions up (before the
    divergence guard, chunk 1 came back 99.8 % NaN and the loop could not continue).  The
    guard reverts each chunk's steps, so the trajectory equals the run without TTA
    (14 finite poses for 14 frames) and the reverts are reported."""
    ref, _, _, _ = tta_run(tmp_path, image_paths, "ref")
    poses, plugin, model, state = tta_run(tmp_path, image_paths, "lr", lr=1e6)
    assert_one_finite_pose_per_frame(poses, TTA_FRAMES)
    assert np.array_equal(poses, ref)
    st = plugin.stats
    assert [s.reverted for s in st] == [False, True, True]
    assert all("diverged" in s.skip_reason and "reverted" in s.skip_reason for s in st[1:])
    assert plugin.summary()["adapted"] == 0
    for k in range(3):  # every cached chunk is finite
        d = np.load(chunk_path(tmp_path / "lr" / "_tmp_results_unaligned", k), allow_pickle=True).item()
        assert np.isfinite(d["world_points"]).all()


def test_tta_plain_adaptation_is_not_reverted(image_paths, tmp_path):
    """The guard does not fire on a sane run (lr 3e-3, the tests' value): 2 chunks adapted."""
    poses, plugin, _, _ = tta_run(tmp_path, image_paths, "ok", lr=3e-3)
    assert_one_finite_pose_per_frame(poses, TTA_FRAMES)
    assert [(s.steps, s.reverted) for s in plugin.stats] == [(0, False), (3, False), (3, False)]
