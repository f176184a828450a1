"""What the viewer shows, computed without a browser: one :class:`ViewRun` per run folder.

Frames: every run is shown in one *reference* frame -- the ground truth's when ``--gt`` is given
(each run mapped onto it by its ATE's Sim(3) Umeyama alignment, the paper's protocol), else the
first run's (every other run mapped onto it the same way, from the camera centres).  Units: the
reference's (metres with ground truth or a metric first run).

Points: a *pool* of the first run's confident pixels (the export's selection,
:mod:`vggt_align.export.points`, up to ``pool`` points, stored in a seeded random order), of
which :func:`visible_points` shows those above a confidence percentile, at most ``budget``
(the first ones of the random order, so a budget is an unbiased sample and moving a slider
costs one pass over the pool, not a resampling).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from chunk_adapters.core.sim3 import Sim3
from vggt_align.export.glb import chunk_colours
from vggt_align.export.points import PointConfig
from vggt_align.export.preprocess import PixelMap
from vggt_align.export.run_folder import RunFolder, read_run_folder
from vggt_align.export.scene import export_intrinsics

log = logging.getLogger(__name__)

__all__ = ["ViewRun", "PointPool", "ChunkNumbers", "load_view_runs", "visible_points", "frame_step", "RUN_COLOURS"]

#: the most camera frustums (and thumbnails) drawn
MAX_FRUSTUMS = 300


def frame_step(n_frames: int) -> int:
    """Every how many frames a frustum (with its thumbnail) is drawn: at most :data:`MAX_FRUSTUMS`."""
    return max(1, -(-int(n_frames) // MAX_FRUSTUMS))


#: trajectory colours of the runs (first: the run whose points are shown) and of the ground truth
RUN_COLOURS = [(230, 80, 40), (40, 120, 230), (40, 170, 90), (170, 60, 200), (200, 170, 30)]
GT_COLOUR = (30, 30, 30)


@dataclass
class PointPool:
    """Points in the reference frame, in a seeded random order.

    Attributes:
        xyz: (P,3) float32 positions; ``rgb`` (P,3) uint8; ``conf`` (P,) float32 the host's
            confidence; ``chunk`` (P,) int32 the chunk of each point.
    """

    xyz: np.ndarray
    rgb: np.ndarray
    conf: np.ndarray
    chunk: np.ndarray

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def percentile_threshold(self, percentile: float) -> float:
        """The confidence below which ``percentile`` % of the pool lies."""
        return float(np.percentile(self.conf, percentile)) if len(self) else 0.0


def visible_points(pool: PointPool, percentile: float, budget: int, chunk: int | None = None) -> np.ndarray:
    """Indices of the shown points: confidence at or above the pool's ``percentile``-th
    percentile, of ``chunk`` only when given, at most ``budget`` (the first in the pool's order)."""
    keep = pool.conf >= pool.percentile_threshold(percentile) if percentile > 0 else np.ones(len(pool), bool)
    if chunk is not None:
        keep &= pool.chunk == chunk
    return np.flatnonzero(keep)[: max(0, int(budget))]


@dataclass
class ChunkNumbers:
    """One chunk's figures: scale ratio (predicted / true path length, 1 = exact; None without
    ground truth), the chunk's ATE (RMSE of its aligned camera centres, reference units; None
    without ground truth), and the chunk's own scale (run units per chunk unit)."""

    scale_ratio: float | None
    ate: float | None
    chunk_scale: float


@dataclass
class ViewRun:
    """One run, in the reference frame (see the module docstring).

    Attributes:
        label: shown name; ``folder`` the run folder.
        centres: (N,3) camera centres; ``cam_to_world`` (N,4,4) poses.
        chunk_of: (N,) each frame's chunk; ``windows`` the chunks' frame ranges.
        fov: (N,) vertical field of view (radians) from the intrinsics; ``aspect`` (N,) width / height.
        thumbnails: frame -> (h,w,3) uint8 small image (every ``thumb_every``-th frame).
        seams: per seam ``(position (3,), median distance in reference units or None)``.
        numbers: per chunk :class:`ChunkNumbers`; ``ate`` the whole run's ATE (None without GT).
        to_reference: the Sim(3) run frame -> reference frame.
    """

    label: str
    folder: Path
    centres: np.ndarray
    cam_to_world: np.ndarray
    chunk_of: np.ndarray
    windows: list
    fov: np.ndarray
    aspect: np.ndarray
    to_reference: Sim3
    unit: str
    numbers: list[ChunkNumbers] = field(default_factory=list)
    ate: float | None = None
    seams: list = field(default_factory=list)
    thumbnails: dict = field(default_factory=dict)
    points: PointPool | None = None

    @property
    def n_chunks(self) -> int:
        return len(self.windows)


def _seams(run: RunFolder, to_ref: Sim3, centres: np.ndarray) -> list:
    """Per seam: the mean camera centre of its shared frames and its median distance (diagnostics)."""
    pairs = (((run.diagnostics or {}).get("seams") or {}).get("pairs")) or []
    out = []
    for k in range(run.n_chunks - 1):
        a = run.windows[k + 1][0]
        b = run.windows[k][1]
        rec = next((p for p in pairs if p.get("pair") == k), None)
        med = None if rec is None or rec.get("median") is None else float(rec["median"]) * to_ref.s
        out.append((centres[a:b].mean(axis=0), med))
    return out


def _numbers(run: RunFolder, est: np.ndarray, gt: np.ndarray | None) -> tuple[list[ChunkNumbers], float | None]:
    from vggt_align import evaluation

    if gt is None:
        return [ChunkNumbers(None, None, float(T.s)) for T in run.transforms], None
    ev = evaluation.evaluate_trajectory(gt, run.trajectory.poses, chunk_ranges=run.windows)
    out = []
    for k, (a, b) in enumerate(run.windows):
        d = est[a:b, :3, 3] - gt[a:b, :3, 3]
        ratio = ev["scale_ratios"][k] if k < len(ev["scale_ratios"]) else None
        out.append(ChunkNumbers(None if ratio is None else float(ratio), float(np.sqrt((d * d).sum(1).mean())),
                                float(run.transforms[k].s)))
    return out, float(ev["ate_rmse"])


def _thumbnail(chw: np.ndarray, width: int) -> np.ndarray:
    a = np.asarray(chw)
    step = max(1, int(np.ceil(a.shape[2] / width)))
    a = a[:, ::step, ::step]
    if np.issubdtype(a.dtype, np.floating):
        a = np.clip(np.rint(np.nan_to_num(a) * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a.transpose(1, 2, 0))


def _view_run(run: RunFolder, label: str, to_ref: Sim3, gt: np.ndarray | None, pool: int, thumb_every: int,
              thumb_width: int, seed: int, with_points: bool) -> ViewRun:
    from vggt_align.export.exporter import build_points

    poses = to_ref.apply_to_poses(run.trajectory.poses)
    centres = poses[:, :3, 3]
    H, W = run.pred_size
    fy = run.intrinsics[:, 1, 1]
    fov = 2.0 * np.arctan(H / (2.0 * fy))
    numbers, ate = _numbers(run, poses, gt)
    thumbs: dict = {}
    points = None
    if with_points:
        sizes = np.tile([W, H], (run.n_frames, 1))
        maps = [PixelMap.identity(W, H)] * run.n_frames
        K = export_intrinsics(run.intrinsics, run.pixel_centre, maps)

        def on_chunk(k, chunk):
            if chunk.images is None:
                return
            first = run.windows[k][0]
            for f in run.owned_frames(k):
                if f % thumb_every == 0:
                    thumbs[int(f)] = _thumbnail(chunk.images[f - first], thumb_width)

        pts = build_points(run, PointConfig(max_points=pool, seed=seed), run.trajectory.poses, K, sizes, maps,
                           tracks=False, on_chunk=on_chunk)
        order = np.random.default_rng([seed, 2024]).permutation(len(pts))
        points = PointPool(xyz=to_ref.apply(pts.xyz[order]).astype(np.float32), rgb=pts.rgb[order],
                           conf=pts.conf[order], chunk=pts.chunk[order])
    return ViewRun(label=label, folder=run.folder, centres=centres, cam_to_world=poses, chunk_of=run.owner,
                   windows=run.windows, fov=fov, aspect=np.full(run.n_frames, W / H), to_reference=to_ref,
                   unit="m" if gt is not None else run.unit.value, numbers=numbers, ate=ate,
                   seams=_seams(run, to_ref, centres), thumbnails=thumbs, points=points)


def load_view_runs(folders: Sequence[str | os.PathLike], gt: str | os.PathLike | np.ndarray | None = None,
                   labels: Sequence[str] | None = None, pool: int = 4_000_000, thumb_every: int | None = None,
                   thumb_width: int = 160, seed: int = 0) -> tuple[list[ViewRun], np.ndarray | None]:
    """The runs to show (points of the first one) and the ground-truth poses (reference frame) or None.

    :param gt: ground-truth poses (a pose file or (N,4,4)), camera-to-world.
    :param pool: the most points kept for the viewer (its sliders choose among them).
    :param thumb_every: a thumbnail every n-th frame (default :func:`frame_step`, where frustums are drawn).
    :raises RunFolderError: a run folder that cannot be read; ValueError: runs of different lengths.
    """
    from chunk_adapters.io.pose_io import read_poses
    from vggt_align import evaluation

    labels = list(labels) if labels else [Path(f).name for f in folders]
    if len(labels) != len(folders):
        raise ValueError(f"--labels: {len(labels)} labels for {len(folders)} runs")
    G = None if gt is None else (read_poses(gt) if not isinstance(gt, np.ndarray) else np.asarray(gt, np.float64))
    out: list[ViewRun] = []
    ref_centres = None if G is None else G[:, :3, 3]
    for i, folder in enumerate(folders):
        run = read_run_folder(folder)
        try:
            c = run.trajectory.poses[:, :3, 3]
            if ref_centres is not None and len(ref_centres) != len(c):
                raise ValueError(f"{folder} has {len(c)} frames, but {'--gt' if G is not None else folders[0]} has "
                                 f"{len(ref_centres)}")
            to_ref = Sim3.identity() if ref_centres is None else evaluation.align_trajectory(ref_centres, c)
            step = thumb_every or frame_step(run.n_frames)
            out.append(_view_run(run, labels[i], to_ref, G, pool, step, thumb_width, seed, with_points=i == 0))
            if ref_centres is None:
                ref_centres = c
        finally:
            run.release()
    return out, G


def frame_colours(run: ViewRun) -> np.ndarray:
    """(N,3) uint8 each frame's chunk colour."""
    return chunk_colours(run.n_chunks)[run.chunk_of]
