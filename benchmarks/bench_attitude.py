"""Attitude anchoring: SGIA global with and without the pitch / roll solve, with and without pitch / roll drift.

For every sequence (real KITTI trajectories; a rolling road and a long steady climb built
on KITTI 07) and every error model (the simulator's default, and the same with the pitch and
roll drift of ``DRIFT`` on), the chunks are simulated once and aligned by the in-tree
VGGT-Long loop three ways: the host alone (IRLS), SGIA global, SGIA global + attitude
(``SGIAConfig.attitude.enabled``).  Columns: ATE RMSE, vertical RMSE (m, along the ground
truth's up axis after the Sim(3) alignment) and the final height error in % of the path
(:func:`vggt_align.evaluation.vertical_errors`).  Writes ``attitude.json`` and ``attitude.md``.

    python benchmarks/bench_attitude.py                     # about 8 minutes on 2 cores
    python benchmarks/bench_attitude.py --quick --out /tmp/q   # seconds: 200 frames of 07
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

if __name__ in ("__main__", "__mp_main__"):      # single-threaded BLAS (see run_suite.py)
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402
from cli_options import parse_run_args, write_json, write_text  # noqa: E402
from kitti_data import trajectory  # noqa: E402
from measure import machine  # noqa: E402
from suite_cases import add_climb, add_slope  # noqa: E402

from chunk_adapters.io.pose_io import write_poses  # noqa: E402
from chunk_adapters.sim.attitude_drift import AttitudeDrift  # noqa: E402
from chunk_adapters.sim.model import SimConfig  # noqa: E402
from chunk_adapters.sim.run import simulate_chunks  # noqa: E402
from vggt_align import evaluation  # noqa: E402
from vggt_align.realign import realign  # noqa: E402

log = logging.getLogger("bench_attitude")

#: --quick: 200 frames of 07, both error models
QUICK = {"rows": ["07"], "max_frames": 200, "workers": 1}
#: (label, KITTI sequence, trajectory change)
ROWS = {"00": ("00", None), "05": ("05", None), "07": ("07", None), "07-slope": ("07", "slope"),
        "07-climb": ("07", "climb")}
#: the pitch / roll drift of the "drift" rows (degrees; chunk_adapters.sim.attitude_drift)
DRIFT = AttitudeDrift(pitch_bend_deg=0.3, roll_bend_deg=-0.2, bend_std_deg=0.1, seam_pitch_std_deg=0.1,
                      seam_roll_std_deg=0.1)
METHODS = {"host": None, "global": {"mode": "global"},
           "global+attitude": {"mode": "global", "attitude": {"enabled": True}}}
CHUNK, OVERLAP, HEIGHT, WIDTH = 60, 30, 42, 136


def run_row(label: str, drift: bool, max_frames: int | None, seed: int = 0) -> list[dict]:
    """Simulate one row's chunks and align them with every method; one record per method."""
    seq, change = ROWS[label]
    gt = trajectory(seq, max_frames=max_frames)
    if change == "slope":
        gt = add_slope(gt)
    elif change == "climb":
        gt = add_climb(gt)
    cfg = SimConfig(height=HEIGHT, width=WIDTH, seed=seed)
    if drift:
        cfg = replace(cfg, attitude_drift=DRIFT)
    out = []
    with tempfile.TemporaryDirectory(prefix="bench_attitude_") as tmp:
        d = Path(tmp)
        gt_txt = write_poses(d / "gt.txt", gt, fmt="kitti")
        t0 = time.perf_counter()
        info = simulate_chunks(d / "chunks", gt_txt, CHUNK, OVERLAP, cfg)
        sim_s = time.perf_counter() - t0
        for method, opts in METHODS.items():
            kw = {} if opts is None else {"sgia": True, "sgia_options": dict(opts)}
            res = realign(d / "chunks", d / f"out_{method}", overlap=OVERLAP, seed=seed, progress_every=10 ** 9, **kw)
            ev = evaluation.evaluate_trajectory(gt, res.poses)
            rec = {"row": label, "sequence": seq, "trajectory": change or "as recorded", "drift": drift,
                   "method": method, "n_frames": int(len(gt)), "n_chunks": len(info["windows"]),
                   "ate_rmse": ev["ate_rmse"], "vertical_rmse": ev["vertical_rmse"],
                   "final_height_error_pct": ev["final_height_error_pct"], "rpe_rot_deg_per_100m":
                       ev["rpe_rot_deg_per_100m"], "seconds": res.seconds, "simulate_seconds": sim_s,
                   "hook_fallbacks": int(sum(res.stats["fallbacks"].values()))}
            if opts is not None and opts.get("attitude"):
                diag = _attitude_diag(d / f"out_{method}")
                rec["attitude_status"] = diag.get("status")
                rec["attitude_reason"] = diag.get("reason")
                rec["attitude_bias_deg"] = (diag.get("summary") or {}).get("bias_deg")
            out.append(rec)
            log.info("%-9s drift=%-5s %-16s ATE %7.3f m  vertical %6.3f m  final %6.3f %%", label, drift, method,
                     rec["ate_rmse"], rec["vertical_rmse"], rec["final_height_error_pct"])
    return out


