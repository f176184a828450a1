"""The attitude solve: how much pitch each seam chains into the trajectory, from every chunk's own turn.

Each chunk k measures, inside itself, how far its last frames are pitched against its first
(:meth:`sgia_plugin.geometry.tilt_profile.TiltProfile.change`: the frames it shares with
the next chunk against those it shares with the previous one): ``d_k`` with standard error
``s_k``, radians.  The host's overlap fits chain these turns: chunk k+1 inherits chunk k's
``d_k`` (a chunk whose trailing frames are pitched by ``d`` hands that pitch to the next
chunk through their shared frames), so the trajectory's pitch drifts by ``sum d_k``.

Model of the run's turns (empirical Bayes): ``d_k ~ N(mu + u_k + beta_k e, s_k^2)`` with
``u_k ~ N(0, tau^2)`` (a systematic turn ``mu`` per chunk, a random part of spread ``tau``)
and ``e ~ N(0, v)`` the error of the run's pooled road-against-path tilt, which moves every
turn together (``beta_k`` each chunk's sensitivity to it); ``mu`` and ``tau`` by maximum
likelihood over the chunks, chunks more than ``outlier_z`` standard deviations from the fit
left out (iterated).  Every chunk's measurement enters with its own standard error, so a
chunk that cannot tell counts for little and a wrong one is left out.

The correction of every chunk is the systematic turn, applied shrunk by its own
significance: ``mu' = mu (1 - (bias_shrink / z_mu)^2)`` (0 for ``|z_mu| <= bias_shrink``,
``z_mu = mu / mu_se``), so a run whose chunks do not turn systematically corrects nothing.
A systematic turn accumulates along the chain with the path (the trajectory climbs or sinks
away); a random one is a random walk of the chunks' pitch and roll together, and taking out
its pitch alone (roll has no lever on a straight road, so it is not measured) leaves the
trajectory as wrong or worse on some drives (benchmarks/bench_attitude.py): with
``correct_random`` each chunk's posterior random part ``E[u_k | d]`` (about ``tau^2 / (tau^2 +
s_k^2) (d_k - mu)``, shrunk by its significance) is taken out too.

Evidence: ``p_systematic``, the two-sided p-value of ``z_mu`` (``enabled = 'auto'`` is on when
it is below ``auto_p``); and, reported, the likelihood ratio ``LR = 2 [l(mu, tau) - l(0, 0)]``
of the turns against "the chunks do not turn" with its p-value from the 50:50 mixture of
chi-square 1 and 2 (``tau = 0`` lies on the boundary).

:func:`apply_attitude` turns pair i's rotation back by the correction of chunk i about its
pitch axis (``R_i <- Rot(-c_i axis_i) R_i``, chunk i's frame) and keeps the pair's pivot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from chunk_adapters.core.sim3 import Sim3
from sgia_plugin.solve.attitude_settings import AttitudeSettings

__all__ = ["AttitudeSolution", "solve_attitude", "apply_attitude", "rotate_about_pivot", "turn_evidence",
           "fit_turns"]

#: the largest spread of the chunks' random turn the fit considers (radians)
MAX_TAU = math.radians(20.0)
ROBUST_PASSES = 5


@dataclass(frozen=True)
class TurnFit:
    """The run's distribution of chunk turns (radians): ``mu`` systematic, ``tau`` random
    spread, ``mu_se``; ``used`` (n,) bool chunks in the fit; ``loglik`` and ``loglik0`` at the
    fit and at (0, 0) over the used chunks; ``random`` (n,) the posterior mean of each used
    chunk's random part (0 elsewhere)."""

    mu: float
    tau: float
    mu_se: float
    used: np.ndarray
    loglik: float
    loglik0: float
    random: np.ndarray


