"""The chain solve: every chunk's log-scale from the host's pair scales and the chunks' invariants.

Chunk k has the log-scale ``y_k = log(sigma_k / sigma_0)`` (sigma_k: chunk units per metre;
gauge ``y_0 = 0``); pair k maps chunk k+1 into chunk k.  Observations (log units):
``log s_host_k = y_k - y_{k+1} + b`` and ``log g_kj = y_k + c_j``.  The normal matrix is
tridiagonal in y with a border (c, b): banded Cholesky and a Schur complement, O(n).  The
robust loss is :func:`~sgia_plugin.solve.robust_irls.two_phase_irls`; the model and the
method: docs/sgia.md, "Global scale solve".
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any, Sequence

import numpy as np

from sgia_plugin.solve.banded import tridiagonal_inverse_bands, upper_band
from sgia_plugin.solve.inputs import chain_inputs, log_inputs
from sgia_plugin.solve.robust_irls import IRLSResult, ObservationGroup, two_phase_irls
from sgia_plugin.solve.settings import GlobalSettings
from sgia_plugin.solve.solution import GlobalSolution, solution_from_irls
from sgia_plugin.status import SolveStatus

__all__ = ["solve_global_scales", "solve_chain"]


@dataclass(frozen=True)
class _Chain:
    """Checked chain inputs: ``h`` (n-1,) log host scales, ``L``/``cf``/``have`` (n, G) log
    invariants, confidences and usable marks, ``yf`` (nf,) the fixed log-scales of chunks
    0..nf-1, ``prior`` the information form ``(Lambda (G+2, G+2), eta (G+2,))`` or None."""

    h: np.ndarray
    L: np.ndarray
    cf: np.ndarray
    have: np.ndarray
    yf: np.ndarray
    prior: tuple[np.ndarray, np.ndarray] | None

    @property
    def n(self) -> int:
        return int(self.L.shape[0])

    @property
    def G(self) -> int:
        return int(self.L.shape[1])

    @property
    def nf(self) -> int:
        return int(self.yf.shape[0])

    @property
    def n_inv_chunks(self) -> int:
        return int(np.count_nonzero(self.have.any(axis=1)))


def _parse_chain(log_host: np.ndarray, log_inv: np.ndarray, conf: np.ndarray, fixed: np.ndarray | None,
                 prior: tuple[np.ndarray, np.ndarray] | None) -> _Chain:
    h, n, L, cf, have = chain_inputs(log_host, log_inv, conf)
    G = L.shape[1]
    if fixed is None:
        yf = np.zeros(0 if prior is not None else 1)
    else:
        yf = np.asarray(fixed, dtype=np.float64).reshape(-1)
    nf = int(yf.shape[0])
    if nf > n or (nf == 0 and prior is None):
        raise ValueError(f"fixed: {nf} fixed chunks for a chain of {n} (and no prior for the gauge)")
    if not np.all(np.isfinite(h)) or not np.all(np.isfinite(yf)):
        raise ValueError("non-finite host scale or fixed log-scale")
    if prior is not None:
        P_lam = np.asarray(prior[0], dtype=np.float64).reshape(G + 2, G + 2)
        P_eta = np.asarray(prior[1], dtype=np.float64).reshape(G + 2)
        if not (np.all(np.isfinite(P_lam)) and np.all(np.isfinite(P_eta))):
            raise ValueError("non-finite prior")
        prior = (P_lam, P_eta)
    return _Chain(h=h, L=L, cf=cf, have=have, yf=yf, prior=prior)


def _active_unknowns(chain: _Chain, settings: GlobalSettings) -> tuple[list[int], bool]:
    """The invariant kinds that get an offset (observed, or constrained by the prior) and
    whether the bias is estimated (it needs two chunks with an invariant, or the prior)."""
    G, have = chain.G, chain.have
    prior_c = np.zeros(G, dtype=bool) if chain.prior is None else np.diag(chain.prior[0])[1:1 + G] > 0
    kinds = [j for j in range(G) if have[:, j].any() or prior_c[j]]
    if chain.prior is None:
        est_bias = bool(settings.estimate_bias and chain.n_inv_chunks >= 2 and chain.n >= 3)
    else:
        est_bias = bool(settings.estimate_bias)
    return kinds, est_bias


def _host_chain_status(chain: _Chain, kinds: list[int]) -> SolveStatus | None:
    """The status when nothing corrects the host's chain (no free chunk, no invariant or one), else None."""
    if chain.prior is None:
        if chain.n == chain.nf:
            return SolveStatus.FIXED_CHAIN
        if chain.n_inv_chunks == 0:
            return SolveStatus.NO_INVARIANT
        if chain.n_inv_chunks == 1:
            # one chunk with invariants (and so no bias): c is fitted exactly, the chain is the host's
            return SolveStatus.ONE_INVARIANT
    elif not kinds and chain.nf >= 1:
        return SolveStatus.NO_INVARIANT
    if chain.n == chain.nf:
        return SolveStatus.FIXED_CHAIN
    return None


