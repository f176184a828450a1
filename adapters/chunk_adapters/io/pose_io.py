"""Reading and writing camera trajectories (camera-to-world 4x4 poses, metres or any unit).

Formats:

* ``kitti``: one line per frame, 12 numbers, the row-major 3x4 ``[R | t]``.
* ``vggt_long``: VGGT-Long's ``camera_poses.txt``, 16 numbers, the row-major 4x4.
* ``tum``: ``timestamp tx ty tz qx qy qz qw`` (quaternion scalar last).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from chunk_adapters.io.atomic import atomic_write_text

__all__ = ["read_poses", "write_poses", "detect_format", "PoseFileError"]


class PoseFileError(ValueError):
    """A pose file is missing, empty or malformed; the message names file and line."""


def detect_format(path: str | os.PathLike) -> str:
    """'kitti', 'vggt_long' or 'tum' from the number of columns of the first data line."""
    for line in _data_lines(path):
        n = len(line[1].split())
        if n == 12:
            return "kitti"
        if n == 16:
            return "vggt_long"
        if n == 8:
            return "tum"
        raise PoseFileError(f"{path}:{line[0]}: {n} numbers per line; expected 12 (KITTI), 16 (VGGT-Long) or 8 (TUM)")
    raise PoseFileError(f"{path}: no poses in file")


def _data_lines(path: str | os.PathLike):
    p = Path(path)
    if not p.is_file():
        raise PoseFileError(f"pose file not found: {p}")
    with open(p) as f:
        for i, line in enumerate(f, 1):
            s = line.strip()
            if s and not s.startswith("#"):
                yield i, s


def read_poses(path: str | os.PathLike, fmt: str | None = None, with_timestamps: bool = False):
    """Read a trajectory as (N,4,4) camera-to-world float64 poses.

    :param fmt: 'kitti', 'vggt_long', 'tum' or None to detect from the columns.
    :param with_timestamps: also return (N,) timestamps (TUM's, else frame numbers).
    """
    fmt = fmt or detect_format(path)
    ncol = {"kitti": 12, "vggt_long": 16, "tum": 8}.get(fmt)
    if ncol is None:
        raise PoseFileError(f"unknown pose format {fmt!r}")
    rows = []
    for lineno, s in _data_lines(path):
        try:
            vals = [float(x) for x in s.split()]
        except ValueError as exc:
            raise PoseFileError(f"{path}:{lineno}: not a number ({exc})") from None
        if len(vals) != ncol:
            raise PoseFileError(f"{path}:{lineno}: {len(vals)} numbers, expected {ncol} for {fmt}")
        rows.append(vals)
    if not rows:
        raise PoseFileError(f"{path}: no poses in file")
    a = np.asarray(rows, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        bad = int(np.argwhere(~np.isfinite(a))[0, 0])
        raise PoseFileError(f"{path}: pose {bad} contains NaN/inf")
    N = a.shape[0]
    T = np.tile(np.eye(4), (N, 1, 1))
    if fmt == "kitti":
        T[:, :3, :] = a.reshape(N, 3, 4)
        stamps = np.arange(N, dtype=np.float64)
    elif fmt == "vggt_long":
        T = a.reshape(N, 4, 4)
        stamps = np.arange(N, dtype=np.float64)
    else:
        T[:, :3, 3] = a[:, 1:4]
        T[:, :3, :3] = Rotation.from_quat(a[:, 4:8]).as_matrix()
        stamps = a[:, 0]
    # VGGT-Long writes S @ c2w, so its rotation blocks may carry the chunk scale: remove it.
    det = np.linalg.det(T[:, :3, :3])
    if np.any(det <= 0):
        bad = int(np.argmax(det <= 0))
        raise PoseFileError(f"{path}: pose {bad} has a rotation block with determinant {det[bad]:.3g} <= 0")
    T[:, :3, :3] /= np.cbrt(det)[:, None, None]
    return (T, stamps) if with_timestamps else T


def write_poses(path: str | os.PathLike, poses: np.ndarray, fmt: str = "kitti",
                timestamps: Sequence[float] | None = None) -> Path:
    """Write (N,4,4) camera-to-world poses atomically (temp file + rename)."""
    T = np.asarray(poses, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"write_poses: expected (N,4,4) poses, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError("write_poses: poses contain NaN/inf")
    N = T.shape[0]
    if fmt == "kitti":
        lines = [" ".join(f"{v:.9e}" for v in T[i, :3, :].reshape(-1)) for i in range(N)]
    elif fmt == "vggt_long":
        lines = [" ".join(repr(float(v)) for v in T[i].reshape(-1)) for i in range(N)]
    elif fmt == "tum":
        ts = np.arange(N, dtype=np.float64) if timestamps is None else np.asarray(timestamps, dtype=np.float64)
        q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
        lines = [" ".join(f"{v:.9f}" for v in (ts[i], *T[i, :3, 3], *q[i])) for i in range(N)]
    else:
        raise ValueError(f"unknown pose format {fmt!r}")
    return atomic_write_text(path, "\n".join(lines) + "\n")
