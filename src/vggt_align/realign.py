"""Re-run VGGT-Long-style alignment on cached chunk files, with or without SGIA, no model.

The cached files (``chunk_0.npy, chunk_1.npy, ...`` in VGGT-Long's format) are only read;
outputs go to ``out_dir``, each written atomically:

* ``camera_poses.txt``: one camera-to-world 4x4 per frame, 16 numbers (VGGT-Long's layout),
* ``poses_kitti.txt``: the same poses, 12 numbers per frame (KITTI's layout),
* ``diagnostics.json``: one record per pair (pair, s_host, s_final, source, alpha,
  host_method, ...), the hook-fallback counts (``hook_stats``), the pairs whose host
  alignment fell back (``host_fallbacks``) and the settings.

Faults degrade, they do not abort: a pair whose point maps cannot be aligned (no usable
pixel, a chunk file that vanished during the run) is aligned on the overlap frames'
camera poses (``host_method`` 'camera poses', see
:func:`~chunk_adapters.core.sim3.align_poses`); a failing plugin falls back to the host's
transform.  Each is logged, counted in ``diagnostics.json`` and printed by the CLI.  A
chunk file that is missing, truncated, malformed (shapes, dtypes, negative confidences)
or has non-finite / non-rigid camera poses is refused up front with a message naming the
file and the field (no trajectory could be made for its frames).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from chunk_adapters.hosts import registry as manager
from chunk_adapters.io.atomic import atomic_write, atomic_write_json
from chunk_adapters.io.chunk_io import ChunkFileError, list_chunk_files, load_chunk_file
from chunk_adapters.core.hookspecs import hookimpl
from chunk_adapters.io.pose_io import write_poses
from chunk_adapters.core.prediction import ChunkPrediction, ChunkValidationError
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.core.chunking import chunk_windows
from chunk_adapters.loops.vggt_long import VGGT_Long, default_config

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
        try:
            # shapes, dtypes, confidences >= 0, finite rigid poses; NaN points or zero
            # confidences are accepted (the pair falls back to the camera poses)
            chunk = ChunkPrediction.from_vggt_long(d, validate=False)
            chunk.validate(require_usable=False)
        except ChunkValidationError as exc:
            raise ChunkFileError(f"chunk file {p}: {exc}") from None
        counts.append(chunk.num_frames)
    chunk_size = counts[0]
    if chunk_size < 2:
        raise ChunkFileError(f"chunk file {files[0]} has {chunk_size} frame: a chunk needs at least 2 frames "
                             f"(pairs are aligned on an overlap of >= 1 frame, fewer than the chunk size)")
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
    stats: dict = field(default_factory=dict)          # hook calls / fallbacks / events
    host_fallbacks: list = field(default_factory=list)  # pairs aligned on camera poses (see module doc)

    @property
    def n_hook_fallbacks(self) -> int:
        return int(sum(self.stats.get("fallbacks", {}).values()))

    @property
    def n_sgia_fallbacks(self) -> int:
        """Pairs where SGIA fell back and the host's scale was kept (in global mode a pair
        without its own invariant is usually bridged by the solve, which changes its scale)."""
        return sum(1 for p in self.pairs
                   if str(p.get("source", "")).startswith("fallback") and p.get("s_final") == p.get("s_host"))


def _check_out_dir(chunk_dir: Path, out_dir: Path) -> None:
    """Refuse an output folder where realign would overwrite input or a result it did not write."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out {out_dir} exists and is not a folder")
    if out_dir.resolve() == chunk_dir.resolve():
        raise ValueError(f"--out {out_dir} is the chunk folder: realign never writes into its input; "
                         f"choose another output folder")
    if any(out_dir.glob("chunk_*.npy")):
        raise ValueError(f"--out {out_dir} holds chunk files (another run's cache?): choose another output folder")
    poses = out_dir / "camera_poses.txt"
    if poses.exists():
        ours = False
        try:
            ours = "hook_stats" in json.loads((out_dir / "diagnostics.json").read_text())
        except (OSError, ValueError, TypeError):
            ours = False
        if not ours:
            raise ValueError(f"--out {out_dir} already holds a camera_poses.txt that realign did not write (no "
                             f"realign diagnostics.json beside it; the host's own result?); choose another output "
                             f"folder or move that file away")


