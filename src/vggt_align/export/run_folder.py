"""One finished run, read once into a typed object: its poses, the chunk cache they came from,
each chunk's transform into the run's frame, and the unit.

A *run folder* is either

* realign's output folder: ``camera_poses.txt`` (and ``diagnostics.json``, which names the
  chunk folder, the host, the camera height and the metric scale), or
* a host's own output folder (VGGT-Long's or DA3-Streaming's ``save_dir``):
  ``camera_poses.txt`` beside its chunk cache ``_tmp_results_unaligned/`` (kept when the
  host's config has ``delete_temp_files: False``).

The chunk cache is read through the project's reader
(:func:`~chunk_adapters.io.chunk_run.scan_chunk_run`; DA3-Streaming's pickled ``Prediction``
files through its allow-listed loader), so every file is checked as realign checks it.

Each chunk's transform ``W_k`` (chunk frame -> the run's frame, a Sim(3) in the poses' unit)
is recovered from the poses: the hosts write a frame's pose from the *last* chunk that holds
it (VGGT-Long's ``save_camera_poses``, SwiftVGGT's and DA3-Streaming's alike overwrite in
chunk order), ``T_run = W_k T_chunk`` with the rotation normalised, so the frames a chunk
*owns* give ``W_k`` exactly (:func:`~chunk_adapters.core.sim3.sim3_from_poses`).  Poses that
do not come from the cache (another run's) are refused.

The cached intrinsics follow the host's pixel convention; :attr:`RunFolder.pixel_centre` is
where the cache's own geometry puts pixel (0, 0)'s centre in that frame (the simulator:
0.5, COLMAP's convention; VGGT's geometry utilities and DA3: 0, pixel indices), measured on
chunk 0 by projecting its points with its cameras.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.sim3 import Sim3, sim3_from_poses
from chunk_adapters.core.trajectory import Trajectory, Unit
from chunk_adapters.io.chunk_io import ChunkFileError
from chunk_adapters.io.chunk_run import DEFAULT_CACHE_BYTES, ChunkRun, scan_chunk_run
from chunk_adapters.io.pose_io import read_poses

log = logging.getLogger(__name__)

__all__ = ["RunFolder", "RunFolderError", "read_run_folder", "HOST_CACHE_DIR", "POSES_FILE"]

POSES_FILE = "camera_poses.txt"
DIAGNOSTICS_FILE = "diagnostics.json"
#: the chunk cache inside a host's own output folder (VGGT-Long's ``result_unaligned_dir``)
HOST_CACHE_DIR = "_tmp_results_unaligned"
#: largest residual of a chunk's owned poses after its recovered transform, relative to the
#: chunk's extent in the run (float32 caches and 16-digit pose files stay far below it)
POSE_MATCH_TOL = 1e-4
#: the arrays a streamed export reads into memory (the rest is mapped)
EXPORT_HOT_KEYS = ("world_points", "world_points_conf")


class RunFolderError(ValueError):
    """A run folder that cannot be exported or viewed; the message names the file and the problem."""


@dataclass
class RunFolder:
    """A finished run (see the module docstring).

    Attributes:
        folder: the run folder.
        kind: 'realign' (realign's output) or 'host' (a host's own output folder).
        host: 'vggt-long', 'swiftvggt' or 'da3-streaming': whose cache and preprocessing.
        trajectory: (N,4,4) camera-to-world poses of every frame, the run's frame (chunk 0's),
            in :attr:`unit`.
        chunks: the scanned chunk cache (windows, prediction size, the chunk dicts).
        transforms: per chunk, the Sim(3) chunk frame -> run frame (run units per chunk unit).
        owner: (N,) the chunk each frame's pose was taken from (the last chunk holding it).
        intrinsics: (N,3,3) the host's pinhole matrices of each frame (its owner's), prediction
            pixels, the host's pixel convention.
        pixel_centre: (x, y) coordinate of pixel (0, 0)'s centre in the intrinsics' frame.
        metric_scale: metres per chunk-0 unit when the run was put in metres (realign's
            ``--camera-height``), else None.
        camera_height: the camera height (metres) that gave the metric scale, or None.
        diagnostics: realign's ``diagnostics.json`` (None for a host's folder).
    """

    folder: Path
    kind: str
    host: str
    trajectory: Trajectory
    chunks: ChunkRun = field(repr=False)
    transforms: list[Sim3]
    owner: np.ndarray
    intrinsics: np.ndarray
    pixel_centre: tuple[float, float]
    metric_scale: float | None = None
    camera_height: float | None = None
    diagnostics: dict | None = field(default=None, repr=False)
    pixel_centre_measured: tuple[float, float] | None = None

    @property
    def n_frames(self) -> int:
        return len(self.trajectory)

    @property
    def n_chunks(self) -> int:
        return self.chunks.n_chunks

    @property
    def unit(self) -> Unit:
        return self.trajectory.unit

    @property
    def pred_size(self) -> tuple[int, int]:
        """(height, width) of the predictions (the cached point maps), pixels."""
        return tuple(self.chunks.image_shape)

    @property
    def windows(self) -> list[tuple[int, int]]:
        return list(self.chunks.windows)

    def owned_frames(self, k: int) -> np.ndarray:
        """The frames whose pose chunk ``k`` gave (global frame numbers, increasing)."""
        return np.flatnonzero(self.owner == k)

    def chunk(self, k: int) -> ChunkPrediction:
        """Chunk ``k`` from the cache (checked by the scan; streamed chunks are read once, when asked)."""
        a, b = self.chunks.windows[k]
        try:
            return ChunkPrediction.from_vggt_long(self.chunks.storage[f"chunk_{k}"], range(a, b), validate=False)
        except (OSError, KeyError) as exc:
            raise ChunkFileError(f"chunk {k} of {self.chunks.folder} cannot be read ({exc})") from None

    def release(self) -> None:
        """Drop the chunk dicts held in memory."""
        self.chunks.release()

    def describe(self) -> dict:
        """The run's facts for an export's ``export.json`` (JSON-ready)."""
        return {"run": str(self.folder), "kind": self.kind, "host": self.host, "chunk_dir": str(self.chunks.folder),
                "n_frames": self.n_frames, "n_chunks": self.n_chunks, "prediction_hw": list(self.pred_size),
                "unit": self.unit.value, "metric_scale": self.metric_scale, "camera_height": self.camera_height,
                "pixel_centre": list(self.pixel_centre),
                "pixel_centre_measured": None if self.pixel_centre_measured is None
                else [float(v) for v in self.pixel_centre_measured]}


def _read_diagnostics(folder: Path) -> dict | None:
    path = folder / DIAGNOSTICS_FILE
    if not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RunFolderError(f"{path} cannot be read ({type(exc).__name__}: {exc})") from None
    return d if isinstance(d, dict) and "hook_stats" in d else None


def _chunk_folder(folder: Path, diag: dict | None, chunks: str | os.PathLike | None) -> Path:
    if chunks is not None:
        return Path(chunks)
    if diag is not None and diag.get("chunk_dir"):
        recorded = Path(str(diag["chunk_dir"]))
        for cand in (recorded, folder / recorded):
            if cand.is_dir():
                return cand
        raise RunFolderError(f"{folder / DIAGNOSTICS_FILE} names the chunk folder {recorded}, which does not exist "
                             f"(moved?): pass it with --chunks")
    cache = folder / HOST_CACHE_DIR
    if not cache.is_dir():
        raise RunFolderError(f"{folder} has no chunk cache ({cache} is missing; VGGT-Long deletes it unless its config "
                             f"has delete_temp_files: False) and no realign diagnostics.json naming one: pass --chunks")
    return cache


def _owners(windows: list[tuple[int, int]], n_frames: int) -> np.ndarray:
    """(N,) the last chunk holding each frame (the hosts write poses in chunk order, later ones win)."""
    owner = np.full(n_frames, -1, dtype=np.int64)
    for k, (a, b) in enumerate(windows):
        owner[a:b] = k
    return owner


def _chunk_poses(chunks: ChunkRun, k: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Chunk ``k``'s (F,4,4) camera-to-chunk poses and (F,3,3) intrinsics (or None), from the scan."""
    d = chunks.storage[f"chunk_{k}"]
    c2w = ChunkPrediction.from_vggt_long({"world_points": np.zeros((0, 1, 1, 3)), "world_points_conf":
                                          np.zeros((0, 1, 1)), "extrinsic": d["extrinsic"]}, validate=False).cam_to_world
    K = d["intrinsic"] if "intrinsic" in d else None
    return np.asarray(c2w, dtype=np.float64), None if K is None or np.asarray(K).dtype == object else np.asarray(K)


