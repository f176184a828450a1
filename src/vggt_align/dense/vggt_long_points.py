"""VGGT-Long's point clouds: which chunk goes to which file, each chunk's points kept in its own
frame until the transforms are final, and the three files.

* ``pcd/{i}_pcd.ply`` (points mapped by the chunk's accumulated Sim(3), as VGGT-Long's
  ``process_long_sequence`` applies ``sim3_list`` before ``save_confident_pointcloud_batch``),
  in VGGT-Long's own file layout: its loop over pairs writes chunk 0 to ``0_pcd.ply`` *and*
  ``1_pcd.ply`` and chunk i-1 to ``{i}_pcd.ply``, so the last chunk is in no file and a run of one
  chunk writes none (``every_chunk=True``: chunk i to ``{i}_pcd.ply``, every chunk once);
* ``pcd/combined_pcd.ply``: VGGT-Long's ``merge_ply_files``, the per-chunk files in
  ``sorted(glob('*_pcd.ply'))`` order, i.e. by file name (0, 10, 11, ..., 19, 1, 20, ... once
  there are 10 or more), streamed;
* ``camera_poses.ply``: the camera centres, all red, as ``save_camera_poses`` writes them.

Memory: one chunk's points at a time; the chunk files are not read again (the points wait in
the spill folder of :class:`ChunkPointSpill`, in the chunk's frame).
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.sim3 import Sim3
from vggt_align.dense.host_rules import PointRule, confidence_threshold, confident_pixels, host_colours, sample_indices
from vggt_align.dense.ply import records, write_centres_ply, write_ply_stream

log = logging.getLogger(__name__)

__all__ = ["PCD_DIR", "COMBINED_FILE", "CAMERA_PLY", "chunk_points", "ChunkPointSpill", "vggt_long_merge_order",
           "vggt_long_file_chunks", "write_vggt_long_clouds"]

PCD_DIR = "pcd"
COMBINED_FILE = "combined_pcd.ply"
CAMERA_PLY = "camera_poses.ply"
_CHUNK_PLY = re.compile(r"^(\d+)_pcd\.ply$")


def chunk_points(chunk: ChunkPrediction, rule: PointRule, rng: np.random.Generator) -> np.ndarray:
    """VGGT-Long's exported points of one chunk, in the chunk's frame: (P,) :data:`VERTEX_DTYPE`
    records in pixel order (confidence >= ``mean(conf) * rule.conf_coef``, finite, then
    ``int(n * rule.sample_ratio)`` drawn by ``rng``), colours from the chunk's images."""
    pts = np.asarray(chunk.world_points)
    conf = np.asarray(chunk.conf)
    n_pix = int(np.prod(conf.shape))
    flat = confident_pixels(conf, confidence_threshold(conf, rule.conf_coef), pts)
    sel = sample_indices(flat.size, rule.sample_ratio, rng)
    if sel is not None:
        flat = flat[sel]
    return records(pts.reshape(-1, 3)[flat], host_colours(chunk.images, flat, n_pix, rule.colours))


class ChunkPointSpill:
    """Each chunk's exported points (:func:`chunk_points`), in the chunk's frame, one ``.npy``
    per chunk in ``spill_dir``, until the transforms are final.  Chunk k's sample is seeded
    with ``[seed, k]``."""

    def __init__(self, rule: PointRule, spill_dir: str | Path, seed: int = 0):
        self.rule = rule
        self.spill_dir = Path(spill_dir)
        self.seed = int(seed)
        self.counts: dict[int, int] = {}
        self.missing_reasons: dict[int, str] = {}
        self.spill_dir.mkdir(parents=True, exist_ok=True)

    def path(self, index: int) -> Path:
        return self.spill_dir / f"chunk_{int(index)}.npy"

    def add_chunk(self, index: int, chunk: ChunkPrediction) -> None:
        """Keep chunk ``index``'s points (once; a repeat is ignored)."""
        if int(index) in self.counts:
            return
        rec = chunk_points(chunk, self.rule, np.random.default_rng([self.seed, int(index)]))
        np.save(self.path(index), rec)
        self.counts[int(index)] = int(rec.shape[0])

    def add_empty(self, index: int, reason: str) -> None:
        """Chunk ``index`` could not be read: it contributes no point (``missing_reasons`` says why)."""
        np.save(self.path(index), records(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)))
        self.counts[int(index)] = 0
        self.missing_reasons[int(index)] = str(reason)

    def load(self, index: int) -> np.ndarray:
        """Chunk ``index``'s (P,) records (memory-mapped)."""
        return np.load(self.path(index), mmap_mode="r")

    def missing(self, n_chunks: int) -> list[int]:
        return [k for k in range(int(n_chunks)) if k not in self.counts]


