"""``seams.png``: one seam's shared-frame points from above, run against run (host vs SGIA), and
the per-seam median distance along the sequence, in the ground truth's frame and metres.

Each realign run folder holds ``camera_poses.txt``, ``diagnostics.json`` (``seams``) and
``seams.npz`` (:mod:`vggt_align.dense.seams`); a run is mapped into the ground-truth frame by
the Sim(3) of its own ATE alignment, so runs in different units are drawn to one scale.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.io.pose_io import read_poses
from vggt_align.dense.seams import SEAM_POINTS_FILE, read_seam_points
from vggt_align.evaluation import align_trajectory

__all__ = ["RunSeams", "load_run_seams", "plot_seams"]


@dataclass
class RunSeams:
    """One run's seams in the ground-truth frame: ``points[pair] = (a (n,3), b (n,3))`` metres,
    ``medians[pair]`` metres (None where unmeasured), ``frames[pair]`` its first shared frame."""

    points: dict
    medians: list
    frames: list
    to_gt: Sim3


def load_run_seams(run_dir: str | os.PathLike, gt_poses: np.ndarray, with_scale: bool = True) -> RunSeams:
    """A realign output folder's seams, mapped into the ground truth's frame (metres)."""
    d = Path(run_dir)
    for name in ("camera_poses.txt", "diagnostics.json", SEAM_POINTS_FILE):
        if not (d / name).is_file():
            raise FileNotFoundError(f"{d / name}: missing (a realign output folder holds camera_poses.txt, "
                                    f"diagnostics.json and {SEAM_POINTS_FILE})")
    est = read_poses(d / "camera_poses.txt")
    G = np.asarray(gt_poses, dtype=np.float64)
    if est.shape[0] != G.shape[0]:
        raise ValueError(f"{d / 'camera_poses.txt'} has {est.shape[0]} poses, the ground truth {G.shape[0]}")
    S = align_trajectory(G[:, :3, 3], est[:, :3, 3], with_scale=with_scale)
    rows = json.loads((d / "diagnostics.json").read_text())["seams"]["pairs"]
    medians = [None if r["median"] is None else r["median"] * S.s for r in rows]
    frames = [None if r["frames"] is None else r["frames"][0] for r in rows]
    pts = {i: (S.apply(a), S.apply(b)) for i, (a, b) in read_seam_points(d / SEAM_POINTS_FILE).items()}
    return RunSeams(pts, medians, frames, S)


def plot_seams(runs: Mapping[str, RunSeams], path: str | os.PathLike, seam: int | None = None,
               title: str = "Seams between neighbouring chunks") -> Path:
    """Top: for each run, seam ``seam``'s points of chunk k and chunk k+1 from above (x against
    z, metres; default: the middle seam).  Bottom: every run's per-seam median along the sequence."""
    from vggt_align.plots import _COLOURS, _figure, _save

    if not runs:
        raise ValueError("plot_seams: no runs")
    common = sorted(set.intersection(*[set(r.points) for r in runs.values()]))
    if not common:
        raise ValueError("plot_seams: the runs share no sampled seam")
    k = common[len(common) // 2] if seam is None else int(seam)
    if k not in common:
        raise ValueError(f"plot_seams: seam {k} was not sampled in every run (have {common[:3]}...{common[-3:]})")
    n = len(runs)
    fig = _figure((4.2 * n, 8.0))
    grid = fig.add_gridspec(2, n, height_ratios=[1.4, 1.0], hspace=0.35)
    for j, (label, r) in enumerate(runs.items()):
        ax = fig.add_subplot(grid[0, j])
        a, b = r.points[k]
        centre = np.mean(np.concatenate([a, b]), axis=0)   # each panel about its own seam
        ax.scatter(a[:, 0] - centre[0], a[:, 2] - centre[2], s=2, color="#1f77b4", alpha=0.6, label=f"chunk {k}")
        ax.scatter(b[:, 0] - centre[0], b[:, 2] - centre[2], s=2, color="#ff7f0e", alpha=0.6, label=f"chunk {k + 1}")
        med = r.medians[k]
        ax.set_title(f"{label}: seam {k}" + ("" if med is None else f", median {med:.3f} m"), fontsize=9)
        ax.set_xlabel("x [m], about the seam's centroid")
        ax.set_ylabel("z [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7, markerscale=4, loc="best")
        ax.grid(alpha=0.3)
    ax = fig.add_subplot(grid[1, :])
    for j, (label, r) in enumerate(runs.items()):
        x = np.arange(len(r.medians))
        y = np.array([np.nan if v is None else v for v in r.medians])
        ax.plot(x, y, "o-", ms=3, color=_COLOURS[j % len(_COLOURS)],
                label=f"{label} (median {np.nanmedian(y):.3f} m)" if np.isfinite(y).any() else label)
    ax.axvline(k, color="grey", ls=":", lw=1)
    ax.set_xlabel("seam (chunk k | k+1)")
    ax.set_ylabel("median pixel distance [m]")
    ax.set_title("per-seam median distance of the shared frames' points", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)
