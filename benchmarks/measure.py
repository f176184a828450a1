"""What benchmarks measure with: the machine's description, the median and interquartile range
of shuffled repeats, and a markdown table's lines."""

from __future__ import annotations

import os
import platform

import numpy as np

__all__ = ["machine", "median_iqr", "md_table"]


def machine() -> dict:
    """Platform, CPU count and the load average at the time of the call (a shared machine's load)."""
    return {"platform": platform.platform(), "cpus": os.cpu_count(),
            "loadavg": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None}


def median_iqr(values) -> tuple[float, list[float]]:
    """(median, [25th, 75th percentile]) of the repeats."""
    v = np.asarray(list(values), dtype=np.float64)
    return float(np.median(v)), [float(np.percentile(v, 25)), float(np.percentile(v, 75))]


def md_table(head: list[str], rows: list[list[str]]) -> list[str]:
    """A markdown table's lines."""
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]