def vggt_long_merge_order(n_files: int) -> list[int]:
    """File indices in the order VGGT-Long's ``merge_ply_files`` concatenates ``{i}_pcd.ply``:
    ``sorted(glob('*_pcd.ply'))``, lexicographic by file name (0, 10, 11, ..., 19, 1, 20, ...)."""
    return [int(_CHUNK_PLY.match(name).group(1)) for name in sorted(f"{i}_pcd.ply" for i in range(int(n_files)))]


def vggt_long_file_chunks(n_chunks: int, every_chunk: bool = False) -> list[int]:
    """Entry i: the chunk whose points VGGT-Long writes to ``{i}_pcd.ply``.

    VGGT-Long (``process_long_sequence``, pair loop ``chunk_idx``) writes ``0_pcd.ply`` from
    chunk 0 and ``{chunk_idx + 1}_pcd.ply`` from the aligned chunk ``chunk_idx``: [0, 0, 1, ...,
    n-2], nothing for one chunk.  ``every_chunk``: [0, 1, ..., n-1].
    """
    n = int(n_chunks)
    if every_chunk:
        return list(range(n))
    return [] if n < 2 else [0] + list(range(n - 1))


def _map(rec: np.ndarray, T: Sim3) -> np.ndarray:
    """(P,3) float64 points of spilled records mapped by ``T`` (the host's ``apply_sim3_direct``:
    ``s R p + t`` in float64), column by column (no BLAS threads for an (N,3) product)."""
    A = T.s * T.R
    x, y, z = (np.asarray(rec[c], dtype=np.float64) for c in ("x", "y", "z"))
    return np.stack([A[i, 0] * x + A[i, 1] * y + A[i, 2] * z + T.t[i] for i in range(3)], axis=1)


def _remove_stale(pcd_dir: Path, n_chunks: int) -> None:
    """Per-chunk files of an earlier, longer realign run into the same folder."""
    for p in pcd_dir.glob("*_pcd.ply"):
        m = _CHUNK_PLY.match(p.name)
        if m and int(m.group(1)) >= n_chunks:
            p.unlink()


def write_vggt_long_clouds(spill: ChunkPointSpill, transforms: Sequence[Sim3], out_dir: str | os.PathLike,
                           camera_centres: np.ndarray, every_chunk: bool = False) -> dict:
    """VGGT-Long's three outputs (see the module docstring) under ``out_dir``.

    :param transforms: chunk k -> output world (chunk 0's frame; metric when realign scaled it).
    :param camera_centres: (N,3) the written trajectory's camera centres (output world).
    :param every_chunk: chunk i to ``{i}_pcd.ply`` instead of VGGT-Long's file layout.
    :return: ``{"files": [...], "points": total, "file_chunks": [...], "points_per_file": [...]}``.
    """
    out = Path(out_dir)
    pcd = out / PCD_DIR
    pcd.mkdir(parents=True, exist_ok=True)
    file_chunks = vggt_long_file_chunks(len(transforms), every_chunk)
    missing = sorted(set(spill.missing(len(transforms))) & set(file_chunks))
    if missing:
        raise RuntimeError(f"dense export: the points of chunks {missing[:5]} were never taken")
    counts = [int(spill.counts[k]) for k in file_chunks]
    _remove_stale(pcd, len(file_chunks))
    write_centres_ply(out / CAMERA_PLY, camera_centres)
    files = [f"{PCD_DIR}/{i}_pcd.ply" for i in range(len(file_chunks))]
    if not file_chunks:  # VGGT-Long writes no point cloud for a single chunk
        log.warning("point cloud: VGGT-Long writes none for a run of one chunk (its loop runs over pairs); "
                    "--pcd-every-chunk writes it")
        return {"files": [CAMERA_PLY], "points": 0, "file_chunks": [], "points_per_file": []}

    def blocks() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        from tqdm import tqdm

        order = vggt_long_merge_order(len(file_chunks))
        for i in tqdm(order, desc="point clouds", unit="file", disable=None, leave=False):  # map, write, pass on
            k = file_chunks[i]
            rec = spill.load(k)
            pts = _map(rec, transforms[k]).astype(np.float32)
            cols = np.stack([rec["red"], rec["green"], rec["blue"]], axis=1)
            write_ply_stream(pcd / f"{i}_pcd.ply", len(pts), [(pts, cols)])   # the host's own layout
            yield pts, cols

    total = int(sum(counts))
    write_ply_stream(pcd / COMBINED_FILE, total, blocks())
    log.info("point clouds: %d points in %d files -> %s", total, len(file_chunks), pcd / COMBINED_FILE)
    return {"files": files + [f"{PCD_DIR}/{COMBINED_FILE}", CAMERA_PLY], "points": total,
            "file_chunks": file_chunks, "points_per_file": counts}
