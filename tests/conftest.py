"""Shared fixtures: the real KITTI trajectories and small simulated runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

PROJECT_ROOT = Path(__file__).resolve().parents[1]
KITTI_DIR = PROJECT_ROOT.parent / "shared" / "data" / "kitti_odometry_gt"


def drifted(T: np.ndarray, step: int, factor: float) -> np.ndarray:
    """An estimate of the (N,4,4) camera-to-world poses ``T`` whose chunk k (increments
    i // step == k) is scaled by factor**k along the path: compounding scale drift."""
    P = T[:, :3, 3]
    d = np.diff(P, axis=0) * (factor ** (np.arange(P.shape[0] - 1) // step))[:, None]
    out = T.copy()
    out[:, :3, 3] = np.concatenate([P[:1], P[:1] + np.cumsum(d, axis=0)])
    return out


def kitti_path(seq: str) -> Path:
    """Path of a KITTI ground-truth sequence in ../shared/data, or skip the test."""
    p = KITTI_DIR / f"{seq}.txt"
    if not p.is_file():
        pytest.skip(f"KITTI ground truth {p} not found (expected ../shared/data/kitti_odometry_gt/ beside the project)")
    return p


@pytest.fixture(scope="session")
def kitti07_gt() -> np.ndarray:
    """The shipped KITTI 07 trajectory (camera-to-world, metres)."""
    from chunk_adapters.sim.model import load_trajectory

    return load_trajectory()


@pytest.fixture(scope="session")
def quick_benchmark(tmp_path_factory):
    """``quick_benchmark(name) -> bench_quick.QuickRun``: the benchmark's CI tier run once per
    session as a subprocess into a fresh folder (tests/bench_quick.py), shared by the tests."""
    from bench_quick import BENCH, run_quick

    runs = {}

    def run(name: str):
        if name not in runs:
            out = tmp_path_factory.mktemp(Path(name).stem) / "out"
            runs[name] = run_quick(BENCH / name, out)
        return runs[name]

    run.runs = runs
    return run


@pytest.fixture(scope="module")
def torch_one_thread():
    """Run a module's torch work on one thread (restored after): with both cores busy the
    tiny-model fits run far slower on two threads."""
    from tta_fixtures import single_thread

    with single_thread():
        yield


def run_in_tree_vggt_long(root, sim, n_frames, chunk, overlap, install=None):
    """The in-tree VGGT-Long-style loop on the first ``n_frames`` of the shipped KITTI 07 with
    the simulated model; ``install(pipeline) -> plugin`` (uninstalled afterwards) or None.

    :return: (evaluation dict, (N,4,4) poses, the pipeline, the plugin or None)
    """
    from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
    from chunk_adapters.sim.model import SimulatedModel, load_trajectory
    from vggt_align import evaluation

    gt = load_trajectory(max_frames=n_frames)
    model = SimulatedModel(gt, sim)
    p = VGGT_Long(None, root, default_config(chunk, overlap), model=model, img_list=model.image_paths()[:n_frames])
    plugin = install(p) if install is not None else None
    try:
        p.run()
    finally:
        if plugin is not None:
            plugin.uninstall()
    poses = p.camera_poses()
    return evaluation.evaluate_trajectory(gt, poses, chunk_ranges=p.chunk_indices), poses, p, plugin
