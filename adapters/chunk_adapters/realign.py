"""Re-run VGGT-Long-style alignment on cached chunk files, with or without SGIA, no model.

The cached files (``chunk_0.npy, chunk_1.npy, ...`` in VGGT-Long's format) are only read;
outputs go to ``out_dir``, each written atomically:

* ``camera_poses.txt``: one camera-to-world 4x4 per frame, 16 numbers (VGGT-Long's layout),
* ``poses_kitti.txt``: the same poses, 12 numbers per frame (KITTI's layout),
* ``diagnostics.json``: one record per pair (pair, s_host, s_final, source, alpha, ...),
  the hook-fallback counts and the settings.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import manager
from .atomic import atomic_write_json
from .chunk_io import ChunkFileError, list_chunk_files, load_chunk_file
from .hookspecs import hookimpl
from .pose_io import write_poses
from .sim3 import Sim3
from .simulate import chunk_windows
from .vggt_long_loop import VGGT_Long, default_config

log = logging.getLogger(__name__)

__all__ = ["RealignResult", "realign", "infer_chunking", "ProgressPlugin"]


class ProgressPlugin:
    """Logs alignment progress every ``every`` pairs; a hook wrapper, so it sees every pair
    whatever the other plugins answer, and never changes a result."""

    def __init__(self, total_pairs: int, every: int = 1):
        self.total = total_pairs
        self.every = max(1, every)
        self.t0 = time.perf_counter()

    @hookimpl(wrapper=True)
    def post_irls_alignment(self, pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):
        result = yield
        done = pair_index + 1
        if done % self.every == 0 or done == self.total:
            log.info("aligned pair %d/%d (s_host=%.4f, %.1f s)", done, self.total, alignment.s,
                     time.perf_counter() - self.t0)
        return result


def infer_chunking(chunk_dir: str | os.PathLike, overlap: int) -> tuple[int, int, int, list[tuple[int, int]]]:
    """(chunk_size, n_chunks, n_frames, windows) of a cached run.

    The chunk size is chunk_0's frame count; every file's frame count must match
    VGGT-Long's chunking for that size and ``overlap``.

    :raises ChunkFileError: on a missing, truncated or inconsistent chunk file.
    :raises ValueError: when ``overlap`` is not in [1, chunk_size).
    """
    files = list_chunk_files(chunk_dir)
    counts = []
    for p in files:
        d = load_chunk_file(p)
        counts.append(int(np.asarray(d["world_points"]).shape[0]))
    chunk_size = counts[0]
    if overlap < 1 or overlap >= chunk_size:
        raise ValueError(f"--overlap {overlap} must be in [1, chunk size {chunk_size}) (chunk size from chunk_0.npy)")
    n = len(files)
    step = chunk_size - overlap
    n_frames = (n - 1) * step + counts[-1] if n > 1 else counts[0]
    windows = chunk_windows(n_frames, chunk_size, overlap)
    if len(windows) != n or any(b - a != c for (a, b), c in zip(windows, counts)):
        raise ChunkFileError(
            f"chunk files in {chunk_dir} have frame counts {counts[:6]}{'...' if n > 6 else ''}, which do not match "
            f"VGGT-Long chunking with chunk size {chunk_size} and overlap {overlap}"
        )
    return chunk_size, n, n_frames, windows


@dataclass
class RealignResult:
    out_dir: Path
    poses: np.ndarray                  # (N,4,4) camera-to-world, chunk-0 frame (metres with camera_height)
    chunk_windows: list
    pairs: list = field(default_factory=list)
    seconds: float = 0.0
    metric_scale: float | None = None
    stats: dict = field(default_factory=dict)


def realign(chunk_dir: str | os.PathLike, out_dir: str | os.PathLike, overlap: int = 30, sgia: bool = False,
            se3: bool = False, alpha: float | None = None, camera_height: float | None = None, seed: int = 0,
            sgia_options: dict | None = None, progress_every: int = 10) -> RealignResult:
    """Align cached chunks (no model) and write the three output files.

    :param chunk_dir: folder with VGGT-Long chunk files (read only).
    :param out_dir: output folder (may not be ``chunk_dir``'s files; nothing there is overwritten).
    :param sgia: install the SGIA plugin (scale from scene invariants).
    :param se3: host alignment in SE(3) (VGGT-Long's ``using_sim3: False``).
    :param alpha: SGIA blending weight (1 = pure invariant scale).
    :param camera_height: known camera height in metres: output in metres (needs ``sgia``).
    """
    chunk_dir = Path(chunk_dir)
    out_dir = Path(out_dir)
    if camera_height is not None and (not np.isfinite(camera_height) or camera_height <= 0):
        raise ValueError(f"--camera-height must be a positive number of metres, got {camera_height}")
    if alpha is not None and not (0.0 <= alpha <= 1.0):
        raise ValueError(f"--alpha must be in [0, 1], got {alpha}")
    if camera_height is not None and not sgia:
        raise ValueError("--camera-height needs --sgia (the metric scale comes from the ground height)")
    chunk_size, n_chunks, n_frames, windows = infer_chunking(chunk_dir, overlap)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pipeline = VGGT_Long(None, out_dir, default_config(chunk_size, overlap, using_sim3=not se3), model=None,
                         img_list=[f"{i:06d}.png" for i in range(n_frames)], unaligned_dir=chunk_dir)
    progress = ProgressPlugin(max(n_chunks - 1, 1), every=progress_every)
    plugin = None
    att = manager.attach(pipeline, progress, name="progress")
    try:
        if sgia:
            try:
                import sgia_plugin
            except ImportError as exc:  # pragma: no cover - the distribution ships it
                raise RuntimeError(f"--sgia needs the sgia_plugin package ({exc})") from None
            options = dict(sgia_options or {})
            if alpha is not None:
                options["alpha"] = alpha
            if camera_height is not None:
                options["camera_height"] = camera_height
            options.setdefault("seed", seed)
            plugin = sgia_plugin.install(pipeline, **options)
        pipeline.run()
        pairs = _pair_records(att.adapter.pair_records, plugin)
        stats = {"calls": dict(att.stats.calls), "fallbacks": dict(att.stats.fallbacks), "events": list(att.stats.events)}
    finally:
        if plugin is not None:
            plugin.uninstall()
        manager.detach(pipeline, progress)
    poses = pipeline.camera_poses()
    metric = None
    if plugin is not None and camera_height is not None:
        metric = plugin.metric_scale()
        if metric is None:
            log.warning("camera height given but chunk 0 has no ground invariant: output stays in chunk-0 units")
        else:
            poses = Sim3(metric).apply_to_poses(poses)
    write_poses(out_dir / "camera_poses.txt", poses, fmt="vggt_long")
    write_poses(out_dir / "poses_kitti.txt", poses, fmt="kitti")
    seconds = time.perf_counter() - t0
    fallbacks = sum(stats["fallbacks"].values())
    if fallbacks:
        log.warning("%d hook fallbacks to the host's result: %s", fallbacks, att.stats.summary())
    atomic_write_json(out_dir / "diagnostics.json", {
        "chunk_dir": str(chunk_dir), "chunk_size": chunk_size, "overlap": overlap, "n_chunks": n_chunks,
        "n_frames": n_frames, "sgia": sgia, "se3": se3, "alpha": alpha, "camera_height": camera_height,
        "metric_scale": metric, "seconds": seconds, "hook_stats": stats, "pairs": pairs,
    })
    return RealignResult(out_dir=out_dir, poses=poses, chunk_windows=windows, pairs=pairs, seconds=seconds,
                         metric_scale=metric, stats=stats)


def _pair_records(host_records: list[dict], plugin: Any) -> list[dict]:
    by_pair = {}
    for d in getattr(plugin, "diagnostics", None) or []:
        if isinstance(d, dict) and "pair" in d:
            by_pair[int(d["pair"])] = d
    out = []
    for rec in host_records:
        r = {"pair": rec["pair"], "s_host": rec["s_host"], "s_final": rec["s_final"],
             "source": "host", "alpha": 0.0}
        extra = by_pair.get(rec["pair"])
        if extra is not None:
            for k, v in extra.items():
                if k not in ("pair", "s_final", "s_host"):
                    r[k] = v
            if not rec["replaced"] and not str(r.get("source", "")).startswith("fallback"):
                r["source"] = "host"
        out.append(r)
    return out
