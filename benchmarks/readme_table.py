"""Splice the suite's generated markdown (benchmarks/results/suite.md) into README.md between
the markers ``<!-- results:start -->`` and ``<!-- results:end -->``, so the README's table is
the benchmark's output and never typed by hand.

    python benchmarks/readme_table.py [--readme README.md --table benchmarks/results/suite.md]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

START, END = "<!-- results:start -->", "<!-- results:end -->"
ROOT = Path(__file__).resolve().parents[1]


def splice(readme_text: str, table: str) -> str:
    """README text with the block between the markers replaced by ``table``.

    :raises ValueError: when the markers are missing or out of order.
    """
    i, j = readme_text.find(START), readme_text.find(END)
    if i < 0 or j < i:
        raise ValueError(f"README has no '{START}' ... '{END}' block")
    return readme_text[: i + len(START)] + "\n" + table.strip() + "\n" + readme_text[j:]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--readme", type=Path, default=ROOT / "README.md")
    ap.add_argument("--table", type=Path, default=ROOT / "benchmarks" / "results" / "suite.md")
    args = ap.parse_args(argv)
    new = splice(args.readme.read_text(), args.table.read_text())
    args.readme.write_text(new)
    print(f"updated {args.readme} from {args.table}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
