"""Small order statistics without ``np.median``/``np.percentile``'s per-call overhead.

For 1-D float arrays with no NaN (callers filter first).  Same definitions as numpy's
defaults (median: mean of the two middle values; percentile: 'linear' interpolation),
computed with one ``np.partition``, which is several times faster on the ~10^4-element
arrays SGIA uses.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["median", "percentile", "column_mean", "robust_spread"]

MAD_TO_SIGMA = 1.4826


def median(a: np.ndarray) -> float:
    """Median of a non-empty 1-D array (NaN for an empty one)."""
    n = int(a.size)
    if n == 0:
        return float("nan")
    k = n // 2
    if n % 2:
        return float(np.partition(a, k)[k])
    p = np.partition(a, [k - 1, k])
    return float(0.5 * (p[k - 1] + p[k]))


def percentile(a: np.ndarray, q: float) -> float:
    """``q``-th percentile (0..100) of a non-empty 1-D array, linear interpolation."""
    n = int(a.size)
    if n == 0:
        return float("nan")
    pos = (q / 100.0) * (n - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, n - 1)
    p = np.partition(a, [lo, hi]) if hi != lo else np.partition(a, lo)
    frac = pos - lo
    return float(p[lo] + (p[hi] - p[lo]) * frac)


def column_mean(x: np.ndarray) -> np.ndarray:
    """(3,) mean of an (n,3) array, column by column (numpy's axis-0 reduction over three
    columns is ~10x slower)."""
    n = x.shape[0]
    return np.array([x[:, j].sum() for j in range(x.shape[1])]) / n


def robust_spread(a: np.ndarray, center: float) -> float:
    """``1.4826 * median(|a - center|) / center``: robust relative spread (center > 0)."""
    return float(MAD_TO_SIGMA * median(np.abs(a - center)) / center)
