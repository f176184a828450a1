"""SGIA global scale solve vs the pairwise rule vs an oracle, on every KITTI trajectory.

One realign per sequence and seed with SGIA in global mode and a recorder; the pairwise
rule, the oracle, the online solve and a corrupted invariant are replayed on its records
(docs/benchmarks.md).  Writes ``sgia_global.json`` and two PNGs.

    python benchmarks/bench_sgia_global.py [--sequences 00 03 04 05 07] [--seeds 0 1 2] [--out DIR]
    python benchmarks/bench_sgia_global.py --quick --out /tmp/q   # seconds: 300 frames of 07, seed 0
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from cli_options import parse_run_args, write_json
from kitti_data import KITTI, trajectory, trajectory_path

import chunk_adapters.reference_hosts.vggt_long as vggt_long_loop
from chunk_adapters.core.hookspecs import hookimpl
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.hosts.registry import get_attachment
from chunk_adapters.sim.model import SimConfig, load_trajectory, occlusion_windows
from chunk_adapters.sim.run import simulate_chunks
from sgia_plugin import SGIAConfig, SGIAPlugin
from sgia_plugin.solve.chain import solve_chain
from sgia_plugin.solve.online import solve_fixed_lag
from sgia_plugin.solve.pairwise import inject_scale
from sgia_plugin.solve.settings import GlobalSettings
from sgia_plugin.status import Decision
from vggt_align import evaluation
from vggt_align.realign import realign

log = logging.getLogger("bench_sgia_global")
#: --quick: the first 300 frames of KITTI 07, seed 0, two timing repeats
QUICK = {"sequences": ["07"], "seeds": [0], "max_frames": 300, "timing_repeats": 2}

CHUNK, OVERLAP = 60, 30
ONLINE_GRID = [(5, 0), (10, 0), (20, 0), (40, 0), (20, 1), (20, 3), (20, 10)]
KITTI_HZ = 10.0


class Recorder:
    """Keeps the host's transform of every pair, each chunk's camera poses and the SGIA plugin."""

    def __init__(self) -> None:
        self.host: dict[int, Sim3] = {}
        self.c2w: dict[int, np.ndarray] = {}
        self.sgia: SGIAPlugin | None = None

    @hookimpl(wrapper=True)
    def post_irls_alignment(self, pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):
        self.host[int(pair_index)] = alignment
        self.c2w[int(pair_index)] = np.asarray(chunk_a.cam_to_world, dtype=np.float64)
        self.c2w[int(pair_index) + 1] = np.asarray(chunk_b.cam_to_world, dtype=np.float64)
        if self.sgia is None:
            att = get_attachment(pipeline)
            found = [p for p in (att.pm.get_plugins() if att is not None else []) if isinstance(p, SGIAPlugin)]
            self.sgia = found[0] if found else None
        return (yield)


class IRLSTimer:
    """Times the host's module-global alignment function in place."""

    def __init__(self) -> None:
        self.ms: list[float] = []
        self._orig = None

    def __enter__(self):
        self._orig = vggt_long_loop.weighted_align_point_maps

        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return self._orig(*a, **k)
            finally:
                self.ms.append((time.perf_counter() - t0) * 1e3)

        vggt_long_loop.weighted_align_point_maps = timed
        return self

    def __exit__(self, *exc):
        vggt_long_loop.weighted_align_point_maps = self._orig
        return False


class PivotOverlap:
    """Stands in for an Overlap whose centroid is already known (the plugin's replay)."""

    def __init__(self, c):
        self._c = np.asarray(c, dtype=np.float64)
        self.num_frames = OVERLAP

    def centroid_b(self):
        return self._c


def assemble(windows, c2w: dict, relative: list[Sim3], n_frames: int) -> np.ndarray:
    """(N,4,4) poses in chunk 0's frame, as the host writes them (a frame in two chunks takes
    the later chunk's pose); ``relative[k]`` maps chunk k+1 into chunk k."""
    poses = np.full((n_frames, 4, 4), np.nan)
    S = Sim3()
    for k, (a, b) in enumerate(windows):
        if k > 0:
            S = S.compose(relative[k - 1])
        poses[a:b] = S.apply_to_poses(c2w[k])
    return poses


