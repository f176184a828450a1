"""SGIA speed: invariant extraction for one 60-frame 294x518 chunk, ours vs a straightforward reference.

Both extract g and w from the same synthetic chunk, side by side (interleaved repeats,
medians); the reference is ``sgia_reference.py`` (docs/benchmarks.md).

    python benchmarks/bench_sgia_speed.py [--repeats 15] [--out DIR]
    python benchmarks/bench_sgia_speed.py --quick --out /tmp/q   # seconds: a 6x60x104 chunk, 2 repeats
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))           # the synthetic scene helper
sys.path.insert(0, str(Path(__file__).resolve().parent))

import sgia_scenes as scenes  # noqa: E402
from cli_options import parse_run_args, write_json  # noqa: E402
from sgia_reference import reference_invariants  # noqa: E402

from sgia_plugin import SGIAConfig, estimate_invariants  # noqa: E402

UNIT_SCALE = 0.37          # chunk units per metre (an arbitrary VGGT-like scale)
HALF_WIDTH = 5.0           # road half width, metres
#: --quick: the same variants on a 6-frame 60x104 chunk, two timed runs of ours, one of the reference
QUICK = {"frames": 6, "height": 60, "width": 104, "repeats": 2, "ref_repeats": 1}


def make_chunk(F: int = 60, H: int = 294, W: int = 518, seed: int = 0):
    poses = scenes.trajectory(F, step=0.9)
    return scenes.make_chunk(poses, H, W, unit_scale=UNIT_SCALE, road_half_width=HALF_WIDTH,
                             noise_std=0.02, outlier_ratio=0.1, seed=seed)


def _time(fn, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def run(repeats: int = 15, ref_repeats: int = 5, full_scoring: bool = False, frames: int = 60, height: int = 294,
        width: int = 518) -> dict:
    """Time our invariant extraction (default and 500-hypothesis configs) against the reference
    on one synthetic chunk of ``frames`` x ``height`` x ``width``; milliseconds per chunk."""
    chunk = make_chunk(frames, height, width)
    wp, conf, poses = chunk.world_points, chunk.conf, chunk.cam_to_world
    variants = {
        "ours (default: 256 hypotheses, preemptive scoring)": SGIAConfig(),
        "ours (500 hypotheses, as the reference)": SGIAConfig(ransac_iterations=500),
    }
    if full_scoring:
        variants["ours (500 hypotheses, each scored on all candidates)"] = SGIAConfig(ransac_iterations=500,
                                                                                     ransac_score_points=None)
    ref_cfg = SGIAConfig()
    ref_name = "reference (Python loop, 500 hypotheses)"
    # warm-up
    for cfg in variants.values():
        estimate_invariants(wp, conf, poses, cfg)
    reference_invariants(wp, conf, poses, ref_cfg, iterations=500)

    times: dict[str, list[float]] = {k: [] for k in variants}
    times[ref_name] = []
    results: dict[str, dict] = {}
    per_ref = max(1, -(-repeats // ref_repeats))
    for _ in range(ref_repeats):                    # side by side: reference x 1, then ours x per_ref each
        t = time.perf_counter()
        ref = reference_invariants(wp, conf, poses, ref_cfg, iterations=500)
        times[ref_name].append((time.perf_counter() - t) * 1e3)
        results[ref_name] = {"g": ref["g"], "w": ref["w"], "reason": ref["reason"]}
        for name, cfg in variants.items():
            for _ in range(per_ref):
                t = time.perf_counter()
                inv = estimate_invariants(wp, conf, poses, cfg)
                times[name].append((time.perf_counter() - t) * 1e3)
            results[name] = {"g": inv.g, "w": inv.w, "reason": inv.reason}

    ref_ms = float(np.median(times[ref_name]))
    ref_min = float(np.min(times[ref_name]))
    g_true = scenes.CAMERA_HEIGHT * UNIT_SCALE
    w_true = 2 * HALF_WIDTH * UNIT_SCALE
    rows = []
    for name, ts in times.items():
        ms = float(np.median(ts))
        res = results[name]
        rows.append({
            "method": name, "ms_median": ms, "ms_min": float(np.min(ts)), "repeats": len(ts),
            "speedup_vs_reference": ref_ms / ms,
            "speedup_of_minima": ref_min / float(np.min(ts)),
            "g": res["g"], "w": res["w"], "reason": res["reason"],
            "g_rel_err_vs_truth": None if res["g"] is None else res["g"] / g_true - 1.0,
            "w_rel_err_vs_truth": None if res["w"] is None else res["w"] / w_true - 1.0,
            "g_rel_diff_vs_reference": None if res["g"] is None or results[ref_name]["g"] is None
            else res["g"] / results[ref_name]["g"] - 1.0,
            "w_rel_diff_vs_reference": None if res["w"] is None or results[ref_name]["w"] is None
            else res["w"] / results[ref_name]["w"] - 1.0,
        })
    return {
        "benchmark": "sgia_speed",
        "chunk": {"frames": int(wp.shape[0]), "height": int(wp.shape[1]), "width": int(wp.shape[2]),
                  "g_true": g_true, "w_true": w_true, "noise_std_m": 0.02, "outlier_ratio": 0.1},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                    "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
        "target_speedup": 40.0,
        "rows": rows,
    }


def print_table(report: dict) -> None:
    print(f"SGIA invariant extraction, one chunk {report['chunk']['frames']}x{report['chunk']['height']}x"
          f"{report['chunk']['width']} (load average {report['machine']['load_average']})")
    print(f"{'method':56s} {'ms/chunk':>9s} {'speedup':>8s} {'(minima)':>8s} {'g err':>9s} {'g vs ref':>9s}"
          f" {'w vs ref':>9s}")

    def pct(v):
        return "   n/a" if v is None else f"{100 * v:+8.3f}%"

    for r in report["rows"]:
        print(f"{r['method']:56s} {r['ms_median']:9.2f} {r['speedup_vs_reference']:7.1f}x "
              f"{r['speedup_of_minima']:7.1f}x {pct(r['g_rel_err_vs_truth'])} {pct(r['g_rel_diff_vs_reference'])}"
              f" {pct(r['w_rel_diff_vs_reference'])}")
    print("(g err: against the scene's true camera height; w is the visible width, the field of view clips"
          " the 10 m street near the camera, so it is compared with the reference)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15, help="timed runs of each of our variants")
    ap.add_argument("--ref-repeats", type=int, default=5, help="timed runs of the reference")
    ap.add_argument("--full-scoring", action="store_true",
                    help="also time ours with every hypothesis scored on all candidates")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--height", type=int, default=294)
    ap.add_argument("--width", type=int, default=518)
    args, out_dir = parse_run_args(ap, argv, QUICK)
    report = run(args.repeats, args.ref_repeats, args.full_scoring, args.frames, args.height, args.width)
    report["quick"] = bool(args.quick)
    print_table(report)
    print(f"wrote {write_json(out_dir, 'sgia_speed.json', report)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
