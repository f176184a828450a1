"""realign's dense outputs in one place: the recorder to attach for the run, then the host's
point-cloud files and the seam statistics from the final transforms
(:mod:`vggt_align.dense.vggt_long_points`, :mod:`vggt_align.dense.swift_points`,
:mod:`vggt_align.dense.seams`)."""

from __future__ import annotations

import logging
import time
from pathlib import Path

from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.sim3 import Sim3
from vggt_align.dense.host_rules import point_rule
from vggt_align.dense.recorder import DenseRecorder
from vggt_align.dense.seams import SEAM_POINTS_FILE, seam_statistics, write_seam_points
from vggt_align.dense.swift_points import SwiftFrameCollector, write_swift_cloud
from vggt_align.dense.vggt_long_points import ChunkPointSpill, vggt_long_file_chunks, write_vggt_long_clouds

log = logging.getLogger(__name__)

__all__ = ["DenseOutputs"]


class DenseOutputs:
    """The point clouds and seams of one realign run.

    :param host: 'vggt-long', 'swiftvggt' or 'da3-streaming' (whose files and rule; DA3-Streaming
        writes VGGT-Long's files, every chunk once).
    :param run: the scanned :class:`~chunk_adapters.io.chunk_run.ChunkRun` (windows, and the
        cached chunks: images for SwiftVGGT's colours, chunks no pair passed).
    :param work_dir: a private folder for the spill files.
    :param pcd: write the point clouds (False: seams only).
    :param sample_ratio, conf_coef: overrides of the host's point rule (None: the host's).
    :param seed: seeds the point and seam samples.
    :param every_chunk: VGGT-Long: chunk i to ``{i}_pcd.ply`` (not the host's file layout).
    """

    def __init__(self, host: str, run, work_dir: str | Path, pcd: bool = True, sample_ratio: float | None = None,
                 conf_coef: float | None = None, seed: int = 0, every_chunk: bool = False):
        self.host = host
        self.run = run
        self.pcd = bool(pcd)
        self.every_chunk = bool(every_chunk) or host == "da3-streaming"
        self.per_chunk = host in ("vggt-long", "da3-streaming")
        self.rule = point_rule(host, sample_ratio, conf_coef)
        self.seed = int(seed)
        spill = Path(work_dir) / "dense_spill"
        points = None
        if self.pcd and self.per_chunk:
            points = ChunkPointSpill(self.rule, spill, self.seed)
        elif self.pcd:
            points = SwiftFrameCollector(self.rule, run.windows, spill, self._images, self.seed)
        self.points = points
        self.recorder = DenseRecorder(points, self.rule.conf_coef, seed=self.seed)

    @property
    def plugins(self) -> list:
        return [self.recorder]

    def _images(self, k: int):
        """Chunk k's cached images, or None (grey points) when they cannot be read."""
        try:
            chunk = self.run.storage[f"chunk_{k}"]
            return chunk["images"] if "images" in chunk else None
        except (OSError, ValueError, KeyError) as exc:
            log.warning("point cloud: chunk %d's images unreadable (%s): its points are grey", k, exc)
            return None

    def _fill_missing(self, host_run) -> None:
        """Chunks no aligned pair passed (a run of one chunk; a pair without chunk data): from
        the host's state (SwiftVGGT) or the cache (VGGT-Long; a file is read again above the
        memory budget)."""
        needed = self.points.missing(self.run.n_chunks)
        if self.per_chunk:
            needed = sorted(set(needed) & set(vggt_long_file_chunks(self.run.n_chunks, self.every_chunk)))
        for k in needed:
            log.info("point cloud: chunk %d taken after the run (no aligned pair passed it)", k)
            if self.per_chunk:
                try:
                    chunk = ChunkPrediction.from_vggt_long(self.run.storage[f"chunk_{k}"], validate=False)
                except (OSError, ValueError, KeyError) as exc:   # a file gone since the scan: the cloud goes on
                    log.warning("point cloud: chunk %d left out (%s)", k, exc)
                    self.points.add_empty(k, f"{type(exc).__name__}: {exc}")
                    continue
            else:
                from chunk_adapters.hosts.swiftvggt import chunk_from_swiftvggt
                chunk = chunk_from_swiftvggt(host_run.pipeline.temporal_chunk_list[k][1], validate=False)
            self.points.add_chunk(k, chunk)

    def write(self, host_run, out_dir: str | Path, metric: float | None, unit: str) -> dict:
        """Write the files into ``out_dir``; ``{"pcd": {...} | None, "seams": {...}}`` for diagnostics.

        :param host_run: the runner's :class:`~vggt_align.realign_hosts.HostRun` (final transforms).
        :param metric: metres per chunk-0 unit when the trajectory was put in metres, else None.
        :param unit: the output's unit ('chunk units' or 'm').
        """
        t0 = time.perf_counter()
        transforms = list(host_run.chunk_transforms)
        if metric is not None:
            transforms = [Sim3(s=float(metric)).compose(T) for T in transforms]
        if len(transforms) != self.run.n_chunks:
            raise RuntimeError(f"dense outputs: {len(transforms)} chunk transforms for {self.run.n_chunks} chunks")
        pcd = None
        if self.points is not None:
            self._fill_missing(host_run)
            if self.per_chunk:
                centres = host_run.trajectory.poses[:, :3, 3] * (1.0 if metric is None else float(metric))
                pcd = write_vggt_long_clouds(self.points, transforms, out_dir, centres, self.every_chunk)
            else:
                pcd = write_swift_cloud(self.points, transforms, out_dir)
            pcd.update(rule=self.rule.to_dict(), seed=self.seed, unit=unit, every_chunk=self.every_chunk,
                       missing_chunks={str(k): v for k, v in getattr(self.points, "missing_reasons", {}).items()},
                       seconds=time.perf_counter() - t0)
        seams = seam_statistics(self.recorder.seams, transforms, unit)
        write_seam_points(Path(out_dir) / SEAM_POINTS_FILE, self.recorder.seams, transforms)
        seams["points_file"] = SEAM_POINTS_FILE
        return {"pcd": pcd, "seams": seams}
