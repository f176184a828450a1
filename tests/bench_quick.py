"""The benchmarks' CI tier for the tests: which scripts are benchmarks, the flag of each one's
quick mode, what its JSON must hold, and a run of it as a subprocess in a folder of ours."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
#: The CI tier's flag where it is not ``--quick``: run_suite's ``--quick`` is a 4-minute subset.
CI_FLAG = {"run_suite.py": "--tiny"}
#: Per benchmark: the JSON file its quick run writes into ``--out`` and top-level keys it must hold.
EXPECTED = {
    "bench_attitude.py": ("attitude.json", {"benchmark", "rows", "summary", "drift_model", "quick"}),
    "bench_dense_eval.py": ("dense_eval.json", {"n", "repeats", "runs", "table", "quick"}),
    "bench_export.py": ("export.json", {"cache", "rows", "viewer", "markdown", "quick"}),
    "bench_false_loops.py": ("false_loops.json", {"benchmark", "sequence", "frames", "rows", "quick"}),
    "bench_irls.py": ("irls.json", {"correspondences", "median_s", "speedup_numpy", "scale_error", "quick"}),
    "bench_loop_closure.py": ("loop_closure.json", {"rows", "summary", "sim", "quick"}),
    "bench_pcd_write.py": ("pcd_write.json", {"sim", "repeats", "runs", "table", "quick"}),
    "bench_realign_scale.py": ("realign_scale.json", {"cache", "repeats", "rows", "markdown", "quick", "thread_cpu"}),
    "bench_sgia_accuracy.py": ("sgia_accuracy.json", {"benchmark", "sequences", "sgia_config", "quick"}),
    "bench_sgia_global.py": ("sgia_global.json", {"benchmark", "runs", "summary", "quick"}),
    "bench_sgia_speed.py": ("sgia_speed.json", {"benchmark", "chunk", "rows", "quick"}),
    "bench_tta.py": ("tta.json", {"meta", "results"}),
    "bench_tta_cost.py": ("tta_cost.json", {"rows", "flop_model", "vggt_1b_flops", "quick"}),
    "bench_tta_domain_shift.py": ("tta_domain_shift.json", {"rows", "seeds", "protocol", "quick"}),
    "bench_tta_hosts.py": ("tta_hosts.json", {"rows", "all_ok", "quick"}),
    "run_suite.py": ("suite.json", {"mode", "runs", "summary", "markdown"}),
}
TIMEOUT_S = 240


def discover(folder: Path = BENCH) -> list[Path]:
    """The benchmark scripts of ``folder``: every ``bench_*.py`` and ``run_suite.py``."""
    found = sorted(Path(folder).glob("bench_*.py"))
    suite = Path(folder) / "run_suite.py"
    return found + ([suite] if suite.is_file() else [])


def ci_flag(script: Path) -> str:
    return CI_FLAG.get(script.name, "--quick")


def quick_mode_problem(script: Path) -> str | None:
    """Why ``script`` has no quick mode that CI can run and check, or None."""
    text = script.read_text()
    flag = ci_flag(script)
    shared = any(f"{name}(" in text for name in ("parse_run_args", "add_run_options"))
    if not shared and f'"{flag}"' not in text:
        return f"{script.name} has no {flag} mode (benchmarks/cli_options.parse_run_args adds --quick and --out)"
    if not shared and '"--out"' not in text:
        return f"{script.name} has no --out option"
    if script.name not in EXPECTED:
        return f"{script.name} is not in tests/bench_quick.EXPECTED (its JSON file and top-level keys)"
    return None


@dataclass
class QuickRun:
    """One quick run: its folder, exit status, output, wall and CPU seconds."""

    script: str
    out: Path
    returncode: int
    output: str
    seconds: float
    cpu_seconds: float


def _text(x: bytes | str | None) -> str:
    return x.decode(errors="replace") if isinstance(x, bytes) else (x or "")


def run_quick(script: Path, out: Path, timeout: float = TIMEOUT_S) -> QuickRun:
    """``python script <CI flag> --out out`` from ``out``'s parent, BLAS and torch on one thread."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1", MPLBACKEND="Agg")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, str(script), ci_flag(script), "--out", str(out)], cwd=out.parent,
                              env=env, capture_output=True, text=True, timeout=timeout)
        code, output = proc.returncode, proc.stdout + proc.stderr
    except subprocess.TimeoutExpired as exc:
        code, output = -1, f"timed out after {timeout} s\n{_text(exc.stdout)}{_text(exc.stderr)}"
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return QuickRun(script.name, out, code, output, time.perf_counter() - t0, cpu)
