"""SGIA on loop-closure edges (chunk b into chunk a): the edge's pivot and the gate against the chain.

:func:`gate_loop` compares a corrected edge with the SGIA-fixed chain between a and b: a
rotation beyond ``loop_max_rotation_deg``, or a pivot moved by more than
``loop_max_translation_ratio`` of the path length (:func:`chain_path_length`, chunk units),
fails it.  :func:`edge_check` then compares the edge's scale and tilt (roll and pitch) with the
chain's, each against its uncertainty (:class:`EdgeUncertainty`): an edge that disagrees
beyond ``z_max`` standard deviations is dropped.  Why and how: docs/sgia.md, "Loop edges".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from chunk_adapters.core.loop_edges import chain_between
from chunk_adapters.core.sim3 import Sim3

__all__ = ["GateResult", "loop_pivot", "chain_path_length", "gate_loop", "EdgeUncertainty", "edge_tilt",
           "edge_check", "chi2_quantile"]


@dataclass(frozen=True)
class GateResult:
    """The gate's verdict on one edge: ``ok``; the rotation (degrees) and the pivot offset
    (fraction of the path length) between the edge and the chain; ``reason`` when rejected."""

    ok: bool
    rotation_deg: float
    translation_ratio: float
    reason: str | None = None


def loop_pivot(overlap_b: Any, chunk_b: Any, mode: str = "overlap_points") -> np.ndarray:
    """(3,) the point of chunk b whose image a corrected loop edge keeps.

    ``overlap_b`` is the overlap the host aligned between chunk b (``points_a``) and the
    loop chunk (``points_b``): the confidence-weighted centroid of chunk b's valid
    overlap points; with ``mode='overlap_cameras'`` the centroid of chunk b's camera
    centres at those frames.
    """
    if mode == "overlap_cameras":
        frames = set(int(f) for f in np.asarray(overlap_b.frame_indices).reshape(-1))
        idx = [i for i, f in enumerate(np.asarray(chunk_b.frame_indices).reshape(-1)) if int(f) in frames]
        c2w = np.asarray(chunk_b.cam_to_world, dtype=np.float64)
        return c2w[idx or [0], :3, 3].mean(axis=0)
    n = overlap_b.num_frames
    m = overlap_b.valid_mask()
    pts = np.asarray(overlap_b.points_a[:n][m], dtype=np.float64)
    if pts.shape[0] == 0:
        allp = np.asarray(overlap_b.points_a, dtype=np.float64).reshape(-1, 3)
        allp = allp[np.isfinite(allp).all(1)]
        return allp.mean(0) if allp.shape[0] else np.zeros(3)
    w = np.sqrt(np.clip(overlap_b.conf_a[:n][m], 0, None) * np.clip(overlap_b.conf_b[:n][m], 0, None))
    w = w.astype(np.float64)
    return (w @ pts) / w.sum() if np.isfinite(w.sum()) and w.sum() > 0 else pts.mean(0)


def chain_path_length(sequential: Sequence[Sim3], a: int, b: int, pivot_b: np.ndarray | None = None) -> float:
    """Length of the polyline through the chunk origins a..b along the chain, plus one chunk
    step on each side and, with ``pivot_b``, twice the pivot's distance from chunk b's origin
    (a loop chunk's own alignment error scales with the scene's depth and a chunk's extent,
    not with the distance driven: a loop between chunks close in time, or a car that stood
    still, is not judged on a path of almost nothing), in chunk a's units."""
    lo, hi = min(a, b), max(a, b)
    T = Sim3()
    pts = [np.zeros(3)]
    for i in range(lo, hi):
        T = T.compose(sequential[i])
        pts.append(T.t.copy())
    length_lo = float(np.sum(np.linalg.norm(np.diff(np.array(pts), axis=0), axis=1)))
    n = len(sequential)
    for k in (lo, hi):                                   # the steps next to each end, in chunk lo's units
        i = min(k, n - 1)
        length_lo += float(np.linalg.norm(sequential[i].t)) * chain_between(sequential, lo, i).s
    length_a = length_lo * chain_between(sequential, a, lo).s
    if pivot_b is not None:
        depth_b = float(np.linalg.norm(np.asarray(pivot_b, dtype=np.float64)))
        length_a += 2.0 * depth_b * chain_between(sequential, a, b).s
    return length_a


