"""Attitude anchoring off / on / auto, on every error model x KITTI sequence x host.

Error models (the simulator's, :class:`chunk_adapters.sim.attitude_drift.AttitudeDrift` on top of
its default scale / yaw / noise errors; :data:`MODELS`): none; today's bend per chunk (pitch and
roll, plus a seam error); a per-frame random walk of pitch inside each chunk (roll half of it) at
three amplitudes; seam-only errors; yaw-only drift.  Every model runs on the real elevation
profiles of the KITTI ground truth (00, 03, 05, 07 by default), chunks of 60 frames with 30
overlap, 42x136 point maps.  The chunks are simulated once per (model, sequence) and aligned three
ways per host, SGIA global with ``attitude=False`` (off), ``True`` (on) and ``'auto'`` (the
default): the in-tree VGGT-Long and SwiftVGGT loops through ``vggt_align.realign.realign``, and,
with ``--vggt-long CHECKOUT``, the unmodified real VGGT-Long through
``benchmarks/real_hosts/vggt_long.py`` (``sgia_plugin.install``).  Columns: ATE RMSE and vertical
RMSE (m, after Sim(3) Umeyama) and auto's choice.  Checks (``summary``): every no-drift row (none,
yaw-only) auto ATE <= off + 1 %; every drift row auto ATE <= off and auto's ATE gain >= 50 % of the
best fixed setting's.  Writes ``attitude.json`` and ``attitude.md``.

    python benchmarks/bench_attitude.py [--vggt-long /path/to/VGGT-Long]   # about an hour on 2 shared cores
    python benchmarks/bench_attitude.py --quick --out /tmp/q                 # seconds: 200 frames of 07
    python benchmarks/bench_attitude.py --with-random --models walk-0.05 --seqs 05 07 --hosts vggt-long --out /tmp/r
"""

from __future__ import annotations

import argparse
import json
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

from cli_options import parse_run_args, write_json, write_text  # noqa: E402
from kitti_data import trajectory  # noqa: E402
from measure import machine  # noqa: E402

from chunk_adapters.io.pose_io import write_poses  # noqa: E402
from chunk_adapters.sim.attitude_drift import AttitudeDrift  # noqa: E402
from chunk_adapters.sim.model import SimConfig  # noqa: E402
from chunk_adapters.sim.run import simulate_chunks  # noqa: E402
from vggt_align import evaluation  # noqa: E402
from vggt_align.realign import realign  # noqa: E402

log = logging.getLogger("bench_attitude")

#: error model -> (AttitudeDrift or None, drift?, what it is)
MODELS = {
    "none": (None, False, "the simulator's default errors only (no pitch / roll / extra yaw drift)"),
    "bend": (AttitudeDrift(pitch_bend_deg=0.3, roll_bend_deg=-0.2, bend_std_deg=0.1, seam_pitch_std_deg=0.1,
                           seam_roll_std_deg=0.1), True,
             "a bend per chunk: pitch N(0.3, 0.1) deg and roll N(-0.2, 0.1) deg across each chunk, seam errors "
             "N(0, 0.1) deg of pitch and of roll"),
    "walk-0.02": (AttitudeDrift(walk_pitch_std_deg=0.02, walk_roll_std_deg=0.01), True,
                  "a per-frame random walk inside each chunk: pitch steps N(0, 0.02) deg, roll N(0, 0.01) deg"),
    "walk-0.05": (AttitudeDrift(walk_pitch_std_deg=0.05, walk_roll_std_deg=0.025), True,
                  "a per-frame random walk inside each chunk: pitch steps N(0, 0.05) deg, roll N(0, 0.025) deg"),
    "walk-0.10": (AttitudeDrift(walk_pitch_std_deg=0.1, walk_roll_std_deg=0.05), True,
                  "a per-frame random walk inside each chunk: pitch steps N(0, 0.1) deg, roll N(0, 0.05) deg"),
    "seam": (AttitudeDrift(seam_pitch_std_deg=0.2, seam_roll_std_deg=0.1), True,
             "seam-only errors: each chunk's leading half turned N(0, 0.2) deg in pitch and N(0, 0.1) deg in roll"),
    "yaw": (AttitudeDrift(walk_yaw_std_deg=0.05), False,
            "yaw-only drift: a per-frame random walk of yaw inside each chunk, steps N(0, 0.05) deg"),
}
SETTINGS = {"off": False, "on": True, "auto": "auto"}
#: --with-random: also each chunk's own random turn taken out (AttitudeSettings.correct_random)
RANDOM = {"on+random": {"enabled": True, "correct_random": True}}
HOSTS = ("vggt-long", "swiftvggt")
CHUNK, OVERLAP, HEIGHT, WIDTH = 60, 30, 42, 136
#: the real VGGT-Long's rows (its runs are slower): sequences and models
REAL = {"seqs": ["07"], "models": list(MODELS)}
#: --quick: 200 frames of 07, two models, the in-tree VGGT-Long
QUICK = {"seqs": ["07"], "models": ["none", "bend"], "hosts": ["vggt-long"], "max_frames": 200, "workers": 1,
         "chunk": 40, "overlap": 20}