def _host_chain(chain: _Chain, status: SolveStatus, s_h: float, s_g: np.ndarray, t0: float) -> GlobalSolution:
    """The host's own chain from the fixed chunks on, with the offsets fitted to it."""
    h, n, nf, G, have, L, cf = chain.h, chain.n, chain.nf, chain.G, chain.have, chain.L, chain.cf
    y = np.empty(n)
    y[:nf] = chain.yf
    for i in range(nf - 1, n - 1):                      # y_{i+1} = y_i - log s_host_i
        y[i + 1] = y[i] - h[i]
    rh = h - (y[:-1] - y[1:])
    rg = np.where(have, L - y[:, None], np.nan)
    offs = np.array([float(np.average(rg[have[:, j], j], weights=cf[have[:, j], j])) if have[:, j].any()
                     else np.nan for j in range(G)])
    rg = rg - np.where(np.isfinite(offs), offs, 0.0)[None, :]
    pair = np.exp(y[:-1] - y[1:])
    if nf >= 1:
        pair[nf - 1:] = np.exp(h[nf - 1:])
    return GlobalSolution(log_scales=y, log_scale_se=np.zeros(n), pair_scales=pair, offsets=offs, bias=0.0,
                          bias_se=None, sigma_host=s_h, sigma_invariant=s_g.copy(), host_residuals=rh,
                          host_weights=np.ones(n - 1), invariant_residuals=rg,
                          invariant_weights=have.astype(np.float64), invariant_leverage=have.astype(np.float64),
                          status=status, iterations=0, converged=True, ms=(time.perf_counter() - t0) * 1e3)


@dataclass
class _ChainFit:
    """One weighted solve of :class:`_ChainProblem` (a ``LinearFit``): ``y`` (n,), the border
    ``pv`` ([c of the active kinds, b]), ``b``, ``offsets`` (G,), ``x = [y, pv]``, residuals
    (host pairs then invariants), and the factors the leverages need."""

    problem: "_ChainProblem"
    y: np.ndarray
    pv: np.ndarray
    b: float
    offsets: np.ndarray
    x: np.ndarray
    residuals: np.ndarray
    weights: tuple[np.ndarray, np.ndarray]
    factors: tuple
    var_y: np.ndarray | None = None                     # (m,) variances of the free y, with the leverages
    _leverages: np.ndarray | None = None

    def leverages(self) -> np.ndarray:
        if self._leverages is None:
            lev_h, lev_g, self.var_y = self.problem.leverages(*self.weights, self.factors)
            self._leverages = np.concatenate([lev_h, lev_g])
        return self._leverages


