"""SGIA (and TTA) in an existing VGGT-Long script: two added lines, no edit to VGGT-Long.

With a real VGGT-Long checkout (github.com/DengKaiCQ/VGGT-Long), after
``pip install /path/to/this/project`` into the same environment, the host's own
``vggt_long.py`` main block becomes::

    vggt_long = VGGT_Long(image_dir, save_dir, config)        # the host object, unchanged
    import sgia_plugin                                         # + line 1
    sgia = sgia_plugin.install(vggt_long, camera_height=1.65)  # + line 2 (and/or tta_plugin.install(vggt_long))
    vggt_long.run()
    vggt_long.close()

``install`` patches only the instance (``process_single_chunk`` and
``process_long_sequence`` are wrapped; ``sim3_list`` is a hooking list while the run
lasts); ``sgia.uninstall()`` restores it exactly.  SGIA corrects every sequential pair
(not the loop-closure pairs) before loop optimisation; ``camera_poses.txt`` is written by
VGGT-Long as usual.  ``sgia.diagnostics`` has one record per pair and
``sgia.metric_scale()`` the factor to metres (KITTI camera height 1.65 m).

This script runs the same two lines on the in-tree VGGT-Long-style loop, with the
simulated VGGT on a KITTI ground-truth trajectory (no weights needed), and prints the ATE
with and without SGIA::

    python examples/vggt_long_two_lines.py --frames 400
    python examples/vggt_long_two_lines.py --gt ../shared/data/kitti_odometry_gt/05.txt --frames 800
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gt", default=None, help="KITTI pose file (default: the shipped sequence 07)")
    ap.add_argument("--frames", type=int, default=400, help="first N frames of the trajectory (default 400)")
    ap.add_argument("--chunk-size", type=int, default=60)
    ap.add_argument("--overlap", type=int, default=30)
    ap.add_argument("--height", type=int, default=28, help="simulated image height (default 28)")
    ap.add_argument("--width", type=int, default=91, help="simulated image width (default 91)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tta", action="store_true", help="also install tta_plugin (no effect with the simulated "
                    "model, which has no torch module; shown for the call)")
    ap.add_argument("--out", default=None, help="output folder (default: a temporary one)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    return ap


def run_once(out_dir: Path, gt, args, use_sgia: bool) -> dict:
    from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
    from chunk_adapters.sim.model import SimConfig, SimulatedModel
    from vggt_align.evaluation import evaluate_trajectory

    model = SimulatedModel(gt, SimConfig(height=args.height, width=args.width, seed=args.seed))
    config = default_config(args.chunk_size, args.overlap)
    t0 = time.perf_counter()
    pipeline = VGGT_Long(None, out_dir, config, model=model, img_list=model.image_paths())   # the host object
    sgia = tta = None
    if use_sgia:
        import sgia_plugin  # line 1
        sgia = sgia_plugin.install(pipeline, camera_height=1.65)            # line 2
        if args.tta:
            import tta_plugin
            tta = tta_plugin.install(pipeline)
    try:
        pipeline.run()
    finally:
        for plugin in (tta, sgia):
            if plugin is not None:
                plugin.uninstall()
    poses = pipeline.camera_poses()
    ev = evaluate_trajectory(gt, poses, chunk_ranges=pipeline.chunk_indices)
    res = {"sgia": use_sgia, "ate_rmse_m": ev["ate_rmse"], "scale_ratio_std": ev["scale_ratio_std"],
           "seconds": time.perf_counter() - t0, "camera_poses": str(Path(out_dir) / "camera_poses.txt")}
    if sgia is not None:
        res["sgia_sources"] = sgia.summary()["sources"]
        res["metric_scale"] = sgia.metric_scale()
    if tta is not None:
        res["tta_chunks"] = len(tta.stats)
    return res


def main(argv: Sequence[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    from chunk_adapters.sim.model import load_trajectory

    gt = load_trajectory(args.gt, max_frames=args.frames)
    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="vggt_long_two_lines_")
        out = Path(tmp.name)
    else:
        out = Path(args.out)
    try:
        rows = [run_once(out / "host", gt, args, False), run_once(out / "sgia", gt, args, True)]
    finally:
        if tmp is not None:
            tmp.cleanup()
    result = {"frames": len(gt), "gt": args.gt or "kitti_07 (shipped)", "rows": rows}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"VGGT-Long-style loop, simulated VGGT on {result['gt']}, {len(gt)} frames")
        for r in rows:
            label = "IRLS + SGIA" if r["sgia"] else "IRLS (host)"
            print(f"  {label:<12} ATE {r['ate_rmse_m']:8.3f} m   scale sigma {r['scale_ratio_std']:.4f}   "
                  f"{r['seconds']:.1f} s" + (f"   {r['sgia_sources']}" if r.get("sgia_sources") else ""))
    return result


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    main()
    sys.exit(0)