def replay(host: list[Sim3], pivots: dict, invariants: dict, config: SGIAConfig, corrupt: tuple | None = None):
    """The plugin's two hooks on recorded host transforms and invariants (optionally one
    chunk's ground height multiplied by a factor).  Returns (per-pair answers, global or None, plugin)."""
    plugin = SGIAPlugin(config)
    invs = dict(invariants)
    if corrupt is not None:
        j, factor = corrupt
        invs[j] = replace(invs[j], g=invs[j].g * factor)

    def invariants_for(chunk, index):
        plugin.chunk_invariants[int(index)] = invs[int(index)]
        return invs[int(index)]

    plugin.invariants_for = invariants_for
    per_pair = []
    for i, T in enumerate(host):
        r = plugin.post_irls_alignment(pipeline=None, pair_index=i, alignment=T, chunk_a=None, chunk_b=None,
                                       overlap=PivotOverlap(pivots[i]), record=None)
        per_pair.append(T if r is None else r)
    glob = plugin.post_sequential_alignment(pipeline=None, alignments=per_pair, host_alignments=list(host),
                                            loop_edges=[], chunk_store=None, ledger=None)
    return per_pair, glob, plugin


def _ratios(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=np.float64)


def metrics(gt, poses, windows) -> dict:
    """ATE and per-chunk scale ratios, by path length (the paper's) and by displacement
    (least-squares scale of the frame-to-frame motion: the path length reads high where the
    car stands still, e.g. KITTI 07's traffic light, even for the oracle)."""
    ev = evaluation.evaluate_trajectory(gt, poses, chunk_ranges=windows)
    r = _ratios(ev["scale_ratios"])
    S = Sim3(ev["alignment"]["s"], np.array(ev["alignment"]["R"]), np.array(ev["alignment"]["t"]))
    rd = evaluation.chunk_scale_ratios(gt, poses, windows, alignment=S, method="displacement")
    return {"ate_rmse": ev["ate_rmse"], "scale_ratio_std": ev["scale_ratio_std"],
            "max_ratio_dev": float(np.nanmax(np.abs(r - 1.0))), "scale_ratios": ev["scale_ratios"],
            "max_ratio_dev_displacement": float(np.nanmax(np.abs(rd - 1.0))),
            "scale_ratios_displacement": [None if not np.isfinite(v) else float(v) for v in rd]}


