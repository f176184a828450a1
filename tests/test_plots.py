"""Plots: bird's-eye trajectory and per-chunk scale ratio figures are written as non-empty PNGs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib", reason="matplotlib not installed (pip install matplotlib)")

from conftest import drifted

from chunk_adapters.core.sim3 import Sim3  # noqa: E402
from vggt_align.evaluation import EvaluationError, chunk_ranges, chunk_scale_ratios  # noqa: E402
from vggt_align.plots import plot_scale_ratios, plot_trajectories, write_evaluation_plots  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _loop(n: int = 200) -> np.ndarray:
    """A planar loop in KITTI camera axes (ground plane x-z, y down), camera-to-world."""
    a = np.linspace(0, 2 * np.pi, n)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = 50 * np.cos(a)
    T[:, 2, 3] = 30 * np.sin(a)
    T[:, 1, 3] = 0.5 * np.sin(3 * a)
    return T


def _is_png(p: Path) -> bool:
    return p.is_file() and p.stat().st_size > 1000 and p.read_bytes()[:8] == PNG_MAGIC


def test_plot_trajectories_writes_png(tmp_path):
    gt = _loop()
    ests = {"without SGIA": Sim3(0.3, np.eye(3), [1, 2, 3]).apply_to_poses(drifted(gt, 40, 1.05)),
            "with SGIA": Sim3(0.3).apply_to_poses(gt)}
    out = plot_trajectories(gt, ests, tmp_path / "sub" / "traj.png", title="loop")
    assert out == tmp_path / "sub" / "traj.png" and _is_png(out)


def test_plot_scale_ratios_writes_png_with_gaps(tmp_path):
    ratios = {"without SGIA": 1.02 ** np.arange(10), "with SGIA": [1.0, 0.99, None, 1.01, float("nan"), 1.0]}
    out = plot_scale_ratios(ratios, tmp_path / "ratios.png")
    assert _is_png(out)


def test_write_evaluation_plots(tmp_path):
    gt = _loop()
    ranges = chunk_ranges(len(gt), 40, 20)
    est = drifted(gt, 20, 1.02)
    paths = write_evaluation_plots(gt, {"estimate": est}, tmp_path, chunk_ranges=ranges)
    assert [p.name for p in paths] == ["trajectory.png", "scale_ratios.png"]
    assert all(_is_png(p) for p in paths)
    assert np.std(chunk_scale_ratios(gt, est, ranges)) > 0.01
    only = write_evaluation_plots(gt, {"estimate": est}, tmp_path / "b")
    assert [p.name for p in only] == ["trajectory.png"]


def test_plot_trajectories_rejects_bad_estimate(tmp_path):
    gt = _loop()
    with pytest.raises(EvaluationError, match="gt has 200 poses, est has 100"):
        plot_trajectories(gt, {"short": gt[:100]}, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()