def gate_loop(edge: Sim3, sequential: Sequence[Sim3], a: int, b: int, pivot_b: np.ndarray,
              max_rotation_deg: float, max_translation_ratio: float) -> GateResult:
    """Compare ``edge`` (b into a) with the chain's transform between a and b."""
    chain = chain_between(sequential, a, b)
    cos = (np.trace(edge.R.T @ chain.R) - 1.0) / 2.0
    rot = math.degrees(math.acos(float(np.clip(cos, -1.0, 1.0))))
    p = np.asarray(pivot_b, dtype=np.float64).reshape(1, 3)
    gap = float(np.linalg.norm(edge.apply(p)[0] - chain.apply(p)[0]))
    path = chain_path_length(sequential, a, b, pivot_b)
    ratio = gap / path if path > 0 else math.inf
    if rot > max_rotation_deg:
        return GateResult(False, rot, ratio, f"rotation {rot:.1f} deg from the chain (max {max_rotation_deg:g})")
    if ratio > max_translation_ratio:
        return GateResult(False, rot, ratio, f"pivot {100 * ratio:.1f} % of the path from the chain's "
                                             f"(max {100 * max_translation_ratio:g} %)")
    return GateResult(True, rot, ratio)


@dataclass(frozen=True)
class EdgeUncertainty:
    """What a loop edge and the SGIA-fixed chain are expected to disagree by, from this run.

    A loop chunk is the same model run at another time, so its errors follow the run's
    sequential chunks' (the solves measured them).

    Attributes:
        scale_sigma: standard deviation of an edge's log scale against the chain (the loop
            noise level, at least the host pairs' noise and bias together).
        tilt_per_seam: standard deviation (radians) of the chain's tilt drift per seam between
            the edge's chunks (the chunks' measured turns; 0 where the attitude solve took it
            out), also the loop chunk's own tilt error; None: no tilt check.
        tilt_floor: the smallest tilt standard deviation (radians).
        z_max: an edge further than this many standard deviations from the chain is dropped.
    """

    scale_sigma: float
    tilt_per_seam: float | None
    tilt_floor: float
    z_max: float

    def tilt_sigma(self, a: int, b: int) -> float | None:
        """Standard deviation (radians) of the tilt between an edge (a, b) and the chain:
        pitch and roll drift over the seams between them, and the loop chunk's own."""
        if self.tilt_per_seam is None:
            return None
        return math.sqrt(self.tilt_floor ** 2 + 2.0 * (abs(b - a) + 1) * self.tilt_per_seam ** 2)


def edge_tilt(edge: Sim3, chain: Sim3, up_a: np.ndarray) -> float:
    """The tilt (radians) between an edge and the chain (both b into a): the part of the
    rotation between them about axes perpendicular to ``up_a`` (chunk a's up, its frame)."""
    from scipy.spatial.transform import Rotation

    v = Rotation.from_matrix(edge.R @ chain.R.T).as_rotvec()
    u = np.asarray(up_a, dtype=np.float64).reshape(3)
    u = u / np.linalg.norm(u)
    return float(np.linalg.norm(v - (v @ u) * u))


def chi2_quantile(q: float, df: int) -> float:
    """Wilson-Hilferty approximation of the chi-square ``q`` quantile with ``df`` degrees of
    freedom (within 1 % for df >= 1 at the tail probabilities used here)."""
    from statistics import NormalDist

    z = NormalDist().inv_cdf(q)
    k = max(int(df), 1)
    return float(k * (1.0 - 2.0 / (9.0 * k) + z * math.sqrt(2.0 / (9.0 * k))) ** 3)


def edge_check(scale_residual: float, leverage: float, tilt: float | None, a: int, b: int,
               unc: EdgeUncertainty) -> tuple[float, float | None, str | None]:
    """``(z_scale, z_tilt, reason)``: the edge's scale residual (log units, against the solved
    chain, ``leverage`` its h_ii) and tilt (radians, None: not checked) in standard deviations,
    and why the edge is dropped (None: it agrees)."""
    sd = unc.scale_sigma * math.sqrt(max(1.0 - float(leverage), 0.05))
    z_s = float(scale_residual) / sd if sd > 0 else 0.0
    z_t = None
    sigma_t = unc.tilt_sigma(a, b)
    if tilt is not None and sigma_t is not None and sigma_t > 0:
        z_t = float(tilt) / sigma_t
    if abs(z_s) > unc.z_max:
        return z_s, z_t, (f"scale {100 * (math.exp(scale_residual) - 1):+.1f} % from the chain ({z_s:+.1f} sd, "
                          f"max {unc.z_max:g})")
    if z_t is not None and z_t > unc.z_max:
        return z_s, z_t, (f"tilt {math.degrees(tilt):.2f} deg from the chain ({z_t:.1f} sd, max {unc.z_max:g})")
    return z_s, z_t, None