def _transforms(chunks: ChunkRun, poses: np.ndarray, owner: np.ndarray, poses_path: Path) -> list[Sim3]:
    """Each chunk's Sim(3) into the run's frame from the poses it owns (module docstring)."""
    out: list[Sim3] = []
    notes: list[int] = []
    for k, (a, b) in enumerate(chunks.windows):
        c2w, _ = _chunk_poses(chunks, k)
        own = np.flatnonzero(owner[a:b] == k)
        src, dst = c2w[own], poses[a + own]
        T, note = sim3_from_poses(src, dst)
        if note is not None and len(own) < b - a:        # owned frames too few to see the scale: all of them
            T2, note2 = sim3_from_poses(c2w, poses[a:b])
            if note2 is None:
                T = Sim3(T2.s, T.R, dst[:, :3, 3].mean(axis=0) - T2.s * T.R @ src[:, :3, 3].mean(axis=0))
                note = None
        if note is not None:
            notes.append(k)
        out.append(T)
        mapped = T.apply_to_poses(src)
        extent = max(float(np.ptp(poses[a:b, :3, 3], axis=0).max()), float(np.abs(dst[:, :3, 3]).max()), 1e-12)
        err = max(float(np.abs(mapped[:, :3, 3] - dst[:, :3, 3]).max()) / extent,
                  float(np.abs(mapped[:, :3, :3] - dst[:, :3, :3]).max()))
        if note is None and err > POSE_MATCH_TOL:
            raise RunFolderError(f"{poses_path} does not come from the chunk cache {chunks.folder}: chunk {k}'s cached "
                                 f"cameras map onto frames {a}..{b - 1} of it with a residual of {err:.2e} of the "
                                 f"chunk's extent (limit {POSE_MATCH_TOL:g}); another run's poses or cache?")
    for k in notes:                                     # a standing car: the scale from a neighbour's points
        j = next((j for j in (k - 1, k + 1) if 0 <= j < len(out) and j not in notes), None)
        if j is None:
            log.warning("chunk %d's cameras do not move and neither do its neighbours': its scale stays 1", k)
            continue
        ratio = _depth_ratio(chunks, j, k)
        a, b = chunks.windows[k]
        own = np.flatnonzero(owner[a:b] == k)
        c2w, _ = _chunk_poses(chunks, k)
        T = out[k]
        s = out[j].s * ratio
        out[k] = Sim3(s, T.R, poses[a + own, :3, 3].mean(axis=0) - s * T.R @ c2w[own, :3, 3].mean(axis=0))
        log.warning("chunk %d's cameras do not move: its scale comes from chunk %d's and the depths of their shared "
                    "frames (ratio %.4f)", k, j, ratio)
    return out


