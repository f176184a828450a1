"""realign's per-host runners: each runs one in-tree host loop on a scanned chunk folder.

A runner takes the :class:`~chunk_adapters.io.chunk_run.ChunkRun` (every chunk file already
read once and checked), a private work folder, the host's :class:`HostOptions` and a
:class:`PluginSession` (which attaches the progress logger, the caller's plugins and SGIA
to the pipeline for the run), and returns a :class:`HostRun`.  Adding a host, or a step to
one host (loop closure, say), means adding or extending one runner in :data:`RUNNERS`.

* ``vggt-long``: the in-tree ``VGGT_Long`` loop with VGGT-Long's config (``using_sim3``,
  ``align_method``, ``IRLS``), no model, chunks served from the scan through VGGT-Long's
  ``temp_files_location: cpu_memory`` layout (``temp_storage['chunk_<i>']``); pairs whose
  point maps cannot be aligned fall back to the overlap frames' camera poses.
* ``da3-streaming``: the in-tree ``DA3_Streaming`` loop with DA3-Streaming's ``align_method``,
  ``align_lib``, ``scale_compute_method`` and ``IRLS``, each chunk's stored ``Prediction``
  served from the scan (the cache read without the ``depth_anything_3`` package).
* ``swiftvggt``: the in-tree ``SwiftVGGT`` loop with SwiftVGGT's ``depth_diff_threshold``
  and ``conf_threshold``, its model outputs formed from the chunk files
  (:class:`~chunk_adapters.reference_hosts.swift_cache.CachedSwiftModel`, reading the scan's storage).
"""

from __future__ import annotations

import contextlib
import logging
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
from tqdm import tqdm

from chunk_adapters.align.irls import prime_overlap_medians
from chunk_adapters.align.loop_closure import parse_loop_chunk_filename
from chunk_adapters.core.hookspecs import hookimpl
from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.records import Ledger
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.core.trajectory import Trajectory
from chunk_adapters.hosts import registry as manager
from chunk_adapters.io.chunk_run import ChunkRun

log = logging.getLogger(__name__)

__all__ = ["HOSTS", "HostOptions", "HostRun", "PluginSession", "ProgressPlugin", "RUNNERS", "run_host", "chunk_loader"]

HOSTS = ("vggt-long", "swiftvggt", "da3-streaming")
_OWNER = {"vggt-long": "VGGT-Long", "swiftvggt": "SwiftVGGT", "da3-streaming": "DA3-Streaming"}
#: the options each host has (the others are refused by name)
_HOST_KEYS = {
    "vggt-long": ("align_method", "irls_delta", "irls_max_iters", "loops", "loop_dir"),
    "swiftvggt": ("depth_diff_threshold", "conf_threshold"),
    "da3-streaming": ("align_method", "align_lib", "scale_compute_method", "irls_delta", "irls_max_iters"),
}
_SWIFT_KEYS = _HOST_KEYS["swiftvggt"]
_ALIGN_METHODS = {"vggt-long": ("numba", "numpy"), "da3-streaming": ("sim3", "se3", "scale+se3")}


