"""Seam consistency: how far apart two neighbouring chunks put the same pixels of their shared
frames once both are aligned (the teaser's inter-chunk overlay, as a number).

For seam i (chunks i and i+1) the recorder (:class:`~vggt_align.dense.recorder.DenseRecorder`)
sampled pixels of the shared frames that both chunks keep by the host's confidence rule.  With
the final chunk-to-world transforms ``W_i``, each pixel's distance is
``|W_i(p_a) - W_{i+1}(p_b)|`` in the output's units (chunk 0 units, or metres with a known
camera height); ``vggt-align eval`` turns them into metres with the ATE's Sim(3) scale.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.io.atomic import atomic_write
from vggt_align.dense.recorder import SeamSample

__all__ = ["seam_statistics", "write_seam_points", "read_seam_points", "SEAM_POINTS_FILE"]

#: the sampled seam points, mapped to the output's world frame (for seams.png)
SEAM_POINTS_FILE = "seams.npz"


def _f64(points: np.ndarray) -> np.ndarray:
    """A seam sample's points (stored in the maps' dtype) as float64, where they are mapped."""
    return np.asarray(points, dtype=np.float64)


def _distances(sample: SeamSample, transforms: Sequence[Sim3]) -> np.ndarray:
    i = sample.pair
    return np.linalg.norm(transforms[i].apply(_f64(sample.points_a)) - transforms[i + 1].apply(_f64(sample.points_b)),
                          axis=1)


def seam_statistics(samples: Mapping[int, SeamSample], transforms: Sequence[Sim3], unit: str) -> dict:
    """Per seam: the median (and 90th percentile) pixel distance between the two chunks'
    points of their shared frames, in ``unit``; ``median`` is None where no pixel was sampled.

    :param transforms: one chunk-to-world Sim(3) per chunk (output frame and units).
    :return: ``{"unit", "pairs": [{"pair", "frames", "n_pixels", "n_sampled", "median",
        "p90"}, ...], "median": median of the per-seam medians, "max": their largest}``.
    """
    rows = []
    for i in range(len(transforms) - 1):
        s = samples.get(i)
        row = {"pair": i, "frames": None if s is None else list(s.frames), "n_pixels": 0 if s is None else s.n_pixels,
               "n_sampled": 0, "median": None, "p90": None}
        if s is not None and s.points_a.shape[0]:
            d = _distances(s, transforms)
            row.update(n_sampled=int(d.size), median=float(np.median(d)), p90=float(np.percentile(d, 90)))
        rows.append(row)
    med = [r["median"] for r in rows if r["median"] is not None]
    return {"unit": unit, "pixels": "shared-frame pixels both chunks keep by the host's confidence rule",
            "pairs": rows, "median": float(np.median(med)) if med else None, "max": float(max(med)) if med else None}


def write_seam_points(path: str | os.PathLike, samples: Mapping[int, SeamSample], transforms: Sequence[Sim3],
                      n_points: int = 1000) -> Path:
    """The first ``n_points`` sampled pixels of every seam, both chunks' points mapped to the
    output's world frame: ``a_<i>``, ``b_<i>`` (n,3) float32 and ``pairs``, as an .npz."""
    arrays: dict[str, np.ndarray] = {}
    pairs = []
    for i, s in sorted(samples.items()):
        if i + 1 >= len(transforms) or not s.points_a.shape[0]:
            continue
        k = min(int(n_points), s.points_a.shape[0])
        arrays[f"a_{i}"] = transforms[i].apply(_f64(s.points_a[:k])).astype(np.float32)
        arrays[f"b_{i}"] = transforms[i + 1].apply(_f64(s.points_b[:k])).astype(np.float32)
        pairs.append(i)
    arrays["pairs"] = np.asarray(pairs, dtype=np.int64)
    return atomic_write(path, lambda f: np.savez(f, **arrays))


def read_seam_points(path: str | os.PathLike) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """``{pair: (a (n,3), b (n,3))}`` from :func:`write_seam_points`'s file."""
    with np.load(path) as z:
        return {int(i): (z[f"a_{i}"].astype(np.float64), z[f"b_{i}"].astype(np.float64)) for i in z["pairs"]}
