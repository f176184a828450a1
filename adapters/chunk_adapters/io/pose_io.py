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

from chunk_adapters.io.atomic import atomic_write_text

__all__ = ["read_poses", "write_poses", "write_intrinsics", "detect_format", "PoseFileError", "LAYOUTS"]


class PoseFileError(ValueError):
    """A pose file is missing, empty or malformed; the message names file and line."""


#: What every pose-file error says the reader expects.
LAYOUTS = ("a text file with one pose a line: 12 numbers (KITTI, row-major 3x4 [R|t]), 16 (VGGT-Long "
           "camera_poses.txt, row-major 4x4) or 8 (TUM: timestamp tx ty tz qx qy qz qw)")
_NCOL = {"kitti": 12, "vggt_long": 16, "tum": 8}
_FMT_BY_NCOL = {v: k for k, v in _NCOL.items()}


def detect_format(path: str | os.PathLike) -> str:
    """'kitti', 'vggt_long' or 'tum' from the number of columns of the first data line.

    :raises PoseFileError: naming the file, the line and the expected layouts.
    """
    for lineno, s in _data_lines(path):
        n = len(s.split())
        if n in _FMT_BY_NCOL:
            return _FMT_BY_NCOL[n]
        raise PoseFileError(f"{path}:{lineno}: {n} number{'' if n == 1 else 's'} on the line; expected {LAYOUTS}")
    raise PoseFileError(f"{path}: no poses in file; expected {LAYOUTS}")


def _data_lines(path: str | os.PathLike):
    """``(line number, stripped text)`` of every non-empty, non-comment line.

    :raises PoseFileError: a missing file, or one that is not text (binary, another encoding).
    """
    p = Path(path)
    if not p.is_file():
        raise PoseFileError(f"pose file not found: {p}")
    raw = p.read_bytes()
    if b"\0" in raw[:4096] or raw[:6] == b"\x93NUMPY":
        what = "a .npy array" if raw[:6] == b"\x93NUMPY" else "binary data"
        raise PoseFileError(f"{p}: not a text pose file (it holds {what}); expected {LAYOUTS}")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise PoseFileError(f"{p}:{line}: not a text pose file (byte 0x{raw[exc.start]:02x} at offset {exc.start} "
                            f"is not UTF-8 text); expected {LAYOUTS}") from None
    for i, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if s and not s.startswith("#"):
            yield i, s


def read_poses(path: str | os.PathLike, fmt: str | None = None, with_timestamps: bool = False):
    """Read a trajectory as (N,4,4) camera-to-world float64 poses.

    :param fmt: 'kitti', 'vggt_long', 'tum' or None to detect from the columns.
    :param with_timestamps: also return (N,) timestamps (TUM's, else frame numbers).
    :raises PoseFileError: a missing, binary or empty file, a line with another column count,
        a word that is not a number, NaN/inf or a rotation block with det <= 0; the message
        names the file, the line and the expected layout.
    """
    fmt = fmt or detect_format(path)
    ncol = _NCOL.get(fmt)
    if ncol is None:
        raise PoseFileError(f"unknown pose format {fmt!r} (one of {sorted(_NCOL)})")
    layout = f"{ncol} numbers a line for the {fmt} layout"
    rows, linenos = [], []
    for lineno, s in _data_lines(path):
        words = s.split()
        if len(words) != ncol:
            numbers = f"{len(words)} number{'' if len(words) == 1 else 's'}"
            raise PoseFileError(f"{path}:{lineno}: {numbers} on the line, expected {layout} (the first "
                                f"pose line sets it; the accepted layouts are {LAYOUTS})")
        try:
            vals = [float(x) for x in words]
        except ValueError as exc:
            raise PoseFileError(f"{path}:{lineno}: not a number ({exc}); expected {layout}") from None
        if not all(np.isfinite(vals)):
            raise PoseFileError(f"{path}:{lineno}: NaN/inf in the pose ({s[:80]}); expected {layout} of finite "
                                f"numbers")
        rows.append(vals)
        linenos.append(lineno)
    if not rows:
        raise PoseFileError(f"{path}: no poses in file; expected {LAYOUTS}")
    a = np.asarray(rows, dtype=np.float64)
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
        norms = np.linalg.norm(a[:, 4:8], axis=1)
        if np.any(norms < 1e-12):
            bad = int(np.argmax(norms < 1e-12))
            raise PoseFileError(f"{path}:{linenos[bad]}: the quaternion (qx qy qz qw) is zero; expected {layout} "
                                f"with a unit quaternion")
        from scipy.spatial.transform import Rotation   # TUM files only: the others never import it
        T[:, :3, :3] = Rotation.from_quat(a[:, 4:8]).as_matrix()
        stamps = a[:, 0]
    # VGGT-Long writes S @ c2w, so its rotation blocks may carry the chunk scale: remove it.
    det = np.linalg.det(T[:, :3, :3])
    if np.any(det <= 0):
        bad = int(np.argmax(det <= 0))
        raise PoseFileError(f"{path}:{linenos[bad]}: pose {bad} has a rotation block with determinant "
                            f"{det[bad]:.3g} <= 0 (expected a rotation, det +1)")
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
        from scipy.spatial.transform import Rotation
        q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
        lines = [" ".join(f"{v:.9f}" for v in (ts[i], *T[i, :3, 3], *q[i])) for i in range(N)]
    else:
        raise ValueError(f"unknown pose format {fmt!r}")
    return atomic_write_text(path, "\n".join(lines) + "\n")


def write_intrinsics(path: str | os.PathLike, intrinsics: np.ndarray) -> Path:
    """Write VGGT-Long's ``intrinsic.txt`` atomically: ``fx fy cx cy`` (pixels) a frame.

    :param intrinsics: (N,3,3) pinhole matrices, one per frame.
    """
    K = np.asarray(intrinsics)
    if K.ndim != 3 or K.shape[1:] != (3, 3):
        raise ValueError(f"write_intrinsics: expected (N,3,3) intrinsics, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError("write_intrinsics: intrinsics contain NaN/inf (a frame without intrinsics?)")
    lines = [f"{k[0, 0]} {k[1, 1]} {k[0, 2]} {k[1, 2]}" for k in K]
    return atomic_write_text(path, "\n".join(lines) + "\n")
