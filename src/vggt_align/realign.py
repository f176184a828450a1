"""Re-run a host's alignment on cached chunk files, with or without SGIA, no model.

The cached files (``chunk_0.npy, chunk_1.npy, ...`` in VGGT-Long's format) are only read,
each once: held in memory when the folder fits ``max_cache_bytes``, else streamed (see
:mod:`chunk_adapters.io.chunk_run`).  The overlap is read from the cache (the cached input
images repeat across neighbouring chunks); a given ``overlap`` is checked against it.  The
host is VGGT-Long (its in-tree loop: confidence-weighted Huber IRLS) or SwiftVGGT (its
in-tree loop: masked Umeyama on depth, model outputs formed from the chunk files), see
:mod:`vggt_align.realign_hosts`.  Outputs go to ``out_dir``, each written atomically:

* ``camera_poses.txt``: one camera-to-world pose per frame in the host's own layout
  (VGGT-Long: 16 numbers, the 4x4; SwiftVGGT: 12 numbers, the 3x4),
* ``poses_kitti.txt``: the same poses, 12 numbers per frame (KITTI's layout),
* ``intrinsic.txt``: the host's ``fx fy cx cy`` per frame,
* ``diagnostics.json``: the run (chunk size, overlap and where it came from, reads per
  chunk file), the host and its options, one record per pair (pair, s_host, s_final,
  source, alpha, host_method, ...), the hook-fallback counts (``hook_stats``), the
  pairs whose host alignment fell back (``host_fallbacks``), the point clouds (``pcd``) and
  the seam consistency per pair (``seams``, :mod:`vggt_align.dense.seams`),
* the host's point clouds (unless ``pcd=False``; :mod:`vggt_align.dense.outputs`): VGGT-Long's
  ``pcd/{i}_pcd.ply``, ``pcd/combined_pcd.ply`` and ``camera_poses.ply``, or SwiftVGGT's
  ``points_3d.ply``, and ``seams.npz`` (the sampled seam points).

Faults degrade, they do not abort: a VGGT-Long pair whose point maps cannot be aligned
(no usable pixel, a chunk file that vanished during the run) is aligned on the overlap
frames' camera poses (``host_method`` 'camera poses', see
:func:`~chunk_adapters.core.sim3.sim3_from_poses`); a failing plugin falls back to the
host's transform.  Each is logged, counted in ``diagnostics.json`` and printed by the CLI.
Refused up front, with a message naming the file and the problem: a chunk file that is
missing, truncated, malformed (shapes, dtypes, negative confidences) or has non-finite /
non-rigid camera poses; a folder that mixes runs (point-map size, intrinsics, confidence
scale or overlap differ from chunk_0's); an ``overlap`` the cache contradicts.
"""

from __future__ import annotations

import gc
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

from chunk_adapters.align.irls_split import release_workspace
from chunk_adapters.core.trajectory import Trajectory
from chunk_adapters.io.atomic import atomic_write_json
from chunk_adapters.io.chunk_run import DEFAULT_CACHE_BYTES, HOT_KEYS, SWIFT_HOT_KEYS, ChunkRun, scan_chunk_run
from chunk_adapters.io.pose_io import write_intrinsics, write_poses
from vggt_align.dense.host_rules import point_rule
from vggt_align.dense.outputs import DenseOutputs
from vggt_align.realign_hosts import HOSTS, HostOptions, HostRun, PluginSession, ProgressPlugin, chunk_loader, run_host

log = logging.getLogger(__name__)

__all__ = ["RealignResult", "realign", "infer_chunking", "scan_chunk_run", "ProgressPlugin", "HostOptions", "HOSTS"]


def infer_chunking(chunk_dir: str | os.PathLike, overlap: int | None = None
                   ) -> tuple[int, int, int, list[tuple[int, int]]]:
    """(chunk_size, n_chunks, n_frames, windows) of a cached run (see :func:`scan_chunk_run`).

    :param overlap: the expected overlap, or None to read it from the cached images.
    :raises ChunkFileError: on a missing, truncated, inconsistent or foreign chunk file.
    :raises ValueError: when ``overlap`` is not in [1, chunk_size) or contradicts the cache.
    """
    run = scan_chunk_run(chunk_dir, overlap, max_cache_bytes=0)
    return run.chunk_size, run.n_chunks, run.n_frames, run.windows