@dataclass(frozen=True)
class HostOptions:
    """The host settings that change the trajectory; None keeps the host's default.

    VGGT-Long (``config['Model']``): ``using_sim3`` (False: SE(3), unit scale),
    ``align_method`` ('numba' | 'numpy', the same mathematics), ``irls_delta`` (Huber
    threshold, chunk units) and ``irls_max_iters``.  DA3-Streaming (``config['Model']``):
    ``align_method`` ('sim3' | 'se3' | 'scale+se3'; ``using_sim3`` False means 'se3'),
    ``align_lib`` ('numba' | 'numpy' | 'torch' | 'triton'), ``scale_compute_method``
    ('auto' | 'ransac' | 'weighted', for scale+se3), ``irls_delta``, ``irls_max_iters``.  SwiftVGGT (its ``args``):
    ``depth_diff_threshold`` (chunk units) and ``conf_threshold`` (a factor of each frame's
    mean depth confidence).  VGGT-Long's loop closure: ``loops`` (a ``loop_closures.txt``
    of frame pairs) with the cached loop chunks in ``loop_dir`` (default: the
    ``_tmp_results_loop`` folder beside the chunk folder, else inside it).
    """

    using_sim3: bool = True
    align_method: str | None = None
    align_lib: str | None = None
    scale_compute_method: str | None = None
    irls_delta: float | None = None
    irls_max_iters: int | None = None
    depth_diff_threshold: float | None = None
    conf_threshold: float | None = None
    loops: str | None = None
    loop_dir: str | None = None

    def check(self, host: str) -> "HostOptions":
        """``self``; raises ValueError naming an option the host does not have or a bad value."""
        if host not in HOSTS:
            raise ValueError(f"--host {host!r}: supported are {', '.join(HOSTS)}")
        if host == "swiftvggt" and (self.loops is not None or self.loop_dir is not None):
            raise ValueError("--loops: realign closes loops with --host vggt-long only (SwiftVGGT keeps its loop "
                             "chunks in memory, so a cached run has none to read)")
        if self.loop_dir is not None and self.loops is None:
            raise ValueError("--loop-dir needs --loops (the frame pairs)")
        if self.loops is not None and not Path(self.loops).is_file():
            what = "is a folder" if Path(self.loops).is_dir() else "not found"
            raise FileNotFoundError(f"--loops {self.loops}: {what}; it is the run's loop_closures.txt (VGGT-Long "
                                    f"writes it beside _tmp_results_unaligned: one 'i, j[, similarity]' frame pair "
                                    f"a line)")
        for other, keys in _HOST_KEYS.items():
            for key in keys:
                if key not in _HOST_KEYS[host] and getattr(self, key) is not None:
                    raise ValueError(f"--{key.replace('_', '-')} is a {_OWNER[other]} option; --host {host} has no "
                                     f"such setting")
        if host == "swiftvggt" and not self.using_sim3:
            raise ValueError("--se3: SwiftVGGT always fits a Sim(3) (Umeyama with scale); --se3 is a VGGT-Long and "
                             "DA3-Streaming option")
        allowed = _ALIGN_METHODS.get(host, ())
        if self.align_method is not None and self.align_method not in allowed:
            raise ValueError(f"--align-method {self.align_method!r}: {_OWNER[host]}'s are "
                             f"{', '.join(repr(a) for a in allowed)}")
        if host == "da3-streaming" and not self.using_sim3 and self.align_method not in (None, "se3"):
            raise ValueError(f"--se3 contradicts --align-method {self.align_method!r} (for DA3-Streaming --se3 is "
                             f"--align-method se3)")
        for key, values in (("align_lib", ("numba", "numpy", "torch", "triton")),
                            ("scale_compute_method", ("auto", "ransac", "weighted"))):
            v = getattr(self, key)
            if v is not None and v not in values:
                raise ValueError(f"--{key.replace('_', '-')} {v!r}: supported are {', '.join(map(repr, values))}")
        for key, ok, rule in (("irls_delta", lambda v: v > 0, "> 0"), ("irls_max_iters", lambda v: v >= 1, ">= 1"),
                              ("depth_diff_threshold", lambda v: v > 0, "> 0"),
                              ("conf_threshold", lambda v: v >= 0, ">= 0")):
            v = getattr(self, key)
            if v is not None and not (np.isfinite(v) and ok(v)):
                raise ValueError(f"--{key.replace('_', '-')} must be {rule}, got {v}")
        return self

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class HostRun:
    """What a runner hands back (the per-pair and per-loop-edge records are in the session's
    ledger, :attr:`PluginSession.ledger`).

    Attributes:
        trajectory: camera-to-world poses of every frame, chunk 0's frame, chunk units.
        intrinsics: (N,3,3) the host's intrinsics per frame (pixels), or None.
        pose_layout: the layout of the host's own ``camera_poses.txt`` ('vggt_long' 16 numbers,
            'kitti' 12).
        chunk_transforms: per chunk, the final Sim(3) chunk -> chunk 0's frame (the host's
            accumulated ``sim3_list``; entry 0 the identity).
        pipeline: the host object after its run (exports that read its state, e.g. SwiftVGGT's points).
    """

    trajectory: Trajectory
    intrinsics: np.ndarray | None = None
    pose_layout: str = "vggt_long"
    chunk_transforms: list = field(default_factory=list)
    pipeline: Any = None


