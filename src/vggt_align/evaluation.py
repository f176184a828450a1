"""Trajectory metrics: ATE after Sim(3) Umeyama alignment, KITTI-style RPE, per-chunk scale ratio.

Frames and units
----------------
All trajectories are (N,4,4) **camera-to-world** poses, frame ``i`` of the estimate
corresponding to frame ``i`` of the ground truth (no timestamp association).  The ground
truth fixes the units: every error below is in ground-truth units (metres for KITTI) after
the estimate has been mapped onto the ground truth by the least-squares similarity
``x -> s R x + t`` of the camera centres (Umeyama 1991, estimate -> ground truth), the
protocol of the VGGT-Long paper and of ``evo_ape --align --correct_scale``.

Metrics
-------
* **ATE** (absolute trajectory error): the distance between aligned estimated and true
  camera centres; RMSE, mean, median and max over frames.
* **RPE** (KITTI odometry protocol): for every 10th frame and every segment length L
  (100, 200, ..., 800 m), the relative pose over the first stretch of the true path at
  least L long is compared with the estimate's; translation error in % of L, rotation error
  in degrees per 100 m, averaged over all segments.  The global Sim(3) scale is applied
  first, so a monocular estimate in arbitrary units is comparable.
* **Vertical error**: the height error of the aligned camera centres along the ground
  truth's up axis (:func:`gt_up_axis`: the mean of the true cameras' up axes, minus their
  image y axis, which is the world's -y for KITTI, whose world frame is the first camera's
  with y pointing down); its RMSE (``vertical_rmse``, gt units) and the last frame's height
  error as a share of the true path length (``final_height_error_pct``, %).  Pitch and roll
  drift shows here first: a trajectory that tilts climbs or sinks away from the truth.
* **Per-chunk scale ratio**: for every chunk ``[start, end)`` of the reconstruction, the
  path length of the globally aligned estimate divided by the true path length over the
  same frames; 1 is perfect, the spread (``scale_ratio_std``) is the paper's drift measure.

evo is used only by :func:`evo_ate_rmse`, the cross-check, and is imported lazily.
"""

from __future__ import annotations

import logging
import math
import os
from typing import Any, Iterable, Sequence

import numpy as np

from chunk_adapters.core.chunking import chunk_windows
from chunk_adapters.core.sim3 import Sim3, umeyama

__all__ = [
    "EvaluationError",
    "KITTI_SEGMENT_LENGTHS",
    "chunk_ranges",
    "align_trajectory",
    "align_poses",
    "ate_errors",
    "ate_rmse",
    "rpe",
    "path_length",
    "chunk_scale_ratios",
    "scale_ratio_std",
    "gt_up_axis",
    "vertical_errors",
    "evaluate_trajectory",
    "evaluate_files",
    "evo_ate_rmse",
    "format_metrics",
]

logger = logging.getLogger(__name__)

#: Segment lengths (ground-truth units, metres) of the KITTI odometry benchmark.
KITTI_SEGMENT_LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


class EvaluationError(ValueError):
    """Trajectories that cannot be evaluated; the message names the problem."""


