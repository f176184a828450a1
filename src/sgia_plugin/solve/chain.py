"""Global scale solve: every chunk's invariant and every pair's host scale in one robust fit.

The pairwise rule (``mode = "sequential"``, the paper's) replaces each pair's scale by
g_k / g_{k+1}.  That trusts every invariant fully (one wrong ground plane puts one chunk at
the wrong scale) and throws away the host's overlap scale, which is locally precise but
biased by about the same amount at every step.  The two sources have complementary errors,
so this module estimates all chunk scales jointly.

Conventions (the hooks'): chunk k has an unknown scale sigma_k (chunk units per metre);
the alignment of pair k maps chunk k+1 into chunk k, so a length L in chunk k+1 is s_k L in
chunk k and the true pair scale is ``s_k = sigma_k / sigma_{k+1}``.  With the log-scales
``y_k = log(sigma_k / sigma_0)`` (gauge: ``y_0 = 0``):

* host scale of pair k:  ``log s_host_k = y_k - y_{k+1} + b + e_k``  (relative; b is the
  host's per-step log-scale bias, the paper's E[eps]),
* invariant of chunk k:  ``log g_k = y_k + c + n_k``  (absolute up to the common offset
  c = log(sigma_0 * true height); weighted by the invariant's confidence),

unknowns y_1..y_{n-1}, c (one offset per invariant kind: ground height, optionally road
width) and b.  The normal matrix is tridiagonal in y with a border of 1-3 columns, so it is
solved by a banded Cholesky factorisation and a Schur complement (O(n)); the leverages
needed for the noise estimates come from the tridiagonal inverse's two central diagonals
(forward and backward pivots), also O(n).

Robust loss: iteratively reweighted least squares in two phases.  Phase 1: Huber
(convex: one minimum) while the noise level of each source is re-estimated at every
iteration by Huber's Proposal 2 on the leverage-corrected standardised residuals
``r_i sqrt(conf_i) / (sigma sqrt(1 - h_ii))``, each weighted by its redundancy
``1 - h_ii``, with a weak prior at ``host_sigma0`` / ``invariant_sigma0`` worth
``sigma_prior_obs`` observations; it ends when the noise levels change by less than 0.1 %.
Phase 2: the final loss (``cauchy``: redescending, a wrong invariant gets a weight near 0
instead of Huber's bounded pull) with the noise levels held, iterated to convergence.

A known camera height does not change the relative scales (it is a re-parametrisation of
c); it turns c into the metric factor: chunk 0's units -> metres is ``height / exp(c)``,
an average over every chunk's invariant instead of chunk 0's alone.

Pure numpy/scipy, deterministic, no state.  :func:`solve_global_scales` is the offline
solve; :mod:`sgia_plugin.solve.online` the streaming variant (a fixed-lag window) and
:mod:`sgia_plugin.solve.with_loops` the solve with loop-closure edges.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any, Sequence

import numpy as np
from scipy.linalg import cho_solve_banded, cholesky_banded

from sgia_plugin.config import GLOBAL_KNOBS, check_global_fields, global_default

__all__ = ["GlobalSettings", "GlobalSolution", "solve_global_scales", "solve_chain", "settings_from_config",
           "tridiagonal_inverse_bands"]

_SIGMA_RTOL = 1e-3             # the noise levels have settled (phase 1 ends)
_DEFAULT_K = {"huber": 1.345, "cauchy": 2.385, "l2": math.inf}


@dataclass(frozen=True)
class GlobalSettings:
    """Knobs of the solve: :class:`sgia_plugin.SGIAConfig`'s fields ``global_<name>``, with
    their defaults and checks (one home: :mod:`sgia_plugin.config`).

    loss: 'huber', 'cauchy' (Huber start, then Cauchy) or 'l2' (no reweighting).
    robust_k: tuning constant in standard deviations (None: 1.345 Huber, 2.385 Cauchy).
    estimate_bias: estimate the host's per-step log-scale bias b (else b = 0).
    bias_prior: standard deviation of a zero-mean prior on b (log units).
    iterations: most IRLS iterations (both phases together).
    min_sigma: floor of every estimated noise level (log units).
    host_sigma0, invariant_sigma0, loop_sigma0: starting noise levels (log units) of the
        host's pair scales, the invariants and the loop edges, and the centres of weak priors
        on them.
    sigma_prior_obs: weight of those priors, in redundant observations.
    tol: convergence on the unknowns (log units); internal, not an ``SGIAConfig`` field.
    """

    loss: str = global_default("loss")
    robust_k: float | None = global_default("robust_k")
    estimate_bias: bool = global_default("estimate_bias")
    bias_prior: float = global_default("bias_prior")
    iterations: int = global_default("iterations")
    min_sigma: float = global_default("min_sigma")
    host_sigma0: float = global_default("host_sigma0")
    invariant_sigma0: float = global_default("invariant_sigma0")
    loop_sigma0: float = global_default("loop_sigma0")
    sigma_prior_obs: float = global_default("sigma_prior_obs")
    tol: float = 1e-9

    def __post_init__(self) -> None:
        check_global_fields(self, "GlobalSettings", "")
        if not (isinstance(self.tol, (int, float)) and math.isfinite(self.tol) and self.tol > 0):
            raise ValueError(f"GlobalSettings.tol={self.tol!r}: must be a finite number > 0")

    @property
    def k(self) -> float:
        return float(self.robust_k) if self.robust_k is not None else _DEFAULT_K[self.loss]


def settings_from_config(config: Any) -> GlobalSettings:
    """:class:`GlobalSettings` from an :class:`~sgia_plugin.SGIAConfig`'s ``global_*`` fields."""
    return GlobalSettings(**{knob: getattr(config, "global_" + knob) for knob in GLOBAL_KNOBS})


