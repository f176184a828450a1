"""The suite's speed table: every (loop, method) timed several times on one simulated
sequence, in a seeded random order, so that no method always runs first (cold caches,
other work on the machine) and each figure is a median with its spread.

Each timing run aligns the same cached chunk files (simulated once); the figures are the
host aligner's milliseconds per pair, SGIA's milliseconds per chunk and the alignment's
frames per second, exactly as the accuracy runs record them.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from suite_runners import run_swiftvggt, run_vggt_long

from chunk_adapters.io.pose_io import read_poses, write_poses
from chunk_adapters.sim.model import SimConfig, load_trajectory
from chunk_adapters.sim.run import simulate_chunks

__all__ = ["SpeedPlan", "run_speed", "speed_table"]

log = logging.getLogger("benchmarks.suite")

_FIELDS = ("host_ms_per_pair", "sgia_ms_per_chunk", "fps")


@dataclass(frozen=True)
class SpeedPlan:
    """Which runs are timed: ``repeats`` of every (loop, method) on the first ``frames``
    frames of ``sequence``, shuffled with ``seed``."""

    sequence: str = "07"
    frames: int = 600
    repeats: int = 5
    seed: int = 0
    loops: tuple = ("vggt_long", "swiftvggt")
    methods: tuple = ("host", "ground", "ground_width", "adaptive", "global")


def run_speed(sp: SpeedPlan, gt_path: Path, height: int, width: int, chunk_size: int, overlap: int,
              work: Path, swift_ok: bool = True) -> dict:
    """Time every (loop, method) ``sp.repeats`` times in a shuffled order.

    :return: ``{"plan": ..., "order": [[loop, method, repeat], ...], "runs": [records]}``;
        each record has ``loop``, ``method``, ``repeat``, ``position`` (its place in the
        order) and the timing fields of the accuracy runs.
    """
    gt = load_trajectory(gt_path, max_frames=sp.frames)
    d = Path(work) / f"speed_{sp.sequence}"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    try:
        gt_txt = write_poses(d / "gt.txt", gt, fmt="kitti")
        truth = simulate_chunks(d / "chunks", gt_txt, chunk_size, overlap, SimConfig(height=height, width=width,
                                                                                     seed=sp.seed))
        gt = read_poses(d / "chunks" / "gt_poses_kitti.txt")
        windows = [tuple(w) for w in truth["windows"]]
        jobs = [(loop, m, r) for loop in sp.loops if loop != "swiftvggt" or swift_ok
                for m in sp.methods for r in range(sp.repeats)]
        order = [jobs[i] for i in np.random.default_rng(sp.seed).permutation(len(jobs))]
        runs = []
        for pos, (loop, method, rep) in enumerate(order):
            out = d / f"out_{pos}"
            t = time.perf_counter()
            if loop == "vggt_long":
                rec = run_vggt_long(d / "chunks", out, gt, windows, overlap, method, sp.seed)
            else:
                rec = run_swiftvggt(d / "chunks", out, truth, gt, windows, overlap, method, sp.seed)
            shutil.rmtree(out, ignore_errors=True)
            runs.append({"loop": loop, "method": method, "repeat": rep, "position": pos,
                         "n_frames": int(len(gt)), "n_pairs": len(windows) - 1,
                         "wall_seconds": time.perf_counter() - t,
                         **{k: rec.get(k) for k in _FIELDS}})
            log.info("  speed %d/%d %-9s %-12s %.2f s", pos + 1, len(order), loop, method, runs[-1]["wall_seconds"])
        return {"plan": {**sp.__dict__, "loops": list(sp.loops), "methods": list(sp.methods)},
                "order": [list(x) for x in order], "runs": runs}
    finally:
        shutil.rmtree(d, ignore_errors=True)


def _spread(values: Sequence[float | None]) -> dict | None:
    v = np.array([x for x in values if x is not None], dtype=np.float64)
    if v.size == 0:
        return None
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "min": float(v.min()), "max": float(v.max()),
            "n": int(v.size)}


def speed_table(result: dict) -> list[dict]:
    """Per (loop, method), in the plan's order: median, quartiles, min and max of each timing field."""
    out = []
    for loop in result["plan"]["loops"]:
        for method in result["plan"]["methods"]:
            rs = [r for r in result["runs"] if r["loop"] == loop and r["method"] == method]
            if rs:
                out.append({"loop": loop, "method": method, "runs": len(rs),
                            **{k: _spread([r[k] for r in rs]) for k in _FIELDS}})
    return out
