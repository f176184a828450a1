"""The main job on a built-in default: a simulated drive on a real KITTI trajectory,
aligned with and without SGIA, with the ATE table and the two plots."""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Sequence

from chunk_adapters.core.chunking import DEFAULT_CHUNK_SIZE, DEFAULT_OVERLAP
from chunk_adapters.io.atomic import atomic_write_json
from chunk_adapters.io.pose_io import read_poses
from chunk_adapters.sim.model import SimConfig
from chunk_adapters.sim.run import simulate_chunks
from vggt_align.realign import realign

log = logging.getLogger(__name__)

__all__ = ["run_demo", "format_table"]


def format_table(rows: Sequence[dict]) -> str:
    """A fixed-width text table of method, ATE (m), scale-ratio sigma, runtime (s)."""
    head = f"{'method':<22}{'ATE RMSE [m]':>14}{'scale sigma':>13}{'align [s]':>11}{'fallbacks':>11}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['method']:<22}{r['ate_rmse']:>14.3f}{r['scale_ratio_std']:>13.4f}{r['seconds']:>11.2f}"
                     f"{r.get('fallbacks', 0):>11d}")
    return "\n".join(lines)


def run_demo(out_dir: str | os.PathLike = "demo_out", gt_path: str | os.PathLike | None = None,
             max_frames: int | None = None, chunk_size: int = DEFAULT_CHUNK_SIZE, overlap: int = DEFAULT_OVERLAP, seed: int = 0,
             height: int | None = None, width: int | None = None, plots: bool = True) -> dict:
    """Simulate, align twice (IRLS only; IRLS + SGIA), evaluate, plot.

    :param gt_path: KITTI pose file (default: the shipped sequence 07, 1,101 frames).
    :return: the results dict also written to ``out_dir/demo_results.json``.
    """
    from vggt_align import evaluation  # local: evaluation needs only numpy/scipy, plots need matplotlib

    out = Path(out_dir)
    t0 = time.perf_counter()
    cfg = SimConfig(seed=seed)
    if height or width:
        cfg = SimConfig(seed=seed, height=height or cfg.height, width=width or cfg.width)
    truth = simulate_chunks(out / "chunks", gt_path, chunk_size, overlap, cfg, max_frames=max_frames)
    sim_seconds = time.perf_counter() - t0
    gt = read_poses(out / "chunks" / "gt_poses_kitti.txt")
    windows = [tuple(w) for w in truth["windows"]]
    rows, estimates, ratios = [], {}, {}
    for label, kwargs in (("IRLS only", {}), ("IRLS + SGIA", {"sgia": True, "camera_height": 1.65})):
        sub = out / ("irls" if not kwargs else "sgia")
        res = realign(out / "chunks", sub, overlap=overlap, seed=seed, **kwargs)
        ev = evaluation.evaluate_trajectory(gt, res.poses, chunk_ranges=windows)
        rows.append({"method": label, "ate_rmse": ev["ate_rmse"], "scale_ratio_std": ev["scale_ratio_std"],
                     "seconds": res.seconds, "fallbacks": int(sum(res.stats["fallbacks"].values())),
                     "sgia_fallback_pairs": res.n_sgia_fallbacks,
                     "metric_scale": res.metric_scale, "out_dir": str(sub)})
        estimates[label] = res.poses
        ratios[label] = ev["scale_ratios"]
    result = {"n_frames": len(gt), "n_chunks": len(windows), "chunk_size": chunk_size, "overlap": overlap,
              "seed": seed, "simulate_seconds": sim_seconds, "rows": rows,
              "ate_reduction": 1.0 - rows[1]["ate_rmse"] / rows[0]["ate_rmse"] if rows[0]["ate_rmse"] > 0 else 0.0}
    if plots:
        from vggt_align import plots as plotting
        result["plots"] = {
            "trajectory": str(plotting.plot_trajectories(gt, estimates, out / "trajectory.png",
                                                         title=f"Simulated drive on {truth['gt_path']}")),
            "scale_ratio": str(plotting.plot_scale_ratios(ratios, out / "scale_ratios.png")),
        }
    result["total_seconds"] = time.perf_counter() - t0
    # what the demo leaves on disk: the simulated chunk cache is most of it
    result["disk_bytes"] = {"total": folder_bytes(out), "chunks": folder_bytes(out / "chunks")}
    atomic_write_json(out / "demo_results.json", result)
    return result


def folder_bytes(folder: str | os.PathLike) -> int:
    """Bytes of the files under ``folder`` (recursively; 0 for a missing folder)."""
    return sum(p.stat().st_size for p in Path(folder).rglob("*") if p.is_file())