class _Turns:
    """The used chunks' turns ``d`` (m,), standard errors ``s`` and offset sensitivities
    ``beta``, with ``v`` the pooled offset's variance: ``d ~ N(mu 1, diag(tau^2 + s^2) + v
    beta beta^T)`` (an error of the pooled offset moves every chunk's turn together)."""

    def __init__(self, d: np.ndarray, s: np.ndarray, beta: np.ndarray, v: float) -> None:
        self.d, self.s, self.beta, self.v = d, s, beta, float(max(v, 0.0))

    def _inv_apply(self, tau2: float, x: np.ndarray) -> tuple[np.ndarray, float]:
        """``Sigma^-1 x`` (Sherman-Morrison) and ``log det Sigma``."""
        Dinv = 1.0 / (tau2 + self.s ** 2)
        b = self.beta * Dinv
        denom = 1.0 + self.v * float(self.beta @ b)
        y = Dinv * x - b * (self.v * float(b @ x) / denom)
        return y, float(np.sum(np.log(tau2 + self.s ** 2)) + math.log(denom))

    def mu_hat(self, tau2: float) -> tuple[float, float]:
        """(GLS mean, its standard error) at ``tau2``."""
        one = np.ones_like(self.d)
        si1, _ = self._inv_apply(tau2, one)
        sid, _ = self._inv_apply(tau2, self.d)
        info = float(one @ si1)
        return float(one @ sid) / info, 1.0 / math.sqrt(info)

    def loglik(self, mu: float, tau2: float) -> float:
        r = self.d - mu
        y, logdet = self._inv_apply(tau2, r)
        return float(-0.5 * (r @ y + logdet + r.size * math.log(2.0 * math.pi)))

    def random_part(self, mu: float, tau2: float) -> np.ndarray:
        """Posterior mean of each chunk's random turn: ``tau^2 Sigma^-1 (d - mu)``."""
        y, _ = self._inv_apply(tau2, self.d - mu)
        return tau2 * y


def _fit_tau(t: _Turns) -> tuple[float, float]:
    """(mu, tau^2) maximising the likelihood: ``mu`` profiled out, ``log tau`` by a bounded
    scalar search, ``tau = 0`` kept when it is better."""
    from scipy.optimize import minimize_scalar

    def neg(lt: float) -> float:
        t2 = math.exp(2.0 * lt)
        return -t.loglik(t.mu_hat(t2)[0], t2)

    floor = float(np.min(t.s)) * 1e-3 if t.s.size else 1e-9
    lo, hi = math.log(max(floor, 1e-12)), math.log(MAX_TAU)
    r = minimize_scalar(neg, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6})
    t2 = math.exp(2.0 * float(r.x))
    mu0 = t.mu_hat(0.0)[0]
    if t.loglik(mu0, 0.0) >= t.loglik(t.mu_hat(t2)[0], t2):
        return mu0, 0.0
    return t.mu_hat(t2)[0], t2


