"""What the dense benchmarks share: the machine's description, median and interquartile range of
shuffled repeats, and writing a result as JSON + markdown (``<name>_quick.*`` in quick mode)."""

from __future__ import annotations

import argparse
import os
import platform
from pathlib import Path

import numpy as np

from chunk_adapters.io.atomic import atomic_write_json, atomic_write_text

__all__ = ["machine", "median_iqr", "write_results", "md_table", "bench_parser"]


def machine() -> dict:
    return {"platform": platform.platform(), "cpus": os.cpu_count(),
            "loadavg": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None}


def median_iqr(values) -> tuple[float, list[float]]:
    """(median, [25th, 75th percentile]) of the repeats."""
    v = np.asarray(list(values), dtype=np.float64)
    return float(np.median(v)), [float(np.percentile(v, 25)), float(np.percentile(v, 75))]


def write_results(out_dir: Path, name: str, quick: bool, res: dict, text: str) -> Path:
    """``out_dir/<name>[_quick].json`` and ``.md``, atomically; prints the markdown."""
    print(text)
    stem = f"{name}_quick" if quick else name
    out = Path(out_dir)
    atomic_write_json(out / f"{stem}.json", res)
    atomic_write_text(out / f"{stem}.md", text)
    return out / f"{stem}.json"


def md_table(head: list[str], rows: list[list[str]]) -> list[str]:
    """A markdown table's lines."""
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]


def bench_parser(doc: str, quick_help: str, default_out: Path) -> argparse.ArgumentParser:
    """The benchmarks' shared options: ``--quick`` and ``--out``."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help=quick_help)
    ap.add_argument("--out", type=Path, default=default_out, help="folder for the JSON and markdown results")
    return ap