class ProgressPlugin:
    """Alignment progress: on a terminal a tqdm bar on stderr (pairs done, rate, ETA), else a
    log line every ``every`` pairs (no bar in logs).  A hook wrapper, so it sees every pair
    whatever the other plugins answer, and never changes a result.

    :param bar: True / False to force the bar on or off; None shows it when stderr is a terminal.
    """

    def __init__(self, total_pairs: int, every: int = 1, bar: bool | None = None):
        self.total = total_pairs
        self.every = max(1, every)
        self.t0 = time.perf_counter()
        self._last = 0
        show = sys.stderr.isatty() if bar is None else bool(bar)
        self.bar = tqdm(total=total_pairs, unit="pair", desc="aligning", file=sys.stderr, dynamic_ncols=True,
                        leave=False) if show else None

    @hookimpl(wrapper=True)
    def post_irls_alignment(self, pipeline, pair_index, alignment):
        result = yield
        done = pair_index + 1
        if done == self._last:              # the guards call wrappers around each plugin's answer: once per pair here
            return result
        self._last = done
        if self.bar is not None:
            self.bar.update(done - self.bar.n)
        elif done % self.every == 0 or done == self.total:
            log.info("aligned pair %d/%d (s_host=%.4f, %.1f s)", done, self.total, alignment.s,
                     time.perf_counter() - self.t0)
        return result

    def close(self) -> None:
        """Close the bar (if any), leaving the terminal line clean."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None


@dataclass
class PluginSession:
    """The plugins of one realign: a progress logger, the caller's ``plugins`` (registered
    first; pluggy asks the last registered first, so SGIA answers first) and SGIA.

    After :meth:`attached`: :attr:`ledger` holds the run's records (every pair and loop edge,
    what each plugin said of it) and :attr:`sgia` the SGIA plugin that was installed.
    """

    n_pairs: int
    plugins: Sequence[Any] = ()
    sgia_options: dict | None = None     # None: no SGIA
    progress_every: int = 10
    ledger: Ledger | None = None
    sgia: Any = None
    sgia_global: Any = None
    sgia_loop_lock: Any = None
    metric_scale: float | None = None

    @contextlib.contextmanager
    def attached(self, pipeline: Any) -> Iterator["PluginSession"]:
        progress = ProgressPlugin(max(self.n_pairs, 1), every=self.progress_every)
        extra = list(self.plugins or ())
        self.ledger = manager.attach(pipeline, progress, name="progress").ledger
        try:
            for p in extra:
                manager.attach(pipeline, p)
            if self.sgia_options is not None:
                import sgia_plugin

                self.sgia = sgia_plugin.install(pipeline, **self.sgia_options)
            yield self
            if self.sgia is not None:
                self.sgia_global = getattr(self.sgia, "global_diagnostics", None)
                self.sgia_loop_lock = getattr(self.sgia, "loop_lock_diagnostics", None)
                if "camera_height" in self.sgia_options:
                    self.metric_scale = self.sgia.metric_scale()
        finally:
            if self.sgia is not None:
                self.sgia.uninstall()
            for p in extra:
                manager.detach(pipeline, p)
            manager.detach(pipeline, progress)
            progress.close()


# --------------------------------------------------------------------------- runners
def run_vggt_long(run: ChunkRun, work_dir: Path, options: HostOptions, session: PluginSession) -> HostRun:
    """The in-tree VGGT-Long loop on the scanned chunks (no model; chunks from the scan)."""
    from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config

    model_keys: dict[str, Any] = {"temp_files_location": "cpu_memory"}
    if options.align_method is not None:
        model_keys["align_method"] = options.align_method
    cfg = default_config(run.chunk_size, run.overlap, using_sim3=options.using_sim3, **model_keys)
    if options.irls_delta is not None:
        cfg["Model"]["IRLS"]["delta"] = float(options.irls_delta)
    if options.irls_max_iters is not None:
        cfg["Model"]["IRLS"]["max_iters"] = int(options.irls_max_iters)
    loop_dir = None
    if options.loops is not None:
        loop_dir = _loop_folder(run.folder, options.loop_dir)
        cfg["Model"].update(loop_enable=True, loop_chunk_size=_loop_chunk_size(loop_dir))
        cfg["Loop"] = {"loop_file": str(options.loops)}
    pipeline = VGGT_Long(None, work_dir, cfg, model=None, img_list=[f"{i:06d}.png" for i in range(run.n_frames)],
                         unaligned_dir=run.folder, align_fallback=True)
    pipeline.temp_storage = run.storage
    if loop_dir is not None:
        pipeline.result_loop_dir = str(loop_dir)
    run.warm_with(_overlap_medians(run))
    try:
        with session.attached(pipeline):
            pipeline.run()
    finally:
        run.warm_with(None)
    fallbacks = {int(f["pair"]): f for f in pipeline.align_fallbacks}
    for rec in session.ledger.pair_list():
        fb = fallbacks.get(rec.index)
        rec.host_method = "irls" if fb is None else fb["method"]
        rec.host_note = None if fb is None else fb["reason"]
    return HostRun(trajectory=Trajectory(pipeline.camera_poses()), intrinsics=pipeline.frame_intrinsics(),
                   pose_layout="vggt_long", chunk_transforms=_chunk_transforms(pipeline.sim3_list), pipeline=pipeline)


def _overlap_medians(run: ChunkRun) -> Callable[[int, dict], None]:
    """For the read-ahead thread: chunk i's overlap medians (VGGT-Long's pair threshold takes
    them of the first and last ``overlap`` frames) while the pair before it is aligned."""
    last = run.n_chunks - 1

    def warm(i: int, d: dict) -> None:
        conf = ChunkPrediction.from_vggt_long(d, validate=False).conf   # the view the host's loop cuts
        prime_overlap_medians(conf, run.overlap, head=i > 0, tail=i < last)

    return warm


def _chunk_transforms(accumulated: Sequence) -> list[Sim3]:
    """[identity, T_1, ..., T_{n-1}]: chunk k -> chunk 0 from a host's accumulated ``(s, R, t)`` list."""
    return [Sim3()] + [Sim3.from_tuple(x) for x in accumulated]


