"""PLY files of the dense outputs: clouds streamed one block at a time in VGGT-Long's layout,
the camera centres as ASCII through trimesh.

The streamed files have VGGT-Long's layout (``write_ply_header`` / ``write_ply_batch`` /
``merge_ply_files``): binary little-endian, ``x y z`` float32 and ``red green blue`` uchar per
vertex.  Every file is written atomically (a temp file beside it, then renamed).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import numpy as np

from chunk_adapters.io.atomic import atomic_write

__all__ = ["VERTEX_DTYPE", "records", "write_ply_stream", "write_centres_ply", "ply_header"]

#: VGGT-Long's vertex record (15 bytes)
VERTEX_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def ply_header(n_vertices: int) -> bytes:
    """VGGT-Long's header (``write_ply_header``) for ``n_vertices`` vertices."""
    lines = ["ply", "format binary_little_endian 1.0", f"element vertex {int(n_vertices)}", "property float x",
             "property float y", "property float z", "property uchar red", "property uchar green",
             "property uchar blue", "end_header"]
    return ("\n".join(lines) + "\n").encode()


def records(points: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """(N,) :data:`VERTEX_DTYPE` records of (N,3) points (cast to float32) and (N,3) uint8 colours."""
    P = np.asarray(points)
    C = np.asarray(colours)
    if P.ndim != 2 or P.shape[1] != 3 or C.shape != P.shape:
        raise ValueError(f"PLY vertices: points (N,3) and colours (N,3) expected, got {P.shape} and {C.shape}")
    rec = np.empty(P.shape[0], dtype=VERTEX_DTYPE)
    rec["x"], rec["y"], rec["z"] = P[:, 0], P[:, 1], P[:, 2]
    rec["red"], rec["green"], rec["blue"] = C[:, 0], C[:, 1], C[:, 2]
    return rec


def write_ply_stream(path: str | os.PathLike, n_vertices: int,
                     blocks: Iterable[tuple[np.ndarray, np.ndarray]]) -> Path:
    """A binary PLY of ``n_vertices`` vertices from ``blocks`` of ((N,3) points, (N,3) uint8
    colours), consumed one at a time (a generator keeps only its current block in memory),
    written atomically.

    :raises ValueError: when the blocks hold another number of vertices than ``n_vertices``
        (``path`` is then left as it was).
    """
    n = int(n_vertices)

    def write(f) -> None:
        f.write(ply_header(n))
        written = 0
        for points, colours in blocks:
            rec = records(points, colours)
            written += rec.shape[0]
            if written > n:
                break
            f.write(rec.tobytes())
        if written != n:
            raise ValueError(f"{path}: the blocks hold {'more than ' if written > n else ''}{written} vertices, "
                             f"the header says {n}")

    return atomic_write(path, write)


def write_centres_ply(path: str | os.PathLike, centres: np.ndarray, colour=(255, 0, 0)) -> Path:
    """Camera centres (N,3) as an ASCII PLY through trimesh, one colour (VGGT-Long's
    ``camera_poses.ply``: every centre red)."""
    import trimesh

    P = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    C = np.broadcast_to(np.asarray(colour, dtype=np.uint8), P.shape)
    data = trimesh.PointCloud(P, colors=C).export(file_type="ply", encoding="ascii")
    return atomic_write(path, lambda f: f.write(data if isinstance(data, bytes) else data.encode()))
