"""The KITTI odometry ground truth the benchmarks read: ``../shared/data/kitti_odometry_gt/NN.txt``
beside the checkout, and for 07 the copy shipped with the package when that folder lacks it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from chunk_adapters.sim.model import default_trajectory_path, load_trajectory

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_odometry_gt"

__all__ = ["KITTI", "trajectory_path", "trajectory"]


def trajectory_path(seq: str, folder: Path = KITTI) -> Path | None:
    """``folder/NN.txt``; for 07 the package's shipped copy when it is not there; None when missing."""
    path = Path(folder) / f"{seq}.txt"
    if path.is_file():
        return path
    return default_trajectory_path() if seq == "07" else None


def trajectory(seq: str, max_frames: int | None = None) -> np.ndarray:
    """(N,4,4) camera-to-world poses in metres of KITTI ``seq`` (the first ``max_frames``).

    Raises:
        FileNotFoundError: naming the file that is missing.
    """
    path = trajectory_path(seq)
    if path is None:
        raise FileNotFoundError(f"KITTI {seq} ground truth not found at {KITTI / (seq + '.txt')}")
    return load_trajectory(path, max_frames=max_frames)
