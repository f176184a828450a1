"""Overlap IRLS speed: the vectorised ``weighted_align_point_maps`` against VGGT-Long's numpy and
numba procedures written as straightforward reference code (``irls_reference.py``); docs/benchmarks.md.

    python benchmarks/bench_irls.py [--frames 30 --height 294 --width 518 --repeats 5 --out DIR]
    python benchmarks/bench_irls.py --quick --out /tmp/q      # seconds: a 2x24x40 overlap, one repeat
"""

from __future__ import annotations

import argparse
import random
import statistics
import time

import irls_reference as ref
import numpy as np
from cli_options import parse_run_args, write_json
from scipy.spatial.transform import Rotation

from chunk_adapters.align.irls import conf_threshold_rule, weighted_align_point_maps
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.reference_hosts.vggt_long import default_config

#: --quick: the same procedures on a 2-frame 24x40 overlap, one repeat
QUICK = {"frames": 2, "height": 24, "width": 40, "repeats": 1}


def make_overlap(frames, h, w, seed=0):
    """Two overlap point maps (chunk a = true Sim(3) of chunk b, 1 cm noise, 10 % gross outliers)."""
    rng = np.random.default_rng(seed)
    true = Sim3(1.23, Rotation.from_rotvec([0.01, 0.2, -0.02]).as_matrix(), [0.3, 0.0, 1.5])
    pb = rng.normal(0, 1, size=(frames, h, w, 3)).astype(np.float32) * np.float32(3)
    pa = true.apply(pb).astype(np.float32) + rng.normal(0, 0.01, size=pb.shape).astype(np.float32)
    out = rng.random((frames, h, w)) < 0.1
    pa[out] += rng.normal(0, 2, size=(int(out.sum()), 3)).astype(np.float32)
    conf1 = rng.uniform(1, 10, size=(frames, h, w)).astype(np.float32)
    conf2 = rng.uniform(1, 10, size=(frames, h, w)).astype(np.float32)
    return pa, conf1, pb, conf2, true


def _host(proc):
    def run(pa, c1, pb, c2, thr):
        tgt, src, w = ref.correspondences(pa, c1, pb, c2, thr)
        return proc(src, tgt, w)
    return run


def _ours(method):
    cfg = default_config(align_method=method)
    return lambda pa, c1, pb, c2, thr: weighted_align_point_maps(pa, c1, pb, c2, None, thr, cfg)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--height", type=int, default=294)
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args, out_dir = parse_run_args(ap, argv, QUICK)
    pa, c1, pb, c2, true = make_overlap(args.frames, args.height, args.width, args.seed)
    thr = conf_threshold_rule(c1, c2)
    n_corr = int(((c1 > thr) & (c2 > thr)).sum())
    runs = {"ours numpy (float64)": _ours("numpy"), "ours numba (float32)": _ours("numba"),
            "host numpy": _host(ref.robust_numpy)}
    if ref.HAVE_NUMBA:
        runs["host numba"] = _host(ref.robust_numba)
        ref.robust_numba(pb[0, :4].reshape(-1, 3), pa[0, :4].reshape(-1, 3), c1[0, :4].reshape(-1))  # compile
    times = {k: [] for k in runs}
    results = {}
    order_rng = random.Random(args.seed)
    for _ in range(args.repeats):
        names = list(runs)
        order_rng.shuffle(names)
        for name in names:
            t0 = time.perf_counter()
            results[name] = runs[name](pa, c1, pb, c2, thr)
            times[name].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    res = {
        "quick": bool(args.quick),
        "correspondences": n_corr, "shape": [args.frames, args.height, args.width], "repeats": args.repeats,
        "numba_installed": ref.HAVE_NUMBA,
        "median_s": med, "min_s": {k: min(v) for k, v in times.items()}, "max_s": {k: max(v) for k, v in times.items()},
        "speedup_numpy": med["host numpy"] / med["ours numpy (float64)"],
        "scale_error": {k: abs(float(r[0]) - true.s) for k, r in results.items()},
        "agreement_numpy": abs(float(results["ours numpy (float64)"][0]) - float(results["host numpy"][0])),
    }
    if ref.HAVE_NUMBA:
        res["speedup_numba"] = med["host numba"] / med["ours numba (float32)"]
        res["agreement_numba"] = abs(float(results["ours numba (float32)"][0]) - float(results["host numba"][0]))
    print(f"IRLS on a {args.frames}x{args.height}x{args.width} overlap ({n_corr:,} correspondences), "
          f"{args.repeats} repeats in shuffled order")
    print(f"  {'procedure':<22} {'median s':>9} {'min':>7} {'max':>7}  |s - s_true|")
    for k in runs:
        print(f"  {k:<22} {med[k]:9.3f} {res['min_s'][k]:7.3f} {res['max_s'][k]:7.3f}  {res['scale_error'][k]:.2e}")
    print(f"  speed-up over the host's numpy path: {res['speedup_numpy']:.2f}x "
          f"(scales agree to {res['agreement_numpy']:.1e})")
    if ref.HAVE_NUMBA:
        print(f"  speed-up over the host's numba path: {res['speedup_numba']:.2f}x "
              f"(scales agree to {res['agreement_numba']:.1e})")
    else:
        print("  numba not installed: no host numba column")
    print(f"  json: {write_json(out_dir, 'irls.json', res)}")
    return res


if __name__ == "__main__":
    main()
