"""A seeded similarity-alignment problem for the float32 IRLS tests (imported by the tests)."""

from __future__ import annotations

import numpy as np


def similarity_problem(n: int, seed: int = 0):
    """(src (n,3), dst (n,3), w (n,)) float32: ``dst = 0.7 R src + [1, 2, 3]`` plus 5 cm noise,
    every 50th point an outlier (+3 on each axis, so the Huber weights matter), weights in [0.5, 3]."""
    rng = np.random.default_rng(seed)
    src = (rng.normal(size=(n, 3)) * [5, 1, 20] + [3, -1, 30]).astype(np.float32)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    dst = (0.7 * src @ q.T + [1, 2, 3] + rng.normal(scale=0.05, size=(n, 3))).astype(np.float32)
    dst[::50] += 3.0
    w = rng.uniform(0.5, 3, n).astype(np.float32)
    return src, dst, w
