"""The benchmark suite (benchmarks/run_suite.py) in its tiny mode, and its building blocks."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
if str(BENCH) not in sys.path:
    sys.path.insert(0, str(BENCH))

import run_suite  # noqa: E402
import suite_cases  # noqa: E402
import suite_report  # noqa: E402
import suite_runners  # noqa: E402


@pytest.fixture(scope="module")
def tiny(quick_benchmark):
    """One tiny suite run (07, first 200 frames, one seed, 28x91 px), files and JSON: the CI
    tier's ``run_suite.py --tiny --out DIR``, shared with tests/test_benchmarks_quick.py."""
    run = quick_benchmark("run_suite.py")
    assert run.returncode == 0, run.output[-4000:]
    out = run.out
    return out, json.loads((out / "suite.json").read_text())


def _finite(x) -> bool:
    return x is not None and math.isfinite(float(x))


def test_tiny_suite_writes_json_and_markdown(tiny):
    out, res = tiny
    md = (out / "suite.md").read_text()
    assert res["mode"] == "tiny" and res["markdown"] == md
    assert "| sequence | frames | loop | seeds | ATE host |" in md
    assert "| 07 | 200 | VGGT-Long | 1 |" in md
    assert "**Robustness**" in md and "**Speed**" in md
    assert sorted(res["plots"]) == ["scale_ratio", "seams", "trajectory"]
    assert "**Dense reconstruction**" in md and "| 07 | 200 |" in md.split("**Dense reconstruction**")[1]
    dense = {r["method"]: r for r in res["summary"]["dense"]}
    assert sorted(dense) == ["global", "ground", "host"]
    assert all(r["chamfer"] > 0 and r["n_est"] > 0 and r["n_gt"] > 0 for r in dense.values())
    for name in res["plots"].values():
        png = out / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert "_poses" not in json.dumps(res)
    runs = res["runs"]
    assert runs and not [r for r in runs if "error" in r]
    cases = {r["case"] for r in runs}
    assert cases == {"baseline", "occluded", "slope", "stops", "attitude_drift"}
    for r in runs:
        for key in ("ate_rmse", "scale_ratio_std", "seconds", "fps"):
            assert _finite(r[key]), (r["loop"], r["method"], r["case"], key, r[key])
        if r["method"] != "host":
            assert _finite(r["sgia_ms_per_chunk"]) and r["sgia_ms_per_chunk"] > 0
        assert _finite(r["host_ms_per_pair"]) and r["host_ms_per_pair"] > 0
    for e in res["summary"]["accuracy"]:
        assert _finite(e["ate_rmse"]["mean"]) and _finite(e["scale_ratio_std"]["mean"])
    speed = res["summary"]["speed"]
    assert [(s["loop"], s["method"], s["runs"]) for s in speed] == [("vggt_long", "host", 2), ("vggt_long", "ground", 2)]
    for s in speed:
        f = s["fps"]
        assert _finite(f["median"]) and 0 < f["min"] <= f["q1"] <= f["median"] <= f["q3"] <= f["max"]
    order = res["speed_runs"]["order"]
    assert sorted(map(tuple, order)) == sorted((loop, m, r) for loop, m in [("vggt_long", "host"), ("vggt_long", "ground")]
                                               for r in range(2))
    assert "median [interquartile range]" in md


def test_tiny_suite_sgia_beats_irls_only(tiny):
    _, res = tiny
    base = {(r["loop"], r["method"]): r for r in res["runs"] if r["case"] == "baseline"}
    host = base[("vggt_long", "host")]
    for method in ("ground", "ground_width", "adaptive"):
        sg = base[("vggt_long", method)]
        assert sg["ate_rmse"] < host["ate_rmse"], (method, sg["ate_rmse"], host["ate_rmse"])
        assert sg["sgia_pairs_used"] > 0
    assert ("swiftvggt", "host") in base and ("swiftvggt", "ground") in base


def test_markdown_marks_missing_swiftvggt(tiny):
    _, res = tiny
    res = dict(res, swiftvggt={"available": False, "reason": "ImportError: no module"})
    res["summary"] = dict(res["summary"])
    md = suite_report.format_markdown(res)
    assert "| SwiftVGGT | TODO: not available (ImportError: no module) |" in md


def test_missing_sequence_is_skipped_with_a_message(tmp_path, capsys):
    res = run_suite.run_suite("full", out_dir=None, gt_dir=tmp_path, sequences=["00"])
    assert res["runs"] == [] and res["skipped"] and "00" in res["skipped"][0]
    assert "not found, skipped" in capsys.readouterr().err


def test_add_stops_repeats_poses():
    T = np.tile(np.eye(4), (100, 1, 1))
    T[:, 2, 3] = np.arange(100.0)
    S, stops = suite_cases.add_stops(T, fractions=(0.5,), frames=10)
    assert len(S) == 110 and len(stops) == 1
    a, b = stops[0]
    assert np.all(S[a:b] == S[a]) and b - a == 11
    assert np.allclose(S[b:, 2, 3], T[a + 1:, 2, 3])


def test_add_slope_climbs_and_pitches_along_the_road():
    n = 801
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = np.arange(n, dtype=float)            # straight ahead along z, 1 m per frame
    S = suite_cases.add_slope(T, grade=0.04, period_m=400.0)
    up = -S[:, 1, 3]                                   # KITTI: y is down
    assert np.allclose(S[:, [0, 2], 3], T[:, [0, 2], 3])
    grade = np.diff(up)
    assert 0.035 < grade.max() <= 0.0401 and -0.0401 <= grade.min() < -0.035
    assert abs(up[-1]) < 1e-6 and up.max() == pytest.approx(0.04 * 400 / np.pi, rel=1e-3)
    R = S[:, :3, :3]
    assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-12)
    # the camera's forward axis follows the road's grade (sign: climbing = looking up = -y)
    fwd = R[:, :, 2]
    mid = slice(5, n - 5)
    assert np.allclose(-fwd[mid, 1] / fwd[mid, 2], np.gradient(up)[mid], atol=2e-3)


def test_timed_global_restores_the_original():
    import chunk_adapters.reference_hosts.vggt_long as loop

    orig = loop.weighted_align_point_maps
    with suite_runners.timed_global("chunk_adapters.reference_hosts.vggt_long", "weighted_align_point_maps") as ms:
        assert loop.weighted_align_point_maps is not orig
    assert loop.weighted_align_point_maps is orig and ms == []


def test_stat_mean_and_spread():
    s = suite_report.stat([1.0, 2.0, 3.0, None, float("nan")])
    assert s == {"mean": 2.0, "sd": 1.0, "min": 1.0, "max": 3.0, "n": 3}
    assert suite_report.stat([None]) is None
