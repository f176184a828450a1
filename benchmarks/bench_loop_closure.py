"""Loop closure with SGIA on KITTI 00, 05, 07 and 00's first 1600 frames (one loop edge, end to
start, as KITTI 09), both in-tree loops and the real VGGT-Long, several seeds (docs/benchmarks.md).

Every variant (host, host + loop closure, SGIA with its defaults alone and with loop closure, the
same with the scale-locked loop pose graph forced on ('locked', ``loop_lock=True``) and off
('unlocked', ``loop_lock=False``), an injected false loop) runs on the same simulated predictions;
loop chunks are predicted by the same simulated model at another time (their own independent
draws of every error).  ATE over seeds, every seed's change of SGIA with loop closure against SGIA
alone, and the loop-closure time per edge.  With ``--vggt-long CHECKOUT`` the unmodified real
VGGT-Long (``benchmarks/real_hosts/vggt_long.py``, its pypose Sim(3) graph) runs the rows of
:data:`REAL_VARIANTS` on :data:`REAL_SEQS`.  Writes ``loop_closure.json`` and ``loop_closure.md``.
A sequence ``NN:F`` is KITTI NN's first F frames.

    python benchmarks/bench_loop_closure.py [--vggt-long CHECKOUT] [--out DIR]
    python benchmarks/bench_loop_closure.py --quick --out /tmp/q   # 07, seed 0, the loop-closure variants
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from cli_options import parse_run_args, write_json, write_text
from kitti_data import trajectory

import sgia_plugin
from chunk_adapters import get_attachment
from chunk_adapters.reference_hosts.swiftvggt import SwiftVGGT
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.loop_model import LoopSimulatedModel, far_pair, loop_pairs_from_trajectory
from chunk_adapters.sim.model import SimConfig, SimulatedModel
from chunk_adapters.sim.simulated_swift import SimulatedSwiftModel
from vggt_align import evaluation

CHUNK, OVERLAP = 60, 30

VARIANTS = {                         # name -> (loop closure, SGIA options or None, false loop)
    "host": (False, None, False),
    "host+LC": (True, None, False),
    "SGIA": (False, {}, False),
    "SGIA+LC": (True, {}, False),
    "SGIA+LC locked": (True, {"loop_lock": True}, False),
    "SGIA+LC unlocked": (True, {"loop_lock": False}, False),
    "host+LC false loop": (True, None, True),
    "SGIA+LC false loop": (True, {}, True),
}
TABLE = ["host", "host+LC", "SGIA", "SGIA+LC", "SGIA+LC locked", "SGIA+LC unlocked", "SGIA+LC false loop"]
#: (with loop closure, alone): the per-seed comparisons of the "never costs" table
AGAINST_ALONE = [("SGIA+LC", "SGIA"), ("SGIA+LC false loop", "SGIA"), ("SGIA+LC locked", "SGIA"),
                 ("SGIA+LC unlocked", "SGIA")]
#: the real VGGT-Long's rows (the harness of benchmarks/real_hosts)
REAL_SEQS = ["00:1600", "07"]
REAL_VARIANTS = ["host+LC", "SGIA", "SGIA+LC", "SGIA+LC false loop"]
#: --quick: KITTI 07 (the loop at its end), seed 0, both hosts, the loop-closure variants
QUICK = {"seqs": ["07"], "seeds": [0],
         "variants": ["host+LC", "host+LC false loop", "SGIA", "SGIA+LC", "SGIA+LC false loop", "SGIA+LC locked"]}

log = logging.getLogger("bench_loop_closure")


class CachedModel:
    """Memoises ``predict_chunk`` by frame list (every variant sees the same predictions);
    returns copies so that no host can change the cache."""

    def __init__(self, model):
        self.model = model
        self._cache: dict[tuple, dict] = {}

    def __getattr__(self, name):
        return getattr(self.model, name)

    def predict_chunk(self, frames):
        key = tuple(int(f) for f in frames)
        if key not in self._cache:
            self._cache[key] = self.model.predict_chunk(list(key))
        return copy.deepcopy(self._cache[key])

    def infer_chunk(self, image_paths):
        from chunk_adapters.sim.model import frame_number

        return self.predict_chunk([frame_number(p) for p in image_paths])


def _timed(obj, name, sink: list):
    orig = getattr(obj, name)

    def wrapper(*a, **k):
        t0 = time.perf_counter()
        try:
            return orig(*a, **k)
        finally:
            sink.append((time.perf_counter() - t0) * 1e3)

    setattr(obj, name, wrapper)


def run_real(checkout: str, gt: np.ndarray, models: dict, loops: bool, sgia: dict | None, false: bool,
             workdir: str) -> dict:
    """One run of the unmodified real VGGT-Long (benchmarks/real_hosts) on the same predictions."""
    from real_hosts.vggt_long import run_vggt_long

    model = models["false" if false else "true"]
    plugins: list = []

    def install(p):
        plugins.append(sgia_plugin.install(p, **sgia))
        return plugins[-1]

    t0 = time.perf_counter()
    run = run_vggt_long(checkout, model, workdir, loop=loops, install=install if sgia is not None else None,
                        config={"Model": {"chunk_size": CHUNK, "overlap": OVERLAP, "align_method": "numba",
                                          "Pointcloud_Save": {"sample_ratio": 0.001}}}, merge_plys=False)
    plugin = plugins[0] if plugins else None
    recs = plugin.loop_diagnostics if plugin is not None else []
    return {"ate": float(evaluation.evaluate_trajectory(gt, run.poses)["ate_rmse"]), "wall_s": time.perf_counter() - t0,
            "loop_items": len(model.loop_pairs()) if loops else 0, "loop_edges_kept":
                sum(1 for r in recs if r.get("source") != "rejected") if plugin is not None else None,
            "rejected": sum(1 for r in recs if r.get("source") == "rejected"), "host_loop_align_ms_per_edge": None,
            "sgia_loop_ms_per_edge": None, "pose_graph_ms_per_edge": None, "loop_graph": run.loop_graph,
            "loop_lock": plugin.loop_lock_diagnostics if plugin is not None else None, "restored": run.restored}


def run_variant(host: str, gt: np.ndarray, models: dict, loops: bool, sgia: dict | None, false: bool,
                workdir: str) -> dict:
    model = models["false" if false else "true"]
    align_ms: list = []
    if host == "vggt-long":
        cfg = default_config(CHUNK, OVERLAP, loop_enable=loops, temp_files_location="cpu_memory")
        p = VGGT_Long(None, workdir, cfg, model=model, img_list=model.image_paths())
        _timed(p, "_align_loops", align_ms)
    else:
        args = {"output_path": workdir, "chunk_size": CHUNK, "overlap_size": OVERLAP, "min_overlap_pixels": 1000}
        m = SimulatedSwiftModel(model if loops else model.model)
        p = SwiftVGGT(args, model=m, image_paths=model.image_paths())
        _timed(p, "get_sim3_for_loops", align_ms)
    plugin = sgia_plugin.install(p, **sgia) if sgia is not None else None
    t0 = time.perf_counter()
    graph_choice = None
    try:
        p.run()
        if plugin is not None:
            graph_choice = get_attachment(p).ledger.loop_graph
    finally:
        if plugin is not None:
            plugin.uninstall()
    wall = time.perf_counter() - t0
    poses = p.camera_poses()
    ate = float(evaluation.evaluate_trajectory(gt, poses)["ate_rmse"])
    n_edges = len(p.loop_sim3_list)
    n_items = len(getattr(p, "loop_predict_list", None) or getattr(p, "loop_prediction_list", None) or [])
    graph = None
    if loops and (graph_choice or {}).get("optimizer") != "locked":
        graph = p.loop_optimizer.last
    sgia_loop_ms = [r.get("ms", 0.0) for r in (plugin.loop_diagnostics if plugin is not None else [])]
    rejected = sum(1 for r in (plugin.loop_diagnostics if plugin is not None else []) if r.get("source") == "rejected")
    return {"ate": ate, "wall_s": wall, "loop_items": n_items, "loop_edges_kept": n_edges, "rejected": rejected,
            "host_loop_align_ms_per_edge": (sum(align_ms) / n_items) if (loops and n_items) else None,
            "sgia_loop_ms_per_edge": float(np.mean(sgia_loop_ms)) if sgia_loop_ms else None,
            "pose_graph_ms_per_edge": (graph.ms / max(n_edges, 1)) if graph is not None and graph.ms
            else ((graph_choice or {}).get("ms", 0.0) / max(n_edges, 1) if (graph_choice or {}).get("ms") else None),
            "loop_graph": graph_choice,
            "loop_lock": plugin.loop_lock_diagnostics if plugin is not None else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seqs", nargs="+", default=["00", "00:1600", "05", "07"],
                    help="KITTI sequences; NN:F is NN's first F frames")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--hosts", nargs="+", default=["vggt-long", "swiftvggt"], choices=["vggt-long", "swiftvggt"])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--vggt-long", default=None, help="a VGGT-Long checkout: add the real host's rows")
    ap.add_argument("--resummarise", type=Path, default=None, help="only rebuild the tables from a JSON file")
    args, out_dir = parse_run_args(ap, argv, QUICK)
    if args.resummarise is not None:
        data = json.loads(args.resummarise.read_text())
        data["summary"] = summarise(data["rows"])
        args.seeds = sorted({r["seed"] for r in data["rows"]})
        write_json(out_dir, "loop_closure.json", data, indent=1, default=float)
        write_text(out_dir, "loop_closure.md", markdown(data["summary"], args))
        print(markdown(data["summary"], args))
        return 0
    logging.basicConfig(level=logging.ERROR)
    sim = SimConfig(height=12, width=40)
    rows = []
    t_all = time.perf_counter()
    for seq in args.seqs:
        name, _, cut = seq.partition(":")
        gt = trajectory(name, max_frames=int(cut) if cut else None)
        pairs = loop_pairs_from_trajectory(gt)
        for seed in args.seeds:
            cfg = SimConfig(**{**sim.__dict__, "seed": int(seed)})
            base = CachedModel(SimulatedModel(gt, cfg))
            fp = far_pair(gt, seed=seed)
            models = {"true": LoopSimulatedModel(base, loop_pairs=pairs),
                      "false": LoopSimulatedModel(base, loop_pairs=pairs, false_loops=[fp])}
            hosts = list(args.hosts) + (["real VGGT-Long"] if args.vggt_long and seq in REAL_SEQS else [])
            for host in hosts:
                for name in args.variants:
                    if host == "real VGGT-Long" and name not in REAL_VARIANTS:
                        continue
                    loops, sgia, false = VARIANTS[name]
                    with tempfile.TemporaryDirectory() as d:
                        if host == "real VGGT-Long":
                            rec = run_real(args.vggt_long, gt, models, loops, sgia, false, str(Path(d) / "run"))
                        else:
                            rec = run_variant(host, gt, models, loops, sgia, false, d)
                    rec.update(host=host, seq=seq, seed=seed, variant=name, n_frames=len(gt), loop_pairs=len(pairs),
                               false_pair=list(fp) if false else None)
                    rows.append(rec)
                    print(f"{host:9s} {seq} seed {seed} {name:20s} ATE {rec['ate']:8.3f} m  "
                          f"({rec['wall_s']:.1f} s, {rec['loop_edges_kept']} edges)", flush=True)
    summary = summarise(rows)
    out = {"command": "python benchmarks/bench_loop_closure.py " + " ".join(argv or sys.argv[1:]),
           "quick": bool(args.quick), "sim": {**sim.__dict__}, "chunk_size": CHUNK, "overlap": OVERLAP, "rows": rows,
           "summary": summary, "total_s": time.perf_counter() - t_all}
    write_json(out_dir, "loop_closure.json", out, indent=1, default=float)
    md = markdown(summary, args)
    write_text(out_dir, "loop_closure.md", md)
    print(md)
    return 0


def _per_seed_change(sub: list[dict], variant: str, against: str) -> list[float]:
    """ATE(variant) / ATE(against) - 1 for every seed that ran both (first run of each)."""
    ch = []
    for seed in sorted({r["seed"] for r in sub}):
        a = [r["ate"] for r in sub if r["variant"] == against and r["seed"] == seed]
        b = [r["ate"] for r in sub if r["variant"] == variant and r["seed"] == seed]
        if a and b:
            ch.append(b[0] / a[0] - 1.0)
    return ch


def summarise(rows: list[dict]) -> dict:
    out: dict = {}
    keys = sorted({(r["host"], r["seq"]) for r in rows})
    for host, seq in keys:
        sub = [r for r in rows if r["host"] == host and r["seq"] == seq]
        cell = {}
        for name in VARIANTS:
            v = [r["ate"] for r in sub if r["variant"] == name]
            if v:
                cell[name] = {"mean": float(np.mean(v)), "std": float(np.std(v)), "n": len(v)}
        for clean, false in (("host+LC", "host+LC false loop"), ("SGIA+LC", "SGIA+LC false loop")):
            ch = _per_seed_change(sub, false, clean)
            if ch:
                cell[f"false loop change {clean}"] = {"mean": float(np.mean(ch)), "max_abs": float(np.max(np.abs(ch)))}
        for key in ("host_loop_align_ms_per_edge", "sgia_loop_ms_per_edge", "pose_graph_ms_per_edge"):
            v = [r[key] for r in sub if r.get(key) is not None]
            cell[key] = float(np.median(v)) if v else None
        for with_lc, alone in AGAINST_ALONE:
            ch = _per_seed_change(sub, with_lc, alone)
            if ch:
                cell[f"vs alone {with_lc}"] = {"mean": float(np.mean(ch)), "worst": float(np.max(ch))}
        locked = [r for r in sub if (r.get("loop_graph") or {}).get("optimizer") == "locked"]
        cell["locked_runs"] = len(locked)
        cell["loop_items"] = max(r["loop_items"] for r in sub if r["variant"] == "host+LC") \
            if any(r["variant"] == "host+LC" for r in sub) else None
        auto = [r for r in sub if r["variant"] == "SGIA+LC" and r.get("loop_lock")]
        cell["auto_lock_chose"] = sorted({str(r["loop_lock"].get("chosen")) for r in auto})
        cell["rejected_false"] = [r.get("rejected") for r in sub if r["variant"] == "SGIA+LC false loop"]
        out[f"{host} {seq}"] = cell
    return out


def markdown(summary: dict, args) -> str:
    lines = ["ATE RMSE (m) after Sim(3) alignment, mean ± σ over seeds " + ", ".join(map(str, args.seeds)) +
             f"; simulated VGGT on the KITTI trajectories (12x40 point maps, chunks {CHUNK}/{OVERLAP}; the "
             "simulator's default errors: scale bias N(4 %, 1 %) across each chunk, yaw bend, noise; loop chunks "
             "drawn independently, as the same model at another time). SGIA: its defaults (global solve, "
             "attitude and loop_lock 'auto'). `python benchmarks/bench_loop_closure.py`", "",
             "| host | seq | loops | " + " | ".join(TABLE) + " | auto lock chose |", "|" + "---|" * (4 + len(TABLE))]
    for key, cell in summary.items():
        host, seq = key.rsplit(" ", 1)
        vals = [f"{cell[n]['mean']:.2f} ± {cell[n]['std']:.2f}" if n in cell else "–" for n in TABLE]
        lines.append(f"| {host} | {seq} | {cell['loop_items']} | " + " | ".join(vals) + " | "
                     + (", ".join(cell.get("auto_lock_chose") or []) or "–") + " |")
    lines += ["", "Injected false loop: relative ATE change (mean over seeds; largest |change| in brackets)", "",
              "| host | seq | host+LC | SGIA+LC |", "|---|---|---|---|"]
    for key, cell in summary.items():
        host, seq = key.rsplit(" ", 1)
        f = lambda k: (f"{100 * cell[k]['mean']:+.1f} % ({100 * cell[k]['max_abs']:.1f} %)"  # noqa: E731
                       if k in cell else "–")
        lines.append(f"| {host} | {seq} | {f('false loop change host+LC')} | "
                     f"{f('false loop change SGIA+LC')} |")
    lines += ["", "Loop closure against no loop closure, per seed: ATE(with LC) / ATE(alone) - 1, mean over seeds "
              "[worst seed] (at or below 0: loop closure never costs)", "",
              "| host | seq | " + " | ".join(f"{a} vs {b}" for a, b in AGAINST_ALONE) + " |",
              "|" + "---|" * (2 + len(AGAINST_ALONE))]
    for key, cell in summary.items():
        host, seq = key.rsplit(" ", 1)
        v = lambda k: (f"{100 * cell[k]['mean']:+.1f} % [{100 * cell[k]['worst']:+.1f} %]"  # noqa: E731
                       if k in cell else "–")
        lines.append(f"| {host} | {seq} | " + " | ".join(v(f"vs alone {a}") for a, _ in AGAINST_ALONE) + " |")
    lines += ["", "Loop closure run time per loop edge (ms, median over runs; this machine's CPU)", "",
              "| host | seq | host loop alignment | SGIA post_loop_alignment | pose graph |", "|---|---|---|---|---|"]
    for key, cell in summary.items():
        host, seq = key.rsplit(" ", 1)
        g = lambda k: f"{cell[k]:.1f}" if cell.get(k) is not None else "–"  # noqa: E731
        lines.append(f"| {host} | {seq} | {g('host_loop_align_ms_per_edge')} | {g('sgia_loop_ms_per_edge')} | "
                     f"{g('pose_graph_ms_per_edge')} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
