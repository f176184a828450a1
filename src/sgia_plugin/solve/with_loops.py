"""The global scale solve with loop-closure edges as extra relative measurements.

The chain model of :mod:`sgia_plugin.solve.chain` (log-scales ``y_k = log(sigma_k /
sigma_0)``, ``y_0 = 0``) gains one observation per loop edge l joining chunks a and b; the
edge maps b into a, so its scale is ``sigma_a / sigma_b``:

* host pair k:       ``log s_host_k = y_k - y_{k+1} + b + e_k``  (per-step bias b),
* invariant (k, j):  ``log g_kj     = y_k + c_j + n_kj``          (weighted by confidence),
* loop edge l:       ``log s_loop_l = y_a - y_b + m_l``            (no per-step bias: the
  loop chunk is aligned to both chunks, so its own scale cancels; its own noise level
  ``sigma_loop``, started at ``loop_sigma0``).

The loss and its two phases are the chain solve's: Huber with every noise level (host,
each invariant kind, loops) re-estimated by Huber's Proposal 2 until they settle, then the
final loss (Cauchy by default) with the levels held.  A wrong loop (a false positive
whose scale disagrees with the chain and the invariants) ends with a weight near 0: it
is down-weighted, not obeyed.

A loop edge breaks the chain's tridiagonal structure, so the normal equations are solved
densely (n + 2 unknowns; 150 chunks take well under a millisecond per iteration).  Without
loop edges :func:`solve_with_loops` is :func:`~sgia_plugin.solve.chain.solve_chain`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from sgia_plugin.solve.chain import (_DEFAULT_K, _SIGMA_RTOL, GlobalSettings, GlobalSolution, _robust_weights,
                                     _update_sigma, chain_inputs, solve_chain)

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
        settings: :class:`~sgia_plugin.solve.chain.GlobalSettings` (``loop_sigma0`` used here).

    Returns:
        ``(solution, loop_fit)``: the chain part as a
        :class:`~sgia_plugin.solve.chain.GlobalSolution` (its ``pair_scales`` replace the
        host's) and a :class:`LoopFit`.  With fewer than two chunks with an invariant the
        chain is the host's ('host chain ...', as in ``solve_chain``) and the loops are only
        scored against it.

    Raises:
        ValueError: malformed input (lengths, a chunk index outside the chain, non-finite values).
        FloatingPointError: a non-finite result.
    """
    t0 = time.perf_counter()
    h, n, L, cf, have = chain_inputs(log_host, log_inv, conf)
    G = L.shape[1]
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
    n_inv_chunks = int(np.count_nonzero(have.any(axis=1)))
    if la.size == 0 or n_inv_chunks < 2 or n < 3:
        sol = solve_chain(h, L, cf, settings)
        r = lz - (sol.log_scales[la] - sol.log_scales[lb])
        return sol, LoopFit(residuals=r, weights=np.ones(la.size), leverage=np.zeros(la.size),
                            sigma_loop=float(settings.loop_sigma0), log_scales=sol.log_scales[la] - sol.log_scales[lb])
    kinds = [j for j in range(G) if have[:, j].any()]
    est_bias = bool(settings.estimate_bias)
    m = n - 1                                              # free log-scales y_1..y_{n-1}
    col_c = {j: m + i for i, j in enumerate(kinds)}
    col_b = m + len(kinds) if est_bias else None
    p = m + len(kinds) + (1 if est_bias else 0)

    # ---- design: rows of host pairs, invariants, loops (column y_k is k - 1; y_0 is fixed at 0)
    def ycol(k: np.ndarray) -> np.ndarray:
        return k - 1

    inv_k, inv_j = np.nonzero(have)
    nh, ng, nl = n - 1, inv_k.size, la.size
    A = np.zeros((nh + ng + nl, p))
    rows_h = np.arange(nh)
    k = np.arange(nh)
    A[rows_h[k >= 1], ycol(k[k >= 1])] += 1.0
    A[rows_h, ycol(k + 1)] -= 1.0
    if est_bias:
        A[rows_h, col_b] = 1.0
    rows_g = nh + np.arange(ng)
    A[rows_g[inv_k >= 1], ycol(inv_k[inv_k >= 1])] = 1.0
    A[rows_g, [col_c[j] for j in inv_j]] = 1.0
    rows_l = nh + ng + np.arange(nl)
    A[rows_l[la >= 1], ycol(la[la >= 1])] += 1.0
    A[rows_l[lb >= 1], ycol(lb[lb >= 1])] -= 1.0
    z = np.concatenate([h, L[inv_k, inv_j], lz])
    cg = cf[inv_k, inv_j]
    prior = np.zeros(p)
    if est_bias:
        prior[col_b] = 1.0 / settings.bias_prior ** 2

    s_h, s_l = float(settings.host_sigma0), float(settings.loop_sigma0)
    s_g = np.full(G, float(settings.invariant_sigma0))

    def solve(w: np.ndarray):
        N = (A * w[:, None]).T @ A + np.diag(prior)
        Ninv = np.linalg.inv(N)
        x = Ninv @ (A.T @ (w * z))
        r = z - A @ x
        lev = np.clip(w * np.einsum("ij,jk,ik->i", A, Ninv, A), 0.0, 1.0)
        return x, r, lev, Ninv

    def weights(rw_h, rw_g, rw_l):
        return np.concatenate([rw_h / s_h ** 2, rw_g * cg / s_g[inv_j] ** 2, rw_l / s_l ** 2])

    def robust(r, loss, kk):
        rh, rg, rl = r[:nh], r[nh:nh + ng], r[nh + ng:]
        return (_robust_weights(rh / s_h, loss, kk), _robust_weights(rg * np.sqrt(cg) / s_g[inv_j], loss, kk),
                _robust_weights(rl / s_l, loss, kk))

    kfin = settings.k
    k1 = kfin if settings.loss == "huber" else _DEFAULT_K["huber"]
    loss1 = "l2" if settings.loss == "l2" else "huber"
    rw = (np.ones(nh), np.ones(ng), np.ones(nl))
    it, sig_prev = 0, None
    for _ in range(max(1, settings.iterations // 2)):
        it += 1
        x, r, lev, Ninv = solve(weights(*rw))
        s_h = _update_sigma(s_h, settings.host_sigma0, r[:nh], np.ones(nh), 1.0 - lev[:nh], settings)
        for j in kinds:
            sj = inv_j == j
            s_g[j] = _update_sigma(s_g[j], settings.invariant_sigma0, r[nh:nh + ng][sj], cg[sj],
                                   1.0 - lev[nh:nh + ng][sj], settings)
        s_l = _update_sigma(s_l, settings.loop_sigma0, r[nh + ng:], np.ones(nl), 1.0 - lev[nh + ng:], settings)
        rw = robust(r, loss1, k1)
        sig = np.concatenate([[s_h, s_l], s_g])
        if sig_prev is not None and np.max(np.abs(sig / sig_prev - 1.0)) < _SIGMA_RTOL:
            break
        sig_prev = sig
    converged, x_prev = False, None
    while it < settings.iterations:
        it += 1
        rw = robust(r, settings.loss, kfin)
        x, r, lev, Ninv = solve(weights(*rw))
        if x_prev is not None and np.max(np.abs(x - x_prev)) < settings.tol:
            converged = True
            break
        x_prev = x
    rw = robust(r, settings.loss, kfin)
    y = np.concatenate([[0.0], x[:m]])
    pair = np.exp(y[:-1] - y[1:])
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(pair)) and np.all(pair > 0)):
        raise FloatingPointError("non-finite global solution with loops")
    b = float(x[col_b]) if est_bias else 0.0
    offs = np.full(G, np.nan)
    for j in kinds:
        offs[j] = x[col_c[j]]
    resid_g = np.full((n, G), np.nan)
    resid_g[inv_k, inv_j] = r[nh:nh + ng]
    weight_g = np.zeros((n, G))
    weight_g[inv_k, inv_j] = rw[1]
    lev_g = np.full((n, G), np.nan)
    lev_g[inv_k, inv_j] = lev[nh:nh + ng]
    se = np.concatenate([[0.0], np.sqrt(np.maximum(np.diag(Ninv)[:m], 0.0))])
    sol = GlobalSolution(log_scales=y, log_scale_se=se, pair_scales=pair, offsets=offs, bias=b,
                         bias_se=float(math.sqrt(max(Ninv[col_b, col_b], 0.0))) if est_bias else None,
                         sigma_host=float(s_h), sigma_invariant=s_g.copy(), host_residuals=r[:nh],
                         host_weights=rw[0], invariant_residuals=resid_g, invariant_weights=weight_g,
                         invariant_leverage=lev_g, status="global", iterations=it, converged=converged,
                         ms=(time.perf_counter() - t0) * 1e3)
    fit = LoopFit(residuals=r[nh + ng:], weights=rw[2], leverage=lev[nh + ng:], sigma_loop=float(s_l),
                  log_scales=y[la] - y[lb])
    return sol, fit