def _attitude_record(diag: dict | None) -> dict:
    att = (diag or {}).get("attitude") or {}
    ev = att.get("evidence") or {}
    return {"attitude_chosen": att.get("chosen"), "attitude_status": att.get("status"),
            "attitude_p_systematic": ev.get("p_systematic"), "attitude_mu_deg": ev.get("mu_deg"),
            "attitude_tau_deg": ev.get("tau_deg"), "attitude_path_tilt_deg": ev.get("path_tilt_deg")}


def run_cell(model: str, seq: str, hosts: tuple, max_frames: int | None, chunk: int, overlap: int,
             vggt_long: str | None, with_random: bool = False, seed: int = 0) -> list[dict]:
    """Simulate one (model, sequence) and align it with every host and setting; one record each."""
    drift, _, _ = MODELS[model]
    gt = trajectory(seq, max_frames=max_frames)
    cfg = SimConfig(height=HEIGHT, width=WIDTH, seed=seed)
    if drift is not None:
        cfg = replace(cfg, attitude_drift=drift)
    out = []
    with tempfile.TemporaryDirectory(prefix="bench_attitude_") as tmp:
        d = Path(tmp)
        gt_txt = write_poses(d / "gt.txt", gt, fmt="kitti")
        t0 = time.perf_counter()
        info = simulate_chunks(d / "chunks", gt_txt, chunk, overlap, cfg)
        sim_s = time.perf_counter() - t0
        settings = {**SETTINGS, **(RANDOM if with_random else {})}
        for host in hosts:
            for name, att in settings.items():
                res = realign(d / "chunks", d / f"out_{host}_{name}", overlap=overlap, seed=seed, host=host,
                              progress_every=10 ** 9, sgia=True, sgia_options={"attitude": att})
                ev = evaluation.evaluate_trajectory(gt, res.poses)
                diag = json.loads((d / f"out_{host}_{name}" / "diagnostics.json").read_text()).get("sgia_global")
                out.append(_record(model, seq, host, name, gt, info, ev, res.seconds, sim_s, diag))
        if vggt_long and seq in REAL["seqs"] and model in REAL["models"]:
            out += _real_runs(vggt_long, model, seq, gt, cfg, chunk, overlap, d, sim_s, info)
    for r in out:
        log.info("%-10s %-3s %-13s %-4s ATE %7.3f  vert %6.3f  (%s)", model, seq, r["host"], r["setting"],
                 r["ate_rmse"], r["vertical_rmse"], r["attitude_chosen"])
    return out


def _record(model, seq, host, name, gt, info, ev, seconds, sim_s, diag) -> dict:
    return {"model": model, "drift": MODELS[model][1], "sequence": seq, "host": host, "setting": name,
            "n_frames": int(len(gt)), "n_chunks": len(info["windows"]), "ate_rmse": ev["ate_rmse"],
            "vertical_rmse": ev["vertical_rmse"], "final_height_error_pct": ev["final_height_error_pct"],
            "seconds": seconds, "simulate_seconds": sim_s, **_attitude_record(diag)}