def _loop_folder(chunk_dir: Path, given: str | None) -> Path:
    """The cached loop chunks: ``given``, else ``_tmp_results_loop`` beside the chunk folder
    (VGGT-Long's layout), else inside it.  Raises FileNotFoundError naming where it looked."""
    tries = [Path(given)] if given else [Path(chunk_dir).parent / "_tmp_results_loop", Path(chunk_dir) / "_tmp_results_loop"]
    for d in tries:
        if d.is_dir():
            return d
    raise FileNotFoundError(f"--loops: no folder of cached loop chunks (looked for {', '.join(map(str, tries))}); "
                            f"give --loop-dir")


def _loop_chunk_size(loop_dir: Path) -> int:
    """VGGT-Long's ``loop_chunk_size`` of the cached run: the commonest frame count of a place
    in the loop chunk names ``loop_{a0}_{a1}_{b0}_{b1}.npy``."""
    counts: Counter = Counter()
    for f in Path(loop_dir).glob("loop_*_*_*_*.npy"):
        ranges = parse_loop_chunk_filename(f.name)
        if ranges is not None:
            counts.update([b - a for a, b in ranges])
    if not counts:
        raise FileNotFoundError(f"--loops: {loop_dir} holds no loop chunk file (loop_<a0>_<a1>_<b0>_<b1>.npy)")
    return int(counts.most_common(1)[0][0])


