"""The two loops of the benchmark suite, each run with and without SGIA on the same chunks.

* **VGGT-Long-style**: :func:`vggt_align.realign.realign` on the simulated chunk files
  (the in-tree ``VGGT_Long`` loop, its IRLS ``weighted_align_point_maps``, SGIA through
  ``sgia_options``).
* **SwiftVGGT-style**: :func:`vggt_align.realign.realign` with ``host='swiftvggt'`` (the
  in-tree ``SwiftVGGT`` loop: plain Umeyama Sim(3) on the host's overlap mask, no IRLS).
  Its model is :class:`~chunk_adapters.reference_hosts.swift_cache.CachedSwiftModel`: SwiftVGGT's
  decoded model outputs (``depth``, ``depth_conf``, ``pose_enc`` decoded to extrinsics and
  intrinsics) formed from the same chunk files, so both loops align the same predictions.

Timing: the host's aligner (``weighted_align_point_maps`` / ``umeyama_sim3``, looked up in
the loops' module globals at call time) is wrapped by a timer for the duration of a run
and restored afterwards; SGIA's time per pair is the plugin's own ``ms`` record (one new
chunk's invariants are extracted per pair, the other is cached, so this is SGIA's time per
chunk); ``fps`` is frames / wall time of the whole alignment run (VGGT-Long: reading the
chunk files, IRLS, SGIA, writing the poses).
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from vggt_align import evaluation
from vggt_align.realign import realign

log = logging.getLogger("benchmarks.suite")

__all__ = ["METHODS", "METHOD_LABELS", "METHOD_SHORT", "HOST_ALIGNER", "LOOPS", "LOOP_LABELS", "run_vggt_long",
           "run_swiftvggt",
           "swiftvggt_status", "timed_global"]

#: method key -> SGIA options (None: the host's alignment alone).
#: The paper's pairwise variants are pinned to ``mode="sequential"``; ``global`` is SGIA's default.
METHODS: dict[str, dict | None] = {
    "host": None,
    "ground": {"mode": "sequential", "use_width": False, "adaptive_alpha": False},
    "ground_width": {"mode": "sequential", "use_width": True, "adaptive_alpha": False},
    "adaptive": {"mode": "sequential", "use_width": True, "adaptive_alpha": True},
    "global": {"mode": "global"},
    "attitude": {"mode": "global", "attitude": {"enabled": True}},
}
METHOD_LABELS = {
    "host": "host only",
    "ground": "SGIA ground",
    "ground_width": "SGIA ground+width",
    "adaptive": "SGIA adaptive",
    "global": "SGIA global",
    "attitude": "SGIA global + attitude",
}
#: short column names of the markdown tables
METHOD_SHORT = {"host": "host", "ground": "ground", "ground_width": "g+w", "adaptive": "adaptive",
                "global": "global", "attitude": "+att"}
#: the host's own aligner, per loop
HOST_ALIGNER = {"vggt_long": "IRLS", "swiftvggt": "Umeyama"}
LOOPS = ("vggt_long", "swiftvggt")
LOOP_LABELS = {"vggt_long": "VGGT-Long", "swiftvggt": "SwiftVGGT"}

CAMERA_HEIGHT_M = 1.65


@contextlib.contextmanager
def timed_global(module_name: str, attr: str):
    """Wrap ``module.attr`` with a timer for the duration of the block; yields the list of
    call durations in milliseconds.  The original is restored on exit."""
    mod = importlib.import_module(module_name)
    orig = getattr(mod, attr)
    times: list[float] = []

    def timed(*args, **kwargs):
        t = time.perf_counter()
        try:
            return orig(*args, **kwargs)
        finally:
            times.append((time.perf_counter() - t) * 1e3)

    setattr(mod, attr, timed)
    try:
        yield times
    finally:
        setattr(mod, attr, orig)


def _sgia_summary(pairs: list[dict]) -> dict:
    sources: dict[str, int] = {}
    sgia = [p.get("sgia") or {} for p in pairs]
    for s in sgia:
        src = str(s.get("source", "host"))
        key = "fallback" if src in ("fallback", "error") else src
        sources[key] = sources.get(key, 0) + 1
    ms = [float(s["ms"]) for s in sgia if s.get("ms") is not None]
    used = sum(v for k, v in sources.items() if k not in ("host", "fallback"))
    # every chunk's invariants are extracted once (cached for the next pair): total / chunks
    return {"sources": sources, "sgia_pairs_used": used,
            "sgia_ms_per_pair": float(np.mean(ms)) if ms else None,
            "sgia_ms_per_chunk": float(np.sum(ms)) / (len(pairs) + 1) if ms else None}


def _metrics(gt: np.ndarray, poses: np.ndarray, windows: list) -> dict:
    ev = evaluation.evaluate_trajectory(gt, poses, chunk_ranges=windows)
    disp = evaluation.chunk_scale_ratios(gt, poses, windows, method="displacement")
    disp = disp[np.isfinite(disp)]
    return {"ate_rmse": ev["ate_rmse"], "scale_ratio_std": ev["scale_ratio_std"],
            "scale_ratio_std_displacement": float(disp.std()) if disp.size else None,
            "rpe_trans_pct": ev["rpe_trans_pct"], "rpe_rot_deg_per_100m": ev["rpe_rot_deg_per_100m"],
            "vertical_rmse": ev["vertical_rmse"], "final_height_error_pct": ev["final_height_error_pct"],
            "alignment_scale": ev["alignment_scale"]}


# --------------------------------------------------------------------------- VGGT-Long
def run_vggt_long(chunk_dir: Path, out_dir: Path, gt: np.ndarray, windows: list, overlap: int, method: str,
                  seed: int, pcd: bool = False, pcd_sample_ratio: float | None = None) -> dict:
    """One realign run of the VGGT-Long-style loop; metrics, SGIA usage and timings (and the
    estimated poses under ``_poses``, which the suite drops before writing JSON).  ``pcd``:
    write VGGT-Long's point clouds too (the dense rows; off for the timed rows)."""
    opts = METHODS[method]
    kwargs: dict[str, Any] = {"pcd": pcd, "pcd_sample_ratio": pcd_sample_ratio}
    if opts is not None:
        kwargs.update(sgia=True, camera_height=CAMERA_HEIGHT_M, sgia_options=dict(opts))
    with timed_global("chunk_adapters.reference_hosts.vggt_long", "weighted_align_point_maps") as host_ms:
        res = realign(chunk_dir, out_dir, overlap=overlap, seed=seed, progress_every=10 ** 9, **kwargs)
    rec = {"loop": "vggt_long", "method": method, "_poses": res.poses, **_metrics(gt, res.poses, windows),
           "n_frames": int(len(gt)), "n_pairs": len(res.pairs), "seconds": res.seconds,
           "fps": len(gt) / res.seconds if res.seconds > 0 else None,
           "host_ms_per_pair": float(np.mean(host_ms)) if host_ms else None,
           "hook_fallbacks": int(sum(res.stats["fallbacks"].values()))}
    if opts is not None:
        rec.update(_sgia_summary(res.pairs))
        # realign put the poses in metres (camera_height / g_0): the residual scale is SGIA's metric error
        rec["metric_scale_error"] = rec["alignment_scale"] - 1.0 if res.metric_scale is not None else None
    return rec


