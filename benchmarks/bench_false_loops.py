"""False loops that look right: same heading, 50-300 m apart, on one KITTI trajectory (docs/benchmarks.md).

Per false loop, the ATE of host + LC, SGIA + LC (pairwise) and global + LC, and which SGIA
gate rejected it; writes ``false_loops.json``.

    python benchmarks/bench_false_loops.py 05 [--out DIR]   # about a minute per sequence and loop
    python benchmarks/bench_false_loops.py --quick --out /tmp/q   # seconds: one loop in 400 frames of 07
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time

import numpy as np
from cli_options import parse_run_args, write_json
from kitti_data import trajectory

import sgia_plugin
from chunk_adapters import get_attachment
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.loop_model import LoopSimulatedModel, loop_pairs_from_trajectory
from chunk_adapters.sim.model import SimConfig, SimulatedModel
from vggt_align import evaluation

VARIANTS = (("host+LC", None), ("SGIA+LC", {"mode": "sequential"}), ("global+LC", {"mode": "global"}))
#: --quick: one false loop in the first 400 frames of the shipped KITTI 07
QUICK = {"sequence": "07", "max_frames": 400, "loops": 1}


def hard_false_pairs(gt: np.ndarray, n: int = 3, seed: int = 5) -> list[tuple[int, int, float, float]]:
    """``n`` frame pairs (i, j, metres apart, heading difference in degrees), seeded."""
    c, h = gt[:, :3, 3], gt[:, :3, 2]
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(100000):
        if len(out) == n:
            break
        i = int(rng.integers(300, len(gt)))
        j = int(rng.integers(0, i - 200))
        d = float(np.linalg.norm(c[i] - c[j]))
        ang = float(np.degrees(np.arccos(np.clip(h[i] @ h[j], -1.0, 1.0))))
        if 50.0 <= d <= 300.0 and ang < 10.0:
            out.append((i, j, d, ang))
    return out


def run_false_loop(gt: np.ndarray, base: SimulatedModel, pairs: list, false: tuple[int, int],
                   sgia: dict | None) -> dict:
    """One VGGT-Long run with loop closure and the false loop ``false`` (frame pair), SGIA
    installed with ``sgia`` options (None: the host alone); its ATE, SGIA's rejections and the
    loop optimiser that ran ('locked', 'host'; None without SGIA)."""
    model = LoopSimulatedModel(base, loop_pairs=pairs, false_loops=[false])
    cfg = default_config(60, 30, loop_enable=True, temp_files_location="cpu_memory")
    with tempfile.TemporaryDirectory() as work:
        p = VGGT_Long(None, work, cfg, model=model, img_list=base.image_paths())
        plugin = sgia_plugin.install(p, **sgia) if sgia is not None else None
        graph = None
        try:
            p.run()
            if plugin is not None:
                graph = (get_attachment(p).ledger.loop_graph or {}).get("optimizer")
        finally:
            if plugin is not None:
                plugin.uninstall()
        ate = float(evaluation.evaluate_trajectory(gt, p.camera_poses())["ate_rmse"])
    why = [r.get("reason") for r in (plugin.loop_diagnostics if plugin else []) if r.get("source") == "rejected"]
    return {"ate_rmse": ate, "rejected": why, "loop_graph": graph}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", nargs="?", default="05", help="KITTI sequence (default 05)")
    ap.add_argument("--max-frames", type=int, default=None, help="first N frames only")
    ap.add_argument("--loops", type=int, default=3, help="false loops to try")
    args, out_dir = parse_run_args(ap, argv, QUICK)
    logging.basicConfig(level=logging.ERROR)
    t0 = time.perf_counter()
    seq = args.sequence
    gt = trajectory(seq, args.max_frames)
    base = SimulatedModel(gt, SimConfig(height=12, width=40))
    pairs = loop_pairs_from_trajectory(gt)
    rows = []
    for i, j, d, ang in hard_false_pairs(gt, n=args.loops):
        for name, opts in VARIANTS:
            rec = run_false_loop(gt, base, pairs, (i, j), opts)
            rows.append({"false_loop": [i, j], "distance_m": d, "heading_deg": ang, "variant": name, **rec})
            print(f"KITTI {seq} false loop ({i}, {j}) {d:.0f} m apart, {ang:.0f} deg: {name:9s} ATE "
                  f"{rec['ate_rmse']:.3f} m; rejected: {rec['rejected']}", flush=True)
    report = {"benchmark": "false_loops", "sequence": seq, "frames": len(gt), "quick": bool(args.quick),
              "true_loop_pairs": len(pairs), "rows": rows, "seconds": time.perf_counter() - t0}
    print(f"wrote {write_json(out_dir, 'false_loops.json', report)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
