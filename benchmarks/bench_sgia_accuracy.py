"""SGIA accuracy: ATE and per-chunk scale drift on real KITTI trajectories (simulated model).

One in-tree VGGT-Long run per sequence with SGIA and a recorder of the host's transforms;
IRLS only, IRLS + SGIA and SGIA's variants come from that run (docs/benchmarks.md).

    python benchmarks/bench_sgia_accuracy.py [--sequences 00 05] [--max-frames N] [--out DIR]
    python benchmarks/bench_sgia_accuracy.py --quick --out /tmp/q   # seconds: 300 frames of 07
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from cli_options import parse_run_args, write_json
from kitti_data import KITTI, trajectory, trajectory_path

import sgia_plugin
from chunk_adapters.core.hookspecs import hookimpl
from chunk_adapters.core.overlap import Overlap
from chunk_adapters.core.sim3 import Sim3, accumulate
from chunk_adapters.hosts.registry import attach, detach
from chunk_adapters.io.chunk_io import ChunkStore
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.model import SimConfig, SimulatedModel, occlusion_windows
from sgia_plugin import SGIAConfig, SGIAPlugin
from sgia_plugin.status import Decision
from vggt_align import evaluation

log = logging.getLogger("bench_sgia_accuracy")
#: --quick: the first 300 frames of KITTI 07 (the package ships it)
QUICK = {"sequences": ["07"], "max_frames": 300}

VARIANTS = {
    "SGIA, camera pivot": {"pivot": "overlap_cameras"},
    "SGIA, ground only (no width)": {"use_width": False},
    "SGIA, one plane per chunk (paper's g)": {"local_refine": False},
    "SGIA, adaptive alpha": {"adaptive_alpha": True},
}


class HostRecorder:
    """Keeps the host's transform of every sequential pair; changes nothing."""

    def __init__(self) -> None:
        self.host: dict[int, Sim3] = {}

    @hookimpl(wrapper=True)
    def post_irls_alignment(self, pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):
        self.host[int(pair_index)] = alignment
        return (yield)


def assemble(chunk_poses: list, relative: list[Sim3], n_frames: int) -> np.ndarray:
    """(N,4,4) poses in chunk 0's frame; a frame in two chunks takes the later chunk's pose (the host's rule)."""
    absolute = [Sim3()] + accumulate(relative)
    poses = np.full((n_frames, 4, 4), np.nan)
    for k, (rng, c2w) in enumerate(chunk_poses):
        poses[rng[0]:rng[1]] = absolute[k].apply_to_poses(c2w)
    return poses


def overlap_of(chunk_a, chunk_b, ov: int) -> Overlap:
    """The overlap exactly as the VGGT-Long adapter builds it."""
    c1, c2 = chunk_a.conf[-ov:], chunk_b.conf[:ov]
    return Overlap(points_a=chunk_a.world_points[-ov:], conf_a=c1, points_b=chunk_b.world_points[:ov], conf_b=c2,
                   conf_threshold=float(min(np.median(c1), np.median(c2)) * 0.1),
                   frame_indices=chunk_b.frame_indices[:ov])


def replay(store: ChunkStore, host: dict[int, Sim3], ov: int, config: SGIAConfig) -> tuple[list[Sim3], SGIAPlugin]:
    """SGIA with ``config`` on the cached chunks and the recorded host transforms."""
    plugin = SGIAPlugin(config)
    out = []
    for i in range(len(host)):
        a, b = store.get(i), store.get(i + 1)
        res = plugin.post_irls_alignment(pipeline=None, pair_index=i, alignment=host[i], chunk_a=a, chunk_b=b,
                                         overlap=overlap_of(a, b, ov), record=None)
        out.append(host[i] if res is None else res)
    return out, plugin


def row(name: str, gt: np.ndarray, poses: np.ndarray, windows, plugin=None, seconds=None) -> dict:
    ev = evaluation.evaluate_trajectory(gt, poses, chunk_ranges=windows)
    fallbacks = [] if plugin is None else [d for d in plugin.diagnostics if Decision(d["source"]).kept_host]
    return {"method": name, "ate_rmse": ev["ate_rmse"], "scale_ratio_std": ev["scale_ratio_std"],
            "rpe_trans_pct": ev["rpe_trans_pct"], "alignment_scale": ev["alignment_scale"],
            "fallback_pairs": len(fallbacks),
            "fallback_reasons": sorted({d["reason"] for d in fallbacks}),
            "seconds": seconds}


