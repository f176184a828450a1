"""Nearest-neighbour distances between two clouds, and the paper's dense metrics.

* **accuracy**: mean distance from each estimated point to its nearest ground-truth point;
* **completeness**: mean distance from each ground-truth point to its nearest estimated point;
* **chamfer**: the mean of the two;
* medians of both, and at a threshold tau: **precision** (estimated points within tau of the
  ground truth), **recall** (ground-truth points within tau of the estimate) and their
  harmonic mean, the **F-score**.

Distances are Euclidean, in the clouds' units, from a k-d tree: pykdtree (default; its
queries run on every core) or scipy's cKDTree.  Queries go in batches of ``batch`` points, so
beyond the two clouds and one tree only the (N,) distances and one batch are in memory.
"""

from __future__ import annotations

import logging
import sys

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["KD_ENGINES", "KDIndex", "nearest_distances", "dense_metrics", "summarise"]

KD_ENGINES = ("pykdtree", "ckdtree")


class KDIndex:
    """A k-d tree over (M,3) float64 points, queried for the nearest neighbour's distance.

    :param engine: 'pykdtree' (default) or 'ckdtree' (scipy).
    """

    def __init__(self, points: np.ndarray, engine: str = "pykdtree"):
        if engine not in KD_ENGINES:
            raise ValueError(f"k-d tree engine {engine!r}: supported are {', '.join(KD_ENGINES)}")
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        self.engine = engine
        if engine == "pykdtree":
            from pykdtree.kdtree import KDTree

            self._tree = KDTree(self.points, leafsize=16)
        else:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.points, balanced_tree=False, compact_nodes=False)

    def query(self, points: np.ndarray) -> np.ndarray:
        """(N,) float64 distance of each of (N,3) ``points`` to its nearest indexed point."""
        q = np.ascontiguousarray(points, dtype=np.float64)
        if self.engine == "pykdtree":
            d, _ = self._tree.query(q, k=1)
        else:
            d, _ = self._tree.query(q, k=1, workers=-1)
        return np.asarray(d, dtype=np.float64).reshape(-1)


def nearest_distances(query: np.ndarray, index: KDIndex, batch: int = 1_000_000, desc: str | None = None) -> np.ndarray:
    """(N,) distance of each query point to its nearest neighbour in ``index``, in batches
    (a tqdm bar on a terminal when ``desc`` is given)."""
    Q = np.asarray(query)
    n = Q.shape[0]
    out = np.empty(n, dtype=np.float64)
    starts = range(0, n, max(1, int(batch)))
    bar = None
    if desc and n > batch and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=n, desc=desc, unit="pt", unit_scale=True, leave=False)
    for a in starts:
        b = min(a + int(batch), n)
        out[a:b] = index.query(Q[a:b])
        if bar is not None:
            bar.update(b - a)
    if bar is not None:
        bar.close()
    return out


def summarise(d_est: np.ndarray, d_gt: np.ndarray, threshold: float) -> dict:
    """The metrics from the two distance arrays (estimate -> GT, GT -> estimate)."""
    acc, comp = float(np.mean(d_est)), float(np.mean(d_gt))
    precision, recall = float(np.mean(d_est < threshold)), float(np.mean(d_gt < threshold))
    f = 0.0 if precision + recall == 0 else 2.0 * precision * recall / (precision + recall)
    return {"accuracy": acc, "completeness": comp, "chamfer": 0.5 * (acc + comp),
            "accuracy_median": float(np.median(d_est)), "completeness_median": float(np.median(d_gt)),
            "precision": precision, "recall": recall, "fscore": f, "fscore_threshold": float(threshold),
            "n_est": int(d_est.size), "n_gt": int(d_gt.size)}


def dense_metrics(est: np.ndarray, gt: np.ndarray, threshold: float, engine: str = "pykdtree",
                  batch: int = 1_000_000) -> tuple[dict, np.ndarray, np.ndarray]:
    """:func:`summarise` of (N,3) ``est`` against (M,3) ``gt`` (same frame and units), with the
    two distance arrays ((N,) estimate -> GT, (M,) GT -> estimate)."""
    d_est = nearest_distances(est, KDIndex(gt, engine), batch, desc="accuracy")
    d_gt = nearest_distances(gt, KDIndex(est, engine), batch, desc="completeness")
    return summarise(d_est, d_gt, threshold), d_est, d_gt