def _attitude_diag(run_dir: Path) -> dict:
    import json

    d = json.loads((run_dir / "diagnostics.json").read_text())
    return (d.get("sgia_global") or {}).get("attitude") or {}


def _job(args):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("chunk_adapters").setLevel(logging.WARNING)
    logging.getLogger("sgia_plugin").setLevel(logging.WARNING)
    logging.getLogger("vggt_align").setLevel(logging.WARNING)
    return run_row(*args)


def table(records: list[dict]) -> str:
    """The markdown table: one line per (row, error model), the three methods side by side."""
    head = ["sequence", "frames", "pitch/roll drift"] + [f"{k} {m}" for k in ("ATE m", "vert. m", "final h %")
                                                         for m in METHODS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    keys = []
    for r in records:
        if (r["row"], r["drift"]) not in keys:
            keys.append((r["row"], r["drift"]))
    idx = {(r["row"], r["drift"], r["method"]): r for r in records}
    for row, drift in keys:
        cells = [row, str(idx[(row, drift, "host")]["n_frames"]), "on" if drift else "off"]
        for key, fmt in (("ate_rmse", ".3f"), ("vertical_rmse", ".3f"), ("final_height_error_pct", ".3f")):
            cells += [format(idx[(row, drift, m)][key], fmt) for m in METHODS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summary(records: list[dict]) -> dict:
    """The checks the docs state: with drift, vertical error and ATE fall with the attitude solve;
    without drift, ATE within 2 % of SGIA global."""
    idx = {(r["row"], r["drift"], r["method"]): r for r in records}
    out = {}
    for (row, drift, m), r in idx.items():
        if m != "global+attitude":
            continue
        g = idx[(row, drift, "global")]
        out[f"{row}/{'drift' if drift else 'no drift'}"] = {
            "ate_ratio": r["ate_rmse"] / g["ate_rmse"], "vertical_ratio": r["vertical_rmse"] / g["vertical_rmse"]}
    no_drift = [v["ate_ratio"] for k, v in out.items() if k.endswith("/no drift")]
    drift = [v for k, v in out.items() if k.endswith("/drift")]
    return {"rows": out, "no_drift_max_ate_ratio": max(no_drift) if no_drift else None,
            "drift_max_ate_ratio": max(v["ate_ratio"] for v in drift) if drift else None,
            "drift_max_vertical_ratio": max(v["vertical_ratio"] for v in drift) if drift else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--workers", type=int, default=2)
    args, out = parse_run_args(ap, argv, QUICK)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    t0 = time.perf_counter()
    jobs = [(row, drift, args.max_frames) for row in args.rows for drift in (False, True)]
    jobs.sort(key=lambda j: -len(trajectory(ROWS[j[0]][0], max_frames=j[2])))     # longest first
    if args.workers > 1:
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            parts = list(pool.map(_job, jobs))
    else:
        parts = [_job(j) for j in jobs]
    order = {(row, drift): i for i, (row, drift) in enumerate((r, d) for r in args.rows for d in (False, True))}
    records = sorted((r for p in parts for r in p), key=lambda r: order[(r["row"], r["drift"])])
    md = table(records)
    drift_text = (f"pitch bend N({DRIFT.pitch_bend_deg}, {DRIFT.bend_std_deg}) deg and roll bend "
                  f"N({DRIFT.roll_bend_deg}, {DRIFT.bend_std_deg}) deg across each chunk, seam errors "
                  f"N(0, {DRIFT.seam_pitch_std_deg}) deg of pitch and of roll")
    result = {"benchmark": "attitude", "quick": bool(args.quick), "rows": records, "summary": summary(records),
              "drift_model": {**DRIFT.to_dict(), "text": drift_text},
              "sim": {"chunk_size": CHUNK, "overlap": OVERLAP, "height": HEIGHT, "width": WIDTH, "seed": 0},
              "machine": machine(), "seconds": time.perf_counter() - t0, "markdown": md}
    write_json(out, "attitude.json", result)
    text = (f"# Attitude anchoring\n\nError model: the simulator's default (scale drift, yaw bend, noise), and "
            f"with pitch/roll drift on: {drift_text}.  Chunks of {CHUNK} frames, overlap {OVERLAP}, point maps "
            f"{HEIGHT}x{WIDTH}, seed 0.  Command: `python benchmarks/bench_attitude.py`.\n\n{md}\n")
    write_text(out, "attitude.md", text)
    print(md)
    print(f"summary: {result['summary']['no_drift_max_ate_ratio']} (no drift, worst ATE ratio attitude/global); "
          f"{result['summary']['drift_max_ate_ratio']} / {result['summary']['drift_max_vertical_ratio']} "
          f"(drift, worst ATE / vertical ratio)")
    print(f"wrote {out / 'attitude.json'} and {out / 'attitude.md'} in {result['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