def fit_turns(d: np.ndarray, s: np.ndarray, outlier_z: float, beta: np.ndarray | None = None,
              offset_var: float = 0.0) -> TurnFit:
    """The robust maximum-likelihood fit of the module docstring over the finite ``d``
    (``beta``: each chunk's sensitivity to the pooled offset, whose variance is ``offset_var``).

    Raises:
        ValueError: fewer than two usable chunks.
    """
    d = np.asarray(d, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    beta = np.zeros_like(d) if beta is None else np.nan_to_num(np.asarray(beta, dtype=np.float64))
    base = np.isfinite(d) & np.isfinite(s) & (s > 0)
    used = base.copy()
    if used.sum() < 2:
        raise ValueError(f"{int(used.sum())} chunk(s) with a measured turn (need 2)")
    mu = tau2 = 0.0
    for _ in range(ROBUST_PASSES):
        t = _Turns(d[used], s[used], beta[used], offset_var)
        mu, tau2 = _fit_tau(t)
        z = np.abs(d - mu) / np.sqrt(tau2 + s ** 2 + offset_var * beta ** 2)
        new = base & (z <= outlier_z)
        if new.sum() < 2 or np.array_equal(new, used):
            break
        used = new
    t = _Turns(d[used], s[used], beta[used], offset_var)
    mu_se = t.mu_hat(tau2)[1]
    random = np.zeros_like(d)
    random[used] = t.random_part(mu, tau2)
    t0 = _Turns(d[used], s[used], beta[used], offset_var)
    return TurnFit(mu=mu, tau=math.sqrt(tau2), mu_se=mu_se, used=used, loglik=t.loglik(mu, tau2),
                   loglik0=t0.loglik(0.0, 0.0), random=random)


def turn_evidence(fit: TurnFit) -> tuple[float, float]:
    """``(LR, p)``: the likelihood ratio of the fit against "no turn" and its p-value (the
    50:50 mixture of chi-square with 1 and 2 degrees of freedom)."""
    lr = max(0.0, 2.0 * (fit.loglik - fit.loglik0))
    # chi-square survival functions: 1 degree of freedom erfc(sqrt(x/2)), 2 degrees exp(-x/2)
    return lr, float(0.5 * math.erfc(math.sqrt(lr / 2.0)) + 0.5 * math.exp(-lr / 2.0))


@dataclass(frozen=True)
class AttitudeSolution:
    """The solved attitude (radians inside, degrees in the records).

    Attributes:
        corrections: (n,) the pitch each chunk's correction turns back (radians; chunk n-1's
            is never applied: no pair follows it).
        measured: (n,) each chunk's measured turn (NaN: not measured).
        measured_se: (n,) its standard error (NaN: not measured).
        used: (n,) bool, in the run's fit (measured and not an outlier).
        mu, tau, mu_se, mu_applied: the run's turn distribution and the systematic part applied.
        lr, p_value: the evidence against "the chunks do not turn" (systematic or random).
        p_systematic: the two-sided p-value of the systematic turn (``mu / mu_se``), the
            evidence ``enabled = 'auto'`` decides on.
        random: (n,) each chunk's posterior random turn (applied with ``correct_random``).
    """

    corrections: np.ndarray
    measured: np.ndarray
    measured_se: np.ndarray
    used: np.ndarray
    mu: float
    tau: float
    mu_se: float
    mu_applied: float
    lr: float
    p_value: float
    p_systematic: float = 1.0
    random: np.ndarray | None = None

    @property
    def n_measured(self) -> int:
        return int(np.count_nonzero(np.isfinite(self.measured)))

    @property
    def n_used(self) -> int:
        return int(np.count_nonzero(self.used))

    def max_correction_deg(self) -> float:
        """The largest correction of one chunk (degrees)."""
        return float(np.degrees(np.abs(self.corrections).max())) if self.corrections.size else 0.0

    def summary(self) -> dict:
        """JSON-ready numbers of the solve."""
        return {"n_chunks": int(self.corrections.size), "n_measured": self.n_measured, "n_used": self.n_used,
                "mu_deg": math.degrees(self.mu), "mu_se_deg": math.degrees(self.mu_se),
                "mu_applied_deg": math.degrees(self.mu_applied), "tau_deg": math.degrees(self.tau),
                "lr": self.lr, "p_value": self.p_value, "p_systematic": self.p_systematic,
                "max_correction_deg": self.max_correction_deg(),
                "total_correction_deg": float(np.degrees(np.sum(self.corrections[:-1])))}

    def chunk_records(self) -> list[dict]:
        """Per chunk: its measured turn and standard error, whether it was used, its correction (degrees)."""
        def num(v: float) -> float | None:
            return float(math.degrees(v)) if math.isfinite(float(v)) else None

        return [{"chunk": k, "turn_deg": num(self.measured[k]), "turn_se_deg": num(self.measured_se[k]),
                 "used": bool(self.used[k]), "correction_deg": num(self.corrections[k])}
                for k in range(self.corrections.size)]


def solve_attitude(turns: Sequence[tuple[float, float] | None], settings: AttitudeSettings,
                   sensitivity: Sequence[float] | None = None, offset_var: float = 0.0) -> AttitudeSolution:
    """Every chunk's correction from the chunks' measured turns (see the module docstring).

    Args:
        turns: n entries ``(d_k, s_k)`` (radians: chunk k's trailing frames against its
            leading ones, and its standard error) or None where chunk k was not measured.
        settings: the :class:`AttitudeSettings`.
        sensitivity: n values ``d d_k / d a`` (how an error of the pooled road-against-path
            tilt ``a`` moves each turn; None: 0).
        offset_var: that pooled tilt's variance (radians squared): a common error of all turns.

    Raises:
        ValueError: fewer than ``settings.min_chunks`` measured chunks, non-finite output.
    """
    n = len(turns)
    d = np.full(n, np.nan)
    s = np.full(n, np.nan)
    for k, t in enumerate(turns):
        if t is not None and math.isfinite(float(t[0])) and math.isfinite(float(t[1])) and float(t[1]) > 0:
            d[k], s[k] = float(t[0]), float(t[1])
    measured = int(np.count_nonzero(np.isfinite(d)))
    if measured < settings.min_chunks:
        raise ValueError(f"{measured} chunk(s) with a measured turn (min_chunks={settings.min_chunks})")
    beta = None if sensitivity is None else np.array([float(b) if b is not None else 0.0 for b in sensitivity])
    fit = fit_turns(d, s, settings.outlier_z, beta, offset_var)
    lr, p = turn_evidence(fit)
    z_mu = fit.mu / fit.mu_se if fit.mu_se > 0 else 0.0
    k = settings.bias_shrink
    mu_applied = fit.mu * max(0.0, 1.0 - (k / z_mu) ** 2) if abs(z_mu) > k else 0.0
    corr = np.full(n, mu_applied)
    u = fit.used
    if settings.correct_random:
        corr[u] = mu_applied + fit.random[u]
    if not np.all(np.isfinite(corr)):
        raise FloatingPointError("solve_attitude: non-finite correction")
    p_sys = math.erfc(abs(z_mu) / math.sqrt(2.0))
    return AttitudeSolution(corrections=corr, measured=d, measured_se=s, used=u.copy(), mu=fit.mu, tau=fit.tau,
                            mu_se=fit.mu_se, mu_applied=mu_applied, lr=lr, p_value=p, p_systematic=p_sys,
                            random=fit.random.copy())


def rotate_about_pivot(T: Sim3, R_new: np.ndarray, pivot_b: np.ndarray) -> Sim3:
    """``T`` with rotation ``R_new``, translation moved so the pivot (chunk b's frame, chunk b
    units) keeps its image: ``s R_new p + t' = s R p + t``."""
    p = np.asarray(pivot_b, dtype=np.float64).reshape(3)
    t = T.t + T.s * (T.R @ p - R_new @ p)
    return Sim3(T.s, R_new, t)


def apply_attitude(pairs: Sequence[Sim3], corrections: np.ndarray, axes: Sequence[np.ndarray],
                   pivots: Sequence[np.ndarray]) -> list[Sim3]:
    """The pair transforms with the pitch turned back: pair i (chunk i+1 into chunk i) becomes
    ``Rot(-corrections[i] axes[i]) R_i`` (``axes[i]`` chunk i's pitch axis, its frame), applied
    about ``pivots[i]`` (a point of chunk i+1, its units)."""
    from scipy.spatial.transform import Rotation  # on first use (sgia_plugin.solve.preload)

    if len(pivots) != len(pairs) or len(axes) < len(pairs) or np.asarray(corrections).shape[0] < len(pairs):
        raise ValueError(f"apply_attitude: {len(pairs)} pairs, {len(pivots)} pivots, {len(axes)} axes, "
                         f"{np.asarray(corrections).shape[0]} corrections")
    out = []
    for i, T in enumerate(pairs):
        c = float(corrections[i])
        if c == 0.0:
            out.append(T)
            continue
        a = np.asarray(axes[i], dtype=np.float64).reshape(3)
        a = a / np.linalg.norm(a)
        turn = Rotation.from_rotvec(-c * a).as_matrix()
        out.append(rotate_about_pivot(T, turn @ T.R, pivots[i]))
    return out