# --------------------------------------------------------------------------- SwiftVGGT
def swiftvggt_status() -> tuple[bool, str]:
    """(available, reason): whether the in-tree SwiftVGGT loop and its adapter import."""
    try:
        from chunk_adapters.hosts import swiftvggt as swiftvggt_adapter  # noqa: F401
        from chunk_adapters.reference_hosts import swiftvggt as swiftvggt_loop
        for name in ("SwiftVGGT", "umeyama_sim3"):
            if not hasattr(swiftvggt_loop, name):
                return False, f"chunk_adapters.reference_hosts.swiftvggt has no {name}"
    except Exception as exc:  # noqa: BLE001 - reported in the output
        return False, f"{type(exc).__name__}: {exc}"
    try:  # the loop converts images to a torch tensor when torch is there: import it before timing
        import torch  # noqa: F401
    except ImportError:
        pass
    return True, "ok"


def run_swiftvggt(chunk_dir: Path, out_dir: Path, truth: dict, gt: np.ndarray, windows: list, overlap: int,
                  method: str, seed: int) -> dict:
    """One realign run of the SwiftVGGT-style loop (``host='swiftvggt'``: its model outputs
    formed from the cached chunk files by :class:`~chunk_adapters.reference_hosts.swift_cache.CachedSwiftModel`);
    metrics, SGIA usage, timings.  ``truth`` is the simulator's record (unused; kept for the
    callers' signature)."""
    opts = METHODS[method]
    kwargs: dict[str, Any] = {"pcd": False}
    if opts is not None:
        kwargs.update(sgia=True, camera_height=CAMERA_HEIGHT_M, sgia_options=dict(opts))
    with timed_global("chunk_adapters.reference_hosts.swiftvggt", "umeyama_sim3") as host_ms:
        res = realign(chunk_dir, out_dir, overlap=overlap, seed=seed, progress_every=10 ** 9, host="swiftvggt",
                      **kwargs)
    if [tuple(w) for w in res.chunk_windows] != [tuple(w) for w in windows]:
        raise RuntimeError("SwiftVGGT's chunking differs from the cached VGGT-Long chunks")
    rec = {"loop": "swiftvggt", "method": method, "_poses": res.poses, **_metrics(gt, res.poses, windows),
           "n_frames": int(len(gt)), "n_pairs": len(res.pairs), "seconds": res.seconds,
           "fps": len(gt) / res.seconds if res.seconds > 0 else None,
           "host_ms_per_pair": float(np.mean(host_ms)) if host_ms else None}
    if opts is not None:
        rec.update(_sgia_summary(res.pairs))
        # realign put the poses in metres (camera_height / g_0): the residual scale is SGIA's metric error
        rec["metric_scale_error"] = rec["alignment_scale"] - 1.0 if res.metric_scale is not None else None
    return rec
