"""Shared fixtures: the real KITTI trajectories and small simulated runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

PROJECT_ROOT = Path(__file__).resolve().parents[1]
KITTI_DIR = PROJECT_ROOT.parent / "shared" / "data" / "kitti_odometry_gt"


def kitti_path(seq: str) -> Path:
    """Path of a KITTI ground-truth sequence in ../shared/data, or skip the test."""
    p = KITTI_DIR / f"{seq}.txt"
    if not p.is_file():
        pytest.skip(f"KITTI ground truth {p} not found (expected ../shared/data/kitti_odometry_gt/ beside the project)")
    return p


@pytest.fixture(scope="session")
def kitti07_gt() -> np.ndarray:
    """The shipped KITTI 07 trajectory (camera-to-world, metres)."""
    from chunk_adapters.simulate import load_trajectory

    return load_trajectory()


@pytest.fixture(scope="module")
def torch_one_thread():
    """Run a module's torch work on one thread (restored after): with both cores busy the
    tiny-model fits run far slower on two threads."""
    from tta_fixtures import single_thread

    with single_thread():
        yield