def run_sequence(seq: str, max_frames: int | None, chunk: int, overlap: int, occlusion: float, seed: int,
                 workdir: Path) -> dict:
    gt = trajectory(seq, max_frames=max_frames)
    # the simulator's own helper picks the occluded chunk windows (as `vggt-align simulate` does)
    occluded = occlusion_windows(len(gt), chunk, overlap, occlusion, seed=seed) if occlusion > 0 else ()
    sim = SimConfig(seed=seed, occluded_frames=occluded)
    model = SimulatedModel(gt, sim)
    p = VGGT_Long(None, workdir / seq, default_config(chunk, overlap), model=model,
                  img_list=model.image_paths()[: len(gt)])
    recorder = HostRecorder()
    attach(p, recorder, name="host-recorder")
    t0 = time.perf_counter()
    plugin = sgia_plugin.install(p, camera_height=1.65)
    try:
        p.run()
    finally:
        plugin.uninstall()
        detach(p, recorder)
    run_s = time.perf_counter() - t0
    windows = p.chunk_indices
    n_pairs = len(windows) - 1
    host = [recorder.host[i] for i in range(n_pairs)]
    rows = [row("IRLS only", gt, assemble(p.all_camera_poses, host, len(gt)), windows),
            row("IRLS + SGIA (default)", gt, p.camera_poses(), windows, plugin)]
    sgia_ms = [d["ms"] for d in plugin.diagnostics]
    store = ChunkStore(p.result_unaligned_dir, windows, capacity=2)
    for name, options in VARIANTS.items():
        rel, vp = replay(store, recorder.host, overlap, SGIAConfig(**options))
        rows.append(row(name, gt, assemble(p.all_camera_poses, rel, len(gt)), windows, vp))
    metric = plugin.metric_scale()
    metric_eval = evaluation.evaluate_trajectory(gt, plugin.to_metric(p.camera_poses())) if metric else None
    base, ours = rows[0], rows[1]
    return {
        "sequence": seq, "frames": len(gt), "chunks": len(windows), "chunk_size": chunk, "overlap": overlap,
        "occluded_windows": [list(w) for w in sim.occluded_frames], "seed": seed,
        "ate_reduction": 1.0 - ours["ate_rmse"] / base["ate_rmse"],
        "targets": {"ate_reduction_min": 0.5, "scale_ratio_std_max": 0.05,
                    "met": bool(1.0 - ours["ate_rmse"] / base["ate_rmse"] >= 0.5 and ours["scale_ratio_std"] < 0.05)},
        "metric_scale": metric,
        "metric_alignment_scale": None if metric_eval is None else metric_eval["alignment_scale"],
        "sgia_ms_per_pair_median": float(np.median(sgia_ms)) if sgia_ms else None,
        "run_seconds": run_s,
        "rows": rows,
    }


def print_report(report: dict) -> None:
    for seq in report["sequences"]:
        print(f"\nKITTI {seq['sequence']}: {seq['frames']} frames, {seq['chunks']} chunks of {seq['chunk_size']} "
              f"(overlap {seq['overlap']}), {len(seq['occluded_windows'])} occluded chunk windows")
        print(f"{'method':40s} {'ATE [m]':>9s} {'scale std':>10s} {'RPE %':>7s} {'fallbacks':>10s}")
        for r in seq["rows"]:
            rpe = "   n/a" if r["rpe_trans_pct"] is None else f"{r['rpe_trans_pct']:7.2f}"
            print(f"{r['method']:40s} {r['ate_rmse']:9.3f} {r['scale_ratio_std']:10.4f} {rpe} {r['fallback_pairs']:10d}")
        print(f"ATE reduction {100 * seq['ate_reduction']:.1f} % (target >= 50 %); scale-ratio std "
              f"{seq['rows'][1]['scale_ratio_std']:.4f} (target < 0.05); metric output: Umeyama scale "
              f"{seq['metric_alignment_scale']}; SGIA {seq['sgia_ms_per_pair_median']:.1f} ms/pair")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", nargs="+", default=["00", "05"])
    ap.add_argument("--max-frames", type=int, default=None, help="first N frames only (quick runs)")
    ap.add_argument("--chunk-size", type=int, default=60)
    ap.add_argument("--overlap", type=int, default=30)
    ap.add_argument("--occlusion", type=float, default=0.1, help="fraction of chunks with the ground hidden")
    ap.add_argument("--seed", type=int, default=0)
    args, out_dir = parse_run_args(ap, argv, QUICK)
    logging.basicConfig(level=logging.WARNING)
    missing = [s for s in args.sequences if trajectory_path(s) is None]
    if missing:
        print(f"KITTI ground truth missing for {missing} (expected in {KITTI})", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="sgia_acc_") as tmp:
        seqs = [run_sequence(s, args.max_frames, args.chunk_size, args.overlap, args.occlusion, args.seed, Path(tmp))
                for s in args.sequences]
    report = {"benchmark": "sgia_accuracy", "quick": bool(args.quick),
              "simulator": "chunk_adapters.sim.model.SimulatedModel (defaults)",
              "sgia_config": SGIAConfig(camera_height=1.65).to_dict(), "variants": VARIANTS,
              "machine": {"cpus": os.cpu_count(),
                          "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
              "seconds": time.perf_counter() - t0, "sequences": seqs}
    print_report(report)
    print(f"\nwrote {write_json(out_dir, 'sgia_accuracy.json', report)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
