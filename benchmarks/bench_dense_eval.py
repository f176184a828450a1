"""Dense evaluation at size: Accuracy / Completeness / Chamfer of an N-point estimate against an
N-point ground truth (full: N = 10 million), timed against one k-d tree build plus one query
of the same sizes, and the two k-d tree libraries side by side.

Rows, each run in its own process (its peak resident memory is the process's), all rows'
repeats in one seeded shuffled order, medians reported:

* ``eval (pykdtree)``: :func:`vggt_align.dense.evaluate.evaluate_clouds` (both directions,
  queries in batches of 1M points, the frame check);
* ``build+query (pykdtree)``: one tree on the GT, one query of every estimated point (half the
  work of the eval: the eval does this twice);
* ``build+query (cKDTree)``: the same with scipy's cKDTree (``workers=-1``).

The clouds are street-like (a road and two facades along a 2 km curved path, 2 cm noise),
seeded, float64.  Memory bound: the peak RSS against the two clouds' bytes.

    python benchmarks/bench_dense_eval.py                 # 10M vs 10M, 3 repeats (tens of minutes on 2 cores)
    python benchmarks/bench_dense_eval.py --quick --out /tmp/q   # 300k points, seconds
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
from cli_options import parse_run_args, write_json, write_text  # noqa: E402
from measure import machine, md_table, median_iqr  # noqa: E402

ROWS = ("eval_pykdtree", "build_query_pykdtree", "build_query_ckdtree")
LABELS = {"eval_pykdtree": "eval (pykdtree)", "build_query_pykdtree": "build+query (pykdtree)",
          "build_query_ckdtree": "build+query (cKDTree)"}


def street_cloud(n: int, seed: int) -> np.ndarray:
    """(n,3) points on a road and two facades along a curved 2 km path (metres), 2 cm noise."""
    r = np.random.default_rng(seed)
    s = r.uniform(0, 2000, n)
    side = r.integers(0, 3, n)
    x = np.where(side == 0, r.uniform(-7, 7, n), np.where(side == 1, -7.0, 7.0))
    y = np.where(side == 0, 1.65, r.uniform(-8, 1.65, n))
    return np.stack([x + 30 * np.sin(s / 300), y, s], 1) + r.normal(0, 0.02, (n, 3))


def _one(row: str, n: int) -> dict:
    """One timed run in this process: seconds and peak RSS (MiB)."""
    est, gt = street_cloud(n, 1), street_cloud(n, 2)
    t = time.perf_counter()
    if row == "eval_pykdtree":
        from chunk_adapters.core.sim3 import Sim3
        from vggt_align.dense.evaluate import DenseEvalConfig, evaluate_clouds
        res = evaluate_clouds(est, gt, Sim3(), DenseEvalConfig(fscore_threshold=0.1))
        value = res["chamfer"]
    else:
        from vggt_align.dense.metrics import KDIndex, nearest_distances
        index = KDIndex(gt, "pykdtree" if row.endswith("pykdtree") else "ckdtree")
        value = float(nearest_distances(est, index).mean())
    seconds = time.perf_counter() - t
    return {"row": row, "n": n, "seconds": seconds, "value": value,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "clouds_mib": (est.nbytes + gt.nbytes) / 2 ** 20}


def run(n: int, repeats: int, seed: int = 0) -> dict:
    jobs = [row for row in ROWS for _ in range(repeats)]
    order = np.random.default_rng(seed).permutation(len(jobs))
    runs = []
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])}
    for k, j in enumerate(order):
        row = jobs[j]
        out = subprocess.run([sys.executable, __file__, "--one", row, "--n", str(n)], capture_output=True, text=True,
                             env=env, check=True)
        rec = json.loads(out.stdout.strip().splitlines()[-1])
        runs.append(rec)
        print(f"[{k + 1}/{len(jobs)}] {LABELS[row]}: {rec['seconds']:.1f} s, peak {rec['peak_rss_mib']:.0f} MiB",
              file=sys.stderr)
    table = []
    for row in ROWS:
        rs = [r for r in runs if r["row"] == row]
        med, iqr = median_iqr(r["seconds"] for r in rs)
        table.append({"row": row, "label": LABELS[row], "median_s": med, "iqr_s": iqr,
                      "peak_rss_mib": float(np.median([r["peak_rss_mib"] for r in rs])),
                      "clouds_mib": rs[0]["clouds_mib"]})
    base = {t["row"]: t["median_s"] for t in table}
    for t in table:
        t["vs_build_query_pykdtree"] = t["median_s"] / base["build_query_pykdtree"]
    return {"n": n, "repeats": repeats, "runs": runs, "table": table, "machine": machine()}


def markdown(res: dict) -> str:
    lines = [f"Dense eval, {res['n']:,} estimated vs {res['n']:,} GT points ({res['repeats']} runs per row, shuffled, "
             f"median [IQR]; {res['machine']['cpus']} cores, load {res['machine']['loadavg']})", ""]
    lines += md_table(["row", "seconds", "x build+query (pykdtree)", "peak RSS [MiB]", "clouds [MiB]"],
                      [[t["label"], f"{t['median_s']:.1f} [{t['iqr_s'][0]:.1f}-{t['iqr_s'][1]:.1f}]",
                        f"{t['vs_build_query_pykdtree']:.2f}", f"{t['peak_rss_mib']:.0f}", f"{t['clouds_mib']:.0f}"]
                       for t in res["table"]])
    return "\n".join(lines) + "\n"


#: What ``--quick`` changes (CI).
QUICK = {"repeats": 2, "n": 300_000}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    quick_help = "300k points, 2 runs per row"
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--one", choices=ROWS, default=None, help=argparse.SUPPRESS)
    args, out = parse_run_args(ap, argv, QUICK, quick_help)
    if args.one:
        print(json.dumps(_one(args.one, args.n)))
        return 0
    n = args.n or (300_000 if args.quick else 10_000_000)
    res = run(n, args.repeats or (2 if args.quick else 3))
    res["command"] = "python benchmarks/bench_dense_eval.py" + (" --quick" if args.quick else "")
    res["quick"] = bool(args.quick)
    text = markdown(res)
    print(text)
    write_json(out, "dense_eval.json", res)
    write_text(out, "dense_eval.md", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