# --------------------------------------------------------------------------- helpers
def _as_poses(name: str, poses: Any) -> np.ndarray:
    T = np.asarray(poses, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise EvaluationError(f"{name}: expected (N,4,4) camera-to-world poses, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        bad = int(np.argwhere(~np.isfinite(T).all(axis=(1, 2)))[0, 0])
        raise EvaluationError(f"{name}: pose {bad} contains NaN/inf")
    return T


def _as_positions(name: str, pts: Any) -> np.ndarray:
    P = np.asarray(pts, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise EvaluationError(f"{name}: expected (N,3) positions, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        bad = int(np.argwhere(~np.isfinite(P).all(axis=1))[0, 0])
        raise EvaluationError(f"{name}: position {bad} contains NaN/inf")
    return P


def _check_pair(gt: Any, est: Any, min_frames: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Validate a (gt, est) pair of pose arrays: shapes, equal length, finite, >= 3 frames."""
    G = _as_poses("gt", gt)
    E = _as_poses("est", est)
    _check_lengths(G.shape[0], E.shape[0], min_frames)
    return G, E


def _check_lengths(n_gt: int, n_est: int, min_frames: int = 3) -> None:
    if n_gt != n_est:
        raise EvaluationError(
            f"trajectory lengths differ: gt has {n_gt} poses, est has {n_est} "
            "(frame i of the estimate must correspond to frame i of the ground truth)"
        )
    if n_gt < min_frames:
        raise EvaluationError(f"need at least {min_frames} frames to evaluate, got {n_gt}")


# -------------------------------------------------------------------------- chunking
def chunk_ranges(n_frames: int, chunk_size: int, overlap: int) -> list[tuple[int, int]]:
    """VGGT-Long's chunking (see :func:`chunk_adapters.core.chunking.chunk_windows`); raises
    :class:`EvaluationError` on bad arguments."""
    try:
        return chunk_windows(n_frames, chunk_size, overlap)
    except ValueError as exc:
        raise EvaluationError(f"chunk_ranges: {exc}") from None


# ------------------------------------------------------------------------- alignment
def align_trajectory(gt_positions: np.ndarray, est_positions: np.ndarray, with_scale: bool = True) -> Sim3:
    """The Umeyama similarity mapping estimated camera centres onto the true ones.

    Args:
        gt_positions: (N,3) true camera centres, world frame, ground-truth units.
        est_positions: (N,3) estimated camera centres, estimate's frame and units.
        with_scale: False fits SE(3) only (scale fixed to 1).

    Returns:
        ``S`` with ``S.apply(est_positions) ~ gt_positions`` in the least-squares sense.
    """
    G = _as_positions("gt_positions", gt_positions)
    E = _as_positions("est_positions", est_positions)
    _check_lengths(G.shape[0], E.shape[0])
    try:
        return umeyama(E, G, with_scale=with_scale)
    except ValueError as exc:
        raise EvaluationError(
            f"cannot align the estimate to the ground truth ({exc}); "
            "does the estimated (or true) trajectory move at all?"
        ) from None


def align_poses(gt: np.ndarray, est: np.ndarray, with_scale: bool = True) -> tuple[np.ndarray, Sim3]:
    """The estimate's (N,4,4) camera-to-world poses mapped into the ground truth's frame and units.

    Returns ``(aligned_est, S)``; ``aligned_est`` is rigid (the scale moves the centres only).
    """
    G, E = _check_pair(gt, est)
    S = align_trajectory(G[:, :3, 3], E[:, :3, 3], with_scale=with_scale)
    return S.apply_to_poses(E), S


# ------------------------------------------------------------------------------- ATE
def ate_errors(gt: np.ndarray, est: np.ndarray, with_scale: bool = True) -> tuple[np.ndarray, Sim3]:
    """(N,) per-frame camera-centre errors in ground-truth units after Sim(3) alignment, and the alignment."""
    G, E = _check_pair(gt, est)
    S = align_trajectory(G[:, :3, 3], E[:, :3, 3], with_scale=with_scale)
    err = np.linalg.norm(S.apply(E[:, :3, 3]) - G[:, :3, 3], axis=1)
    return err, S


def ate_rmse(gt: np.ndarray, est: np.ndarray, with_scale: bool = True) -> float:
    """Absolute trajectory error RMSE (ground-truth units) after Umeyama Sim(3) alignment.

    Args:
        gt, est: (N,4,4) camera-to-world poses; only the camera centres are used.
        with_scale: False aligns with SE(3) (for metric estimates).
    """
    err, _ = ate_errors(gt, est, with_scale=with_scale)
    return float(np.sqrt(np.mean(err * err)))


# ------------------------------------------------------------------------------- RPE
def path_length(positions: np.ndarray) -> float:
    """Length of the polyline through (N,3) positions (their units)."""
    P = np.asarray(positions, dtype=np.float64)
    if P.shape[0] < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum())


def _cumulative_distance(P: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])


def _rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angles (rad) of (..., 3, 3) rotations.

    ``atan2(|vee(R - R^T)| / 2, (trace R - 1) / 2)``: the same angle as the KITTI devkit's
    ``acos((trace - 1) / 2)`` but accurate near 0, where ``acos`` loses half the digits.
    """
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return np.arctan2(0.5 * np.linalg.norm(w, axis=-1), c)


def rpe(
    gt: np.ndarray,
    est: np.ndarray,
    delta_m: float | Sequence[float] = 100.0,
    step: int = 10,
    with_scale: bool = True,
) -> dict[str, Any]:
    """KITTI-style relative pose error over segments of given path lengths.

    For every ``step``-th first frame ``i`` and every length ``L`` in ``delta_m``, ``j`` is the
    first frame whose true distance along the path from ``i`` exceeds ``L`` (segments running
    past the end are skipped); with ``dG = G_i^-1 G_j``, ``dE = E_i^-1 E_j`` and
    ``X = dE^-1 dG``, the translation error is ``|t(X)| / L`` and the rotation error
    ``angle(R(X)) / L``.  The estimate is first mapped by the global Umeyama Sim(3), so its
    relative translations are in ground-truth units.

    Args:
        gt, est: (N,4,4) camera-to-world poses.
        delta_m: one segment length or several, ground-truth units (KITTI: 100..800 m,
            :data:`KITTI_SEGMENT_LENGTHS`).
        step: first-frame stride (KITTI: 10).
        with_scale: apply the Sim(3) scale (True for monocular estimates).

    Returns:
        dict with ``trans_pct`` (mean translation error, % of the segment length),
        ``rot_deg_per_100m`` (mean rotation error, degrees per 100 m), ``n_segments``,
        ``lengths`` (the lengths asked for) and ``per_length`` (the same three numbers per
        length, keyed by the length as a string).  Means are ``None`` where no segment fits.
    """
    G, E = _check_pair(gt, est)
    lengths = [float(delta_m)] if np.isscalar(delta_m) else [float(x) for x in delta_m]
    if not lengths:
        raise EvaluationError("rpe: no segment lengths given")
    if any(not math.isfinite(L) or L <= 0 for L in lengths):
        raise EvaluationError(f"rpe: segment lengths must be finite and positive, got {lengths}")
    if int(step) < 1:
        raise EvaluationError(f"rpe: step must be >= 1, got {step}")
    E, _ = align_poses(G, E, with_scale=with_scale)
    dist = _cumulative_distance(G[:, :3, 3])
    first_all = np.arange(0, G.shape[0], int(step))
    G_inv = np.linalg.inv(G)
    E_inv = np.linalg.inv(E)

    t_all: list[np.ndarray] = []
    r_all: list[np.ndarray] = []
    per_length: dict[str, dict[str, Any]] = {}
    for L in lengths:
        last = np.searchsorted(dist, dist[first_all] + L, side="right")
        ok = last < G.shape[0]
        i, j = first_all[ok], last[ok]
        if i.size == 0:
            per_length[f"{L:g}"] = {"trans_pct": None, "rot_deg_per_100m": None, "n_segments": 0}
            continue
        dG = G_inv[i] @ G[j]
        dE = E_inv[i] @ E[j]
        X = np.linalg.inv(dE) @ dG
        t_err = np.linalg.norm(X[:, :3, 3], axis=1) / L
        r_err = _rotation_angle(X[:, :3, :3]) / L
        t_all.append(t_err)
        r_all.append(r_err)
        per_length[f"{L:g}"] = {
            "trans_pct": float(100.0 * t_err.mean()),
            "rot_deg_per_100m": float(np.degrees(r_err.mean()) * 100.0),
            "n_segments": int(i.size),
        }
    n_seg = int(sum(a.size for a in t_all))
    if n_seg == 0:
        logger.warning(
            "rpe: the true path (%.3g units) is shorter than the shortest segment (%g); no RPE",
            dist[-1], min(lengths),
        )
        trans = rot = None
    else:
        trans = float(100.0 * np.concatenate(t_all).mean())
        rot = float(np.degrees(np.concatenate(r_all).mean()) * 100.0)
    return {
        "trans_pct": trans,
        "rot_deg_per_100m": rot,
        "n_segments": n_seg,
        "lengths": lengths,
        "per_length": per_length,
    }


# ----------------------------------------------------------------------- scale ratio
def chunk_scale_ratios(
    gt: np.ndarray,
    est: np.ndarray,
    chunk_ranges: Iterable[tuple[int, int]],
    alignment: Sim3 | None = None,
    min_path_fraction: float = 0.05,
    method: str = "path",
) -> np.ndarray:
    """Per-chunk ratio of estimated to true path length after global Sim(3) alignment.

    For chunk ``[start, end)``: ``s * len(est centres[start:end]) / len(gt centres[start:end])``
    with ``s`` the global Umeyama scale (estimate -> ground truth).  1 means the chunk has
    the right scale relative to the whole trajectory; the ratios' spread is the drift.

    Args:
        gt, est: (N,4,4) camera-to-world poses.
        chunk_ranges: half-open frame ranges, e.g. from :func:`chunk_ranges`.
        alignment: a precomputed estimate -> ground-truth Sim(3); None fits one.
        min_path_fraction: a chunk whose true path is shorter than this fraction of the
            median chunk's (the vehicle barely moves) gets NaN: a ratio of two lengths made
            of noise says nothing about scale.
        method: ``"path"`` (the paper's definition, the ratio of path lengths) or
            ``"displacement"``: the least-squares scale of the frame-to-frame displacements,
            ``sum(de . dg) / sum(|dg|^2)``.  Per-frame jitter of the estimated centres adds
            to its path length, so ``"path"`` reads high where the vehicle moves slowly;
            ``"displacement"`` is unbiased under zero-mean jitter and ignores standing frames.

    Returns:
        (K,) float64 ratios, NaN for chunks too short to measure.
    """
    G, E = _check_pair(gt, est)
    ranges = [(int(a), int(b)) for a, b in chunk_ranges]
    if not ranges:
        raise EvaluationError("chunk_scale_ratios: no chunk ranges given")
    N = G.shape[0]
    for k, (a, b) in enumerate(ranges):
        if not (0 <= a < b <= N):
            raise EvaluationError(f"chunk {k}: range [{a}, {b}) is not inside the {N} frames")
        if b - a < 2:
            raise EvaluationError(f"chunk {k}: range [{a}, {b}) has fewer than 2 frames, no path length")
    if method not in ("path", "displacement"):
        raise EvaluationError(f"chunk_scale_ratios: method must be 'path' or 'displacement', got {method!r}")
    S = alignment if alignment is not None else align_trajectory(G[:, :3, 3], E[:, :3, 3])
    dg = _cumulative_distance(G[:, :3, 3])
    len_g = np.array([dg[b - 1] - dg[a] for a, b in ranges])
    floor = max(float(min_path_fraction) * float(np.median(len_g)), 1e-12)
    ratios = np.full(len(ranges), np.nan)
    ok = len_g > floor
    if method == "path":
        de = _cumulative_distance(E[:, :3, 3]) * S.s
        len_e = np.array([de[b - 1] - de[a] for a, b in ranges])
        ratios[ok] = len_e[ok] / len_g[ok]
    else:
        DG = np.diff(G[:, :3, 3], axis=0)
        DE = np.diff(S.apply(E[:, :3, 3]), axis=0)
        num = np.concatenate([[0.0], np.cumsum(np.einsum("ij,ij->i", DE, DG))])
        den = np.concatenate([[0.0], np.cumsum(np.einsum("ij,ij->i", DG, DG))])
        for k in np.flatnonzero(ok):
            a, b = ranges[k]
            ratios[k] = (num[b - 1] - num[a]) / (den[b - 1] - den[a])
    if not ok.all():
        logger.info("chunk_scale_ratios: %d chunk(s) barely move (true path <= %.3g); ratio NaN: %s",
                    int((~ok).sum()), floor, np.flatnonzero(~ok).tolist())
    return ratios


def scale_ratio_std(ratios: Sequence[float | None] | np.ndarray) -> float:
    """Population standard deviation of the finite scale ratios (NaN/None skipped); NaN if none."""
    r = np.array([np.nan if x is None else x for x in np.asarray(ratios, dtype=object).reshape(-1)],
                 dtype=np.float64)
    r = r[np.isfinite(r)]
    return float(np.std(r)) if r.size else float("nan")


# -------------------------------------------------------------------------- reports
def _none_if_nan(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def gt_up_axis(gt: np.ndarray, camera_down: Sequence[float] = (0.0, 1.0, 0.0)) -> np.ndarray:
    """(3,) unit up axis of the ground truth's world frame: minus the mean of the true
    cameras' down axes (``R_i @ camera_down``; (0, 1, 0) for KITTI / OpenCV cameras, y down).

    For KITTI the world frame is the first camera's, so this is close to (0, -1, 0); the mean
    over the sequence rather than the first camera alone averages out the camera's own pitch
    against the road and the road's grade where the first frame stands on one.

    :param gt: (N,4,4) camera-to-world ground-truth poses.
    :raises EvaluationError: when the mean down axis vanishes (cameras pointing every way).
    """
    G = _as_poses("ground truth", gt)
    d = np.asarray(camera_down, dtype=np.float64).reshape(3)
    mean_down = np.einsum("nij,j->i", G[:, :3, :3], d / np.linalg.norm(d)) / G.shape[0]
    n = float(np.linalg.norm(mean_down))
    if not n > 1e-6:
        raise EvaluationError("gt_up_axis: the ground truth's camera down axes average to zero (no up axis)")
    return -mean_down / n


def vertical_errors(gt: np.ndarray, est: np.ndarray, with_scale: bool = True, alignment: Sim3 | None = None,
                    camera_down: Sequence[float] = (0.0, 1.0, 0.0)) -> dict[str, Any]:
    """Height errors of the aligned estimate along the ground truth's up axis (:func:`gt_up_axis`).

    The estimate is first mapped onto the ground truth by the ATE's Sim(3) (``alignment``,
    estimate -> ground truth; computed when None), so a global tilt of the whole estimate
    is removed and what remains is the height the estimate gains or loses along the way.

    :param gt, est: (N,4,4) camera-to-world poses.
    :return: ``vertical_rmse`` and ``vertical_max`` (gt units), ``final_height_error``
        (gt units, signed: estimate minus truth along up), ``final_height_error_pct``
        (``|final_height_error|`` / true path length, in %), ``up_axis`` (list of 3).
    """
    G, E = _check_pair(gt, est)
    S = alignment if alignment is not None else align_trajectory(G[:, :3, 3], E[:, :3, 3], with_scale=with_scale)
    up = gt_up_axis(G, camera_down)
    dh = (S.apply(E[:, :3, 3]) - G[:, :3, 3]) @ up
    length = path_length(G[:, :3, 3])
    return {"vertical_rmse": float(np.sqrt(np.mean(dh * dh))), "vertical_max": float(np.abs(dh).max()),
            "final_height_error": float(dh[-1]),
            "final_height_error_pct": float(100.0 * abs(dh[-1]) / length) if length > 0 else None,
            "up_axis": [float(v) for v in up]}


def evaluate_trajectory(
    gt: np.ndarray,
    est: np.ndarray,
    chunk_ranges: Iterable[tuple[int, int]] | None = None,
    rpe_lengths: Sequence[float] = KITTI_SEGMENT_LENGTHS,
    with_scale: bool = True,
    scale_ratio_method: str = "path",
) -> dict[str, Any]:
    """All metrics of one estimate, as a JSON-ready dict (floats, lists, None; no NaN).

    Args:
        gt, est: (N,4,4) camera-to-world poses; errors come out in ground-truth units.
        chunk_ranges: the reconstruction's chunks ``[(start, end), ...]``; None skips the
            scale ratios.
        rpe_lengths: RPE segment lengths (ground-truth units).
        with_scale: Sim(3) (True) or SE(3) alignment.
        scale_ratio_method: ``"path"`` or ``"displacement"``, see :func:`chunk_scale_ratios`.

    Returns:
        ``ate_rmse``, ``ate_mean``, ``ate_median``, ``ate_max`` (gt units);
        ``rpe_trans_pct``, ``rpe_rot_deg_per_100m``, ``rpe_segments`` (None/0 where the
        path is shorter than every segment length); ``scale_ratios`` (list, None for
        chunks that barely move, or None without chunks), ``scale_ratio_std``;
        ``n_frames``, ``n_chunks``, ``gt_path_length``; ``alignment_scale`` and
        ``alignment`` (``{"s", "R", "t"}``, estimate -> ground truth); ``vertical_rmse``,
        ``vertical_max``, ``final_height_error``, ``final_height_error_pct`` and ``up_axis``
        (:func:`vertical_errors`, after the same alignment).
    """
    G, E = _check_pair(gt, est)
    err, S = ate_errors(G, E, with_scale=with_scale)
    r = rpe(G, E, delta_m=rpe_lengths, with_scale=with_scale)
    out: dict[str, Any] = {
        "n_frames": int(G.shape[0]),
        "gt_path_length": path_length(G[:, :3, 3]),
        "ate_rmse": float(np.sqrt(np.mean(err * err))),
        "ate_mean": float(err.mean()),
        "ate_median": float(np.median(err)),
        "ate_max": float(err.max()),
        "rpe_trans_pct": r["trans_pct"],
        "rpe_rot_deg_per_100m": r["rot_deg_per_100m"],
        "rpe_segments": r["n_segments"],
        "rpe_lengths": r["lengths"],
        "scale_ratios": None,
        "scale_ratio_std": None,
        "n_chunks": None,
        "scale_ratio_method": None,
        "alignment_scale": float(S.s),
        "alignment": {"s": float(S.s), "R": S.R.tolist(), "t": S.t.tolist()},
    }
    out.update(vertical_errors(G, E, alignment=S))
    if chunk_ranges is not None:
        ranges = list(chunk_ranges)
        ratios = chunk_scale_ratios(G, E, ranges, alignment=S, method=scale_ratio_method)
        out["scale_ratio_method"] = scale_ratio_method
        out["scale_ratios"] = [_none_if_nan(x) for x in ratios]
        out["scale_ratio_std"] = _none_if_nan(scale_ratio_std(ratios))
        out["n_chunks"] = len(ranges)
    return out


def evaluate_files(
    gt_path: str | os.PathLike,
    est_path: str | os.PathLike,
    chunk_size: int | None = None,
    overlap: int | None = None,
    gt_format: str | None = None,
    est_format: str | None = None,
    rpe_lengths: Sequence[float] = KITTI_SEGMENT_LENGTHS,
    with_scale: bool = True,
    scale_ratio_method: str = "path",
) -> dict[str, Any]:
    """:func:`evaluate_trajectory` on two pose files (KITTI 12-number, VGGT-Long 16-number or TUM).

    Formats are detected from the column count unless given.  ``chunk_size`` (with
    ``overlap``, default 0) gives the chunking for the scale ratios, as the reconstruction
    used it; without it the scale ratios are None.  The dict also holds both paths and formats.

    :raises PoseFileError: a missing, binary or malformed file: 'ground truth: ' or
        'estimate: ', then the file, the line and the expected layout.
    """
    from chunk_adapters.io.pose_io import PoseFileError, detect_format, read_poses

    def read(role: str, path, fmt):
        try:
            fmt = fmt or detect_format(path)
            return read_poses(path, fmt), fmt
        except PoseFileError as exc:  # the file, the line and the layout are in the message; add the role
            raise PoseFileError(f"{role}: {exc}") from None

    G, gfmt = read("ground truth", gt_path, gt_format)
    E, efmt = read("estimate", est_path, est_format)
    if G.shape[0] != E.shape[0]:
        raise EvaluationError(
            f"trajectory lengths differ: {gt_path} has {G.shape[0]} poses, {est_path} has {E.shape[0]}"
        )
    ranges = None
    if chunk_size is not None:
        ranges = chunk_ranges(G.shape[0], chunk_size, 0 if overlap is None else overlap)
    elif overlap is not None:
        raise EvaluationError("evaluate_files: overlap given without chunk_size")
    out = evaluate_trajectory(G, E, chunk_ranges=ranges, rpe_lengths=rpe_lengths, with_scale=with_scale,
                              scale_ratio_method=scale_ratio_method)
    out.update({"gt_path": str(gt_path), "est_path": str(est_path), "gt_format": gfmt, "est_format": efmt,
                "chunk_size": chunk_size, "overlap": None if chunk_size is None else (overlap or 0)})
    return out


def format_metrics(result: dict[str, Any]) -> str:
    """A short human-readable summary of an :func:`evaluate_trajectory` dict."""
    def f(x: Any, spec: str) -> str:
        return "n/a" if x is None else format(x, spec)

    lines = [
        f"frames {result['n_frames']}, true path {result['gt_path_length']:.1f}, "
        f"alignment scale {result['alignment_scale']:.4g}",
        f"ATE rmse {result['ate_rmse']:.4f}  mean {result['ate_mean']:.4f}  "
        f"median {result['ate_median']:.4f}  max {result['ate_max']:.4f}",
        f"RPE trans {f(result['rpe_trans_pct'], '.3f')} %  rot {f(result['rpe_rot_deg_per_100m'], '.3f')} deg/100m"
        f"  ({result['rpe_segments']} segments)",
    ]
    if result.get("vertical_rmse") is not None:
        lines.append(f"vertical rmse {result['vertical_rmse']:.4f}  final height error "
                     f"{result['final_height_error']:+.4f} ({f(result.get('final_height_error_pct'), '.3f')} % of path)")
    if result.get("scale_ratios") is not None:
        lines.append(f"scale ratio sigma {f(result['scale_ratio_std'], '.4f')} over {result['n_chunks']} chunks")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- evo
def evo_ate_rmse(gt: np.ndarray, est: np.ndarray, with_scale: bool = True) -> float:
    """ATE RMSE computed by evo (``evo_ape`` translation part, ``--align --correct_scale``).

    The cross-check of :func:`ate_rmse`; needs ``pip install evo``.
    """
    G, E = _check_pair(gt, est)
    try:
        from evo.core import metrics
        from evo.core.trajectory import PosePath3D
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("evo_ate_rmse needs evo: pip install evo (or the 'eval' extra)") from exc
    from scipy.spatial.transform import Rotation

    def path(T: np.ndarray) -> "PosePath3D":
        q = Rotation.from_matrix(T[:, :3, :3]).as_quat()  # x y z w
        return PosePath3D(positions_xyz=T[:, :3, 3].copy(), orientations_quat_wxyz=q[:, [3, 0, 1, 2]])

    ref, traj = path(G), path(E)
    traj.align(ref, correct_scale=with_scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, traj))
    return float(ape.get_statistic(metrics.StatisticsType.rmse))