@dataclass
class RealignResult:
    """What :func:`realign` wrote, and the run's facts.

    Attributes:
        trajectory: camera-to-world poses, chunk 0's frame (metres with ``camera_height``).
        pairs: one record per pair (:meth:`~chunk_adapters.core.records.PairRecord.to_dict`).
        loops: one record per loop edge, same layout (``--loops``).
        stats: hook calls, fallbacks per hook and the fallback events.
    """

    out_dir: Path
    trajectory: Trajectory
    chunk_windows: list
    pairs: list = field(default_factory=list)
    loops: list = field(default_factory=list)
    seconds: float = 0.0
    metric_scale: float | None = None
    stats: dict = field(default_factory=dict)
    host: str = "vggt-long"
    overlap: int | None = None
    overlap_source: str | None = None  # 'images', 'given' or 'single chunk'
    chunk_reads: list = field(default_factory=list)     # reads per chunk file
    dense: dict = field(default_factory=dict)           # diagnostics' 'pcd' and 'seams'
    loop_graph: dict | None = None                      # which loop pose graph ran (Ledger.loop_graph)

    @property
    def poses(self) -> np.ndarray:
        """(N,4,4) camera-to-world poses (:attr:`trajectory`'s)."""
        return self.trajectory.poses

    @property
    def host_fallbacks(self) -> list[dict]:
        """The pairs the host aligned otherwise than by its own rule (``host_method`` camera
        poses / identity), with the reason."""
        return [{"pair": p["pair"], "method": p["host_method"], "reason": p["host_note"]} for p in self.pairs
                if p.get("host_note")]

    @property
    def n_hook_fallbacks(self) -> int:
        return int(sum(self.stats.get("fallbacks", {}).values()))

    @property
    def n_sgia_fallbacks(self) -> int:
        """Pairs where SGIA kept the host's scale: no usable invariant, or SGIA failed (in global
        mode a pair without its own invariant is usually bridged by the solve, which changes its scale)."""
        return sum(1 for p in self.pairs if p.get("sgia") is not None and p["s_final"] == p["s_host"]
                   and p["sgia"].get("source") in ("fallback", "error"))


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


def _check_alpha(alpha, sgia: bool, sgia_options: dict | None) -> None:
    """Refuse ``alpha`` where nothing reads it: it is the pairwise rule's blend weight
    (``mode='sequential'``); the global and online solves weigh the host's scales themselves."""
    if alpha is None:
        return
    if not sgia:
        raise ValueError("--alpha needs --sgia (it is SGIA's blend weight)")
    from sgia_plugin.config import SGIAConfig

    mode = (sgia_options or {}).get("mode") or SGIAConfig.mode
    if mode != "sequential":
        raise ValueError(f"--alpha {alpha:g} has no effect in SGIA's {mode} mode (its solve weighs the host's "
                         f"scales and the invariants by their estimated noise); alpha is the pairwise rule's blend "
                         f"weight: add --sgia-mode sequential")


def _check_arguments(overlap, alpha, camera_height, sgia) -> None:
    if camera_height is not None and (isinstance(camera_height, bool) or not np.isfinite(camera_height)
                                      or camera_height <= 0):
        raise ValueError(f"--camera-height must be a positive number of metres, got {camera_height}")
    if alpha is not None and not (0.0 <= alpha <= 1.0):
        raise ValueError(f"--alpha must be in [0, 1], got {alpha}")
    if camera_height is not None and not sgia:
        raise ValueError("--camera-height needs --sgia (the metric scale comes from the ground height)")
    if overlap is not None and (isinstance(overlap, bool) or not isinstance(overlap, (int, np.integer))):
        raise ValueError(f"--overlap must be an integer, got {overlap!r}")


