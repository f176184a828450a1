"""No build or download leftovers among the tracked files (``scripts/check_files.py``)."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("check_files", ROOT / "scripts" / "check_files.py")
check_files = importlib.util.module_from_spec(spec)
spec.loader.exec_module(check_files)


@pytest.fixture
def tracked():
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: no tracked files to check")
    return check_files.tracked_files(ROOT)


def test_no_tracked_file_is_large_or_binary_outside_the_data_folders(tracked):
    assert len(tracked) > 50
    assert check_files.offending(ROOT, tracked) == []


def test_the_check_refuses_a_wheel_and_a_large_file_but_not_results(tmp_path):
    (tmp_path / "benchmarks" / "results").mkdir(parents=True)
    (tmp_path / "x.whl").write_bytes(b"PK\x03\x04\0\0binary")
    (tmp_path / "big.txt").write_text("a" * (check_files.MAX_BYTES + 1))
    (tmp_path / "ok.py").write_text("print('fine')\n")
    (tmp_path / "benchmarks" / "results" / "plot.png").write_bytes(b"\x89PNG\0" * 10)
    bad = check_files.offending(tmp_path, ["x.whl", "big.txt", "ok.py", "benchmarks/results/plot.png"])
    assert bad == ["x.whl (binary)", "big.txt (1.0 MB > 1 MB)"]
