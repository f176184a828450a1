"""SGIA (and TTA) in an existing SwiftVGGT script: two added lines, no edit to SwiftVGGT.

With a real SwiftVGGT checkout (github.com/Jho-Yonsei/SwiftVGGT), after
``pip install /path/to/this/project`` into the same environment, ``run.py`` becomes::

    model = SwiftVGGT(args, device, dtype)                 # the host object, unchanged
    import sgia_plugin                                     # + line 1
    sgia = sgia_plugin.install(model, camera_height=1.65)  # + line 2 (and/or tta_plugin.install(model))
    model.run()

``install`` wraps only the instance's ``run_single_temporal_chunk``: before each temporal
chunk the TTA hook sees the chunk's image tensor and ``model.model`` (the VGGT module);
after it, the pair's ``(s, R, t)`` that SwiftVGGT appended to ``sim3_list`` is corrected
in place, before loop optimisation; loop-centric chunks are left alone.
``sgia.uninstall()`` restores the instance.

This script runs the same two lines on the in-tree SwiftVGGT-style loop with the simulated
VGGT on KITTI ground-truth trajectories and prints the ATE with and without SGIA::

    python examples/swiftvggt_two_lines.py --frames 600
    python examples/swiftvggt_two_lines.py --all-shared      # every sequence in ../shared/data/kitti_odometry_gt

``--max-host-deviation`` is SGIA's guard that rejects an invariant scale further than that
relative amount from the host's (default: SGIA's own default); SwiftVGGT's plain Umeyama
on its depth-agreement mask can be further off than that when neighbouring chunks'
scales differ a lot, see docs/hosts.md.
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

SHARED_GT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti_odometry_gt"


def _mhd(text: str):
    """'default' (SGIA's own), 'none' (guard off) or a number."""
    t = text.lower()
    if t == "default":
        return "default"
    return None if t in ("none", "off") else float(text)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gt", default=None, help="KITTI pose file (default: the shipped sequence 07)")
    ap.add_argument("--all-shared", action="store_true", help=f"every *.txt pose file in {SHARED_GT}")
    ap.add_argument("--frames", type=int, default=600, help="first N frames (default 600; 0 = all)")
    ap.add_argument("--chunk-size", type=int, default=75, help="SwiftVGGT's default 75")
    ap.add_argument("--overlap", type=int, default=30, help="SwiftVGGT's default 30")
    ap.add_argument("--height", type=int, default=28, help="simulated image height (default 28)")
    ap.add_argument("--width", type=int, default=91, help="simulated image width (default 91)")
    ap.add_argument("--scale-jitter", type=float, default=None, help="simulator's per-chunk scale jitter "
                    "(default: SimConfig's)")
    ap.add_argument("--max-host-deviation", type=_mhd, default="default", help="SGIA guard: 'default', a number or 'none'")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="output folder (default: a temporary one)")
    ap.add_argument("--json", action="store_true")
    return ap


def run_once(out_dir: Path, gt, args, use_sgia: bool) -> dict:
    from chunk_adapters.reference_hosts.swiftvggt import SwiftVGGT
    from chunk_adapters.sim.model import SimConfig, SimulatedModel
    from chunk_adapters.sim.simulated_swift import SimulatedSwiftModel
    from vggt_align.evaluation import evaluate_trajectory

    cfg = dict(height=args.height, width=args.width, seed=args.seed)
    if args.scale_jitter is not None:
        cfg["scale_jitter"] = args.scale_jitter
    sim = SimulatedModel(gt, SimConfig(**cfg))
    t0 = time.perf_counter()
    host_args = {"output_path": str(out_dir), "chunk_size": args.chunk_size, "overlap_size": args.overlap}
    model = SwiftVGGT(host_args, "cpu", None, model=SimulatedSwiftModel(sim), image_paths=sim.image_paths())
    sgia = None
    if use_sgia:
        import sgia_plugin  # line 1
        options = {} if args.max_host_deviation == "default" else {"max_host_deviation": args.max_host_deviation}
        sgia = sgia_plugin.install(model, camera_height=1.65, **options)     # line 2
    try:
        model.run()
    finally:
        if sgia is not None:
            sgia.uninstall()
    ev = evaluate_trajectory(gt, model.camera_poses(), chunk_ranges=model.chunk_windows())
    res = {"sgia": use_sgia, "ate_rmse_m": ev["ate_rmse"], "scale_ratio_std": ev["scale_ratio_std"],
           "seconds": time.perf_counter() - t0, "chunks": model.num_chunks}
    if sgia is not None:
        summary = sgia.summary()
        res["sgia_sources"] = summary["sources"]
        res["sgia_fallback_reasons"] = sorted(set(summary["fallback_reasons"]))
        res["metric_scale"] = sgia.metric_scale()
    return res


def main(argv: Sequence[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    from chunk_adapters.sim.model import load_trajectory

    if args.all_shared:
        paths = sorted(p for p in SHARED_GT.glob("*.txt") if not p.name.endswith(".times.txt"))
        if not paths:
            raise SystemExit(f"no pose files in {SHARED_GT}")
    else:
        paths = [args.gt]
    tmp = tempfile.TemporaryDirectory(prefix="swiftvggt_two_lines_") if args.out is None else None
    out = Path(tmp.name if tmp else args.out)
    sequences = []
    try:
        for path in paths:
            gt = load_trajectory(path, max_frames=args.frames or None)
            name = Path(path).stem if path else "07 (shipped)"
            rows = [run_once(out / name / "host", gt, args, False), run_once(out / name / "sgia", gt, args, True)]
            sequences.append({"sequence": name, "frames": len(gt), "rows": rows})
            if not args.json:
                h, s = rows
                print(f"KITTI {name:<13} {len(gt):5d} frames {h['chunks']:4d} chunks   ATE host {h['ate_rmse_m']:8.2f} m"
                      f"  SGIA {s['ate_rmse_m']:8.2f} m   scale sigma {h['scale_ratio_std']:.3f} -> "
                      f"{s['scale_ratio_std']:.3f}   SGIA pairs {s['sgia_sources']}", flush=True)
    finally:
        if tmp is not None:
            tmp.cleanup()
    result = {"max_host_deviation": args.max_host_deviation, "sequences": sequences}
    if args.json:
        print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    main()
    sys.exit(0)