def realign(chunk_dir: str | os.PathLike, out_dir: str | os.PathLike, overlap: int | None = None,
            sgia: bool = False, se3: bool = False, alpha: float | None = None, camera_height: float | None = None,
            seed: int = 0, sgia_options: dict | None = None, progress_every: int = 10,
            plugins: Sequence[Any] = (), host: str = "vggt-long",
            host_options: HostOptions | dict | None = None,
            max_cache_bytes: int = DEFAULT_CACHE_BYTES, pcd: bool = True, pcd_sample_ratio: float | None = None,
            pcd_conf_coef: float | None = None, pcd_every_chunk: bool = False) -> RealignResult:
    """Align cached chunks (no model) with ``host``'s rule and write the output files.

    :param chunk_dir: folder with VGGT-Long chunk files (read only).
    :param out_dir: output folder; not ``chunk_dir``, and not a folder holding a
        ``camera_poses.txt`` that realign did not write (the host's own result).
    :param overlap: the run's overlap in frames; None reads it from the cached images.
        When given it must match them (where the images cannot tell, it is used as given).
    :param sgia: install the SGIA plugin (scale from scene invariants).
    :param se3: VGGT-Long alignment in SE(3) (``using_sim3: False``; same as
        ``host_options.using_sim3 = False``).
    :param alpha: SGIA's blend weight of the pairwise rule (1 = pure invariant scale); only
        with ``sgia`` and ``sgia_options={"mode": "sequential"}`` (the other modes ignore it, so
        it is refused there).
    :param camera_height: known camera height in metres: output in metres (needs ``sgia``).
    :param plugins: more ``vggt_align`` plugin objects to attach for the run (registered
        before SGIA; pluggy asks the last registered first, so SGIA answers first).
    :param host: 'vggt-long' (default), 'swiftvggt' or 'da3-streaming' (its pickled
        ``Prediction`` chunk files): whose alignment rule to run.
    :param host_options: :class:`HostOptions` (or its fields as a dict).
    :param max_cache_bytes: keep the chunk dicts in memory when the files total at most this;
        above it the run is streamed (three chunks in memory, the next one read ahead); either
        way each file is read once (``max_cache_bytes=0``: the former scan-then-re-read mode,
        each file read twice).
    :param pcd: write the host's point clouds (as the host does by default).
    :param pcd_sample_ratio, pcd_conf_coef: the host's point rule's sample ratio and
        confidence factor (None: the host's, VGGT-Long 0.015 / 0.75, SwiftVGGT 0.15 / 0.75).
    :param pcd_every_chunk: VGGT-Long: chunk i to ``pcd/{i}_pcd.ply``, every chunk once (the
        host's own loop writes chunk 0 twice and the last chunk never; that is the default).
    :raises ChunkFileError: a missing, truncated, malformed or foreign chunk file (named).
    :raises ValueError: a bad argument, overlap or output folder (named, with the value).
    """
    chunk_dir = Path(chunk_dir)
    out_dir = Path(out_dir)
    _check_arguments(overlap, alpha, camera_height, sgia)
    _check_alpha(alpha, sgia, sgia_options)
    if isinstance(host_options, dict):
        host_options = HostOptions(**host_options)
    options = host_options or HostOptions()
    if se3:
        options = HostOptions(**{**options.to_dict(), "using_sim3": False})
    options.check(host)
    point_rule(host, pcd_sample_ratio, pcd_conf_coef)  # a bad ratio or factor fails before any work
    run = scan_chunk_run(chunk_dir, None if overlap is None else int(overlap), max_cache_bytes=max_cache_bytes,
                         hot_keys=SWIFT_HOT_KEYS if host == "swiftvggt" else HOT_KEYS, loader=chunk_loader(host))
    _check_out_dir(chunk_dir, out_dir)
    sgia_kwargs = None
    if sgia:
        sgia_kwargs = dict(sgia_options or {})
        if alpha is not None:
            sgia_kwargs["alpha"] = alpha
        if camera_height is not None:
            sgia_kwargs["camera_height"] = camera_height
        sgia_kwargs.setdefault("seed", seed)
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    finished = False
    t0 = time.perf_counter()
    # the host loop writes its own files as the host does; they go to a private folder, so
    # out_dir only ever gets realign's files (taken from the pipeline, not from those files)
    work_dir = Path(tempfile.mkdtemp(prefix=".realign-", dir=out_dir))
    dense = None
    try:
        dense = DenseOutputs(host, run, work_dir, pcd=pcd, sample_ratio=pcd_sample_ratio, conf_coef=pcd_conf_coef,
                             seed=seed, every_chunk=pcd_every_chunk)
        session = PluginSession(n_pairs=run.n_chunks - 1, plugins=[*plugins, *dense.plugins],
                                sgia_options=sgia_kwargs, progress_every=progress_every)
        host_run = run_host(host, run, work_dir, options, session, seed=seed)
        run.raise_deferred()   # a streamed chunk that failed its checks refuses the run, as the scan would have
        result = _write_outputs(run, out_dir, host, options, session, host_run, camera_height, t0, dense)
        finished = True
        return result
    finally:
        if dense is not None:
            dense.recorder.finish()    # a run that failed leaves no seam thread behind
        shutil.rmtree(work_dir, ignore_errors=True)
        if created and not finished:
            _remove_if_empty(out_dir)  # a refused run leaves no (empty) output folder it made
        # The chunks held in memory (up to max_cache_bytes) go now: the host objects that
        # referred to them form reference cycles (patched lists point back to the pipeline),
        # which Python would free only at some later garbage collection; a caller running
        # realign in a loop would hold one run's chunks per call until then.
        run.release()
        release_workspace()            # the alignment's reused buffers (~75 MB at 154x518)
        gc.collect()


