"""False loops that look right: same heading, 50-300 m apart, on one KITTI trajectory.

``bench_loop_closure.py`` injects one false loop between two places at least 150 m apart
(any heading; the rotation gate catches most).  Here the false loops are chosen to be hard:
both places face the same way (within 10 deg), so only the translation gate
(``loop_max_translation_ratio``) can catch them.  Prints, per false loop, the ATE of the
host + LC, SGIA + LC (pairwise) and global + LC, and which SGIA gate rejected it.

Run: ``python benchmarks/bench_false_loops.py 05`` (about a minute per sequence and loop).
"""

from __future__ import annotations

import logging
import sys
import tempfile
from pathlib import Path

import numpy as np

import sgia_plugin
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.loop_model import LoopSimulatedModel, loop_pairs_from_trajectory
from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory
from vggt_align import evaluation

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_odometry_gt"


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


def main(seq: str = "05") -> None:
    logging.basicConfig(level=logging.ERROR)
    gt = load_trajectory(KITTI / f"{seq}.txt")
    base = SimulatedModel(gt, SimConfig(height=12, width=40))
    pairs = loop_pairs_from_trajectory(gt)
    for i, j, d, ang in hard_false_pairs(gt):
        for name, opts in (("host+LC", None), ("SGIA+LC", {"mode": "sequential"}), ("global+LC", {"mode": "global"})):
            model = LoopSimulatedModel(base, loop_pairs=pairs, false_loops=[(i, j)])
            cfg = default_config(60, 30, loop_enable=True, temp_files_location="cpu_memory")
            p = VGGT_Long(None, tempfile.mkdtemp(), cfg, model=model, img_list=base.image_paths())
            plugin = sgia_plugin.install(p, **opts) if opts else None
            p.run()
            if plugin is not None:
                plugin.uninstall()
            ate = evaluation.evaluate_trajectory(gt, p.camera_poses())["ate_rmse"]
            why = [r.get("reason") for r in (plugin.loop_diagnostics if plugin else []) if r.get("source") == "rejected"]
            print(f"KITTI {seq} false loop ({i}, {j}) {d:.0f} m apart, {ang:.0f} deg: {name:9s} ATE {ate:.3f} m; "
                  f"rejected: {why}", flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:])