def pick_corrupted_chunk(invariants: dict, n: int) -> int | None:
    for j in list(range(n // 2, n - 1)) + list(range(n // 2 - 1, 0, -1)):
        if all(invariants.get(k) is not None and invariants[k].ok for k in (j - 1, j, j + 1)):
            return j
    return None


def run_one(seq: str, seed: int, args, tmp: Path) -> dict:
    gt_path = trajectory_path(seq)
    gt = load_trajectory(gt_path, max_frames=args.max_frames)
    n_frames = len(gt)
    occluded = occlusion_windows(n_frames, CHUNK, OVERLAP, args.occlusion, seed=seed) if args.occlusion > 0 else ()
    sim = SimConfig(height=args.height, width=args.width, seed=seed, occluded_frames=occluded)
    chunk_dir = tmp / f"{seq}_{seed}" / "chunks"
    t0 = time.perf_counter()
    info = simulate_chunks(chunk_dir, gt_path, chunk_size=CHUNK, overlap=OVERLAP, config=sim,
                           max_frames=args.max_frames)
    sim_s = time.perf_counter() - t0
    windows = [tuple(w) for w in info["windows"]]
    n = len(windows)
    true = np.array([c["scale"] for c in info["chunks"]], dtype=np.float64)

    rec = Recorder()
    t0 = time.perf_counter()
    with IRLSTimer() as timer:
        res = realign(chunk_dir, tmp / f"{seq}_{seed}" / "global", overlap=OVERLAP, sgia=True, seed=0,
                      sgia_options={"mode": "global"}, plugins=[rec], progress_every=10 ** 6)
    realign_s = time.perf_counter() - t0
    plugin = rec.sgia
    assert plugin is not None and plugin.global_solution is not None, "SGIA global solve did not run"
    host = [rec.host[i] for i in range(n - 1)]
    pivots = dict(plugin.run_state.pivots)
    invs = {k: plugin.chunk_invariants[k] for k in range(n)}
    # the pairwise rule's answer of each pair, which global mode records (s_pairwise) but does not return
    by_pair = {int(r["pair"]): r for r in plugin.diagnostics}
    s_pair = [float(by_pair[i].get("s_sequential", by_pair[i].get("s_pairwise", host[i].s))) for i in range(n - 1)]
    sequential = [inject_scale(host[i], s_pair[i], pivots[i]) for i in range(n - 1)]
    sol = plugin.global_solution
    glob = [inject_scale(T, float(s), pivots[i]) for i, (T, s) in enumerate(zip(host, sol.pair_scales))]
    oracle = [inject_scale(T, float(true[i] / true[i + 1]), pivots[i]) for i, T in enumerate(host)]

    P = {"irls": assemble(windows, rec.c2w, host, n_frames),
         "sequential": assemble(windows, rec.c2w, sequential, n_frames),
         "global": res.poses,
         "oracle": assemble(windows, rec.c2w, oracle, n_frames)}
    consistency = float(np.max(np.abs(assemble(windows, rec.c2w, glob, n_frames) - res.poses)))
    M = {k: metrics(gt, v, windows) for k, v in P.items()}

    # ---- online (fixed lag), the same inputs
    g = np.array([invs[k].g if invs[k].ok else np.nan for k in range(n)])
    cg = np.array([invs[k].conf_g if invs[k].ok else 0.0 for k in range(n)])
    s_host = np.array([T.s for T in host])
    settings = plugin.config.solve
    online = []
    for L, D in ONLINE_GRID:
        on = solve_fixed_lag(s_host, g, cg, window=L, lag=D, settings=settings)
        rel = [inject_scale(T, float(s), pivots[i]) for i, (T, s) in enumerate(zip(host, on.pair_scales))]
        m = metrics(gt, assemble(windows, rec.c2w, rel, n_frames), windows)
        solved = on.solve_ms[on.solve_ms > 0]
        online.append({"window": L, "lag": D, "latency_frames": D * (CHUNK - OVERLAP),
                       "latency_s_at_10hz": D * (CHUNK - OVERLAP) / KITTI_HZ, "ate_rmse": m["ate_rmse"],
                       "scale_ratio_std": m["scale_ratio_std"], "max_ratio_dev": m["max_ratio_dev"],
                       "solve_ms_median": float(np.median(solved)) if solved.size else 0.0,
                       "solve_ms_max": float(np.max(solved)) if solved.size else 0.0})

    # ---- one chunk's invariant corrupted by 2x
    corrupted = None
    j = pick_corrupted_chunk(invs, n)
    if j is not None:
        cfg = plugin.config
        out = {"chunk": j, "factor": 2.0}
        for name, config, use_global in (("sequential", cfg.with_(mode="sequential"), False),
                                         ("sequential_no_gate", cfg.with_(mode="sequential", max_host_deviation=None),
                                          False),
                                         ("global", cfg.with_(mode="global"), True)):
            per_pair, gl, rp = replay(host, pivots, invs, config, corrupt=(j, 2.0))
            rel = gl if (use_global and gl is not None) else per_pair
            m = metrics(gt, assemble(windows, rec.c2w, rel, n_frames), windows)
            clean = M["global" if use_global else "sequential"]
            change = np.nanmax(np.abs(_ratios(m["scale_ratios_displacement"])
                                      / _ratios(clean["scale_ratios_displacement"]) - 1.0))
            out[name] = {"ate_rmse": m["ate_rmse"], "max_ratio_dev": m["max_ratio_dev"],
                         "max_ratio_dev_displacement": m["max_ratio_dev_displacement"],
                         "within_10pct": bool(m["max_ratio_dev_displacement"] <= 0.10),
                         "within_10pct_path": bool(m["max_ratio_dev"] <= 0.10),
                         "max_change_vs_clean": float(change),
                         "corrupted_chunk_ratio": m["scale_ratios_displacement"][j],
                         "scale_ratios": m["scale_ratios"],
                         "scale_ratios_displacement": m["scale_ratios_displacement"]}
            if use_global and rp.global_diagnostics is not None:
                out[name]["weight_of_corrupted_invariant"] = rp.global_diagnostics["chunks"][j]["ground_weight"]
        corrupted = out
    # replay of the clean global solve must equal the hook's own (determinism, no chunk data needed)
    _, gl_clean, _ = replay(host, pivots, invs, plugin.config.with_(mode="global"))
    replay_diff = float(max(abs(a.s - b.s) for a, b in zip(gl_clean, glob))) if gl_clean else None

    # ---- timing: the solve vs the host's alignment
    t_solve = []
    lg = np.where(np.isfinite(g), np.log(np.where(np.isfinite(g), g, 1.0)), np.nan)[:, None]
    for _ in range(args.timing_repeats):
        t1 = time.perf_counter()
        solve_chain(np.log(s_host), lg, cg[:, None], settings)
        t_solve.append((time.perf_counter() - t1) * 1e3)
    irls_ms = np.array(timer.ms)
    gap = M["sequential"]["ate_rmse"] - M["oracle"]["ate_rmse"]
    closed = (M["sequential"]["ate_rmse"] - M["global"]["ate_rmse"]) / gap if gap > 0 else None
    row = {
        "sequence": seq, "seed": seed, "frames": n_frames, "chunks": n, "occluded_chunks": len(occluded),
        "ate": {k: M[k]["ate_rmse"] for k in M},
        "scale_ratio_std": {k: M[k]["scale_ratio_std"] for k in M},
        "max_ratio_dev": {k: M[k]["max_ratio_dev"] for k in M},
        "max_ratio_dev_displacement": {k: M[k]["max_ratio_dev_displacement"] for k in M},
        "global_le_sequential": bool(M["global"]["ate_rmse"] <= M["sequential"]["ate_rmse"]),
        "gap_closed": closed,
        "sequential_fallback_pairs": sum(1 for d in plugin.diagnostics if Decision(d["source"]).kept_host),
        "bias": sol.bias, "bias_se": sol.bias_se, "sigma_host": sol.sigma_host,
        "sigma_invariant": float(sol.sigma_invariant[0]),
        "n_invariants": int(np.isfinite(g).sum()),
        "n_downweighted": int(sol.summary()["n_downweighted"]),
        "true_per_step_log_bias": float(np.mean(np.log(s_host) - np.log(true[:-1] / true[1:]))),
        "solve_ms_in_hook": plugin.global_diagnostics.get("hook_ms"),
        "solve_ms_median": float(np.median(t_solve)),
        "host_align_ms_per_pair_median": float(np.median(irls_ms)) if irls_ms.size else None,
        "host_align_ms_total": float(irls_ms.sum()),
        "online": online, "corrupted": corrupted,
        "check_assembly_vs_realign_max_abs": consistency, "check_replay_vs_hook_max_abs": replay_diff,
        "seconds": {"simulate": sim_s, "realign": realign_s},
    }
    if args.plot_sequence == seq and seed == args.seeds[0] or (args.plot_sequence == seq and seq in args.long
                                                               and seed == args.long_seeds[0]):
        plot(seq, seed, M, corrupted, args)
    print(f"  {seq} seed {seed}: {n} chunks, ATE irls {M['irls']['ate_rmse']:.2f}  sequential "
          f"{M['sequential']['ate_rmse']:.2f}  global {M['global']['ate_rmse']:.2f}  oracle "
          f"{M['oracle']['ate_rmse']:.2f} m; gap closed {closed if closed is None else round(100 * closed, 1)} %; "
          f"solve {np.median(t_solve):.1f} ms vs IRLS {irls_ms.sum() / 1e3:.1f} s "
          f"({sim_s:.0f} s sim, {realign_s:.0f} s realign)", flush=True)
    return row


def plot(seq, seed, M, corrupted, args) -> None:
    try:
        from vggt_align.plots import plot_scale_ratios
    except ImportError:  # pragma: no cover
        return
    try:
        args.out_dir.mkdir(parents=True, exist_ok=True)
        plot_scale_ratios({"IRLS only": M["irls"]["scale_ratios"], "SGIA sequential": M["sequential"]["scale_ratios"],
                           "SGIA global": M["global"]["scale_ratios"], "oracle (true scales)": M["oracle"]["scale_ratios"]},
                          args.out_dir / f"sgia_global_scale_ratios_{seq}.png",
                          title=f"KITTI {seq} (simulated, seed {seed}): per-chunk scale ratio")
        if corrupted is not None:
            plot_scale_ratios({"sequential (default gate)": corrupted["sequential"]["scale_ratios_displacement"],
                               "sequential (no gate)": corrupted["sequential_no_gate"]["scale_ratios_displacement"],
                               "global": corrupted["global"]["scale_ratios_displacement"]},
                              args.out_dir / f"sgia_global_corrupted_{seq}.png", band=0.10,
                              title=f"KITTI {seq}: chunk {corrupted['chunk']}'s ground height x2 "
                                    f"(scale ratio by displacement)")
    except Exception as exc:  # noqa: BLE001 - a plot must not lose the numbers
        log.warning("plot failed: %s", exc)


def summarise(rows: list[dict]) -> dict:
    by_seq: dict[str, list[dict]] = {}
    for r in rows:
        by_seq.setdefault(r["sequence"], []).append(r)
    table = []
    for seq, rs in by_seq.items():
        ate = {k: float(np.mean([r["ate"][k] for r in rs])) for k in ("irls", "sequential", "global", "oracle")}
        closed = [r["gap_closed"] for r in rs if r["gap_closed"] is not None]
        table.append({"sequence": seq, "seeds": [r["seed"] for r in rs], "chunks": rs[0]["chunks"],
                      "ate_mean": ate, "gap_closed_min": float(min(closed)) if closed else None,
                      "gap_closed_mean": float(np.mean(closed)) if closed else None,
                      "global_le_sequential_all": all(r["global_le_sequential"] for r in rs)})
    corr = [r["corrupted"] for r in rows if r["corrupted"] is not None]
    online = {}
    for L, D in ONLINE_GRID:
        ratios = [next(o for o in r["online"] if o["window"] == L and o["lag"] == D)["ate_rmse"] / r["ate"]["global"]
                  for r in rows]
        seq_ratios = [next(o for o in r["online"] if o["window"] == L and o["lag"] == D)["ate_rmse"]
                      / r["ate"]["sequential"] for r in rows]
        ms = [next(o for o in r["online"] if o["window"] == L and o["lag"] == D)["solve_ms_median"] for r in rows]
        online[f"L{L}_D{D}"] = {"window": L, "lag": D, "latency_frames": D * (CHUNK - OVERLAP),
                                "latency_s_at_10hz": D * (CHUNK - OVERLAP) / KITTI_HZ,
                                "ate_over_global_mean": float(np.mean(ratios)),
                                "ate_over_global_max": float(np.max(ratios)),
                                "ate_over_sequential_mean": float(np.mean(seq_ratios)),
                                "solve_ms_per_pair_median": float(np.median(ms))}
    big = max(rows, key=lambda r: r["chunks"])
    closed_all = [r["gap_closed"] for r in rows if r["gap_closed"] is not None]
    return {
        "table": table,
        "online": online,
        "targets": {
            "global_le_sequential_every_run": all(r["global_le_sequential"] for r in rows),
            "gap_closed_min": float(min(closed_all)) if closed_all else None,
            "half_gap_closed_every_run": all(c >= 0.5 for c in closed_all),
            "corrupted_runs": len(corr),
            "corrupted_ratio_method": "displacement (path length reads high where the car stands still; "
                                      "path-length results in each run's 'within_10pct_path')",
            "corrupted_global_within_10pct_every_run": all(c["global"]["within_10pct"] for c in corr),
            "corrupted_global_within_10pct_runs": sum(c["global"]["within_10pct"] for c in corr),
            "corrupted_global_max_change_vs_clean": float(max(c["global"]["max_change_vs_clean"] for c in corr))
            if corr else None,
            "corrupted_sequential_no_gate_outside_10pct_runs": sum(not c["sequential_no_gate"]["within_10pct"]
                                                                   for c in corr),
            "corrupted_sequential_default_outside_10pct_runs": sum(not c["sequential"]["within_10pct"] for c in corr),
            "clean_oracle_max_ratio_dev_displacement": float(max(r["max_ratio_dev_displacement"]["oracle"]
                                                                 for r in rows)),
            "clean_oracle_max_ratio_dev_path": float(max(r["max_ratio_dev"]["oracle"] for r in rows)),
            "solve_ms_for_largest": {"chunks": big["chunks"], "solve_ms_median": big["solve_ms_median"],
                                     "host_align_ms_per_pair_median": big["host_align_ms_per_pair_median"],
                                     "host_align_ms_total": big["host_align_ms_total"]},
        },
    }


def print_report(report: dict) -> None:
    print(f"\n{'seq':>4s} {'seeds':>8s} {'chunks':>6s} {'IRLS':>8s} {'sequential':>10s} {'global':>8s} {'oracle':>8s}"
          f" {'gap closed (min)':>17s}  global<=seq")
    for t in report["summary"]["table"]:
        a = t["ate_mean"]
        gc = "n/a" if t["gap_closed_min"] is None else f"{100 * t['gap_closed_min']:.0f} %"
        print(f"{t['sequence']:>4s} {','.join(map(str, t['seeds'])):>8s} {t['chunks']:6d} {a['irls']:8.2f} "
              f"{a['sequential']:10.2f} {a['global']:8.2f} {a['oracle']:8.2f} {gc:>17s}  "
              f"{t['global_le_sequential_all']}")
    print("\nonline (fixed lag): ATE / global ATE (mean over runs), latency, solve ms per pair")
    for k, o in report["summary"]["online"].items():
        print(f"  window {o['window']:3d} lag {o['lag']:2d} ({o['latency_s_at_10hz']:4.1f} s at 10 Hz): "
              f"x{o['ate_over_global_mean']:.3f} of global (max x{o['ate_over_global_max']:.3f}), "
              f"x{o['ate_over_sequential_mean']:.3f} of sequential, {o['solve_ms_per_pair_median']:.1f} ms")
    print("\ncorrupted invariant (2x), max |scale ratio - 1| by displacement [by path]: sequential / "
          "sequential without gate / global; clean oracle")
    for r in report["runs"]:
        c = r["corrupted"]
        if c is not None:
            cells = " / ".join(f"{c[k]['max_ratio_dev_displacement']:.3f} [{c[k]['max_ratio_dev']:.3f}]"
                               for k in ("sequential", "sequential_no_gate", "global"))
            w = c["global"].get("weight_of_corrupted_invariant")
            print(f"  {r['sequence']} seed {r['seed']} chunk {c['chunk']:3d}: {cells}; oracle "
                  f"{r['max_ratio_dev_displacement']['oracle']:.3f} [{r['max_ratio_dev']['oracle']:.3f}]; "
                  f"weight {w:.4f}" if w is not None else "")
    t = report["summary"]["targets"]
    s = t["solve_ms_for_largest"]
    print(f"\nsolve for {s['chunks']} chunks: {s['solve_ms_median']:.1f} ms; host IRLS "
          f"{s['host_align_ms_per_pair_median']:.0f} ms per pair, {s['host_align_ms_total'] / 1e3:.1f} s in all")
    print("targets:", json.dumps({k: v for k, v in t.items() if k != "solve_ms_for_largest"}))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", nargs="+", default=["00", "03", "04", "05", "07"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="seeds of the shorter sequences")
    ap.add_argument("--long-seeds", nargs="+", type=int, default=[0, 1],
                    help="seeds of the sequences over --long-frames frames (00, 05)")
    ap.add_argument("--long-frames", type=int, default=2000)
    ap.add_argument("--height", type=int, default=42)
    ap.add_argument("--width", type=int, default=136)
    ap.add_argument("--occlusion", type=float, default=0.1, help="fraction of chunks with the ground hidden")
    ap.add_argument("--timing-repeats", type=int, default=20)
    ap.add_argument("--plot-sequence", default="07")
    ap.add_argument("--max-frames", type=int, default=None, help="first N frames of each sequence only")
    args, out_dir = parse_run_args(ap, argv, QUICK)
    args.out_dir = out_dir
    logging.basicConfig(level=logging.ERROR)
    missing = [s for s in args.sequences if trajectory_path(s) is None]
    if missing:
        print(f"KITTI ground truth missing for {missing} (expected in {KITTI}); running the others", file=sys.stderr)
    seqs = [s for s in args.sequences if s not in missing]
    if not seqs:
        return 2
    args.long = [s for s in seqs if len(trajectory(s, args.max_frames)) > args.long_frames]
    t0 = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory(prefix="sgia_global_") as tmp:
        for seq in seqs:
            for seed in (args.long_seeds if seq in args.long else args.seeds):
                rows.append(run_one(seq, seed, args, Path(tmp)))
    report = {
        "benchmark": "sgia_global",
        "quick": bool(args.quick),
        "command": "python benchmarks/bench_sgia_global.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "simulator": {"height": args.height, "width": args.width, "chunk_size": CHUNK, "overlap": OVERLAP,
                      "occlusion": args.occlusion, "other": "SimConfig defaults"},
        "sgia_config": SGIAConfig(mode="global").to_dict(),
        "global_settings": GlobalSettings().__dict__,
        "oracle": "pair k scale = true_scale_k / true_scale_{k+1} (chunk units per metre at the chunk centre), "
                  "host rotation, pivot-preserving translation",
        "machine": {"cpus": os.cpu_count(),
                    "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
        "seconds": time.perf_counter() - t0,
        "runs": rows,
    }
    report["summary"] = summarise(rows)
    print_report(report)
    out = write_json(args.out_dir, "sgia_global.json", report, indent=1,
                     default=lambda o: None if isinstance(o, float) and not math.isfinite(o) else str(o))
    print(f"\nwrote {out} ({report['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
