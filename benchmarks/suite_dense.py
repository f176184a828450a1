"""The suite's dense rows: Accuracy / Completeness / Chamfer of VGGT-Long's point cloud against
the simulated LiDAR ground truth, host vs SGIA pairwise (ground) vs SGIA global.

For a dense unit the simulator also writes ``gt_cloud.ply`` (:mod:`chunk_adapters.sim.lidar`,
a scan every ``LIDAR_STRIDE`` frames); realign writes VGGT-Long's ``pcd/combined_pcd.ply``
(its own rule and file layout, sample ratio ``PCD_SAMPLE_RATIO``); ``vggt-align eval``'s dense
metrics compare them after the ATE's Sim(3), both clouds voxel-downsampled to ``VOXEL`` m.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from chunk_adapters.sim.lidar import LidarConfig
from vggt_align import evaluation
from vggt_align.dense.clouds import read_cloud
from vggt_align.dense.evaluate import DenseEvalConfig, evaluate_clouds

__all__ = ["DENSE_METHODS", "LIDAR", "PCD_SAMPLE_RATIO", "VOXEL", "dense_record", "dense_lines", "DENSE_NOTE"]

DENSE_METHODS = ("host", "ground", "global")
LIDAR_STRIDE = 10
LIDAR = LidarConfig(frame_stride=LIDAR_STRIDE)
PCD_SAMPLE_RATIO = 0.1
VOXEL = 0.2
FSCORE_THRESHOLD = 0.5
MAX_RANGE = 30.0
_KEYS = ("accuracy", "completeness", "chamfer", "fscore", "accuracy_median", "completeness_median", "n_est", "n_gt")

DENSE_NOTE = (
    f"Dense reconstruction (the paper's Waymo-table metrics, metres): VGGT-Long's own point cloud "
    f"(`pcd/combined_pcd.ply`, its confidence rule and file layout, sample ratio {PCD_SAMPLE_RATIO}) against the "
    f"simulated LiDAR ground truth `gt_cloud.ply` (64 beams over +2° to -24.8°, 360°, up to 80 m, a scan every "
    f"{LIDAR_STRIDE} frames, 0.1 m cells; it sees no upper facade, as a real LiDAR does not), after the ATE's "
    f"Sim(3), both clouds cropped to {MAX_RANGE:g} m of the true camera path and in {VOXEL} m voxels; *accuracy* = mean distance estimate -> GT, *completeness* = GT -> "
    f"estimate, *chamfer* = their mean, F-score at {FSCORE_THRESHOLD} m; *pairwise* = SGIA ground (the paper's "
    f"rule), *global* = SGIA's default. Seed 0, the error model above. Seam = median pixel distance between "
    f"neighbouring chunks' points of their shared frames (median over seams, metres)."
)


def dense_record(out_dir: Path, gt_poses: np.ndarray, gt_cloud: np.ndarray) -> dict:
    """The dense metrics of one realign output folder (its poses, cloud and seams)."""
    from chunk_adapters.io.pose_io import read_poses
    from vggt_align.dense.evaluate import seams_in_metres

    est = read_poses(Path(out_dir) / "camera_poses.txt")
    S = evaluation.align_trajectory(gt_poses[:, :3, 3], est[:, :3, 3])
    res = evaluate_clouds(read_cloud(Path(out_dir) / "pcd" / "combined_pcd.ply"), gt_cloud, S,
                          DenseEvalConfig(fscore_threshold=FSCORE_THRESHOLD, voxel=VOXEL, max_range=MAX_RANGE),
                          gt_centres=gt_poses[:, :3, 3])
    out = {k: res[k] for k in _KEYS}
    seams = seams_in_metres(Path(out_dir) / "diagnostics.json", S.s) or {}
    out["seam_median_m"] = seams.get("seam_median_m_overall")
    return out


def dense_lines(runs: Sequence[dict]) -> list[str]:
    """The markdown table of the dense runs (VGGT-Long loop, seed 0, baseline case)."""
    rows: dict[str, dict] = {}
    frames: dict[str, int] = {}
    for r in runs:
        if r.get("dense") and r["loop"] == "vggt_long" and r["case"] == "baseline":
            rows.setdefault(r["sequence"], {})[r["method"]] = r["dense"]
            frames[r["sequence"]] = r["n_frames"]
    if not rows:
        return []
    cols = [("accuracy", "Acc"), ("completeness", "Comp"), ("chamfer", "Chamfer"), ("fscore", "F"),
            ("seam_median_m", "seam")]
    label = {"host": "host", "ground": "pairwise", "global": "global"}
    head = "| sequence | frames | " + " | ".join(f"{c} {label[m]}" for _, c in cols for m in DENSE_METHODS) + " |"
    lines = ["", "**Dense reconstruction** (metres; F-score unitless)", "", DENSE_NOTE, "", head,
             "|" + "---|" * (2 + len(cols) * len(DENSE_METHODS))]
    for seq in sorted(rows):
        cells = []
        for key, _ in cols:
            for m in DENSE_METHODS:
                v = rows[seq].get(m, {}).get(key)
                cells.append("n/a" if v is None else f"{v:.3f}")
        lines.append(f"| {seq} | {frames[seq]} | " + " | ".join(cells) + " |")
    return lines