def _remove_if_empty(folder: Path) -> None:
    try:
        folder.rmdir()
    except OSError:
        pass


def _write_outputs(run: ChunkRun, out_dir: Path, host: str, options: HostOptions, session: PluginSession,
                   host_run: HostRun, camera_height: float | None, t0: float,
                   dense: DenseOutputs | None = None) -> RealignResult:
    ledger = session.ledger
    stats = ledger.stats_dict()
    pairs = [rec.to_dict() for rec in ledger.pair_list()]
    loops = [rec.to_dict() for rec in ledger.loop_list()]
    trajectory = host_run.trajectory
    metric = None
    if camera_height is not None:
        metric = session.metric_scale
        if metric is None:
            log.warning("camera height given but chunk 0 has no ground invariant: output stays in chunk-0 units")
        else:
            trajectory = trajectory.to_metric(metric)
    n_frames = run.n_frames
    poses = trajectory.poses
    if poses.shape[0] != n_frames or not np.all(np.isfinite(poses)):  # the loop guarantees it; never write less
        raise RuntimeError(f"realign produced {int(np.isfinite(poses).all(axis=(1, 2)).sum())} finite poses for "
                           f"{n_frames} frames; nothing written")
    write_poses(out_dir / "camera_poses.txt", poses, fmt=host_run.pose_layout)
    write_poses(out_dir / "poses_kitti.txt", poses, fmt="kitti")
    if host_run.intrinsics is not None:
        write_intrinsics(out_dir / "intrinsic.txt", host_run.intrinsics)
    dense_info = {} if dense is None else dense.write(host_run, out_dir, metric, trajectory.unit.value)
    seconds = time.perf_counter() - t0
    result = RealignResult(out_dir=out_dir, trajectory=trajectory, chunk_windows=run.windows, pairs=pairs,
                           loops=loops, seconds=seconds, metric_scale=metric, stats=stats, host=host,
                           overlap=run.overlap, overlap_source=run.overlap_source, chunk_reads=list(run.reads),
                           loop_graph=None if ledger.loop_graph is None else dict(ledger.loop_graph))
    sgia = session.sgia_options is not None
    if result.n_hook_fallbacks or result.host_fallbacks or (sgia and result.n_sgia_fallbacks):
        log.warning("realign: %d hook fallbacks (%s); host alignment fell back on %d of %d pairs%s",
                    result.n_hook_fallbacks, ledger.summary(), len(result.host_fallbacks), len(pairs),
                    f"; SGIA kept the host's scale on {result.n_sgia_fallbacks} pairs" if sgia else "")
    atomic_write_json(out_dir / "diagnostics.json", {
        **run.summary(), "host": host, "host_options": options.to_dict(), "sgia": sgia,
        "se3": not options.using_sim3, "alpha": (session.sgia_options or {}).get("alpha"),
        "camera_height": camera_height, "metric_scale": metric, "seconds": seconds, "hook_stats": stats,
        "host_fallbacks": result.host_fallbacks, "sgia_global": session.sgia_global, "pairs": pairs, "loops": loops,
        "loop_graph": result.loop_graph, "sgia_loop_lock": session.sgia_loop_lock, **dense_info,
    })
    result.dense = dense_info
    return result
