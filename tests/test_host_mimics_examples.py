"""Every script in examples/ runs (main() with small arguments) and reports what it promises."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SMALL = ["--frames", "150", "--height", "16", "--width", "52"]


def load(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_example_has_a_documented_main():
    names = sorted(p.stem for p in EXAMPLES.glob("*.py"))
    assert {"vggt_long_two_lines", "swiftvggt_two_lines", "realign_cached_run"} <= set(names)
    for name in names:
        mod = load(name)
        assert callable(getattr(mod, "main", None)) and "python examples/" in (mod.__doc__ or "")


def test_vggt_long_two_lines(tmp_path, capsys):
    res = load("vggt_long_two_lines").main(SMALL + ["--chunk-size", "40", "--overlap", "15", "--out", str(tmp_path)])
    host, sgia = res["rows"]
    assert not host["sgia"] and sgia["sgia"]
    assert math.isfinite(host["ate_rmse_m"]) and math.isfinite(sgia["ate_rmse_m"])
    assert sgia["ate_rmse_m"] < host["ate_rmse_m"]
    assert (tmp_path / "sgia" / "camera_poses.txt").is_file()
    assert "IRLS + SGIA" in capsys.readouterr().out


def test_swiftvggt_two_lines(tmp_path, capsys):
    res = load("swiftvggt_two_lines").main(SMALL + ["--chunk-size", "40", "--overlap", "15", "--out", str(tmp_path),
                                                    "--max-host-deviation", "none"])
    (seq,) = res["sequences"]
    host, sgia = seq["rows"]
    assert seq["frames"] == 150 and host["chunks"] == sgia["chunks"] == 6
    assert sgia["ate_rmse_m"] < host["ate_rmse_m"] and sgia["metric_scale"] > 0
    assert (tmp_path / seq["sequence"] / "sgia" / "camera_poses.txt").is_file()
    assert "KITTI" in capsys.readouterr().out


def test_swiftvggt_two_lines_parses_the_guard_option():
    mod = load("swiftvggt_two_lines")
    ap = mod.build_parser()
    assert ap.parse_args([]).max_host_deviation == "default"
    assert ap.parse_args(["--max-host-deviation", "none"]).max_host_deviation is None
    assert ap.parse_args(["--max-host-deviation", "0.5"]).max_host_deviation == 0.5


def test_realign_cached_run(tmp_path, capsys):
    res = load("realign_cached_run").main(SMALL + ["--chunk-size", "40", "--overlap", "15", "--out", str(tmp_path),
                                                   "--json"])
    irls, sgia = res["rows"]
    assert irls["method"] == "IRLS only" and sgia["method"] == "IRLS + SGIA"
    assert sgia["ate_rmse_m"] < irls["ate_rmse_m"] and sgia["metric_scale"] > 0
    assert (tmp_path / "sgia" / "diagnostics.json").is_file()
    assert '"rows"' in capsys.readouterr().out