@dataclass(frozen=True)
class GlobalSolution:
    """The joint estimate of a chain of n chunks (arrays over chunks or pairs).

    Attributes:
        log_scales: (n,) y_k = log(sigma_k / sigma_0); y_0 = 0 (or the fixed values).
        log_scale_se: (n,) standard errors of y_k (0 for fixed chunks).
        pair_scales: (n-1,) the solved pair scales exp(y_k - y_{k+1}); exactly the host's
            scales when the status is 'host chain'.
        offsets: (G,) solved invariant offsets c_j (NaN for a kind without observations).
        bias, bias_se: the host's per-step log-scale bias and its standard error (bias_se
            None when the bias was not estimated).
        sigma_host, sigma_invariant: noise levels used at the end (log units); the latter
            (G,) per invariant kind.
        host_residuals: (n-1,) log s_host_k - (y_k - y_{k+1} + b).
        host_weights: (n-1,) final robust weights of the host observations (0..1).
        invariant_residuals: (n, G) log g_k - (y_k + c); NaN where a chunk has none.
        invariant_weights: (n, G) final robust weights (0..1), 0 where a chunk has none.
        invariant_leverage: (n, G) leverages h_ii of the invariant observations.
        status: 'global', 'host chain (no invariant)', 'host chain (one invariant)'.
        iterations: IRLS iterations run; converged: whether the last phase converged.
        ms: wall time of the solve.
    """

    log_scales: np.ndarray
    log_scale_se: np.ndarray
    pair_scales: np.ndarray
    offsets: np.ndarray
    bias: float
    bias_se: float | None
    sigma_host: float
    sigma_invariant: np.ndarray
    host_residuals: np.ndarray
    host_weights: np.ndarray
    invariant_residuals: np.ndarray
    invariant_weights: np.ndarray
    invariant_leverage: np.ndarray
    status: str
    iterations: int
    converged: bool
    ms: float = 0.0

    @property
    def n_chunks(self) -> int:
        return int(self.log_scales.shape[0])

    def metric_scale(self, camera_height: float, kind: int = 0) -> float | None:
        """Chunk 0's units -> metres from the solved offset: ``camera_height / exp(c)``."""
        c = float(self.offsets[kind]) if self.offsets.size > kind else float("nan")
        if not math.isfinite(c):
            return None
        v = float(camera_height) / math.exp(c)
        return v if math.isfinite(v) and v > 0 else None

    def chunk_records(self, kinds: Sequence[str] = ("ground",)) -> list[dict[str, Any]]:
        """One JSON-ready dict per chunk: scale, residuals of both sources, weights."""
        out = []
        n = self.n_chunks
        for k in range(n):
            rec: dict[str, Any] = {
                "chunk": k, "log_scale": _f(self.log_scales[k]), "scale": _f(math.exp(self.log_scales[k])),
                "log_scale_se": _f(self.log_scale_se[k]),
                "host_residual_in": _f(self.host_residuals[k - 1]) if k > 0 else None,
                "host_weight_in": _f(self.host_weights[k - 1]) if k > 0 else None,
            }
            for j, name in enumerate(kinds[: self.invariant_residuals.shape[1]]):
                rec[f"{name}_residual"] = _f(self.invariant_residuals[k, j])
                rec[f"{name}_weight"] = _f(self.invariant_weights[k, j]) if np.isfinite(
                    self.invariant_residuals[k, j]) else None
                rec[f"{name}_leverage"] = _f(self.invariant_leverage[k, j]) if np.isfinite(
                    self.invariant_residuals[k, j]) else None
            out.append(rec)
        return out

    def summary(self, kinds: Sequence[str] = ("ground",)) -> dict[str, Any]:
        """Solve-level diagnostics (JSON-ready)."""
        return {"status": self.status, "bias": _f(self.bias), "bias_se": _f(self.bias_se),
                "sigma_host": _f(self.sigma_host),
                "sigma_invariant": {name: _f(v) for name, v in zip(kinds, self.sigma_invariant)},
                "offsets": {name: _f(v) for name, v in zip(kinds, self.offsets)},
                "iterations": int(self.iterations), "converged": bool(self.converged), "ms": _f(self.ms),
                "n_chunks": self.n_chunks,
                "n_invariants": int(np.isfinite(self.invariant_residuals).sum()),
                "n_downweighted": int((np.isfinite(self.invariant_residuals) & (self.invariant_weights < 0.5)).sum())}


