"""Re-align a cached VGGT-Long run with and without SGIA, then evaluate: the Python API.

VGGT-Long writes every chunk's prediction to ``<save_dir>/_tmp_results_unaligned/chunk_{i}.npy``
(keep them with ``delete_temp_files: False``).  Those files are enough to redo the alignment
without the model, which is the fastest way to try SGIA on your own data::

    from vggt_align.realign import realign
    res = realign("exps/.../_tmp_results_unaligned", "realigned_sgia", sgia=True,
                  camera_height=1.65)        # res.poses: (N,4,4) camera-to-world, metres
    # plus realigned_sgia/camera_poses.txt, poses_kitti.txt, intrinsic.txt, diagnostics.json
    # the overlap is read from the cached images (res.overlap); host="swiftvggt" runs
    # SwiftVGGT's rule on the same files

This script makes such a cache with the simulated VGGT first (no weights needed), then runs
the three steps -- simulate, realign (IRLS only; IRLS + SGIA), evaluate -- and prints the
table::

    python examples/realign_cached_run.py --frames 400
    python examples/realign_cached_run.py --chunks /path/to/_tmp_results_unaligned --gt poses.txt
    python examples/realign_cached_run.py --host swiftvggt

The command-line equivalent is ``vggt-align simulate`` / ``vggt-align realign`` /
``vggt-align eval``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from pathlib import Path
from typing import Sequence


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--chunks", default=None, help="an existing VGGT-Long chunk folder (skips the simulation)")
    ap.add_argument("--gt", default=None, help="ground-truth pose file (KITTI / VGGT-Long / TUM); "
                    "default: the shipped KITTI 07 for the simulation")
    ap.add_argument("--frames", type=int, default=400, help="frames to simulate (default 400)")
    ap.add_argument("--chunk-size", type=int, default=60)
    ap.add_argument("--overlap", type=int, default=None,
                    help="simulation: default 30; an existing folder: default read from its cached images")
    ap.add_argument("--host", choices=("vggt-long", "swiftvggt"), default="vggt-long",
                    help="whose alignment rule realign runs (default vggt-long)")
    ap.add_argument("--height", type=int, default=28, help="simulated image height (default 28)")
    ap.add_argument("--width", type=int, default=91, help="simulated image width (default 91)")
    ap.add_argument("--camera-height", type=float, default=1.65, help="metres; metric output with SGIA")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="output folder (default: a temporary one)")
    ap.add_argument("--json", action="store_true")
    return ap


def main(argv: Sequence[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    from chunk_adapters.io.pose_io import read_poses
    from chunk_adapters.sim.model import SimConfig
    from chunk_adapters.sim.run import simulate_chunks
    from vggt_align.evaluation import evaluate_trajectory
    from vggt_align.realign import realign

    tmp = tempfile.TemporaryDirectory(prefix="realign_cached_run_") if args.out is None else None
    out = Path(tmp.name if tmp else args.out)
    try:
        # 1. the cache: a real VGGT-Long chunk folder, or a simulated one
        if args.chunks is None:
            simulate_chunks(out / "chunks", args.gt, args.chunk_size, 30 if args.overlap is None else args.overlap,
                            SimConfig(height=args.height, width=args.width, seed=args.seed), max_frames=args.frames)
            chunk_dir, gt_path = out / "chunks", out / "chunks" / "gt_poses_kitti.txt"
        else:
            chunk_dir, gt_path = Path(args.chunks), (Path(args.gt) if args.gt else None)
        gt = read_poses(gt_path) if gt_path is not None else None
        # 2. realign twice, 3. evaluate
        rows = []
        rule = "IRLS" if args.host == "vggt-long" else "Umeyama"
        for label, options in ((f"{rule} only", {}),
                               (f"{rule} + SGIA", {"sgia": True, "camera_height": args.camera_height})):
            res = realign(chunk_dir, out / ("irls" if not options else "sgia"), overlap=args.overlap, seed=args.seed,
                          host=args.host, **options)
            row = {"method": label, "host": res.host, "overlap": res.overlap, "seconds": res.seconds,
                   "metric_scale": res.metric_scale,
                   "fallback_pairs": res.n_sgia_fallbacks,
                   "camera_poses": str(res.out_dir / "camera_poses.txt")}
            if gt is not None:
                ev = evaluate_trajectory(gt[: len(res.poses)], res.poses, chunk_ranges=res.chunk_windows)
                row.update(ate_rmse_m=ev["ate_rmse"], scale_ratio_std=ev["scale_ratio_std"],
                           rpe_trans_pct=ev["rpe_trans_pct"])
            rows.append(row)
    finally:
        if tmp is not None:
            tmp.cleanup()
    result = {"chunk_dir": str(chunk_dir), "rows": rows}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for r in rows:
            ate = f"ATE {r['ate_rmse_m']:8.3f} m   scale sigma {r['scale_ratio_std']:.4f}" if "ate_rmse_m" in r else "no GT"
            print(f"{r['method']:<14} {ate}   {r['seconds']:.2f} s   SGIA fallbacks {r['fallback_pairs']}")
    return result


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    main()
    sys.exit(0)
