"""A Sim(3) pose graph over chunks: the in-tree loops' loop optimiser.

The hosts' ``Sim3LoopOptimizer.optimize(sim3_list, loop_sim3_list)`` takes the sequential
transforms (entry i maps chunk i+1 into chunk i) and the loop edges ``(a, b, (s, R, t))``
(a into b), solves for every chunk's absolute Sim(3) (chunk k into chunk 0; chunk 0 fixed)
so that all edges agree as well as possible, and returns the sequential transforms
implied by the solution.  VGGT-Long and SwiftVGGT solve it with pypose and
Levenberg-Marquardt on the Sim(3) Lie algebra, every edge with unit information.

Ours: the same unknowns, edges and unit weights, started from the chain with its scales
re-fitted to every edge's log scale (a linear least-squares, :func:`_scale_first`), then
solved by Levenberg-Marquardt with a
sparse Jacobian (each edge's 7 residuals touch 14 unknowns; the Jacobian is taken by finite
differences over a colouring of the chunks, so one evaluation of all residuals per colour
and parameter) and a sparse direct solve of the damped normal equations
(:func:`scipy.sparse.linalg.spsolve`).  scipy is already a dependency (the SGIA solve uses
it) and this is enough for graphs of a few hundred chunks on a CPU; pypose would add torch
to a path that needs none.  (``scipy.optimize.least_squares`` with ``jac_sparsity`` was
tried first: its inexact LSMR steps needed 100+ evaluations, 9 s on a 150-chunk graph.)

Residual of an edge M (chunk j into chunk i): ``D = M^-1 o T_i^-1 o T_j`` (identity when the
absolute poses agree with the edge), ``r = [rotvec(D.R), D.t, log D.s]`` (radians, chunk j
units, log scale), the first-order Sim(3) logarithm.  The unknowns are right increments
``T_k o Exp(delta_k)`` of the current estimate, re-centred after every accepted step.

Held degrees of freedom (``hold``, the scale-locked loop closure of docs/sgia.md): with
``'scale'`` every chunk's absolute scale stays that of the input chain (an SE(3) graph over
the chain's scales: 6 unknowns per chunk, the log-scale residual, a constant, left out, no
scale fit first) and the returned transforms carry the input's scales exactly; with
``'scale+attitude'`` the rotation increment of chunk k is a turn about the world's up axis
``up`` (chunk 0's frame) only, ``R_k <- Rz_up(theta) R_k``, so each chunk's tilt against
``up`` (roll and pitch) is held too (4 unknowns per chunk: yaw, x, y, z).
"""

from __future__ import annotations

import logging
import time
from typing import Sequence

import numpy as np

from chunk_adapters.core.sim3 import Sim3, accumulate

log = logging.getLogger(__name__)

__all__ = ["optimize_pose_graph", "PoseGraphResult", "Sim3LoopOptimizer", "HOLDS", "edge_residuals"]

#: What :func:`optimize_pose_graph` can hold: nothing (Sim(3)), the scales (SE(3)), the scales and
#: roll / pitch (4-DoF).
HOLDS = ("none", "scale", "scale+attitude")


class PoseGraphResult:
    """Outcome of :func:`optimize_pose_graph`: ``sequential`` (list of (s, R, t)), the cost
    at the start (after the scale fit) and at the end (half the sum of squared residuals),
    residual evaluations, wall time in ms."""

    def __init__(self, sequential: list, cost0: float, cost: float, nfev: int, ms: float, hold: str = "none"):
        self.sequential, self.cost0, self.cost, self.nfev, self.ms = sequential, cost0, cost, nfev, ms
        self.hold = hold


def _rotation():
    """scipy's ``Rotation``, imported on first use (a run without loop closure never pays it)."""
    from scipy.spatial.transform import Rotation
    return Rotation