def _f(v: Any) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


# --------------------------------------------------------------------------- linear algebra
def tridiagonal_inverse_bands(d: np.ndarray, e: np.ndarray, chol_upper: np.ndarray | None = None
                              ) -> tuple[np.ndarray, np.ndarray]:
    """Main and first off-diagonal of the inverse of a symmetric positive-definite
    tridiagonal matrix (diagonal ``d`` (m,), off-diagonal ``e`` (m-1,)), in O(m).

    With the forward pivots alpha (``alpha_0 = d_0``, ``alpha_i = d_i - e_{i-1}^2 /
    alpha_{i-1}``, the squared diagonal of the upper Cholesky factor) and the backward
    pivots beta (the same from the other end): ``inv_ii = 1 / (alpha_i + beta_i - d_i)``
    and ``inv_{i,i+1} = -e_i inv_{i+1,i+1} / alpha_i``.
    """
    m = d.shape[0]
    if chol_upper is None:
        chol_upper = cholesky_banded(_band(d, e), lower=False, check_finite=False)
    alpha = chol_upper[1] ** 2
    if m == 1:
        return 1.0 / d, np.empty(0)
    rev = cholesky_banded(_band(d[::-1], e[::-1]), lower=False, check_finite=False)
    beta = (rev[1] ** 2)[::-1]
    diag = 1.0 / (alpha + beta - d)
    off = -e * diag[1:] / alpha[:-1]
    return diag, off


def _band(d: np.ndarray, e: np.ndarray) -> np.ndarray:
    ab = np.zeros((2, d.shape[0]))
    ab[0, 1:] = e
    ab[1] = d
    return ab


