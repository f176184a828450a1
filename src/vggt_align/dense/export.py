"""realign's point clouds, as the selected host writes them, from the final transforms.

* ``--host vggt-long``: ``pcd/{i}_pcd.ply`` (points mapped by the chunk's accumulated Sim(3),
  as VGGT-Long's ``process_long_sequence`` applies ``sim3_list`` before
  ``save_confident_pointcloud_batch``), in VGGT-Long's own file layout: its loop over pairs
  writes chunk 0 to ``0_pcd.ply`` *and* ``1_pcd.ply`` and chunk i-1 to ``{i}_pcd.ply``, so the
  last chunk is in no file and a run of one chunk writes none (``every_chunk=True``: chunk i to
  ``{i}_pcd.ply``, every chunk once); ``pcd/combined_pcd.ply`` (VGGT-Long's
  ``merge_ply_files``: the per-chunk clouds in ``sorted(glob('*_pcd.ply'))`` order, i.e. by
  file name: 0, 10, 11, ..., 19, 1, 20, ... once there are 10 or more chunks) and
  ``camera_poses.ply`` (the camera centres, all red, as ``save_camera_poses`` writes them).
* ``--host swiftvggt``: ``points_3d.ply`` (SwiftVGGT's ``align_chunks``: per frame the aligned
  points of every chunk holding it averaged, then the frame's confidence rule and sample).

Memory: one chunk's points at a time (VGGT-Long: from the recorder's spill files, so no chunk
file is read again; SwiftVGGT: from the host's own per-chunk state, which it keeps anyway,
frame by frame).  The combined file is streamed.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from chunk_adapters.core.prediction import finite_points
from chunk_adapters.core.sim3 import Sim3
from vggt_align.dense.host_rules import PointRule, confidence_threshold, confident_mask, host_colours, sample_indices
from vggt_align.dense.ply import write_centres_ply, write_cloud_ply, write_ply_stream
from vggt_align.dense.recorder import DenseRecorder

log = logging.getLogger(__name__)

__all__ = ["PCD_DIR", "COMBINED_FILE", "CAMERA_PLY", "SWIFT_FILE", "vggt_long_merge_order", "vggt_long_file_chunks", "write_vggt_long_clouds",
           "write_swift_cloud", "swift_frame_points"]

PCD_DIR = "pcd"
COMBINED_FILE = "combined_pcd.ply"
CAMERA_PLY = "camera_poses.ply"
SWIFT_FILE = "points_3d.ply"
_CHUNK_PLY = re.compile(r"^(\d+)_pcd\.ply$")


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
    """(P,3) points of spilled records mapped by ``T`` in float64 (the host's ``apply_sim3_direct``)."""
    P = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    return T.apply(P)


def _remove_stale(pcd_dir: Path, n_chunks: int) -> None:
    """Per-chunk files of an earlier, longer realign run into the same folder."""
    for p in pcd_dir.glob("*_pcd.ply"):
        m = _CHUNK_PLY.match(p.name)
        if m and int(m.group(1)) >= n_chunks:
            p.unlink()


def write_vggt_long_clouds(recorder: DenseRecorder, transforms: Sequence[Sim3], out_dir: str | os.PathLike,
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
    missing = sorted(set(recorder.missing(len(transforms))) & set(file_chunks))
    if missing:
        raise RuntimeError(f"dense export: the points of chunks {missing[:5]} were never taken")
    counts = [int(recorder.counts[k]) for k in file_chunks]
    _remove_stale(pcd, len(file_chunks))
    write_centres_ply(out / CAMERA_PLY, camera_centres)
    files = [f"{PCD_DIR}/{i}_pcd.ply" for i in range(len(file_chunks))]
    if not file_chunks:  # VGGT-Long writes no point cloud for a single chunk
        log.warning("point cloud: VGGT-Long writes none for a run of one chunk (its loop runs over pairs); "
                    "--pcd-every-chunk writes it")
        return {"files": [CAMERA_PLY], "points": 0, "file_chunks": [], "points_per_file": []}

    def blocks() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for i in vggt_long_merge_order(len(file_chunks)):  # one file at a time: map, write it, pass it on
            k = file_chunks[i]
            rec = recorder.load_chunk(k)
            pts = _map(rec, transforms[k]).astype(np.float32)
            cols = np.stack([rec["red"], rec["green"], rec["blue"]], axis=1)
            write_cloud_ply(pcd / f"{i}_pcd.ply", pts, cols)
            yield pts, cols

    total = int(sum(counts))
    write_ply_stream(pcd / COMBINED_FILE, total, blocks())
    log.info("point clouds: %d points in %d files -> %s", total, len(file_chunks), pcd / COMBINED_FILE)
    return {"files": files + [f"{PCD_DIR}/{COMBINED_FILE}", CAMERA_PLY], "points": total,
            "file_chunks": file_chunks, "points_per_file": counts}


# --------------------------------------------------------------------------- SwiftVGGT
def swift_frame_points(chunks: Sequence[tuple[tuple[int, int], dict]], transforms: Sequence[Sim3],
                       rule: PointRule, images_of: Callable[[int], Any], seed: int = 0, count_only: bool = False
                       ) -> Iterator[tuple[int, np.ndarray | None, np.ndarray | None]]:
    """SwiftVGGT's exported points, frame by frame in frame order: ``(count, points, colours)``.

    :param chunks: the host's ``temporal_chunk_list``: ``((start, end), {'points_3d' (F,H,W,3),
        'depth_conf' (F,H,W), ...})`` per chunk, chunk frames.
    :param transforms: chunk k -> output world.
    :param images_of: chunk k -> its (F,3,H,W) images in [0, 1] (or None: grey).
    :param count_only: yield ``(count, None, None)`` without mapping points (the header's count).
    """
    ranges = [(int(r[0]), int(r[1])) for r, _ in chunks]
    n_frames = max(b for _, b in ranges)
    holders: list[list[int]] = [[] for _ in range(n_frames)]
    for k, (a, b) in enumerate(ranges):
        for f in range(a, b):
            holders[f].append(k)
    images: dict[int, Any] = {}
    for f in range(n_frames):
        ks = holders[f]
        conf = np.mean(np.stack([np.asarray(chunks[k][1]["depth_conf"][f - ranges[k][0]], dtype=np.float32)
                                 for k in ks]), axis=0)
        pts_c = [chunks[k][1]["points_3d"][f - ranges[k][0]] for k in ks]
        finite = np.logical_and.reduce([finite_points(p) for p in pts_c])
        keep = confident_mask(conf, confidence_threshold(conf, rule.conf_coef)) & finite
        flat = np.flatnonzero(keep.reshape(-1))
        sel = sample_indices(flat.size, rule.sample_ratio, np.random.default_rng([seed, f]))
        if sel is not None:
            flat = flat[sel]
        if count_only:
            yield int(flat.size), None, None
            continue
        pts = np.mean([transforms[k].apply(np.asarray(p, dtype=np.float64).reshape(-1, 3)[flat])
                       for k, p in zip(ks, pts_c)], axis=0)
        k0 = ks[0]
        if k0 not in images:
            images.clear()
            images[k0] = images_of(k0)
        img = images[k0]
        frame_img = None if img is None else np.asarray(img)[f - ranges[k0][0]][None]
        yield int(flat.size), pts.astype(np.float32), host_colours(frame_img, flat, int(np.prod(conf.shape)))


def write_swift_cloud(chunks, transforms: Sequence[Sim3], rule: PointRule, images_of: Callable[[int], Any],
                      out_dir: str | os.PathLike, seed: int = 0) -> dict:
    """SwiftVGGT's ``points_3d.ply`` (see :func:`swift_frame_points`), streamed."""
    path = Path(out_dir) / SWIFT_FILE
    total = sum(c for c, _, _ in swift_frame_points(chunks, transforms, rule, images_of, seed, count_only=True))
    blocks = ((p, c) for _, p, c in swift_frame_points(chunks, transforms, rule, images_of, seed))
    write_ply_stream(path, total, blocks)
    log.info("point cloud: %d points -> %s", total, path)
    return {"files": [SWIFT_FILE], "points": int(total)}