def _depth_ratio(chunks: ChunkRun, j: int, k: int) -> float:
    """Chunk-j units per chunk-k unit: the median over the shared frames' pixels (finite in both,
    positive) of the ratio of their depths in the two chunks."""
    (aj, bj), (ak, bk) = chunks.windows[j], chunks.windows[k]
    shared = range(max(aj, ak), min(bj, bk))
    ratios = []
    for name, a, frames in ((j, aj, shared), (k, ak, shared)):
        ch = ChunkPrediction.from_vggt_long(chunks.storage[f"chunk_{name}"], validate=False)
        z = []
        for f in frames:
            T = np.asarray(ch.cam_to_world[f - a], dtype=np.float64)
            P = np.asarray(ch.world_points[f - a], dtype=np.float64).reshape(-1, 3)[::7]
            z.append((P - T[:3, 3]) @ T[:3, 2])
        ratios.append(np.concatenate(z))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = ratios[0] / ratios[1]
        r = r[np.isfinite(r) & (ratios[0] > 0) & (ratios[1] > 0)]
    return float(np.median(r)) if r.size else 1.0


def _pixel_centre(chunk: ChunkPrediction, K: np.ndarray, max_pixels: int = 20000) -> tuple[float, float]:
    """Where chunk's geometry puts pixel centres: the median of (projected u - column, projected
    v - row) over the finite confident pixels of its first frame."""
    pts = np.asarray(chunk.world_points[0], dtype=np.float64)
    conf = np.asarray(chunk.conf[0], dtype=np.float64)
    H, W = conf.shape
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(pts).all(axis=-1) & np.isfinite(conf) & (conf >= np.nanmedian(conf))
    rows, cols = np.nonzero(ok)
    if rows.size == 0:
        return 0.5, 0.5
    step = max(1, rows.size // max_pixels)
    rows, cols = rows[::step], cols[::step]
    T = np.asarray(chunk.cam_to_world[0], dtype=np.float64)
    X = (pts[rows, cols] - T[:3, 3]) @ T[:3, :3]
    front = X[:, 2] > 1e-9
    if not front.any():
        return 0.5, 0.5
    X, rows, cols = X[front], rows[front], cols[front]
    u = K[0, 0] * X[:, 0] / X[:, 2] + K[0, 1] * X[:, 1] / X[:, 2] + K[0, 2]
    v = K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]
    return float(np.median(u - cols)), float(np.median(v - rows))


