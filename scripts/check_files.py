"""Fail on committed files that look like build or download leftovers.

A tracked file over 1 MB, or a binary one (a NUL byte in its first 8 KiB), is refused
unless it lies under one of the allowed folders: benchmark results and the packages' data.
Run from anywhere inside the repository: ``python scripts/check_files.py``; exit status 1
lists the offending files.  CI runs it before the tests (``.ci/run``).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

MAX_BYTES = 1_000_000
ALLOWED = (
    "benchmarks/results/",
    "adapters/chunk_adapters/sim/data/",
    "src/tta_plugin/testing/",
    "docs/images/",
)


def tracked_files(root: Path) -> list[str]:
    """Paths tracked by git (relative, '/'-separated); raises RuntimeError outside a git checkout."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=root, check=True, capture_output=True).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        raise RuntimeError(f"cannot list tracked files in {root}: {exc}") from exc
    return [p for p in out.decode().split("\0") if p]


def is_binary(path: Path) -> bool:
    with open(path, "rb") as fh:
        return b"\0" in fh.read(8192)


def offending(root: Path, files: list[str] | None = None) -> list[str]:
    """``'PATH (why)'`` for every tracked file outside :data:`ALLOWED` that is too large or binary."""
    bad = []
    for rel in tracked_files(root) if files is None else files:
        if rel.startswith(ALLOWED):
            continue
        path = root / rel
        if not path.is_file():
            continue
        size = path.stat().st_size
        if size > MAX_BYTES:
            bad.append(f"{rel} ({size / 1e6:.1f} MB > {MAX_BYTES / 1e6:.0f} MB)")
        elif is_binary(path):
            bad.append(f"{rel} (binary)")
    return bad


def main() -> int:
    root = Path(__file__).resolve().parents[1]
    bad = offending(root)
    if bad:
        sys.stderr.write("files that look like build or download leftovers (allowed only under "
                         + ", ".join(ALLOWED) + "):\n" + "".join(f"  {b}\n" for b in bad))
        return 1
    sys.stdout.write(f"check_files: {len(tracked_files(root))} tracked files, none too large or binary\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
