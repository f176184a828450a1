"""End to end: SGIA installed on the in-tree VGGT-Long-style loop over a real KITTI trajectory
(simulated model) reduces the ATE of IRLS-only alignment, falls back where the ground is
hidden, and with a known camera height puts the trajectory in metres."""

from dataclasses import replace

import numpy as np
import pytest
from conftest import run_in_tree_vggt_long

import sgia_plugin
from chunk_adapters.sim.model import SimConfig, load_trajectory
from vggt_align import evaluation

N_FRAMES, CHUNK, OVERLAP = 240, 40, 20
SIM = SimConfig(height=28, width=92)
OCCLUDED = replace(SIM, occluded_frames=((100, 140),))     # chunk 5 = frames 100..139 sees a truck


def _run(root, sim, use_sgia, **options):
    install = (lambda p: sgia_plugin.install(p, **options)) if use_sgia else None
    ev, poses, _, plugin = run_in_tree_vggt_long(root, sim, N_FRAMES, CHUNK, OVERLAP, install)
    return ev, plugin, poses


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    cache = {}

    def get(name):
        if name not in cache:
            root = tmp_path_factory.mktemp(name)
            cache[name] = {
                "irls": lambda: _run(root, SIM, False),
                "sgia": lambda: _run(root, SIM, True, camera_height=1.65),
                "irls_occ": lambda: _run(root, OCCLUDED, False),
                "sgia_occ": lambda: _run(root, OCCLUDED, True, mode="sequential"),  # the pairwise rule's fallbacks
                "sgia_noiseless": lambda: _run(root, SIM.noiseless(), True, camera_height=1.65),
                "sgia_cams": lambda: _run(root, SIM, True, pivot="overlap_cameras"),
            }[name]()
        return cache[name]

    return get


def test_sgia_reduces_ate_on_the_in_tree_loop(runs):
    base, _, _ = runs("irls")
    ours, plugin, _ = runs("sgia")
    assert np.isfinite(base["ate_rmse"]) and np.isfinite(ours["ate_rmse"])
    assert ours["ate_rmse"] < 0.5 * base["ate_rmse"], (ours["ate_rmse"], base["ate_rmse"])
    assert ours["scale_ratio_std"] < min(0.05, base["scale_ratio_std"])
    assert len(plugin.diagnostics) == len(plugin.chunk_invariants) - 1
    assert not any(r["source"].startswith("fallback") for r in plugin.diagnostics)


def test_hidden_ground_falls_back_and_still_helps(runs):
    base, _, _ = runs("irls_occ")
    ours, plugin, _ = runs("sgia_occ")
    fallbacks = [r for r in plugin.diagnostics if r["source"].startswith("fallback")]
    # both pairs touching chunk 5; chunks 4 and 6 see the truck in half their frames
    assert {4, 5} <= {r["pair"] for r in fallbacks} <= {3, 4, 5, 6}
    assert all(r["s_final"] == r["s_host"] and r["reason"].startswith(("chunk a", "chunk b")) for r in fallbacks)
    assert ours["ate_rmse"] < base["ate_rmse"]


@pytest.mark.parametrize("name,tol", [("sgia_noiseless", 0.01), ("sgia", 0.05)])
def test_known_camera_height_gives_metres(runs, name, tol):
    """The simulator's scale bias inside each chunk (4 %) is beyond any per-chunk Sim(3),
    hence the looser bound with it."""
    ev, plugin, poses = runs(name)
    m = plugin.metric_scale()
    assert m is not None and m > 0
    ev_m = evaluation.evaluate_trajectory(load_trajectory(max_frames=N_FRAMES), plugin.to_metric(poses))
    assert abs(ev_m["alignment_scale"] - 1.0) < tol          # already in metres: Umeyama scale ~ 1
    # In metres, a rigid alignment (no scale) must do almost as well as the Sim(3) one; with
    # the trajectory left in chunk units its ATE would be of the order of the path itself.
    rigid = evaluation.evaluate_trajectory(load_trajectory(max_frames=N_FRAMES), plugin.to_metric(poses),
                                           with_scale=False)
    gt = load_trajectory(max_frames=N_FRAMES)
    path = evaluation.path_length(gt[:, :3, 3])
    unscaled = evaluation.evaluate_trajectory(gt, poses, with_scale=False)
    assert rigid["ate_rmse"] < tol * path / 4
    assert unscaled["ate_rmse"] > 10 * rigid["ate_rmse"]


def test_camera_pivot_option(runs):
    points, _, _ = runs("sgia")
    cams, plugin, _ = runs("sgia_cams")
    assert plugin.config.pivot == "overlap_cameras"
    assert cams["ate_rmse"] < points["ate_rmse"]