class _ChainProblem:
    """The chain's weighted least squares (a ``RobustProblem``): observations are the n-1
    host pairs, then the invariants by chunk; unknowns the free y (chunks nf..n-1, m of
    them) and the border p = [c of each active kind, b]."""

    def __init__(self, chain: _Chain, kinds: list[int], est_bias: bool, settings: GlobalSettings, s_h: float,
                 s_g: np.ndarray) -> None:
        self.chain, self.kinds, self.est_bias, self.sigma_invariant_start = chain, kinds, est_bias, s_g
        n, nf = chain.n, chain.nf
        self.m = m = n - nf
        self.col_c = {j: idx for idx, j in enumerate(kinds)}
        self.p = len(kinds) + (1 if est_bias else 0)
        self.col_b = len(kinds) if est_bias else None
        pair_i = np.arange(n - 1)
        self.free_a = pair_i >= nf                      # chunk i free (y index i - nf)
        self.free_b = (pair_i + 1) >= nf                # chunk i+1 free
        self.both = self.free_a & self.free_b
        self.ia = pair_i - nf                           # y index of chunk i (valid where free_a)
        self.ib = pair_i + 1 - nf
        y_fixed_full = np.concatenate([chain.yf, np.zeros(m)])    # fixed values, 0 for the free chunks
        self.zh = chain.h - (y_fixed_full[:-1] - y_fixed_full[1:])  # host obs minus the fixed part
        self.inv_k, self.inv_j = inv_k, inv_j = np.nonzero(chain.have)  # invariants (row-major: by chunk)
        self.inv_free = inv_k >= nf
        self.zg = chain.L[inv_k, inv_j] - np.where(self.inv_free, 0.0, y_fixed_full[inv_k])
        cg = chain.cf[inv_k, inv_j]
        self.inv_col = np.array([self.col_c[j] for j in inv_j], dtype=np.int64)
        self.gi = inv_k[self.inv_free] - nf
        if chain.prior is not None:                     # the prior's block on the active [y_first, border]
            sel_p = [0] + [1 + j for j in kinds] + ([1 + chain.G] if est_bias else [])
            self.PL = chain.prior[0][np.ix_(sel_p, sel_p)]
            self.PE = chain.prior[1][sel_p]
        self.prior_b = 1.0 / settings.bias_prior ** 2 if chain.prior is None else 0.0
        nh = n - 1
        self.groups = [ObservationGroup(np.arange(nh), np.ones(nh), settings.host_sigma0, s_h)] + [
            ObservationGroup(nh + np.flatnonzero(inv_j == j), cg[inv_j == j], settings.invariant_sigma0,
                             float(s_g[j])) for j in kinds]

    def solve(self, weights: np.ndarray) -> _ChainFit:
        nh = self.chain.n - 1
        wh, wg = weights[:nh].copy(), weights[nh:].copy()
        y, pv, factors = self._factor_solve(*self._normal_equations(wh, wg))
        b = float(pv[self.col_b]) if self.est_bias else 0.0
        c_full = np.full(self.chain.G, np.nan)
        for j in self.kinds:
            c_full[j] = pv[self.col_c[j]]
        rh = self.chain.h - (y[:-1] - y[1:] + b)
        rg = self.chain.L[self.inv_k, self.inv_j] - (y[self.inv_k] + c_full[self.inv_j])
        return _ChainFit(problem=self, y=y, pv=pv, b=b, offsets=c_full, x=np.concatenate([y, pv]),
                         residuals=np.concatenate([rh, rg]), weights=(wh, wg), factors=factors)

    def _normal_equations(self, wh: np.ndarray, wg: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(d, e, ry, B, C, rp)``: the tridiagonal block T (m x m: diagonal d, off-diagonal e),
        the border B (m x p) and C (p x p), and the right-hand sides ry (m,), rp (p,)."""
        m, p, ia, ib, free_a, free_b, both = self.m, self.p, self.ia, self.ib, self.free_a, self.free_b, self.both
        gi, inv_free, inv_j, zh, zg = self.gi, self.inv_free, self.inv_j, self.zh, self.zg
        d = np.bincount(ia[free_a], wh[free_a], m) + np.bincount(ib[free_b], wh[free_b], m) \
            + np.bincount(gi, wg[inv_free], m)
        e = -np.bincount(ia[both], wh[both], max(m - 1, 0)) if m > 1 else np.zeros(0)
        ry = np.bincount(ia[free_a], wh[free_a] * zh[free_a], m) - np.bincount(ib[free_b], wh[free_b] * zh[free_b], m) \
            + np.bincount(gi, wg[inv_free] * zg[inv_free], m)
        B = np.zeros((m, p))
        C = np.zeros((p, p))
        rp = np.zeros(p)
        if self.est_bias:
            cb = self.col_b
            B[:, cb] = np.bincount(ia[free_a], wh[free_a], m) - np.bincount(ib[free_b], wh[free_b], m)
            C[cb, cb] = wh.sum() + self.prior_b
            rp[cb] = float(np.dot(wh, zh))
        for j in self.kinds:
            sj = inv_j == j
            cj = self.col_c[j]
            B[:, cj] = np.bincount(gi[inv_j[inv_free] == j], wg[inv_free & sj], m)
            C[cj, cj] = wg[sj].sum()
            rp[cj] = float(np.dot(wg[sj], zg[sj]))
        if self.chain.prior is not None:
            d[0] += self.PL[0, 0]
            B[0] += self.PL[0, 1:]
            C += self.PL[1:, 1:]
            ry[0] += self.PE[0]
            rp += self.PE[1:]
        return d, e, ry, B, C, rp

    def _factor_solve(self, d: np.ndarray, e: np.ndarray, ry: np.ndarray, B: np.ndarray, C: np.ndarray,
                      rp: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple]:
        """``(y (n,), pv (p,), factors)``: banded Cholesky of T and a Schur complement on the border."""
        from scipy.linalg import cho_solve_banded, cholesky_banded  # on first use (sgia_plugin.solve.preload)

        U = cholesky_banded(upper_band(d, e), lower=False, check_finite=False)
        sol = cho_solve_banded((U, False), np.concatenate([ry[:, None], B], axis=1), check_finite=False)
        ty, Gm = sol[:, 0], sol[:, 1:]
        Sinv = np.linalg.inv(C - B.T @ Gm) if self.p else np.zeros((0, 0))
        pv = Sinv @ (rp - B.T @ ty)
        y = np.concatenate([self.chain.yf, ty - Gm @ pv])
        return y, pv, (d, e, U, Gm, Sinv)

    def leverages(self, wh: np.ndarray, wg: np.ndarray, factors: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(h_ii of the host pairs (n-1,), of the invariants, variances of the free y (m,))``:
        ``h_ii = w_i a_i^T N^-1 a_i`` from the two central bands of T^-1 and the border, O(n)."""
        d, e, U, Gm, Sinv = factors
        ia, ib, free_a, free_b, both, gi = self.ia, self.ib, self.free_a, self.free_b, self.both, self.gi
        tdiag, toff = tridiagonal_inverse_bands(d, e, U)
        GS = Gm @ Sinv                                    # (m, p); N^-1_{y,border} = -GS
        nyy_d = tdiag + np.einsum("ij,ij->i", GS, Gm)
        nyy_o = toff + np.einsum("ij,ij->i", GS[:-1], Gm[1:])
        qh = np.zeros(self.chain.n - 1)
        qh[free_a] += nyy_d[ia[free_a]]
        qh[free_b] += nyy_d[ib[free_b]]
        qh[both] -= 2.0 * nyy_o[ia[both]]
        if self.est_bias:
            cb = self.col_b
            qh += Sinv[cb, cb]
            qh[free_a] -= 2.0 * GS[ia[free_a], cb]
            qh[free_b] += 2.0 * GS[ib[free_b], cb]
        qg = Sinv[self.inv_col, self.inv_col].copy()
        qg[self.inv_free] += nyy_d[gi] - 2.0 * GS[gi, self.inv_col[self.inv_free]]
        return np.clip(wh * qh, 0.0, 1.0), np.clip(wg * qg, 0.0, 1.0), nyy_d

    def solution(self, result: IRLSResult, t0: float) -> GlobalSolution:
        """The :class:`GlobalSolution` of the robust fit ``result``."""
        fit = result.fit
        fit.leverages()                                   # and the variances of y
        se = np.zeros(self.chain.n)
        se[self.chain.nf:] = np.sqrt(np.maximum(fit.var_y, 0.0))
        s_g = self.sigma_invariant_start.copy()
        for j, s in zip(self.kinds, result.sigmas[1:]):
            s_g[j] = s
        Sinv = fit.factors[4]
        bias_se = float(math.sqrt(max(Sinv[self.col_b, self.col_b], 0.0))) if self.est_bias else None
        return solution_from_irls(fit.y, se, fit.offsets, fit.b, bias_se, s_g, result, self.inv_k, self.inv_j, t0)


def _sigma_start(G: int, settings: GlobalSettings, sigma_start: tuple[float, np.ndarray] | None
                 ) -> tuple[float, np.ndarray]:
    if sigma_start is None:
        return float(settings.host_sigma0), np.full(G, float(settings.invariant_sigma0))
    return float(sigma_start[0]), np.array(sigma_start[1], dtype=np.float64).reshape(G)


def solve_chain(log_host: np.ndarray, log_inv: np.ndarray, conf: np.ndarray, settings: GlobalSettings,
                fixed: np.ndarray | None = None, prior: tuple[np.ndarray, np.ndarray] | None = None,
                sigma_start: tuple[float, np.ndarray] | None = None) -> GlobalSolution:
    """The robust joint solve on log quantities (the core; see :func:`solve_global_scales`).

    Args:
        log_host: (n-1,) log host pair scales (finite).
        log_inv: (n, G) log invariants, NaN where a chunk has none.
        conf: (n, G) their confidences (> 0 where log_inv is finite).
        settings: :class:`GlobalSettings`.
        fixed: (n_fixed,) known log-scales of chunks 0..n_fixed-1; default ``[0.0]`` (the
            gauge y_0 = 0); empty when ``prior`` carries the gauge.
        prior: information form ``(Lambda, eta)`` ((2+G) x (2+G), (2+G,)) over
            ``[y of the first free chunk, c_0 .. c_{G-1}, b]``: what observations no longer
            in the chain said (the online variant's marginalised past).  Includes the bias
            prior; None: the bias prior alone.
        sigma_start: (sigma_host, (G,) sigma_invariant) to start from (default: the settings').
    """
    t0 = time.perf_counter()
    chain = _parse_chain(log_host, log_inv, conf, fixed, prior)
    kinds, est_bias = _active_unknowns(chain, settings)
    s_h, s_g = _sigma_start(chain.G, settings, sigma_start)
    status = _host_chain_status(chain, kinds)
    if status is not None:
        return _host_chain(chain, status, s_h, s_g, t0)
    problem = _ChainProblem(chain, kinds, est_bias, settings, s_h, s_g)
    return problem.solution(two_phase_irls(problem, settings), t0)


def solve_global_scales(host_scales: Sequence[float], invariants: Any, confidences: Any = None,
                        settings: GlobalSettings | None = None) -> GlobalSolution:
    """Every chunk's log-scale from the host's pair scales and the chunks' invariants.

    Args:
        host_scales: (n-1,) the host's pair scales (pair k maps chunk k+1 into chunk k), > 0.
        invariants: (n,) or (n, G) invariants per chunk (chunk units; e.g. camera height g,
            and optionally road width w as a second column); None/NaN/<= 0 where missing.
        confidences: same shape, in (0, 1]; None: all 1.  Weight of each invariant.
        settings: :class:`GlobalSettings` (defaults when None).

    Returns:
        :class:`GlobalSolution`; its ``pair_scales`` replace the host's.  Without any
        invariant (or with one, which only fixes the offset) the pair scales are exactly
        the host's.

    Raises:
        ValueError: malformed input (host scales not finite and positive, wrong lengths).
        FloatingPointError: the solve produced a non-finite result (the plugin falls back).
    """
    g = np.array(invariants, dtype=np.float64)          # None -> NaN
    n = int(g.shape[0]) if g.ndim >= 1 else 0
    if n < 1:
        raise ValueError("no chunks")
    lh, lg, cf = log_inputs(host_scales, g, confidences, n)
    sol = solve_chain(lh, lg, cf, settings or GlobalSettings())
    if sol.status.host_chain:                           # bit-exact: the host's own scales
        sol = replace(sol, pair_scales=np.asarray(host_scales, dtype=np.float64).reshape(-1).copy())
    return sol
