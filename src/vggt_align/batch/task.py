"""One (sequence, method) of a batch: realign, evaluate against the ground truth, plot.

Pure Python (no Ray): :func:`run_task` is what a Ray task calls, and can be called by hand.
Its outputs go to ``OUT/<sequence>/<method>/``: ``realign/`` (realign's files), ``plots/``
and ``result.json`` (the record, written last and atomically: a finished task is one whose
``result.json`` says ``status: ok``; a rerun skips it).  A failure never raises: the record
has ``status: failed`` and ``error`` (the exception's type and message, which names the file
for a broken chunk cache).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.io.atomic import atomic_write_json
from vggt_align.batch.manifest import METHODS, SequenceJob

log = logging.getLogger(__name__)

__all__ = ["run_task", "task_dir", "finished_record", "cloud_metrics", "CLOUD_FILES"]

#: realign's dense cloud per host, in the order looked for (VGGT-Long and DA3-Streaming; SwiftVGGT)
CLOUD_FILES = ("pcd/combined_pcd.ply", "points_3d.ply")
#: the dense metrics a batch record keeps (``vggt-align eval --cloud``'s keys, GT units)
DENSE_KEYS = ("accuracy", "completeness", "chamfer", "fscore", "n_est", "n_gt")


def task_dir(out_root: str | Path, job: SequenceJob, method: str) -> Path:
    return Path(out_root) / job.name / method


def finished_record(out_root: str | Path, job: SequenceJob, method: str) -> dict | None:
    """The record of a finished task (``result.json`` with ``status: ok``), or None."""
    path = task_dir(out_root, job, method) / "result.json"
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) and rec.get("status") == "ok" else None


def cloud_metrics(realign_dir: Path, gt_cloud: Path | None, gt_poses: np.ndarray, est_to_gt: Sim3) -> dict | None:
    """The dense metrics (:data:`DENSE_KEYS`) of realign's cloud in ``realign_dir`` against
    ``gt_cloud``, as ``vggt-align eval --cloud --gt-cloud`` measures them with its defaults
    (the ATE's Sim(3) ``est_to_gt``, no crop, no voxels); None without a GT cloud.

    :param gt_poses: (N,4,4) ground-truth camera-to-world poses (GT units).
    :raises FileNotFoundError: realign wrote no cloud (``--no-pcd``?).  :raises CloudError:
        the GT cloud is missing or unreadable (named).
    """
    if gt_cloud is None:
        return None
    from vggt_align.dense.evaluate import evaluate_cloud_files

    est = next((realign_dir / f for f in CLOUD_FILES if (realign_dir / f).is_file()), None)
    if est is None:
        raise FileNotFoundError(f"chamfer: realign wrote no point cloud in {realign_dir} (looked for "
                                f"{', '.join(CLOUD_FILES)})")
    res = evaluate_cloud_files(est, gt_cloud, gt_poses, est_to_gt)
    return {k: res[k] for k in DENSE_KEYS}


def _metrics(job: SequenceJob, realign_dir: Path, chunk_size: int, overlap: int) -> tuple[dict, Sim3]:
    """The record's trajectory metrics and the ATE's Sim(3) (estimate -> ground truth)."""
    from vggt_align.evaluation import evaluate_files

    m = evaluate_files(job.gt, realign_dir / "poses_kitti.txt", chunk_size=chunk_size, overlap=overlap)
    a = m["alignment"]
    return ({k: m[k] for k in ("n_frames", "ate_rmse", "rpe_trans_pct", "rpe_rot_deg_per_100m", "scale_ratio_std",
                               "gt_path_length")},
            Sim3(a["s"], np.asarray(a["R"]), np.asarray(a["t"])))


def _plots(job: SequenceJob, realign_dir: Path, out: Path, chunk_size: int, overlap: int, label: str) -> list[str]:
    from chunk_adapters.io.pose_io import read_poses
    from vggt_align import evaluation, plots

    gt, est = read_poses(job.gt), read_poses(realign_dir / "poses_kitti.txt")
    paths = plots.write_evaluation_plots(gt, {label: est}, out,
                                         chunk_ranges=evaluation.chunk_ranges(len(gt), chunk_size, overlap),
                                         title=f"{job.name}: {label}")
    return [str(p) for p in paths]


def run_task(job: SequenceJob, method: str, out_root: str | Path, plots: bool = True, force: bool = False) -> dict:
    """Realign ``job``'s chunks with ``method``, evaluate, plot; returns the record.

    Skips (returns the stored record with ``skipped: True``) when the task already finished,
    unless ``force``.  Never raises: a failure is a record with ``status: failed``.
    """
    if not force:
        done = finished_record(out_root, job, method)
        if done is not None:
            return {**done, "skipped": True}
    out = task_dir(out_root, job, method)
    rec: dict[str, Any] = {"sequence": job.name, "method": method, "status": "failed", "error": None,
                           "chunks": str(job.chunks), "gt": str(job.gt),
                           "gt_cloud": None if job.gt_cloud is None else str(job.gt_cloud), "chamfer": None,
                           "dense": None, "plots": [], "skipped": False}
    t0 = time.perf_counter()
    try:
        from vggt_align.realign import realign
        from vggt_align.realign_hosts import HostOptions

        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
        sgia, mode = METHODS[method]
        o = job.options
        options = HostOptions(using_sim3=bool(o.get("using_sim3", True)), align_method=o.get("align_method"))
        res = realign(job.chunks, out / "realign", overlap=o.get("overlap"), sgia=sgia,
                      camera_height=o.get("camera_height") if sgia else None, seed=int(o.get("seed", 0)),
                      host=o.get("host", "vggt-long"), host_options=options,
                      sgia_options={"mode": mode} if sgia else None, progress_every=10 ** 9)
        a, b = res.chunk_windows[0]
        metrics, est_to_gt = _metrics(job, out / "realign", b - a, res.overlap)
        rec.update(metrics)
        rec.update(realign_seconds=res.seconds, n_pairs=len(res.pairs), host_fallbacks=len(res.host_fallbacks),
                   sgia_fallbacks=res.n_sgia_fallbacks if sgia else None)
        if job.gt_cloud is not None:
            from chunk_adapters.io.pose_io import read_poses

            rec["dense"] = cloud_metrics(out / "realign", job.gt_cloud, read_poses(job.gt), est_to_gt)
            rec["chamfer"] = rec["dense"]["chamfer"]
        if plots:
            rec["plots"] = _plots(job, out / "realign", out / "plots", b - a, res.overlap, method)
        rec["status"] = "ok"
    except Exception as exc:  # noqa: BLE001 - one failing sequence must not stop the others
        rec["error"] = f"{type(exc).__name__}: {exc}"
        log.warning("batch: %s / %s failed: %s", job.name, method, rec["error"])
    rec["seconds"] = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "result.json", rec)
    return rec
