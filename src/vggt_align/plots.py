"""PNG figures: bird's-eye trajectories against ground truth, per-chunk scale ratios.

matplotlib is imported lazily and used through its object-oriented API with the Agg
canvas (no pyplot, no global backend switch), so the package imports without it and the
plots work headless.  Files are written atomically.

Trajectories are (N,4,4) camera-to-world poses.  The bird's-eye view assumes KITTI camera
axes (x right, y down, z forward): the ground plane is x-z, so x is plotted against z.
"""

from __future__ import annotations

import io
import logging
import os
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from chunk_adapters.io.atomic import atomic_write
from vggt_align.evaluation import EvaluationError, align_poses, ate_errors, chunk_scale_ratios, scale_ratio_std

__all__ = ["plot_trajectories", "plot_scale_ratios", "write_evaluation_plots"]

logger = logging.getLogger(__name__)

_COLOURS = ["#d62728", "#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf"]


def _figure(figsize: tuple[float, float]):
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("plots need matplotlib: pip install matplotlib (or the 'plots' extra)") from exc
    fig = Figure(figsize=figsize, dpi=120)
    FigureCanvasAgg(fig)
    return fig


def _finish(fig, ax, xlabel: str, ylabel: str, title: str, path: str | os.PathLike) -> Path:
    """Label, title, grid and legend of a one-axes figure, then :func:`_save`."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    return _save(fig, path)


def _save(fig, path: str | os.PathLike) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    data = buf.getvalue()
    out = atomic_write(path, lambda f: f.write(data))
    logger.info("wrote %s (%d bytes)", out, len(data))
    return out


def plot_trajectories(
    gt: np.ndarray,
    estimates: Mapping[str, np.ndarray],
    path: str | os.PathLike,
    title: str = "Trajectory (bird's-eye view)",
    with_scale: bool = True,
) -> Path:
    """Bird's-eye view (x against z) of the ground truth and each Sim(3)-aligned estimate.

    Args:
        gt: (N,4,4) true camera-to-world poses (KITTI camera axes; units label the axes).
        estimates: ``{label: (N,4,4) camera-to-world poses}``, each aligned to ``gt`` by its
            own Umeyama Sim(3) before plotting; the legend gives each one's ATE RMSE.
        path: the PNG to write.
        title: figure title.

    Returns:
        ``path`` as a Path.
    """
    G = np.asarray(gt, dtype=np.float64)
    if G.ndim != 3 or G.shape[1:] != (4, 4):
        raise EvaluationError(f"gt: expected (N,4,4) camera-to-world poses, got shape {G.shape}")
    fig = _figure((7.0, 7.0))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(G[:, 0, 3], G[:, 2, 3], color="black", lw=2.0, label="ground truth")
    ax.plot(G[0, 0, 3], G[0, 2, 3], "o", color="black", ms=6)
    for k, (label, est) in enumerate(estimates.items()):
        A, _ = align_poses(G, est, with_scale=with_scale)
        err, _ = ate_errors(G, est, with_scale=with_scale)
        rmse = float(np.sqrt(np.mean(err * err)))
        ax.plot(A[:, 0, 3], A[:, 2, 3], color=_COLOURS[k % len(_COLOURS)], lw=1.3,
                label=f"{label} (ATE {rmse:.2f})")
    ax.set_aspect("equal", adjustable="datalim")
    return _finish(fig, ax, "x (right)", "z (forward)", title, path)


def plot_scale_ratios(
    ratios: Mapping[str, Sequence[float | None] | np.ndarray],
    path: str | os.PathLike,
    title: str = "Per-chunk scale ratio (predicted / true path length)",
    band: float = 0.05,
) -> Path:
    """Per-chunk scale ratio of each estimate, with the ``1 +- band`` band shaded.

    Args:
        ratios: ``{label: (K,) ratios}`` as from :func:`~vggt_align.evaluation.chunk_scale_ratios`;
            NaN/None (chunks that barely move) leave gaps.  The legend gives each sigma.
        path: the PNG to write.
        band: half-width of the shaded band (0.05: +-5 %).

    Returns:
        ``path`` as a Path.
    """
    fig = _figure((8.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    kmax = 1
    for k, (label, r) in enumerate(ratios.items()):
        y = np.array([np.nan if v is None else v for v in np.asarray(r, dtype=object).reshape(-1)], dtype=np.float64)
        kmax = max(kmax, y.size)
        sigma = scale_ratio_std(y)
        ax.plot(np.arange(y.size), y, "-o", ms=3, lw=1.2, color=_COLOURS[k % len(_COLOURS)],
                label=f"{label} ($\\sigma$ = {sigma:.4f})")
    ax.axhspan(1.0 - band, 1.0 + band, color="tab:green", alpha=0.15, label=f"$\\pm${band:.0%}")
    ax.axhline(1.0, color="black", lw=0.8, ls="--")
    ax.set_xlim(-0.5, kmax - 0.5)
    return _finish(fig, ax, "chunk", "scale ratio", title, path)


def write_evaluation_plots(
    gt: np.ndarray,
    estimates: Mapping[str, np.ndarray],
    out_dir: str | os.PathLike,
    chunk_ranges: Iterable[tuple[int, int]] | None = None,
    title: str = "",
    scale_ratio_method: str = "path",
) -> list[Path]:
    """Both figures for ``{label: est}`` into ``out_dir``: ``trajectory.png`` and, when
    ``chunk_ranges`` is given, ``scale_ratios.png`` (ratios by ``scale_ratio_method``, see
    :func:`~vggt_align.evaluation.chunk_scale_ratios`).  Returns the paths written."""
    out = Path(out_dir)
    paths = [plot_trajectories(gt, estimates, out / "trajectory.png",
                               title=title or "Trajectory (bird's-eye view)")]
    if chunk_ranges is not None:
        ranges = list(chunk_ranges)
        ratios = {label: chunk_scale_ratios(gt, est, ranges, method=scale_ratio_method)
                  for label, est in estimates.items()}
        paths.append(plot_scale_ratios(ratios, out / "scale_ratios.png"))
    return paths
