"""The two-phase robust fit shared by the scale solves: IRLS over groups of observations.

Each group (the host's pair scales, the invariants of one kind, the loop edges) has one
noise level sigma (log units) and per-observation confidences.  Phase 1: Huber, each
sigma re-estimated by Huber's Proposal 2 until they settle; phase 2: the final loss with
the sigmas held, to convergence.  The method: docs/sgia.md, "Global scale solve".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

from sgia_plugin.solve.settings import DEFAULT_K, GlobalSettings

__all__ = ["ObservationGroup", "LinearFit", "RobustProblem", "IRLSResult", "two_phase_irls", "robust_weights",
           "update_sigma"]

SIGMA_RTOL = 1e-3              # the noise levels have settled (phase 1 ends)


@dataclass(frozen=True)
class ObservationGroup:
    """Observations that share one noise level.

    Attributes:
        index: (k,) their positions in the problem's observation vector.
        conf: (k,) their confidences in (0, 1] (the weight is ``conf / sigma^2``).
        sigma0: starting noise level and centre of its weak prior (log units).
        start: the noise level to start from (log units); None: ``sigma0``.
    """

    index: np.ndarray
    conf: np.ndarray
    sigma0: float
    start: float | None = None


class LinearFit(Protocol):
    """One weighted least-squares solution: ``x`` (the unknowns, for the convergence test),
    ``residuals`` (N,) observed minus fitted (log units) and ``leverages()`` (N,) h_ii."""

    x: np.ndarray
    residuals: np.ndarray

    def leverages(self) -> np.ndarray: ...


class RobustProblem(Protocol):
    """A linear model over N observations partitioned into ``groups``; ``solve(weights)``
    fits it with the (N,) weights (``conf * robust weight / sigma^2``)."""

    groups: Sequence[ObservationGroup]

    def solve(self, weights: np.ndarray) -> LinearFit: ...


@dataclass(frozen=True)
class IRLSResult:
    """The robust fit: the last weighted ``fit``, the final noise level of each group
    (``sigmas``, log units), the (N,) robust weights (0..1) the last fit would be re-run
    with, the iterations run, and whether phase 2 converged."""

    fit: LinearFit
    sigmas: list[float]
    weights: np.ndarray
    iterations: int
    converged: bool


def robust_weights(u: np.ndarray, loss: str, k: float) -> np.ndarray:
    """IRLS weights (0..1) of standardised residuals ``u`` for ``loss`` with tuning constant ``k``."""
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


_BETA = _huber_beta(DEFAULT_K["huber"])


def update_sigma(sigma: float, sigma0: float, r: np.ndarray, conf: np.ndarray, red: np.ndarray,
                 settings: GlobalSettings) -> float:
    """One step of Huber's Proposal 2 for one group's noise level (log units), leverage-corrected,
    with a weak prior.

    ``u_i = r_i sqrt(conf_i) / (sigma sqrt(red_i))`` are the standardised residuals
    (``red_i = 1 - h_ii``, all (k,)); each enters with its redundancy as weight, and ``sigma0``
    as ``sigma_prior_obs`` pseudo-observations:
    ``sigma'^2 = (sigma^2 sum red_i psi(u_i)^2 / beta + nu0 sigma0^2) / (sum red_i + nu0)``,
    psi the Huber function (k = 1.345), beta = E[psi(Z)^2].
    """
    red = np.clip(red, 0.0, 1.0)
    total = float(red.sum())
    nu0 = float(settings.sigma_prior_obs)
    ok = red > 1e-9
    u = np.zeros_like(r)
    u[ok] = r[ok] * np.sqrt(conf[ok] / red[ok]) / sigma
    psi2 = np.minimum(u * u, DEFAULT_K["huber"] ** 2)
    num = sigma * sigma * float(np.dot(red, psi2)) / _BETA + nu0 * sigma0 * sigma0
    den = total + nu0
    if not den > 0:
        return sigma
    new = math.sqrt(max(num / den, 0.0))
    return max(new, settings.min_sigma) if math.isfinite(new) else sigma


def two_phase_irls(problem: RobustProblem, settings: GlobalSettings) -> IRLSResult:
    """The robust fit of ``problem`` (see the module docstring); ``settings.iterations``
    bounds both phases together, phase 1 runs at most half of them."""
    groups = problem.groups
    n_obs = sum(int(g.index.size) for g in groups)
    conf = np.empty(n_obs)
    member = np.empty(n_obs, dtype=np.int64)              # group of each observation
    for i, g in enumerate(groups):
        conf[g.index] = g.conf
        member[g.index] = i
    sigma = np.array([g.sigma0 if g.start is None else g.start for g in groups], dtype=np.float64)
    root_conf = np.sqrt(conf)
    k_final = settings.k
    k1 = k_final if settings.loss == "huber" else DEFAULT_K["huber"]
    loss1 = "l2" if settings.loss == "l2" else "huber"
    rw = np.ones(n_obs)
    it, sigma_prev = 0, None
    for _ in range(max(1, settings.iterations // 2)):     # phase 1: Huber, noise levels re-estimated
        it += 1
        fit = problem.solve(rw * conf / sigma[member] ** 2)
        red = 1.0 - fit.leverages()
        for i, g in enumerate(groups):
            sigma[i] = update_sigma(sigma[i], g.sigma0, fit.residuals[g.index], g.conf, red[g.index], settings)
        rw = robust_weights(fit.residuals * root_conf / sigma[member], loss1, k1)
        if sigma_prev is not None and np.max(np.abs(sigma / sigma_prev - 1.0)) < SIGMA_RTOL:
            break
        sigma_prev = sigma.copy()
    converged, x_prev = False, None
    while it < settings.iterations:                       # phase 2: the final loss, noise levels held
        it += 1
        rw = robust_weights(fit.residuals * root_conf / sigma[member], settings.loss, k_final)
        fit = problem.solve(rw * conf / sigma[member] ** 2)
        if x_prev is not None and np.max(np.abs(fit.x - x_prev)) < settings.tol:
            converged = True
            break
        x_prev = fit.x
    rw = robust_weights(fit.residuals * root_conf / sigma[member], settings.loss, k_final)
    return IRLSResult(fit=fit, sigmas=[float(s) for s in sigma], weights=rw, iterations=it, converged=converged)