def _retract(base: tuple[np.ndarray, np.ndarray, np.ndarray], delta: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All chunks' (R (n,3,3), t (n,3), s (n,)) with chunk 0 fixed and chunk k >= 1 moved by
    the right increment ``T_k o Exp(delta_k)`` (delta_k = rotation vector, translation in
    chunk k's units, log scale): a chart centred on the current estimate, never near the
    rotation-vector singularity whatever the absolute headings."""
    R0, t0, s0 = base
    D = delta.reshape(-1, 7)
    dR = _rotation().from_rotvec(D[:, :3]).as_matrix()
    R = R0.copy()
    t = t0.copy()
    s = s0.copy()
    R[1:] = R0[1:] @ dR
    t[1:] = t0[1:] + s0[1:, None] * np.einsum("kab,kb->ka", R0[1:], D[:, 3:6])
    s[1:] = s0[1:] * np.exp(D[:, 6])
    return R, t, s


def _scale_first(seq: list[Sim3], ii: np.ndarray, jj: np.ndarray, Ms: list[Sim3]) -> list[Sim3]:
    """The starting chain: the sequential transforms with their scales replaced by the
    least-squares fit of every edge's log scale (``log s_j - log s_i = log s_M``, linear, all
    edges alike; chunk 0 fixed), rotations and translations kept.  A drifted chain's scale
    error is mostly removed before Levenberg-Marquardt starts, which then needs a few
    iterations instead of dozens (and does not stop in a worse minimum)."""
    n = len(seq) + 1
    A = np.zeros((len(ii), n - 1))
    rows = np.arange(len(ii))
    A[rows[jj > 0], jj[jj > 0] - 1] += 1.0
    A[rows[ii > 0], ii[ii > 0] - 1] -= 1.0
    z = np.log([M.s for M in Ms])
    sigma = np.concatenate([[0.0], np.linalg.lstsq(A, z, rcond=None)[0]])
    return [Sim3(float(np.exp(sigma[k + 1] - sigma[k])), T.R, T.t) for k, T in enumerate(seq)]


def _edges(seq: list[Sim3], loops: Sequence) -> tuple[np.ndarray, np.ndarray, list[Sim3]]:
    """Edges ``(ii, jj, M)``, M mapping chunk jj into chunk ii: the chain, then the loops (a into b)."""
    n = len(seq) + 1
    ii = list(range(n - 1))
    jj = list(range(1, n))
    Ms = list(seq)
    for a, b, srt in loops:
        ii.append(int(b))
        jj.append(int(a))
        Ms.append(Sim3.from_tuple(srt))                   # a into b
    return np.array(ii), np.array(jj), Ms


def _edge_residuals(R: np.ndarray, t: np.ndarray, s: np.ndarray, ii: np.ndarray, jj: np.ndarray,
                    Minv: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """(edges, 7) residuals ``[rotvec, t, log s]`` of ``D = M^-1 o T_i^-1 o T_j``."""
    MR, Mt, Ms_ = Minv
    Ri_T = np.transpose(R[ii], (0, 2, 1))
    R_ij = Ri_T @ R[jj]
    t_ij = np.einsum("eab,eb->ea", Ri_T, t[jj] - t[ii]) / s[ii][:, None]
    s_ij = s[jj] / s[ii]
    RD = MR @ R_ij
    tD = Ms_[:, None] * np.einsum("eab,eb->ea", MR, t_ij) + Mt
    sD = Ms_ * s_ij
    return np.concatenate([_rotation().from_matrix(RD).as_rotvec(), tD, np.log(sD)[:, None]], axis=1)


def _inverse_stack(Ms: list[Sim3]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    Minv = [M.inverse() for M in Ms]
    return np.array([M.R for M in Minv]), np.array([M.t for M in Minv]), np.array([M.s for M in Minv])


def edge_residuals(sequential: Sequence, loops: Sequence) -> np.ndarray:
    """(edges, 7) residuals of the chain ``sequential`` against every edge (the chain's own
    edges first, all zero, then one row per loop ``(a, b, (s, R, t))``, a into b): rotation
    vector (radians), translation (chunk units), log scale.  What a pose graph lowers."""
    seq = [Sim3.from_tuple(x) for x in sequential]
    ii, jj, Ms = _edges(seq, loops)
    acc = [Sim3()] + accumulate(seq)
    R, t, s = (np.array([T.R for T in acc]), np.array([T.t for T in acc]), np.array([T.s for T in acc]))
    return _edge_residuals(R, t, s, ii, jj, _inverse_stack(Ms))


def optimize_pose_graph(sequential: Sequence, loops: Sequence, max_nfev: int = 30, tol: float = 1e-8,
                        hold: str = "none", up: Sequence[float] | None = None) -> PoseGraphResult:
    """Solve the chunk pose graph.

    Args:
        sequential: (n-1) host tuples ``(s, R, t)``, entry i maps chunk i+1 into chunk i.
        loops: host loop entries ``(a, b, (s, R, t))``, each mapping chunk a into chunk b.
        max_nfev: most Levenberg-Marquardt iterations.
        tol: stop when the cost falls by less than this fraction, or the step is below it.
        hold: one of :data:`HOLDS` (see the module docstring).
        up: the world's up direction in chunk 0's frame (any length); needed with
            ``hold='scale+attitude'``.

    Returns:
        :class:`PoseGraphResult`; ``sequential`` is the input unchanged (new tuples) when
        there is no loop edge.

    Raises:
        ValueError: an unknown ``hold``, or ``'scale+attitude'`` without a finite, non-zero ``up``.
    """
    from scipy.sparse import coo_matrix, diags
    from scipy.sparse.linalg import spsolve

    if hold not in HOLDS:
        raise ValueError(f"hold must be one of {HOLDS}, got {hold!r}")
    u = None
    if hold == "scale+attitude":
        u = np.asarray(up if up is not None else [np.nan] * 3, dtype=np.float64).reshape(-1)
        if u.shape != (3,) or not np.all(np.isfinite(u)) or float(np.linalg.norm(u)) < 1e-12:
            raise ValueError(f"hold='scale+attitude' needs a finite non-zero up vector, got {up!r}")
        u = u / np.linalg.norm(u)
    t0 = time.perf_counter()
    seq = [Sim3.from_tuple(x) for x in sequential]
    n = len(seq) + 1
    if not loops or n < 2:
        return PoseGraphResult([T.as_tuple() for T in seq], 0.0, 0.0, 0, 0.0, hold)
    ii, jj, Ms = _edges(seq, loops)
    Minv = _inverse_stack(Ms)
    P = {"none": 7, "scale": 6, "scale+attitude": 4}[hold]     # unknowns per chunk
    Q = 7 if hold == "none" else 6                              # residuals per edge (log s held: constant)

    def expand(x: np.ndarray) -> np.ndarray:
        """The reduced unknowns -> the 7-vector right increments of chunks 1..n-1."""
        X = x.reshape(-1, P)
        if P == 7:
            return X
        D = np.zeros((X.shape[0], 7))
        if P == 6:
            D[:, :6] = X
        else:   # a turn about up, as a right increment about R_k^T up
            D[:, :3] = X[:, :1] * np.einsum("kba,b->ka", base[0][1:], u)
            D[:, 3:6] = X[:, 1:]
        return D

    def residuals(x: np.ndarray) -> np.ndarray:
        R, t, s = _retract(base, expand(x))
        return _edge_residuals(R, t, s, ii, jj, Minv)[:, :Q].reshape(-1)

    # colour the chunks so that no edge joins two chunks of one colour (greedy)
    nbrs: list[set] = [set() for _ in range(n)]
    for i, j in zip(ii, jj):
        nbrs[i].add(j)
        nbrs[j].add(i)
    colour = np.full(n, -1)
    for k in range(1, n):
        used = {colour[m] for m in nbrs[k] if colour[m] >= 0}
        colour[k] = next(c for c in range(n) if c not in used)
    rows_of = [np.concatenate([np.arange(Q * e, Q * e + Q) for e in np.flatnonzero((ii == k) | (jj == k))])
               for k in range(n)]

    def jacobian(x: np.ndarray, r: np.ndarray, h: float = 1e-6):
        data, rows, cols = [], [], []
        for c in range(int(colour.max()) + 1):
            members = np.flatnonzero(colour == c)
            for p in range(P):
                xp = x.copy()
                xp[P * (members - 1) + p] += h
                dr = (residuals(xp) - r) / h
                for k in members:
                    rk = rows_of[k]
                    data.append(dr[rk])
                    rows.append(rk)
                    cols.append(np.full(rk.size, P * (k - 1) + p))
        return coo_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(r.size, x.size)).tocsr()

    start = seq if hold != "none" else _scale_first(seq, ii, jj, Ms)
    acc = [Sim3()] + accumulate(start)
    base = (np.array([T.R for T in acc]), np.array([T.t for T in acc]), np.array([T.s for T in acc]))
    zero = np.zeros(P * (n - 1))
    r = residuals(zero)
    cost0 = cost = 0.5 * float(r @ r)
    lam, nfev = 1e-6, 1
    for _ in range(max_nfev):
        J = jacobian(zero, r)
        nfev += P * (int(colour.max()) + 1)
        JtJ = (J.T @ J).tocsc()
        g = J.T @ r
        d = JtJ.diagonal()
        step = spsolve((JtJ + diags(lam * np.maximum(d, 1e-12))).tocsc(), -g)
        r_new = residuals(step)
        nfev += 1
        cost_new = 0.5 * float(r_new @ r_new)
        if cost_new < cost:
            done = cost - cost_new <= tol * max(cost, 1e-300) or float(np.max(np.abs(step))) < tol
            base = _retract(base, expand(step))
            r, cost = r_new, cost_new
            lam = max(lam / 10.0, 1e-12)
            if done:
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    R, t, s = base
    out = []
    for k in range(n - 1):
        Ta = Sim3(s[k], R[k], t[k])
        Tb = Sim3(s[k + 1], R[k + 1], t[k + 1])
        T = Ta.inverse().compose(Tb)
        if hold != "none":     # the held scales exactly as they came in (not a product of ratios)
            T = Sim3(seq[k].s, T.R, T.t)
        out.append(T.as_tuple())
    ms = (time.perf_counter() - t0) * 1e3
    log.info("pose graph (%s held): %d chunks, %d loop edges, cost %.3g -> %.3g, %d evaluations, %.0f ms", hold, n,
             len(loops), cost0, cost, nfev, ms)
    return PoseGraphResult(out, cost0, cost, nfev, ms, hold)


class Sim3LoopOptimizer:
    """The hosts' loop optimiser interface on :func:`optimize_pose_graph`:
    ``optimize(sim3_list, loop_sim3_list) -> sim3_list`` (sequential transforms, entry i
    maps chunk i+1 into chunk i; loop entries ``(a, b, (s, R, t))`` map a into b).

    :param config: the host's config (kept; VGGT-Long passes its config, SwiftVGGT its args).
    :param max_iterations: most Levenberg-Marquardt iterations.

    ``last`` holds the last :class:`PoseGraphResult` (timing, costs).
    """

    def __init__(self, config: object = None, max_iterations: int = 50):
        self.config = config
        self.max_iterations = int(max_iterations)
        self.last: PoseGraphResult | None = None

    def sequential_to_absolute_poses(self, sim3_list: Sequence) -> list[Sim3]:
        """Chunk k into chunk 0 for k = 0..n-1 (chunk 0: identity)."""
        return [Sim3()] + accumulate([Sim3.from_tuple(x) for x in sim3_list])

    def optimize(self, sim3_list: Sequence, loop_sim3_list: Sequence) -> list:
        if not len(loop_sim3_list):
            log.info("no loop constraints: returning the sequential transforms unchanged")
            return [tuple(x) for x in sim3_list]
        self.last = optimize_pose_graph(sim3_list, loop_sim3_list, max_nfev=self.max_iterations)
        return self.last.sequential