def realign(chunk_dir: str | os.PathLike, out_dir: str | os.PathLike, overlap: int = 30, sgia: bool = False,
            se3: bool = False, alpha: float | None = None, camera_height: float | None = None, seed: int = 0,
            sgia_options: dict | None = None, progress_every: int = 10,
            plugins: Sequence[Any] = ()) -> RealignResult:
    """Align cached chunks (no model) and write the three output files.

    :param chunk_dir: folder with VGGT-Long chunk files (read only).
    :param out_dir: output folder; not ``chunk_dir``, and not a folder holding a
        ``camera_poses.txt`` that realign did not write (the host's own result).
    :param sgia: install the SGIA plugin (scale from scene invariants).
    :param se3: host alignment in SE(3) (VGGT-Long's ``using_sim3: False``).
    :param alpha: SGIA blending weight (1 = pure invariant scale).
    :param camera_height: known camera height in metres: output in metres (needs ``sgia``).
    :param plugins: more ``vggt_align`` plugin objects to attach for the run (registered
        before SGIA; pluggy asks the last registered first, so SGIA answers first).
    :raises ChunkFileError: a missing, truncated or malformed chunk file (named).
    :raises ValueError: a bad argument or output folder (named, with the value).
    """
    chunk_dir = Path(chunk_dir)
    out_dir = Path(out_dir)
    if camera_height is not None and (isinstance(camera_height, bool) or not np.isfinite(camera_height)
                                      or camera_height <= 0):
        raise ValueError(f"--camera-height must be a positive number of metres, got {camera_height}")
    if alpha is not None and not (0.0 <= alpha <= 1.0):
        raise ValueError(f"--alpha must be in [0, 1], got {alpha}")
    if camera_height is not None and not sgia:
        raise ValueError("--camera-height needs --sgia (the metric scale comes from the ground height)")
    if isinstance(overlap, bool) or not isinstance(overlap, (int, np.integer)):
        raise ValueError(f"--overlap must be an integer, got {overlap!r}")
    chunk_size, n_chunks, n_frames, windows = infer_chunking(chunk_dir, int(overlap))
    _check_out_dir(chunk_dir, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # the loop's own outputs go to a private folder: out_dir only ever gets realign's files
    work_dir = Path(tempfile.mkdtemp(prefix=".realign-", dir=out_dir))
    try:
        return _run(chunk_dir, out_dir, work_dir, int(overlap), sgia, se3, alpha, camera_height, seed, sgia_options,
                    progress_every, plugins, chunk_size, n_chunks, n_frames, windows, t0)
    finally:
        shutil.rmtree(work_dir, ignore_errors=True)


def _run(chunk_dir, out_dir, work_dir, overlap, sgia, se3, alpha, camera_height, seed, sgia_options, progress_every,
         plugins, chunk_size, n_chunks, n_frames, windows, t0) -> RealignResult:
    pipeline = VGGT_Long(None, work_dir, default_config(chunk_size, overlap, using_sim3=not se3), model=None,
                         img_list=[f"{i:06d}.png" for i in range(n_frames)], unaligned_dir=chunk_dir,
                         align_fallback=True)
    progress = ProgressPlugin(max(n_chunks - 1, 1), every=progress_every)
    plugin = None
    extra = list(plugins or ())
    att = manager.attach(pipeline, progress, name="progress")
    try:
        for i, p in enumerate(extra):
            manager.attach(pipeline, p)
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
        host_fallbacks = [dict(f) for f in pipeline.align_fallbacks]
        pairs = _pair_records(att.adapter.pair_records, plugin, host_fallbacks, att.stats.events, sgia)
        stats = att.stats.to_dict()
        sgia_global = getattr(plugin, "global_diagnostics", None) if plugin is not None else None
    finally:
        if plugin is not None:
            plugin.uninstall()
        for p in extra:
            manager.detach(pipeline, p)
        manager.detach(pipeline, progress)
    poses = pipeline.camera_poses()
    intrinsics = work_dir / "intrinsic.txt"
    metric = None
    if plugin is not None and camera_height is not None:
        metric = plugin.metric_scale()
        if metric is None:
            log.warning("camera height given but chunk 0 has no ground invariant: output stays in chunk-0 units")
        else:
            poses = Sim3(metric).apply_to_poses(poses)
    if poses.shape[0] != n_frames or not np.all(np.isfinite(poses)):  # the loop guarantees it; never write less
        raise RuntimeError(f"realign produced {int(np.isfinite(poses).all(axis=(1, 2)).sum())} finite poses for "
                           f"{n_frames} frames; nothing written")
    write_poses(out_dir / "camera_poses.txt", poses, fmt="vggt_long")
    write_poses(out_dir / "poses_kitti.txt", poses, fmt="kitti")
    if intrinsics.is_file():
        text = intrinsics.read_text()
        atomic_write(out_dir / "intrinsic.txt", lambda f: f.write(text), mode="w")
    seconds = time.perf_counter() - t0
    result = RealignResult(out_dir=out_dir, poses=poses, chunk_windows=windows, pairs=pairs, seconds=seconds,
                           metric_scale=metric, stats=stats, host_fallbacks=host_fallbacks)
    if result.n_hook_fallbacks or host_fallbacks or (sgia and result.n_sgia_fallbacks):
        log.warning("realign: %d hook fallbacks (%s); host alignment fell back on %d of %d pairs%s",
                    result.n_hook_fallbacks, manager.HookStats(**stats).summary(), len(host_fallbacks),
                    len(pairs), f"; SGIA kept the host's scale on {result.n_sgia_fallbacks} pairs" if sgia else "")
    atomic_write_json(out_dir / "diagnostics.json", {
        "chunk_dir": str(chunk_dir), "chunk_size": chunk_size, "overlap": overlap, "n_chunks": n_chunks,
        "n_frames": n_frames, "sgia": sgia, "se3": se3, "alpha": alpha, "camera_height": camera_height,
        "metric_scale": metric, "seconds": seconds, "hook_stats": stats, "host_fallbacks": host_fallbacks,
        "sgia_global": sgia_global, "pairs": pairs,
    })
    return result


def _pair_records(host_records: list[dict], plugin: Any, host_fallbacks: list[dict] = (),
                  hook_events: list[dict] = (), sgia: bool = False) -> list[dict]:
    by_pair = {}
    for d in getattr(plugin, "diagnostics", None) or []:
        if isinstance(d, dict) and "pair" in d:
            by_pair[int(d["pair"])] = d
    host_fb = {int(f["pair"]): f for f in host_fallbacks}
    events: dict[int, list[str]] = {}
    for e in hook_events:
        if e.get("hook") == "post_irls_alignment" and e.get("index") is not None:
            events.setdefault(int(e["index"]), []).append(str(e.get("reason")))
    out = []
    for rec in host_records:
        pair = rec["pair"]
        fb = host_fb.get(pair)
        r = {"pair": pair, "s_host": rec["s_host"], "s_final": rec["s_final"],
             "source": "host", "alpha": 0.0, "host_method": "irls" if fb is None else fb["method"],
             "host_fallback_reason": None if fb is None else fb["reason"]}
        extra = by_pair.get(pair)
        if extra is not None:
            for k, v in extra.items():
                if k not in ("pair", "s_final", "s_host"):
                    r[k] = v
            if not rec["replaced"] and not str(r.get("source", "")).startswith("fallback"):
                r["source"] = "host"
        elif sgia and pair in events:  # SGIA was not consulted (e.g. unreadable chunk data)
            r["source"] = "fallback:" + "; ".join(events[pair])
            r["reason"] = "; ".join(events[pair])
        if pair in events:
            r["hook_fallbacks"] = events[pair]
        out.append(r)
    return out