def _snap(v: float) -> float:
    """The pixel convention nearest to a measured offset: 0 (indices) or 0.5 (centres)."""
    return 0.0 if abs(v) <= abs(v - 0.5) else 0.5


def read_run_folder(folder: str | os.PathLike, chunks: str | os.PathLike | None = None, host: str | None = None,
                    max_cache_bytes: int = DEFAULT_CACHE_BYTES) -> RunFolder:
    """Read a run folder (see the module docstring).

    :param chunks: the chunk cache (default: the folder realign's diagnostics names, or the host's
        ``_tmp_results_unaligned/`` inside ``folder``).
    :param host: whose cache ('vggt-long', 'swiftvggt', 'da3-streaming'; default: realign's
        record, else 'vggt-long').
    :param max_cache_bytes: a cache up to this size is held in memory, a larger one streamed.
    :raises RunFolderError: no poses, no cache, poses and cache disagree (count or values).
    :raises ChunkFileError: a chunk file that realign would refuse (named).
    """
    from vggt_align.realign_hosts import HOSTS, chunk_loader

    folder = Path(folder)
    if not folder.is_dir():
        raise RunFolderError(f"run folder {folder} does not exist")
    poses_path = folder / POSES_FILE
    if not poses_path.is_file():
        raise RunFolderError(f"{folder} holds no camera poses ({POSES_FILE} missing): not a realign output folder nor "
                             f"a host's output folder")
    diag = _read_diagnostics(folder)
    host = host or (diag or {}).get("host") or "vggt-long"
    if host not in HOSTS:
        raise RunFolderError(f"host {host!r}: supported are {', '.join(HOSTS)}")
    poses = read_poses(poses_path)
    chunk_dir = _chunk_folder(folder, diag, chunks)
    overlap = (diag or {}).get("overlap")
    run = scan_chunk_run(chunk_dir, overlap, max_cache_bytes=max_cache_bytes, hot_keys=EXPORT_HOT_KEYS,
                         loader=chunk_loader(host))
    try:
        if len(poses) != run.n_frames:
            raise RunFolderError(f"{poses_path} has {len(poses)} poses, but the chunk cache {chunk_dir} holds "
                                 f"{run.n_frames} frames ({run.n_chunks} chunks): not the same run")
        owner = _owners(run.windows, run.n_frames)
        transforms = _transforms(run, poses, owner, poses_path)
        Ks = []
        for k, (a, b) in enumerate(run.windows):
            _, K = _chunk_poses(run, k)
            if K is None:
                raise RunFolderError(f"chunk file {run.files[k]} holds no intrinsics (a Pi3 cache?): the cameras "
                                     f"cannot be exported")
            Ks.append(np.asarray(K, dtype=np.float64)[owner[a:b] == k])
        intrinsics = np.concatenate(Ks, axis=0)
        measured = _pixel_centre(ChunkPrediction.from_vggt_long(run.storage["chunk_0"], validate=False),
                                 np.asarray(_chunk_poses(run, 0)[1][0], dtype=np.float64))
    except BaseException:
        run.release()
        raise
    centre = (_snap(measured[0]), _snap(measured[1]))
    if max(abs(measured[0] - centre[0]), abs(measured[1] - centre[1])) > 0.25:
        log.warning("the cache's points project %.2f / %.2f px from their pixels: pixel centres taken at %.1f / %.1f",
                    measured[0], measured[1], *centre)
    metric = (diag or {}).get("metric_scale")
    unit = Unit.METRES if metric is not None else Unit.CHUNK
    return RunFolder(folder=folder, kind="realign" if diag is not None else "host", host=host,
                     trajectory=Trajectory(poses, unit=unit), chunks=run, transforms=transforms, owner=owner,
                     intrinsics=intrinsics, pixel_centre=centre, metric_scale=None if metric is None else float(metric),
                     camera_height=(diag or {}).get("camera_height"), diagnostics=diag,
                     pixel_centre_measured=measured)
