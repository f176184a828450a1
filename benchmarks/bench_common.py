"""What the dense benchmarks share: the machine's description, median and interquartile range of
shuffled repeats, and writing a result as JSON + markdown (``<name>_quick.*`` in quick mode)."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import numpy as np

from chunk_adapters.io.atomic import atomic_write_json, atomic_write_text

__all__ = ["machine", "median_iqr", "write_results"]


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
