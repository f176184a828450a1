"""The global scale solve with loop-closure edges as extra relative measurements.

The chain model of :mod:`sgia_plugin.solve.chain` gains one observation per loop edge l
(chunk b into chunk a): ``log s_loop_l = y_a - y_b + m_l`` (log units; no per-step bias,
its own noise level).  A loop breaks the chain's tridiagonal structure, so the normal
equations are solved densely (n + 2 unknowns).  Model and loss: docs/sgia.md, "Loop edges".
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from sgia_plugin.solve.chain import solve_chain
from sgia_plugin.solve.inputs import chain_inputs
from sgia_plugin.solve.robust_irls import IRLSResult, ObservationGroup, two_phase_irls
from sgia_plugin.solve.settings import GlobalSettings
from sgia_plugin.solve.solution import GlobalSolution, solution_from_irls

__all__ = ["LoopFit", "solve_with_loops"]


@dataclass(frozen=True)
class LoopFit:
    """What the solve says about each loop edge (arrays over edges).

    Attributes:
        residuals: (L,) ``log s_loop - (y_a - y_b)`` at the solution.
        weights: (L,) final robust weights (0..1); near 0 for an edge the solve overruled.
        leverage: (L,) leverages h_ii.
        sigma_loop: the loops' noise level used at the end (log units).
        log_scales: (L,) the solved ``y_a - y_b`` (log of the edge's scale, b into a).
    """

    residuals: np.ndarray
    weights: np.ndarray
    leverage: np.ndarray
    sigma_loop: float
    log_scales: np.ndarray

    def records(self, chunks_a: Sequence[int], chunks_b: Sequence[int]) -> list[dict]:
        """One JSON-ready dict per edge."""
        out = []
        for i, (a, b) in enumerate(zip(chunks_a, chunks_b)):
            out.append({"loop": i, "a": int(a), "b": int(b), "residual": float(self.residuals[i]),
                        "weight": float(self.weights[i]), "leverage": float(self.leverage[i]),
                        "scale": float(math.exp(self.log_scales[i]))})
        return out


@dataclass
class _DenseFit:
    """One weighted solve of :class:`_LoopProblem` (a ``LinearFit``): unknowns ``x``
    ([y_1..y_{n-1}, c of the active kinds, b]), residuals, the inverse normal matrix."""

    x: np.ndarray
    residuals: np.ndarray
    Ninv: np.ndarray
    A: np.ndarray
    w: np.ndarray
    _leverages: np.ndarray | None = None

    def leverages(self) -> np.ndarray:
        if self._leverages is None:
            self._leverages = np.clip(self.w * np.einsum("ij,jk,ik->i", self.A, self.Ninv, self.A), 0.0, 1.0)
        return self._leverages


class _LoopProblem:
    """The chain and its loop edges as one dense weighted least squares (a ``RobustProblem``):
    observations host pairs (n-1), invariants (by chunk), loop edges; y_0 = 0 is fixed."""

    def __init__(self, h: np.ndarray, L: np.ndarray, cf: np.ndarray, have: np.ndarray, la: np.ndarray,
                 lb: np.ndarray, lz: np.ndarray, settings: GlobalSettings) -> None:
        n, G = L.shape
        self.n, self.G, self.la, self.lb = n, G, la, lb
        self.kinds = kinds = [j for j in range(G) if have[:, j].any()]
        self.est_bias = est_bias = bool(settings.estimate_bias)
        self.m = m = n - 1                              # free log-scales y_1..y_{n-1}: column k - 1
        self.col_c = col_c = {j: m + i for i, j in enumerate(kinds)}
        self.col_b = col_b = m + len(kinds) if est_bias else None
        p = m + len(kinds) + (1 if est_bias else 0)
        self.inv_k, self.inv_j = inv_k, inv_j = np.nonzero(have)
        nh, ng, nl = n - 1, inv_k.size, la.size
        A = np.zeros((nh + ng + nl, p))
        rows_h = np.arange(nh)
        k = np.arange(nh)
        A[rows_h[k >= 1], k[k >= 1] - 1] += 1.0
        A[rows_h, k] -= 1.0
        if est_bias:
            A[rows_h, col_b] = 1.0
        rows_g = nh + np.arange(ng)
        A[rows_g[inv_k >= 1], inv_k[inv_k >= 1] - 1] = 1.0
        A[rows_g, [col_c[j] for j in inv_j]] = 1.0
        rows_l = nh + ng + np.arange(nl)
        A[rows_l[la >= 1], la[la >= 1] - 1] += 1.0
        A[rows_l[lb >= 1], lb[lb >= 1] - 1] -= 1.0
        self.A, self.z = A, np.concatenate([h, L[inv_k, inv_j], lz])
        self.prior = np.zeros(p)
        if est_bias:
            self.prior[col_b] = 1.0 / settings.bias_prior ** 2
        cg = cf[inv_k, inv_j]
        self.groups = ([ObservationGroup(rows_h, np.ones(nh), settings.host_sigma0)]
                       + [ObservationGroup(rows_g[inv_j == j], cg[inv_j == j], settings.invariant_sigma0)
                          for j in kinds]
                       + [ObservationGroup(rows_l, np.ones(nl), settings.loop_sigma0)])
        self.sigma_invariant_start = np.full(G, float(settings.invariant_sigma0))

    def solve(self, w: np.ndarray) -> _DenseFit:
        A, z = self.A, self.z
        N = (A * w[:, None]).T @ A + np.diag(self.prior)
        Ninv = np.linalg.inv(N)
        x = Ninv @ (A.T @ (w * z))
        return _DenseFit(x=x, residuals=z - A @ x, Ninv=Ninv, A=A, w=w)

    def solution(self, result: IRLSResult, t0: float) -> tuple[GlobalSolution, LoopFit]:
        """The chain part as a :class:`GlobalSolution` and the edges' :class:`LoopFit`."""
        fit, m, nl = result.fit, self.m, self.la.size
        x, Ninv = fit.x, fit.Ninv
        y = np.concatenate([[0.0], x[:m]])
        offs = np.full(self.G, np.nan)
        s_g = self.sigma_invariant_start.copy()
        for j, s in zip(self.kinds, result.sigmas[1:]):
            offs[j] = x[self.col_c[j]]
            s_g[j] = s
        se = np.concatenate([[0.0], np.sqrt(np.maximum(np.diag(Ninv)[:m], 0.0))])
        bias_se = float(math.sqrt(max(Ninv[self.col_b, self.col_b], 0.0))) if self.est_bias else None
        sol = solution_from_irls(y, se, offs, float(x[self.col_b]) if self.est_bias else 0.0, bias_se, s_g, result,
                                 self.inv_k, self.inv_j, t0, what="global solution with loops")
        loops = slice(fit.residuals.size - nl, None)
        return sol, LoopFit(residuals=fit.residuals[loops], weights=result.weights[loops],
                            leverage=fit.leverages()[loops], sigma_loop=result.sigmas[-1],
                            log_scales=y[self.la] - y[self.lb])


def _loop_inputs(loop_a: Sequence[int], loop_b: Sequence[int], log_loop: Sequence[float], n: int, h: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    la = np.asarray(loop_a, dtype=np.int64).reshape(-1)
    lb = np.asarray(loop_b, dtype=np.int64).reshape(-1)
    lz = np.asarray(log_loop, dtype=np.float64).reshape(-1)
    if not (la.shape == lb.shape == lz.shape):
        raise ValueError(f"loop edges: {la.size} chunk a, {lb.size} chunk b, {lz.size} scales")
    if la.size and (min(la.min(), lb.min()) < 0 or max(la.max(), lb.max()) >= n):
        raise ValueError(f"loop edge chunk index outside 0..{n - 1}")
    if not (np.all(np.isfinite(h)) and np.all(np.isfinite(lz))):
        raise ValueError("non-finite host or loop log scale")
    if la.size and np.any(la == lb):
        raise ValueError("a loop edge joins a chunk to itself")
    return la, lb, lz


def solve_with_loops(log_host: np.ndarray, log_inv: np.ndarray, conf: np.ndarray, loop_a: Sequence[int],
                     loop_b: Sequence[int], log_loop: Sequence[float], settings: GlobalSettings
                     ) -> tuple[GlobalSolution, LoopFit]:
    """The joint robust solve of the chain and its loop edges.

    Args:
        log_host: (n-1,) log host pair scales (pair k maps chunk k+1 into chunk k).
        log_inv: (n, G) log invariants, NaN where a chunk has none.
        conf: (n, G) their confidences.
        loop_a, loop_b: (L,) chunk indices of each edge (the edge maps b into a).
        log_loop: (L,) log scales of the edges (finite).
        settings: :class:`~sgia_plugin.solve.settings.GlobalSettings` (``loop_sigma0`` used here).

    Returns:
        ``(solution, loop_fit)``: the chain part as a
        :class:`~sgia_plugin.solve.solution.GlobalSolution` (its ``pair_scales`` replace the
        host's) and a :class:`LoopFit`.  With fewer than two chunks with an invariant the
        chain is the host's ('host chain ...', as in ``solve_chain``) and the loops are only
        scored against it.

    Raises:
        ValueError: malformed input (lengths, a chunk index outside the chain, non-finite values).
        FloatingPointError: a non-finite result.
    """
    t0 = time.perf_counter()
    h, n, L, cf, have = chain_inputs(log_host, log_inv, conf)
    la, lb, lz = _loop_inputs(loop_a, loop_b, log_loop, n, h)
    n_inv_chunks = int(np.count_nonzero(have.any(axis=1)))
    if la.size == 0 or n_inv_chunks < 2 or n < 3:
        sol = solve_chain(h, L, cf, settings)
        r = lz - (sol.log_scales[la] - sol.log_scales[lb])
        return sol, LoopFit(residuals=r, weights=np.ones(la.size), leverage=np.zeros(la.size),
                            sigma_loop=float(settings.loop_sigma0), log_scales=sol.log_scales[la] - sol.log_scales[lb])
    problem = _LoopProblem(h, L, cf, have, la, lb, lz, settings)
    return problem.solution(two_phase_irls(problem, settings), t0)
