"""realign's dense outputs in one place: the recorder to attach for the run, then the files and
the seam statistics from the final transforms (see :mod:`vggt_align.dense.export`,
:mod:`vggt_align.dense.seams`)."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.sim3 import Sim3
from vggt_align.dense.export import vggt_long_file_chunks, write_swift_cloud, write_vggt_long_clouds
from vggt_align.dense.host_rules import point_rule
from vggt_align.dense.recorder import DenseRecorder
from vggt_align.dense.seams import SEAM_POINTS_FILE, seam_statistics, write_seam_points

log = logging.getLogger(__name__)

__all__ = ["DenseOutputs"]


class DenseOutputs:
    """The point clouds and seams of one realign run.

    :param host: 'vggt-long' or 'swiftvggt' (whose files and rule).
    :param work_dir: a private folder for the recorder's spill files.
    :param pcd: write the point clouds (False: seams only).
    :param sample_ratio, conf_coef: overrides of the host's point rule (None: the host's).
    :param seed: seeds the point and seam samples.
    :param every_chunk: VGGT-Long: chunk i to ``{i}_pcd.ply`` (not the host's file layout).
    """

    def __init__(self, host: str, work_dir: str | Path, pcd: bool = True, sample_ratio: float | None = None,
                 conf_coef: float | None = None, seed: int = 0, every_chunk: bool = False):
        self.host = host
        self.pcd = bool(pcd)
        self.every_chunk = bool(every_chunk)
        self.rule = point_rule(host, sample_ratio, conf_coef)
        self.seed = int(seed)
        self.recorder = DenseRecorder(self.rule, Path(work_dir) / "dense_spill", seed=self.seed,
                                      keep_points=self.pcd and host == "vggt-long")

    @property
    def plugins(self) -> list:
        return [self.recorder]

    def write(self, run, host_run, out_dir: str | Path, metric: float | None, unit: str) -> dict:
        """Write the files into ``out_dir``; ``{"pcd": {...} | None, "seams": {...}}`` for diagnostics.

        :param run: the scanned :class:`~chunk_adapters.io.chunk_run.ChunkRun`.
        :param host_run: the runner's :class:`~vggt_align.realign_hosts.HostRun` (transforms, host state).
        :param metric: metres per chunk-0 unit when the trajectory was put in metres, else None.
        """
        t0 = time.perf_counter()
        transforms = list(host_run.chunk_transforms)
        if metric is not None:
            transforms = [Sim3(s=float(metric)).compose(T) for T in transforms]
        if len(transforms) != run.n_chunks:
            raise RuntimeError(f"dense outputs: {len(transforms)} chunk transforms for {run.n_chunks} chunks")
        pcd = None
        if self.pcd:
            if self.host == "vggt-long":
                needed = set(vggt_long_file_chunks(run.n_chunks, self.every_chunk))
                for k in sorted(needed & set(self.recorder.missing(run.n_chunks))):  # a pair without chunk data
                    log.info("point cloud: chunk %d read again (no aligned pair passed it)", k)
                    self.recorder.add_chunk(k, ChunkPrediction.from_vggt_long(run.storage[f"chunk_{k}"],
                                                                              validate=False))
                pcd = write_vggt_long_clouds(self.recorder, transforms, out_dir, _centres(host_run, metric),
                                             self.every_chunk)
            else:
                chunks = list(host_run.pipeline.temporal_chunk_list)[:run.n_chunks]
                pcd = write_swift_cloud(chunks, transforms, self.rule, lambda k: _images(run, k), out_dir, self.seed)
            pcd.update(rule=self.rule.to_dict(), seed=self.seed, unit=unit, every_chunk=self.every_chunk,
                       seconds=time.perf_counter() - t0)
        seams = seam_statistics(self.recorder.seams, transforms, unit)
        write_seam_points(Path(out_dir) / SEAM_POINTS_FILE, self.recorder.seams, transforms)
        seams["points_file"] = SEAM_POINTS_FILE
        return {"pcd": pcd, "seams": seams}


def _centres(host_run, metric: float | None) -> Any:
    """(N,3) camera centres of the written trajectory (the runner's are in chunk 0 units)."""
    poses = host_run.trajectory.poses
    return poses[:, :3, 3] * (1.0 if metric is None else float(metric))


def _images(run, k: int):
    """Chunk k's cached images (from memory when the run is cached, else its file again)."""
    chunk = run.storage[f"chunk_{k}"]
    return chunk["images"] if "images" in chunk else None
