"""``vggt-align eval --cloud EST --gt-cloud GT``: the estimated cloud in the ground truth's frame,
cropped and downsampled as asked, then Accuracy / Completeness / Chamfer / F-score
(:mod:`vggt_align.dense.metrics`), and the seams of the run in metres.

The estimate is mapped by the Sim(3) (or SE(3)) the ATE uses, fitted on the camera centres
(estimate -> ground truth, :func:`vggt_align.evaluation.align_trajectory`): the cloud must be
in the frame and units of the estimated poses (realign writes both so).  Then, in this order:
``max_range`` keeps points of both clouds within that distance (metres) of the nearest
ground-truth camera centre; ``crop_to_gt`` drops estimated points outside the ground truth's
axis-aligned extent (grown by the F-score threshold); ``voxel`` replaces both clouds by their
voxel centroids.  A ground truth in another frame or unit is caught, not measured: when more
than half the estimated points end up farther than ``far_distance`` (default 10 times the
threshold) from every ground-truth point, :class:`DenseEvalError` says so.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.core.voxels import voxel_centroids
from vggt_align.dense.clouds import CloudError, accumulate_velodyne, read_cloud
from vggt_align.dense.metrics import KD_ENGINES, KDIndex, dense_metrics

log = logging.getLogger(__name__)

__all__ = ["DenseEvalConfig", "DenseEvalError", "evaluate_clouds", "evaluate_cloud_files", "load_gt_cloud",
           "seams_in_metres", "format_dense"]


class DenseEvalError(ValueError):
    """The clouds cannot be compared as given (another frame or unit, nothing left after a crop)."""


@dataclass(frozen=True)
class DenseEvalConfig:
    """Settings of the dense evaluation (lengths in ground-truth units, metres for KITTI)."""

    fscore_threshold: float = 0.5
    max_range: float | None = None
    crop_to_gt: bool = False
    voxel: float | None = None
    frame_check: bool = True
    far_distance: float | None = None       # default 10 * fscore_threshold
    engine: str = "pykdtree"
    batch: int = 1_000_000

    def check(self) -> "DenseEvalConfig":
        """``self``; ValueError naming the option."""
        for name in ("fscore_threshold", "max_range", "voxel", "far_distance"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise ValueError(f"--{name.replace('_', '-')} must be a positive number, got {v}")
        if self.engine not in KD_ENGINES:
            raise ValueError(f"k-d tree engine {self.engine!r}: supported are {', '.join(KD_ENGINES)}")
        return self

    @property
    def far(self) -> float:
        return self.far_distance if self.far_distance is not None else 10.0 * self.fscore_threshold


def load_gt_cloud(path: str | os.PathLike, gt_poses: np.ndarray | None = None, calib: str | os.PathLike | None = None,
                  voxel: float | None = None, stride: int = 1, max_range: float | None = None) -> np.ndarray:
    """The ground-truth cloud: a file (:func:`~vggt_align.dense.clouds.read_cloud`) or a KITTI
    velodyne folder accumulated with ``gt_poses`` (camera 0 -> world) and ``calib``."""
    p = Path(path)
    if p.is_dir():
        if gt_poses is None:
            raise CloudError(f"{p}: a velodyne folder needs the ground-truth poses (--gt) to be accumulated")
        return accumulate_velodyne(p, gt_poses, calib, voxel=voxel or 0.1, stride=stride, max_range=max_range)
    return read_cloud(p)


def _extent(P: np.ndarray) -> str:
    lo, hi = P.min(axis=0), P.max(axis=0)
    return "[" + ", ".join(f"{a:.4g}..{b:.4g}" for a, b in zip(lo, hi)) + "]"


def _mismatch(est: np.ndarray, gt: np.ndarray, why: str) -> DenseEvalError:
    return DenseEvalError(f"{why}: the GT cloud seems to be in another frame or unit than the GT poses (a velodyne-"
                          f"frame or millimetre cloud, another sequence?); estimate extent {_extent(est)}, GT extent "
                          f"{_extent(gt)} (x, y, z, GT units); pass --no-frame-check to measure anyway")


def evaluate_clouds(est: np.ndarray, gt: np.ndarray, est_to_gt: Sim3, config: DenseEvalConfig | None = None,
                    gt_centres: np.ndarray | None = None) -> dict:
    """Dense metrics of (N,3) ``est`` (the estimated poses' frame and units) against (M,3)
    ``gt`` (ground truth), JSON-ready.

    :param est_to_gt: the ATE's alignment, estimate -> ground truth.
    :param gt_centres: (K,3) ground-truth camera centres (needed for ``max_range``).
    :raises DenseEvalError: another frame or unit (see the module docstring), or nothing left.
    """
    cfg = (config or DenseEvalConfig()).check()
    E = est_to_gt.apply(np.asarray(est, dtype=np.float64))
    G = np.asarray(gt, dtype=np.float64)
    n_in = (E.shape[0], G.shape[0])
    if cfg.max_range is not None:
        if gt_centres is None:
            raise ValueError("--max-range needs the ground-truth camera centres (--gt)")
        centres = KDIndex(np.asarray(gt_centres, dtype=np.float64), cfg.engine)
        E = E[centres.query(E) <= cfg.max_range]
        G = G[centres.query(G) <= cfg.max_range]
    if cfg.crop_to_gt and E.size and G.size:
        lo, hi = G.min(axis=0) - cfg.fscore_threshold, G.max(axis=0) + cfg.fscore_threshold
        E = E[np.all((E >= lo) & (E <= hi), axis=1)]
    if E.shape[0] == 0 or G.shape[0] == 0:
        raise DenseEvalError(f"no {'estimated' if E.shape[0] == 0 else 'ground-truth'} point left after the crops "
                             f"(max range {cfg.max_range}, crop to GT {cfg.crop_to_gt}) of {n_in[0]} estimated and "
                             f"{n_in[1]} GT points")
    if cfg.frame_check:
        lo, hi = G.min(axis=0) - cfg.far, G.max(axis=0) + cfg.far
        inside = np.all((E >= lo) & (E <= hi), axis=1).mean()
        if inside < 0.5:
            raise _mismatch(E, G, f"{100 * (1 - inside):.0f} % of the estimated points lie outside the GT cloud's "
                                  f"extent after alignment")
    if cfg.voxel is not None:
        E, G = voxel_centroids(E, cfg.voxel), voxel_centroids(G, cfg.voxel)
    out, d_est, _ = dense_metrics(E, G, cfg.fscore_threshold, cfg.engine, cfg.batch)
    far = float(np.mean(d_est > cfg.far))
    if cfg.frame_check and far > 0.5:
        raise _mismatch(E, G, f"{100 * far:.0f} % of the estimated points are more than {cfg.far:g} from every GT "
                              f"point after alignment (median {np.median(d_est):.4g})")
    out.update(far_fraction=far, far_distance=cfg.far, n_est_input=n_in[0], n_gt_input=n_in[1],
               dense_alignment={"s": float(est_to_gt.s), "R": est_to_gt.R.tolist(), "t": est_to_gt.t.tolist()},
               dense_settings={k: v for k, v in asdict(cfg).items() if k != "batch"})
    return out


def evaluate_cloud_files(cloud: str | os.PathLike, gt_cloud: str | os.PathLike, gt_poses: np.ndarray,
                         est_to_gt: Sim3, config: DenseEvalConfig | None = None, calib: str | os.PathLike | None = None,
                         stride: int = 1) -> dict:
    """:func:`evaluate_clouds` on files: the estimated cloud ``cloud`` (a PLY in the estimated
    poses' frame and units, e.g. realign's ``pcd/combined_pcd.ply``) against ``gt_cloud`` (any
    :func:`load_gt_cloud` input), what ``vggt-align eval --cloud --gt-cloud`` and
    ``vggt-align batch`` measure.

    :param gt_poses: (N,4,4) ground-truth camera-to-world poses (GT units): the crop's camera
        centres and a velodyne folder's accumulation.
    :param est_to_gt: the ATE's alignment, estimate -> ground truth.
    :raises CloudError: a missing or unreadable cloud (named).  :raises DenseEvalError: see
        :func:`evaluate_clouds`.
    """
    cfg = config or DenseEvalConfig()
    gt_poses = np.asarray(gt_poses, dtype=np.float64)
    gt = load_gt_cloud(gt_cloud, gt_poses, calib, voxel=cfg.voxel, stride=stride, max_range=cfg.max_range)
    out = evaluate_clouds(read_cloud(cloud), gt, est_to_gt, cfg, gt_centres=gt_poses[:, :3, 3])
    out.update(cloud_path=str(cloud), gt_cloud_path=str(gt_cloud))
    return out


def seams_in_metres(diagnostics: str | os.PathLike, scale: float) -> dict | None:
    """The run's per-seam medians (diagnostics.json ``seams``, output units) times ``scale``
    (the ATE's estimate -> GT scale): ``seam_median_m`` per seam, their median and max; None
    when the file has no seams."""
    try:
        seams = json.loads(Path(diagnostics).read_text()).get("seams")
    except (OSError, ValueError):
        return None
    if not seams or not seams.get("pairs"):
        return None
    per = [None if r.get("median") is None else float(r["median"]) * scale for r in seams["pairs"]]
    ok = [v for v in per if v is not None]
    return {"seam_median_m": per, "seam_median_m_overall": float(np.median(ok)) if ok else None,
            "seam_median_m_max": float(max(ok)) if ok else None, "seam_source": str(diagnostics)}


def format_dense(res: dict) -> str:
    """Two lines of the dense metrics (and one of the seams) for the terminal."""
    lines = []
    if "accuracy" in res:
        lines.append(f"dense: accuracy {res['accuracy']:.4f}  completeness {res['completeness']:.4f}  chamfer "
                     f"{res['chamfer']:.4f}  (medians {res['accuracy_median']:.4f} / {res['completeness_median']:.4f})")
        lines.append(f"       F-score@{res['fscore_threshold']:g} {res['fscore']:.4f} (precision {res['precision']:.4f}, "
                     f"recall {res['recall']:.4f}); {res['n_est']} estimated, {res['n_gt']} GT points")
    if res.get("seam_median_m_overall") is not None:
        lines.append(f"seams: median {res['seam_median_m_overall']:.4f}, worst {res['seam_median_m_max']:.4f} "
                     f"(per-seam median pixel distance, GT units)")
    return "\n".join(lines)
