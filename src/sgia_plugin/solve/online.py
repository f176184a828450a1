"""Streaming variant of the global scale solve: a fixed-lag window over the last chunks.

The model and the robust loss are those of :mod:`sgia_plugin.solve.chain`; here pairs
arrive one at a time (``mode = "online"``), each window of ``window`` chunks is solved with
:func:`~sgia_plugin.solve.chain.solve_chain`, chunks leaving the window are marginalised
into a prior (a Schur complement), and each chunk's log-scale is committed ``lag`` pairs
after it arrived and never changes again.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from sgia_plugin.solve.chain import solve_chain
from sgia_plugin.solve.inputs import log_inputs
from sgia_plugin.solve.settings import GlobalSettings
from sgia_plugin.solve.solution import GlobalSolution

__all__ = ["OnlineSolution", "FixedLagSolver", "solve_fixed_lag"]


@dataclass(frozen=True)
class OnlineSolution:
    """The streaming variant's result: scales committed ``lag`` pairs after they arrived.

    Attributes:
        log_scales: (n,) committed log-scales (y_0 = 0).
        pair_scales: (n-1,) committed pair scales exp(y_k - y_{k+1}) (exactly the host's
            where a window had no invariant information).
        window, lag: the settings (window in chunks, lag in pairs).
        solve_ms: (n-1,) time of the window solve run when each pair arrived (0: waiting).
        statuses: status of each window solve ('waiting' while the lag fills).
    """

    log_scales: np.ndarray
    pair_scales: np.ndarray
    window: int
    lag: int
    solve_ms: np.ndarray = field(repr=False)
    statuses: list = field(default_factory=list, repr=False)


class FixedLagSolver:
    """Incremental fixed-lag solve: :meth:`push` one pair (and its chunk b) at a time.

    When pair k arrives, the chunks ``max(0, k + 2 - window) .. k + 1`` are solved jointly
    (the same robust model as the offline solve) and chunk ``k + 1 - lag`` is committed: its
    log-scale never changes again.  A chunk leaving the window is marginalised out (a
    Schur complement on the information of its observations, at their last robust weights)
    into a prior on the next chunk's log-scale, the offsets and the bias, so the window
    keeps what the past said about them and the gauge y_0 = 0, and committed values are
    never fed back as data (no drift).  Per pair the cost is one solve of ``window``
    chunks.

    Args:
        inv0, conf0: chunk 0's invariants ((G,) log values, NaN where missing) and confidences.
        window: chunks per solve (>= lag + 2).
        lag: pairs between a chunk's arrival and its commitment (0: at once).
    """

    def __init__(self, inv0: np.ndarray, conf0: np.ndarray, window: int = 20, lag: int = 0,
                 settings: GlobalSettings | None = None) -> None:
        if not (isinstance(lag, int) and not isinstance(lag, bool) and lag >= 0):
            raise ValueError(f"lag={lag!r}: must be an integer >= 0")
        if not (isinstance(window, int) and not isinstance(window, bool) and window >= lag + 2):
            raise ValueError(f"window={window!r}: must be an integer >= lag + 2 = {lag + 2}")
        self.settings = settings or GlobalSettings()
        self.window, self.lag = window, lag
        row = np.asarray(inv0, dtype=np.float64).reshape(-1)
        self.G = row.shape[0]
        self.lh: list[float] = []
        self.lg: list[np.ndarray] = [row]
        self.cf: list[np.ndarray] = [np.asarray(conf0, dtype=np.float64).reshape(self.G)]
        self.y: list[float] = [0.0]
        self.exact: list[bool] = [False]
        self.lo = 0
        self.prior: tuple[np.ndarray, np.ndarray] | None = None
        self.last: GlobalSolution | None = None
        self.sigma: tuple[float, np.ndarray] | None = None
        self.statuses: list[str] = []
        self.solve_ms: list[float] = []
        self._seen_invariant = False

    @property
    def n_committed(self) -> int:
        return len(self.y)

    def push(self, log_host: float, inv: np.ndarray, conf: np.ndarray, final: bool = False) -> list[int]:
        """Pair k = (number of pairs so far) arrives with chunk k+1's invariants.

        :param final: the last pair: every chunk not yet committed is committed now.
        :return: the chunks committed by this call.
        """
        if not math.isfinite(log_host):
            raise ValueError(f"non-finite log host scale {log_host!r}")
        self.lh.append(float(log_host))
        self.lg.append(np.asarray(inv, dtype=np.float64).reshape(self.G))
        self.cf.append(np.asarray(conf, dtype=np.float64).reshape(self.G))
        top = len(self.lh)
        target = top - self.lag
        if target < self.n_committed and not final:
            self.statuses.append("waiting")
            self.solve_ms.append(0.0)
            return []
        t0 = time.perf_counter()
        lo_new = max(0, top + 1 - self.window)
        while self.lo < lo_new:
            self._marginalise()
        lo = self.lo
        lh = np.array(self.lh[lo:top])
        lg = np.array(self.lg[lo:top + 1])
        cf = np.array(self.cf[lo:top + 1])
        fixed = np.zeros(1) if lo == 0 else np.zeros(0)
        sol = solve_chain(lh, lg, cf, self.settings, fixed=fixed, prior=self.prior, sigma_start=self.sigma)
        self.last, self.sigma = sol, (sol.sigma_host, sol.sigma_invariant.copy())
        upto = top if final else target
        committed = []
        self._seen_invariant = self._seen_invariant or bool(np.isfinite(lg).any())
        # no invariant so far: nothing to correct, the committed chain is the host's, exactly
        exact = sol.status.host_chain or not self._seen_invariant
        for t in range(self.n_committed, upto + 1):
            if exact:
                self.y.append(self.y[t - 1] - self.lh[t - 1])
            else:
                self.y.append(float(sol.log_scales[t - lo]))
            self.exact.append(exact)
            committed.append(t)
        self.statuses.append(sol.status)
        self.solve_ms.append((time.perf_counter() - t0) * 1e3)
        return committed

    def _marginalise(self) -> None:
        """Move chunk ``lo``'s observations into the prior on [y_{lo+1}, c, b]."""
        G, lo, sol = self.G, self.lo, self.last
        assert sol is not None
        nv = G + 3                                         # [y_lo, y_lo+1, c_0..c_{G-1}, b]
        lam = np.zeros((nv, nv))
        eta = np.zeros(nv)
        ib = G + 2
        if self.prior is None:
            lam[ib, ib] += 1.0 / self.settings.bias_prior ** 2
        else:
            idx = [0] + list(range(2, G + 3))             # prior over [y_lo, c, b]
            lam[np.ix_(idx, idx)] += self.prior[0]
            eta[idx] += self.prior[1]
        # host observation lo: h = y_lo - y_{lo+1} + b
        w = float(sol.host_weights[0]) / sol.sigma_host ** 2
        a = np.zeros(nv)
        a[0], a[1], a[ib] = 1.0, -1.0, 1.0
        lam += w * np.outer(a, a)
        eta += w * a * self.lh[lo]
        # invariants of chunk lo: l_j = y_lo + c_j
        for j in range(G):
            if math.isfinite(sol.invariant_residuals[0, j]):
                cfj = float(np.clip(self.cf[lo][j], 0.0, 1.0))
                w = float(sol.invariant_weights[0, j]) * cfj / float(sol.sigma_invariant[j]) ** 2
                a = np.zeros(nv)
                a[0], a[2 + j] = 1.0, 1.0
                lam += w * np.outer(a, a)
                eta += w * a * self.lg[lo][j]
        if lo == 0:                                        # y_0 = 0 is a constant: drop its row and column
            new_lam, new_eta = lam[1:, 1:], eta[1:]
        else:                                              # Schur complement on y_lo
            l00 = lam[0, 0]
            new_lam = lam[1:, 1:] - np.outer(lam[1:, 0], lam[0, 1:]) / l00
            new_eta = eta[1:] - lam[1:, 0] * eta[0] / l00
        self.prior = (0.5 * (new_lam + new_lam.T), new_eta)
        self.lo += 1

    def result(self, host_scales: np.ndarray | None = None) -> OnlineSolution:
        y = np.array(self.y)
        pair = np.exp(y[:-1] - y[1:])
        if host_scales is not None:
            hs = np.asarray(host_scales, dtype=np.float64).reshape(-1)
            ex = np.array(self.exact[1:], dtype=bool)
            pair[ex] = hs[: len(pair)][ex]
        return OnlineSolution(log_scales=y, pair_scales=pair, window=self.window, lag=self.lag,
                              solve_ms=np.array(self.solve_ms), statuses=list(self.statuses))


def solve_fixed_lag(host_scales: Sequence[float], invariants: Any, confidences: Any = None,
                    window: int = 20, lag: int = 0, settings: GlobalSettings | None = None) -> OnlineSolution:
    """Streaming solve of a whole sequence with :class:`FixedLagSolver` (for benchmarks and
    tests): pair k arrives, the last ``window`` chunks are solved, chunk ``k + 1 - lag`` is
    committed.  ``lag = 0`` is what a host that uses every pair at once gets (the plugin's
    ``mode = "online"``); ``lag = D`` delays each chunk's scale by D pairs for the
    information of the D chunks after it.
    """
    g = np.array(invariants, dtype=np.float64)
    n = int(g.shape[0])
    lh, lg, cf = log_inputs(host_scales, g, confidences, n)
    solver = FixedLagSolver(lg[0], cf[0], window=window, lag=lag, settings=settings)
    for k in range(n - 1):
        solver.push(lh[k], lg[k + 1], cf[k + 1], final=(k == n - 2))
    return solver.result(np.asarray(host_scales, dtype=np.float64))
