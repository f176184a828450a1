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

from chunk_adapters.io.atomic import atomic_write_json
from vggt_align.batch.manifest import METHODS, SequenceJob

log = logging.getLogger(__name__)

__all__ = ["run_task", "task_dir", "finished_record", "cloud_metrics", "CHAMFER_MISSING"]

CHAMFER_MISSING = ("chamfer needs realign's point clouds (pcd/combined_pcd.ply) and the point-cloud evaluation of "
                   "'vggt-align eval --cloud/--gt-cloud' (issue #19), which this build does not have")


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


def cloud_metrics(realign_dir: Path, gt_cloud: Path | None) -> tuple[float | None, str | None]:
    """(chamfer distance of realign's dense cloud to ``gt_cloud``, None) or (None, why not).

    The call site of the point-cloud evaluation: it is used when the evaluation module has
    ``chamfer_files(est_ply, gt_ply) -> {"chamfer": ...}`` and realign wrote
    ``pcd/combined_pcd.ply`` (both come with issue #19)."""
    if gt_cloud is None:
        return None, None
    from vggt_align import evaluation

    chamfer = getattr(evaluation, "chamfer_files", None)
    est = realign_dir / "pcd" / "combined_pcd.ply"
    if chamfer is None or not est.is_file():
        return None, CHAMFER_MISSING
    return float(chamfer(est, gt_cloud)["chamfer"]), None


def _metrics(job: SequenceJob, realign_dir: Path, chunk_size: int, overlap: int) -> dict:
    from vggt_align.evaluation import evaluate_files

    m = evaluate_files(job.gt, realign_dir / "poses_kitti.txt", chunk_size=chunk_size, overlap=overlap)
    return {k: m[k] for k in ("n_frames", "ate_rmse", "rpe_trans_pct", "rpe_rot_deg_per_100m", "scale_ratio_std",
                              "gt_path_length")}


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
                           "chamfer_note": None, "plots": [], "skipped": False}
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
        rec.update(_metrics(job, out / "realign", b - a, res.overlap))
        rec.update(realign_seconds=res.seconds, n_pairs=len(res.pairs), host_fallbacks=len(res.host_fallbacks),
                   sgia_fallbacks=res.n_sgia_fallbacks if sgia else None)
        rec["chamfer"], rec["chamfer_note"] = cloud_metrics(out / "realign", job.gt_cloud)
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