# --------------------------------------------------------------------------- the solve
def _robust_weights(u: np.ndarray, loss: str, k: float) -> np.ndarray:
    a = np.abs(u)
    if loss == "l2":
        return np.ones_like(a)
    if loss == "huber":
        return np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))
    return 1.0 / (1.0 + (a / k) ** 2)


def _huber_beta(k: float) -> float:
    """E[min(Z^2, k^2)] for a standard normal Z (consistency factor of Huber's Proposal 2)."""
    if not math.isfinite(k):
        return 1.0
    phi = math.exp(-0.5 * k * k) / math.sqrt(2.0 * math.pi)
    Phi = 0.5 * (1.0 + math.erf(k / math.sqrt(2.0)))
    return (2.0 * Phi - 1.0) - 2.0 * k * phi + 2.0 * k * k * (1.0 - Phi)


_BETA = _huber_beta(_DEFAULT_K["huber"])


def _update_sigma(sigma: float, sigma0: float, r: np.ndarray, conf: np.ndarray, red: np.ndarray,
                  settings: GlobalSettings) -> float:
    """One step of Huber's Proposal 2 for one source's noise level, leverage-corrected,
    with a weak prior.

    ``u_i = r_i sqrt(conf_i) / (sigma sqrt(red_i))`` are the standardised residuals
    (``red_i = 1 - h_ii``: an observation the fit leans on has a smaller residual); each
    enters with its redundancy as weight, and the starting value ``sigma0`` enters as
    ``sigma_prior_obs`` pseudo-observations:
    ``sigma'^2 = (sigma^2 sum red_i psi(u_i)^2 / beta + nu0 sigma0^2) / (sum red_i + nu0)``,
    psi the Huber function (k = 1.345), beta = E[psi(Z)^2].  The fixed point is the robust
    noise level (an outlier counts as k sigma at most); the prior only matters for short
    chains (9 chunks: a handful of redundant observations).
    """
    red = np.clip(red, 0.0, 1.0)
    total = float(red.sum())
    nu0 = float(settings.sigma_prior_obs)
    ok = red > 1e-9
    u = np.zeros_like(r)
    u[ok] = r[ok] * np.sqrt(conf[ok] / red[ok]) / sigma
    psi2 = np.minimum(u * u, _DEFAULT_K["huber"] ** 2)
    num = sigma * sigma * float(np.dot(red, psi2)) / _BETA + nu0 * sigma0 * sigma0
    den = total + nu0
    if not den > 0:
        return sigma
    new = math.sqrt(max(num / den, 0.0))
    return max(new, settings.min_sigma) if math.isfinite(new) else sigma


