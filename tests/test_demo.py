"""The README's main job, end to end at a reduced size."""

import json

import numpy as np

from vggt_align.cli import main
from vggt_align.demo import run_demo


def test_demo_runs_end_to_end_and_writes_plots(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["-q", "demo", "--out", str(out), "--max-frames", "260", "--chunk-size", "40", "--overlap", "20"]) == 0
    printed = capsys.readouterr().out
    assert "IRLS only" in printed and "IRLS + SGIA" in printed and "SGIA reduces ATE" in printed
    res = json.loads((out / "demo_results.json").read_text())
    irls, sgia = res["rows"]
    assert res["n_frames"] == 260 and res["n_chunks"] == 12
    assert np.isfinite(irls["ate_rmse"]) and np.isfinite(sgia["ate_rmse"])
    assert sgia["ate_rmse"] < 0.5 * irls["ate_rmse"]
    for name in ("trajectory.png", "scale_ratios.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_demo_is_deterministic(tmp_path):
    a = run_demo(tmp_path / "a", max_frames=150, chunk_size=30, overlap=10, plots=False)
    b = run_demo(tmp_path / "b", max_frames=150, chunk_size=30, overlap=10, plots=False)
    for ra, rb in zip(a["rows"], b["rows"]):
        assert ra["ate_rmse"] == rb["ate_rmse"] and ra["scale_ratio_std"] == rb["scale_ratio_std"]
    for sub in ("irls", "sgia"):
        assert (tmp_path / "a" / sub / "camera_poses.txt").read_bytes() == \
            (tmp_path / "b" / sub / "camera_poses.txt").read_bytes()