def _real_runs(checkout, model, seq, gt, cfg, chunk, overlap, d, sim_s, info) -> list[dict]:
    """The unmodified real VGGT-Long (benchmarks/real_hosts) with ``sgia_plugin.install(p, attitude=...)``."""
    import sgia_plugin
    from real_hosts.vggt_long import run_vggt_long

    from chunk_adapters.sim.model import SimulatedModel

    out = []
    for name, att in SETTINGS.items():
        plugins = []

        def install(p, att=att):
            plugins.append(sgia_plugin.install(p, attitude=att))
            return plugins[-1]

        t0 = time.perf_counter()
        run = run_vggt_long(checkout, SimulatedModel(gt, cfg), d / f"real_{name}", install=install,
                            config={"Model": {"chunk_size": chunk, "overlap": overlap, "align_method": "numba",
                                              "Pointcloud_Save": {"sample_ratio": 0.001}}})
        ev = evaluation.evaluate_trajectory(gt, run.poses)
        rec = _record(model, seq, "real VGGT-Long", name, gt, info, ev, time.perf_counter() - t0, sim_s,
                      plugins[0].global_diagnostics)
        rec["restored"] = run.restored
        out.append(rec)
    return out


def _job(args):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for name in ("chunk_adapters", "sgia_plugin", "vggt_align", "real_hosts"):
        logging.getLogger(name).setLevel(logging.WARNING)
    return run_cell(*args)