def run_swiftvggt(run: ChunkRun, work_dir: Path, options: HostOptions, session: PluginSession) -> HostRun:
    """The in-tree SwiftVGGT loop, its model outputs formed from the scanned chunks."""
    from chunk_adapters.reference_hosts.swift_cache import CachedSwiftModel
    from chunk_adapters.reference_hosts.swiftvggt import SwiftVGGT

    for i, path in enumerate(run.files):  # before anything runs: what SwiftVGGT's heads need
        present = run.keys_set(i)
        missing = [k for k in ("depth", "depth_conf", "intrinsic") if k not in present]
        if missing:
            raise ValueError(f"chunk file {path} has no {', '.join(missing)}: --host swiftvggt forms SwiftVGGT's "
                             f"model outputs from depth, depth_conf and intrinsic (VGGT-Long's chunk keys)")
    model = CachedSwiftModel(run.storage, run.chunk_size, run.overlap, run.n_frames)
    args: dict[str, Any] = {"output_path": str(work_dir), "chunk_size": run.chunk_size, "overlap_size": run.overlap}
    for key in _SWIFT_KEYS:
        if getattr(options, key) is not None:
            args[key] = float(getattr(options, key))
    pipeline = SwiftVGGT(args, model=model, image_paths=[f"{i:06d}.png" for i in range(run.n_frames)])
    if [tuple(w) for w in pipeline.chunk_windows()] != [tuple(w) for w in run.windows]:
        raise RuntimeError(f"SwiftVGGT's chunking {pipeline.chunk_windows()[:3]}... differs from the cached chunks' "
                           f"{run.windows[:3]}...")
    with session.attached(pipeline):
        pipeline.run()
    for rec in session.ledger.pair_list():
        rec.host_method = "umeyama"
    return HostRun(trajectory=Trajectory(pipeline.camera_poses()), intrinsics=pipeline.frame_intrinsics(),
                   pose_layout="kitti", chunk_transforms=_chunk_transforms(pipeline.aligned_sim3_list),
                   pipeline=pipeline)


def run_da3_streaming(run: ChunkRun, work_dir: Path, options: HostOptions, session: PluginSession,
                      seed: int = 0) -> HostRun:
    """The in-tree DA3-Streaming loop on the scanned chunks: each chunk's stored ``Prediction``
    (no model), unprojected and aligned by the host's rule."""
    from chunk_adapters.align.da3 import default_config
    from chunk_adapters.reference_hosts.da3_streaming import DA3_Streaming

    model_keys: dict[str, Any] = {}
    method = options.align_method or ("sim3" if options.using_sim3 else "se3")
    model_keys["align_method"] = method
    for key in ("align_lib", "scale_compute_method"):
        if getattr(options, key) is not None:
            model_keys[key] = getattr(options, key)
    cfg = default_config(run.chunk_size, run.overlap, **model_keys)
    if options.irls_delta is not None:
        cfg["Model"]["IRLS"]["delta"] = float(options.irls_delta)
    if options.irls_max_iters is not None:
        cfg["Model"]["IRLS"]["max_iters"] = int(options.irls_max_iters)
    pipeline = DA3_Streaming(None, work_dir, cfg, model=None, img_list=[f"{i:06d}.png" for i in range(run.n_frames)],
                             unaligned_dir=run.folder, chunk_source=lambda i: run.storage[f"chunk_{i}"]["da3"],
                             seed=seed)
    with session.attached(pipeline):
        pipeline.run()
    for rec, info in zip(session.ledger.pair_list(), pipeline.scale_info):
        rec.host_method = method if not info else f"{method} (depth scale {info['method']})"
    return HostRun(trajectory=Trajectory(pipeline.camera_poses()), intrinsics=pipeline.frame_intrinsics(),
                   pose_layout="vggt_long", chunk_transforms=_chunk_transforms(pipeline.sim3_list), pipeline=pipeline)


#: host name -> runner(run, work_dir, options, session) -> HostRun
RUNNERS: dict[str, Callable[[ChunkRun, Path, HostOptions, PluginSession], HostRun]] = {
    "vggt-long": run_vggt_long,
    "swiftvggt": run_swiftvggt,
    "da3-streaming": run_da3_streaming,
}


def chunk_loader(host: str) -> Callable[[Path], dict] | None:
    """How realign's scan reads ``host``'s chunk files (None: VGGT-Long's chunk dicts)."""
    if host == "da3-streaming":
        from chunk_adapters.align.da3 import load_da3_chunk_dict

        return load_da3_chunk_dict
    return None


def run_host(host: str, run: ChunkRun, work_dir: Path, options: HostOptions, session: PluginSession,
             seed: int = 0) -> HostRun:
    """Run ``host``'s runner; ValueError for an unknown host.  ``seed``: DA3-Streaming's RANSAC
    subsample (the host draws it from numpy's global generator; ``np.random.seed(seed)`` before
    its run draws the same)."""
    try:
        runner = RUNNERS[host]
    except KeyError:
        raise ValueError(f"--host {host!r}: supported are {', '.join(RUNNERS)}") from None
    if host == "da3-streaming":
        return run_da3_streaming(run, work_dir, options, session, seed=seed)
    return runner(run, work_dir, options, session)
