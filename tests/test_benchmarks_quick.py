"""Every benchmark (benchmarks/bench_*.py, run_suite.py) runs its quick mode, the CI tier, as a
subprocess into a folder of ours: exit status 0 and a JSON with the expected top-level keys.
A benchmark without a quick mode fails here; benchmarks/results/ is never written."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import pytest
from bench_quick import BENCH, EXPECTED, ci_flag, discover, quick_mode_problem, run_quick

SCRIPTS = discover()
RESULTS = BENCH / "results"


def results_digest() -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(RESULTS.iterdir()) if p.is_file()}


RESULTS_BEFORE = results_digest()


def test_the_benchmarks_are_discovered():
    names = {p.name for p in SCRIPTS}
    assert "run_suite.py" in names and "bench_tta.py" in names and len(names) >= 11
    assert not {"suite_cases.py", "irls_reference.py", "sgia_reference.py", "cli_options.py"} & names


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_quick_mode_runs_and_writes_its_json(script, quick_benchmark):
    problem = quick_mode_problem(script)
    assert problem is None, problem
    if script.name.startswith("bench_tta"):
        pytest.importorskip("torch")
    run = quick_benchmark(script.name)
    assert run.returncode == 0, f"{script.name} {ci_flag(script)} exited with {run.returncode}:\n{run.output[-4000:]}"
    name, keys = EXPECTED[script.name]
    data = json.loads((run.out / name).read_text())
    assert keys <= set(data), f"{name} lacks {sorted(keys - set(data))}"
    if script.name == "run_suite.py":
        quick = data["mode"] == "tiny"
    else:
        quick = data.get("quick", data.get("meta", {}).get("quick"))
    assert quick is True, f"{name} does not say it comes from a quick run"


def test_a_benchmark_without_a_quick_mode_fails_discovery(tmp_path):
    (tmp_path / "bench_new.py").write_text(
        "import argparse, json\n"
        "ap = argparse.ArgumentParser()\n"
        "ap.add_argument('--json', default='results/new.json')\n"
        "args = ap.parse_args()\n"
        "print(json.dumps({'rows': []}))\n")
    (tmp_path / "suite_helper.py").write_text("X = 1\n")
    scripts = discover(tmp_path)
    assert [p.name for p in scripts] == ["bench_new.py"]
    assert "bench_new.py has no --quick mode" in quick_mode_problem(scripts[0])
    run = run_quick(scripts[0], tmp_path / "out", timeout=60)
    assert run.returncode == 2 and "unrecognized arguments: --quick" in run.output
    assert not (tmp_path / "out").exists()
    # a quick mode not yet registered with its JSON keys fails too
    (tmp_path / "bench_new.py").write_text("from cli_options import parse_run_args\nargs, out = parse_run_args(ap, None, {})\n")
    assert "not in tests/bench_quick.EXPECTED" in quick_mode_problem(scripts[0])


def test_a_quick_run_refuses_benchmarks_results(tmp_path):
    proc = subprocess.run([sys.executable, str(BENCH / "bench_irls.py"), "--quick", "--out", str(RESULTS)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "a --quick run never writes into" in proc.stderr


def test_quick_modes_left_benchmarks_results_untouched(quick_benchmark):
    assert results_digest() == RESULTS_BEFORE
    runs = sorted(quick_benchmark.runs.values(), key=lambda r: -r.seconds)
    report = ", ".join(f"{r.script} {r.seconds:.1f} s ({r.cpu_seconds:.1f} s CPU)" for r in runs)
    total = sum(r.seconds for r in runs)
    cpu = sum(r.cpu_seconds for r in runs)
    print(f"\nquick modes: {len(runs)} runs, {total:.0f} s wall, {cpu:.0f} s CPU: {report}")