def table(records: list[dict]) -> str:
    """One line per (model, sequence, host): off / on / auto ATE and vertical RMSE, auto's choice."""
    names = list(SETTINGS) + [n for n in RANDOM if any(r["setting"] == n for r in records)]
    head = (["model", "seq", "host"] + [f"ATE {n}" for n in names] + [f"vert {n}" for n in names]
            + ["auto chose", "p (systematic)"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    idx = {(r["model"], r["sequence"], r["host"], r["setting"]): r for r in records}
    for key in _keys(records):
        cell = [idx.get(key + (s,)) for s in names]
        if any(c is None for c in cell):
            continue
        p = cell[2]["attitude_p_systematic"]
        lines.append("| " + " | ".join(
            list(key) + [f"{c['ate_rmse']:.3f}" for c in cell] + [f"{c['vertical_rmse']:.3f}" for c in cell]
            + [str(cell[2]["attitude_chosen"]), "–" if p is None else f"{p:.1e}"]) + " |")
    return "\n".join(lines)


def _keys(records):
    keys = []
    for r in records:
        k = (r["model"], r["sequence"], r["host"])
        if k not in keys:
            keys.append(k)
    return keys


def summary(records: list[dict]) -> dict:
    """The checks of the module docstring, per row and overall (ATE; the vertical RMSE beside it)."""
    idx = {(r["model"], r["sequence"], r["host"], r["setting"]): r for r in records}
    rows, fails = {}, []
    for key in _keys(records):
        off, on, auto = (idx.get(key + (s,)) for s in SETTINGS)
        if off is None or on is None or auto is None:
            continue
        name = " ".join(key)
        r = {"ate_auto_over_off": auto["ate_rmse"] / off["ate_rmse"],
             "vertical_auto_over_off": auto["vertical_rmse"] / off["vertical_rmse"],
             "ate_on_over_off": on["ate_rmse"] / off["ate_rmse"], "auto_chose": auto["attitude_chosen"]}
        if MODELS[key[0]][1]:
            best = min(off["ate_rmse"], on["ate_rmse"])
            gain = off["ate_rmse"] - best
            r["best_gain_m"] = gain
            r["auto_share_of_best_gain"] = (off["ate_rmse"] - auto["ate_rmse"]) / gain if gain > 0 else None
            r["ok"] = auto["ate_rmse"] <= off["ate_rmse"] + 1e-9 and (
                gain <= 0 or off["ate_rmse"] - auto["ate_rmse"] >= 0.5 * gain - 1e-9)
        else:
            r["ok"] = auto["ate_rmse"] <= 1.01 * off["ate_rmse"]
        rows[name] = r
        if not r["ok"]:
            fails.append(name)
    return {"rows": rows, "n_rows": len(rows), "failing_rows": fails,
            "no_drift_worst_auto_over_off": max((v["ate_auto_over_off"] for k, v in rows.items()
                                                 if not MODELS[k.split()[0]][1]), default=None),
            "drift_worst_auto_over_off": max((v["ate_auto_over_off"] for k, v in rows.items()
                                              if MODELS[k.split()[0]][1]), default=None)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    ap.add_argument("--seqs", nargs="+", default=["00", "03", "05", "07"])
    ap.add_argument("--hosts", nargs="+", default=list(HOSTS), choices=list(HOSTS))
    ap.add_argument("--vggt-long", default=os.environ.get("VGGT_LONG_CHECKOUT"),
                    help="a VGGT-Long checkout: add the real host's rows (benchmarks/real_hosts/README.md)")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--chunk", type=int, default=CHUNK)
    ap.add_argument("--overlap", type=int, default=OVERLAP)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--with-random", action="store_true",
                    help="also a column with each chunk's random turn taken out (correct_random=True)")
    args, out = parse_run_args(ap, argv, QUICK)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    t0 = time.perf_counter()
    jobs = [(m, s, tuple(args.hosts), args.max_frames, args.chunk, args.overlap, args.vggt_long, args.with_random)
            for m in args.models for s in args.seqs]
    jobs.sort(key=lambda j: -len(trajectory(j[1], max_frames=j[3])))        # longest first
    if args.workers > 1:
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            parts = list(pool.map(_job, jobs))
    else:
        parts = [_job(j) for j in jobs]
    order = {(m, s): i for i, (m, s) in enumerate((m, s) for m in args.models for s in args.seqs)}
    hosts = list(args.hosts) + ["real VGGT-Long"]
    records = sorted((r for p in parts for r in p),
                     key=lambda r: (order[(r["model"], r["sequence"])], hosts.index(r["host"])))
    md = table(records)
    summ = summary(records)
    result = {"benchmark": "attitude", "quick": bool(args.quick), "rows": records, "summary": summ,
              "drift_model": {m: {"drift": MODELS[m][1], "text": MODELS[m][2],
                                  "attitude_drift": None if MODELS[m][0] is None else MODELS[m][0].to_dict()}
                              for m in args.models},
              "sim": {"chunk_size": args.chunk, "overlap": args.overlap, "height": HEIGHT, "width": WIDTH, "seed": 0},
              "real_vggt_long": {"checkout": args.vggt_long, **REAL} if args.vggt_long else None,
              "machine": machine(), "seconds": time.perf_counter() - t0, "markdown": md}
    write_json(out, "attitude.json", result)
    models = "\n".join(f"- **{m}**{' (drift)' if MODELS[m][1] else ''}: {MODELS[m][2]}" for m in args.models)
    text = (f"# Attitude anchoring: off / on / auto\n\nCommand: `python benchmarks/bench_attitude.py"
            f"{' --vggt-long CHECKOUT' if args.vggt_long else ''}`.  Simulated VGGT on the KITTI ground truth "
            f"(its real elevation profiles), chunks of {args.chunk} frames with {args.overlap} overlap, point maps "
            f"{HEIGHT}x{WIDTH}, seed 0, SGIA global; on top of the simulator's default errors (scale drift, yaw "
            f"bend, noise) each row adds one error model:\n\n{models}\n\n{md}\n\nChecks: {summ['n_rows']} rows, "
            f"failing: {summ['failing_rows'] or 'none'}; worst auto / off ATE without drift "
            f"{summ['no_drift_worst_auto_over_off']}, with drift {summ['drift_worst_auto_over_off']}.\n")
    write_text(out, "attitude.md", text)
    print(md)
    print(f"checks: {summ['n_rows']} rows, failing {summ['failing_rows'] or 'none'}")
    print(f"wrote {out / 'attitude.json'} and {out / 'attitude.md'} in {result['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