def chain_inputs(log_host: np.ndarray, log_inv: np.ndarray, conf: np.ndarray
                 ) -> tuple[np.ndarray, int, np.ndarray, np.ndarray, np.ndarray]:
    """The chain solves' inputs as float arrays: ``(h (n-1,), n, L (n,G), cf (n,G), have (n,G))``.

    ``have`` marks the usable invariants (finite value, finite positive confidence); the
    others get ``L = nan`` and ``cf = 0``.  Log-scales are natural logs of chunk units.
    """
    h = np.asarray(log_host, dtype=np.float64).reshape(-1)
    n = h.shape[0] + 1
    L = np.asarray(log_inv, dtype=np.float64).reshape(n, -1)
    cf = np.asarray(conf, dtype=np.float64).reshape(n, L.shape[1])
    have = np.isfinite(L) & np.isfinite(cf) & (cf > 0)
    return h, n, np.where(have, L, np.nan), np.where(have, cf, 0.0), have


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
    m = n - nf                                          # free chunks nf..n-1
    n_inv_chunks = int(np.count_nonzero(have.any(axis=1)))
    prior_c = np.zeros(G, dtype=bool) if prior is None else np.diag(P_lam)[1:1 + G] > 0
    kinds = [j for j in range(G) if have[:, j].any() or prior_c[j]]
    # the bias needs two chunks with an invariant at least (otherwise it only tilts the chain)
    if prior is None:
        est_bias = bool(settings.estimate_bias and n_inv_chunks >= 2 and n >= 3)
    else:
        est_bias = bool(settings.estimate_bias)
    if sigma_start is None:
        s_h = float(settings.host_sigma0)
        s_g = np.full(G, float(settings.invariant_sigma0))
    else:
        s_h = float(sigma_start[0])
        s_g = np.array(sigma_start[1], dtype=np.float64).reshape(G)

    def host_chain(status: str) -> GlobalSolution:
        y = np.empty(n)
        y[:nf] = yf
        for i in range(nf - 1, n - 1):                  # y_{i+1} = y_i - log s_host_i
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

    if prior is None:
        if m == 0:
            return host_chain("fixed chain")
        if n_inv_chunks == 0:
            return host_chain("host chain (no invariant)")
        if n_inv_chunks == 1:
            # one chunk with invariants (and so no bias): c is fitted exactly, the chain is the host's
            return host_chain("host chain (one invariant)")
    elif not kinds and nf >= 1:
        return host_chain("host chain (no invariant)")
    if m == 0:
        return host_chain("fixed chain")

    # ---- index bookkeeping
    col_c = {j: idx for idx, j in enumerate(kinds)}
    p = len(kinds) + (1 if est_bias else 0)
    col_b = len(kinds) if est_bias else None
    pair_i = np.arange(n - 1)
    free_a = pair_i >= nf                               # chunk i free (y index i - nf)
    free_b = (pair_i + 1) >= nf                         # chunk i+1 free
    both = free_a & free_b
    ia = pair_i - nf                                    # y index of chunk i (valid where free_a)
    ib = pair_i + 1 - nf
    y_fixed_full = np.concatenate([yf, np.zeros(m)])    # fixed values, 0 for the free chunks
    zh = h - (y_fixed_full[:-1] - y_fixed_full[1:])     # host obs minus the fixed part
    inv_k, inv_j = np.nonzero(have)                     # invariant observations (row-major: by chunk)
    inv_free = inv_k >= nf
    zg = L[inv_k, inv_j] - np.where(inv_free, 0.0, y_fixed_full[inv_k])
    cg = cf[inv_k, inv_j]
    inv_col = np.array([col_c[j] for j in inv_j], dtype=np.int64)
    gi = inv_k[inv_free] - nf
    # the prior's block on the active unknowns [y_first, border]
    if prior is not None:
        sel_p = [0] + [1 + j for j in kinds] + ([1 + G] if est_bias else [])
        PL = P_lam[np.ix_(sel_p, sel_p)]
        PE = P_eta[sel_p]
    prior_b = 1.0 / settings.bias_prior ** 2 if prior is None else 0.0

    def solve(wh: np.ndarray, wg: np.ndarray):
        """Weighted least squares: normal equations T (m x m tridiagonal), B (m x p), C (p x p)."""
        d = np.bincount(ia[free_a], wh[free_a], m) + np.bincount(ib[free_b], wh[free_b], m) \
            + np.bincount(gi, wg[inv_free], m)
        e = -np.bincount(ia[both], wh[both], max(m - 1, 0)) if m > 1 else np.zeros(0)
        ry = np.bincount(ia[free_a], wh[free_a] * zh[free_a], m) - np.bincount(ib[free_b], wh[free_b] * zh[free_b], m) \
            + np.bincount(gi, wg[inv_free] * zg[inv_free], m)
        B = np.zeros((m, p))
        C = np.zeros((p, p))
        rp = np.zeros(p)
        if est_bias:
            B[:, col_b] = np.bincount(ia[free_a], wh[free_a], m) - np.bincount(ib[free_b], wh[free_b], m)
            C[col_b, col_b] = wh.sum() + prior_b
            rp[col_b] = float(np.dot(wh, zh))
        for j in kinds:
            sj = inv_j == j
            cj = col_c[j]
            B[:, cj] = np.bincount(gi[inv_j[inv_free] == j], wg[inv_free & sj], m)
            C[cj, cj] = wg[sj].sum()
            rp[cj] = float(np.dot(wg[sj], zg[sj]))
        if prior is not None:
            d[0] += PL[0, 0]
            B[0] += PL[0, 1:]
            C += PL[1:, 1:]
            ry[0] += PE[0]
            rp += PE[1:]
        # banded Cholesky + Schur complement on the border
        U = cholesky_banded(_band(d, e), lower=False, check_finite=False)
        sol = cho_solve_banded((U, False), np.concatenate([ry[:, None], B], axis=1), check_finite=False)
        ty, Gm = sol[:, 0], sol[:, 1:]
        Sinv = np.linalg.inv(C - B.T @ Gm) if p else np.zeros((0, 0))
        pv = Sinv @ (rp - B.T @ ty)
        y = np.concatenate([yf, ty - Gm @ pv])
        return y, pv, (d, e, U, Gm, Sinv)

    def leverages(wh: np.ndarray, wg: np.ndarray, factors) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """h_ii = w_i a_i^T N^-1 a_i of every observation, and the variances of y, from the
        two central bands of T^-1 and the border (O(n))."""
        d, e, U, Gm, Sinv = factors
        tdiag, toff = tridiagonal_inverse_bands(d, e, U)
        GS = Gm @ Sinv                                    # (m, p); N^-1_{y,border} = -GS
        nyy_d = tdiag + np.einsum("ij,ij->i", GS, Gm)
        nyy_o = toff + np.einsum("ij,ij->i", GS[:-1], Gm[1:])
        qh = np.zeros(n - 1)
        qh[free_a] += nyy_d[ia[free_a]]
        qh[free_b] += nyy_d[ib[free_b]]
        qh[both] -= 2.0 * nyy_o[ia[both]]
        if est_bias:
            qh += Sinv[col_b, col_b]
            qh[free_a] -= 2.0 * GS[ia[free_a], col_b]
            qh[free_b] += 2.0 * GS[ib[free_b], col_b]
        qg = Sinv[inv_col, inv_col].copy()
        qg[inv_free] += nyy_d[gi] - 2.0 * GS[gi, inv_col[inv_free]]
        return np.clip(wh * qh, 0.0, 1.0), np.clip(wg * qg, 0.0, 1.0), nyy_d

    def residuals(y: np.ndarray, pv: np.ndarray):
        b = float(pv[col_b]) if est_bias else 0.0
        c_full = np.full(G, np.nan)
        for j in kinds:
            c_full[j] = pv[col_c[j]]
        return h - (y[:-1] - y[1:] + b), L[inv_k, inv_j] - (y[inv_k] + c_full[inv_j]), b, c_full

    # phase 1: Huber (convex: one minimum) with the noise levels re-estimated until they
    # settle; phase 2: the final loss with the noise levels held, iterated to convergence
    k = settings.k
    k1 = k if settings.loss == "huber" else _DEFAULT_K["huber"]
    loss1 = "l2" if settings.loss == "l2" else "huber"
    rw_h = np.ones(n - 1)
    rw_g = np.ones(inv_k.size)
    it = 0
    sig_prev = None
    for _ in range(max(1, settings.iterations // 2)):
        it += 1
        wh, wg = rw_h / s_h ** 2, rw_g * cg / s_g[inv_j] ** 2
        y, pv, factors = solve(wh, wg)
        rh, rg, b, c_full = residuals(y, pv)
        lev_h, lev_g, _ = leverages(wh, wg, factors)
        s_h = _update_sigma(s_h, settings.host_sigma0, rh, np.ones_like(rh), 1.0 - lev_h, settings)
        for j in kinds:
            sj = inv_j == j
            s_g[j] = _update_sigma(s_g[j], settings.invariant_sigma0, rg[sj], cg[sj], 1.0 - lev_g[sj], settings)
        rw_h = _robust_weights(rh / s_h, loss1, k1)
        rw_g = _robust_weights(rg * np.sqrt(cg) / s_g[inv_j], loss1, k1)
        sig = np.concatenate([[s_h], s_g])
        if sig_prev is not None and np.max(np.abs(sig / sig_prev - 1.0)) < _SIGMA_RTOL:
            break
        sig_prev = sig
    converged = False
    x_prev = None
    while it < settings.iterations:
        it += 1
        rw_h = _robust_weights(rh / s_h, settings.loss, k)
        rw_g = _robust_weights(rg * np.sqrt(cg) / s_g[inv_j], settings.loss, k)
        wh, wg = rw_h / s_h ** 2, rw_g * cg / s_g[inv_j] ** 2
        y, pv, factors = solve(wh, wg)
        rh, rg, b, c_full = residuals(y, pv)
        x = np.concatenate([y, pv])
        if x_prev is not None and np.max(np.abs(x - x_prev)) < settings.tol:
            converged = True
            break
        x_prev = x
    lev_h, lev_g, nyy_d = leverages(wh, wg, factors)
    Sinv = factors[4]
    rw_h = _robust_weights(rh / s_h, settings.loss, k)
    rw_g = _robust_weights(rg * np.sqrt(cg) / s_g[inv_j], settings.loss, k)
    # ---- final quantities (the robust weights the last fit would be re-run with)
    se = np.zeros(n)
    se[nf:] = np.sqrt(np.maximum(nyy_d, 0.0))
    resid_g = np.full((n, G), np.nan)
    resid_g[inv_k, inv_j] = rg
    weight_g = np.zeros((n, G))
    weight_g[inv_k, inv_j] = rw_g
    lev = np.full((n, G), np.nan)
    lev[inv_k, inv_j] = lev_g
    pair = np.exp(y[:-1] - y[1:])
    if not (np.all(np.isfinite(pair)) and np.all(pair > 0) and np.all(np.isfinite(y))):
        raise FloatingPointError("non-finite global solution")
    return GlobalSolution(log_scales=y, log_scale_se=se, pair_scales=pair, offsets=c_full, bias=b,
                          bias_se=float(math.sqrt(max(Sinv[col_b, col_b], 0.0))) if est_bias else None,
                          sigma_host=float(s_h), sigma_invariant=s_g.copy(), host_residuals=rh,
                          host_weights=rw_h, invariant_residuals=resid_g, invariant_weights=weight_g,
                          invariant_leverage=lev, status="global", iterations=it, converged=converged,
                          ms=(time.perf_counter() - t0) * 1e3)


def _log_inputs(host_scales: Sequence[float], invariants: Any, confidences: Any, n: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s = np.asarray(host_scales, dtype=np.float64).reshape(-1)
    if s.shape[0] != n - 1:
        raise ValueError(f"{s.shape[0]} host scales for {n} chunks")
    if not (np.all(np.isfinite(s)) and np.all(s > 0)):
        bad = int(np.flatnonzero(~(np.isfinite(s) & (s > 0)))[0])
        raise ValueError(f"host scale of pair {bad} is {s[bad]!r}: must be finite and > 0")
    g = np.array(invariants, dtype=np.float64)
    if g.ndim == 1:
        g = g[:, None]
    c = np.ones_like(g) if confidences is None else np.array(confidences, dtype=np.float64).reshape(g.shape)
    ok = np.isfinite(g) & (g > 0) & np.isfinite(c) & (c > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        lg = np.where(ok, np.log(np.where(ok, g, 1.0)), np.nan)
    return np.log(s), lg, np.where(ok, np.minimum(c, 1.0), 0.0)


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
    lh, lg, cf = _log_inputs(host_scales, g, confidences, n)
    sol = solve_chain(lh, lg, cf, settings or GlobalSettings())
    if sol.status.startswith("host chain"):             # bit-exact: the host's own scales
        sol = replace(sol, pair_scales=np.asarray(host_scales, dtype=np.float64).reshape(-1).copy())
    return sol
