"""What a scale solve returns: :class:`GlobalSolution` (log-scales per chunk, diagnostics)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from sgia_plugin.solve.robust_irls import IRLSResult
from sgia_plugin.status import SolveStatus

__all__ = ["GlobalSolution", "solution_from_irls", "num_or_none"]


@dataclass(frozen=True)
class GlobalSolution:
    """The joint estimate of a chain of n chunks (arrays over chunks or pairs).

    Attributes:
        log_scales: (n,) y_k = log(sigma_k / sigma_0); y_0 = 0 (or the fixed values).
        log_scale_se: (n,) standard errors of y_k (0 for fixed chunks).
        pair_scales: (n-1,) the solved pair scales exp(y_k - y_{k+1}); exactly the host's
            scales when ``status.host_chain``.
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
        status: a :class:`~sgia_plugin.status.SolveStatus`.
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
    status: SolveStatus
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
                "chunk": k, "log_scale": num_or_none(self.log_scales[k]),
                "scale": num_or_none(math.exp(self.log_scales[k])),
                "log_scale_se": num_or_none(self.log_scale_se[k]),
                "host_residual_in": num_or_none(self.host_residuals[k - 1]) if k > 0 else None,
                "host_weight_in": num_or_none(self.host_weights[k - 1]) if k > 0 else None,
            }
            for j, name in enumerate(kinds[: self.invariant_residuals.shape[1]]):
                rec[f"{name}_residual"] = num_or_none(self.invariant_residuals[k, j])
                rec[f"{name}_weight"] = num_or_none(self.invariant_weights[k, j]) if np.isfinite(
                    self.invariant_residuals[k, j]) else None
                rec[f"{name}_leverage"] = num_or_none(self.invariant_leverage[k, j]) if np.isfinite(
                    self.invariant_residuals[k, j]) else None
            out.append(rec)
        return out

    def summary(self, kinds: Sequence[str] = ("ground",)) -> dict[str, Any]:
        """Solve-level diagnostics (JSON-ready)."""
        return {"status": self.status, "bias": num_or_none(self.bias), "bias_se": num_or_none(self.bias_se),
                "sigma_host": num_or_none(self.sigma_host),
                "sigma_invariant": {name: num_or_none(v) for name, v in zip(kinds, self.sigma_invariant)},
                "offsets": {name: num_or_none(v) for name, v in zip(kinds, self.offsets)},
                "iterations": int(self.iterations), "converged": bool(self.converged), "ms": num_or_none(self.ms),
                "n_chunks": self.n_chunks,
                "n_invariants": int(np.isfinite(self.invariant_residuals).sum()),
                "n_downweighted": int((np.isfinite(self.invariant_residuals) & (self.invariant_weights < 0.5)).sum())}


def num_or_none(v: Any) -> float | None:
    """``float(v)`` when finite, else None (JSON-friendly diagnostics)."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def solution_from_irls(y: np.ndarray, se: np.ndarray, offsets: np.ndarray, bias: float, bias_se: float | None,
                       sigma_invariant: np.ndarray, result: IRLSResult, inv_k: np.ndarray, inv_j: np.ndarray,
                       t0: float, what: str = "global solution") -> GlobalSolution:
    """A :class:`GlobalSolution` from a robust fit whose observations are ordered host pairs
    (n-1,) then invariants (at chunks ``inv_k``, kinds ``inv_j``, both (m,)), then any others.

    ``y``/``se``: (n,) log-scales and their standard errors; ``offsets``, ``sigma_invariant``:
    (G,); ``t0``: ``time.perf_counter()`` at the start of the solve.  Raises
    ``FloatingPointError`` ("non-finite <what>") on a non-finite result.
    """
    n, G = y.shape[0], offsets.shape[0]
    nh, ng = n - 1, inv_k.size
    pair = np.exp(y[:-1] - y[1:])
    if not (np.all(np.isfinite(pair)) and np.all(pair > 0) and np.all(np.isfinite(y))):
        raise FloatingPointError(f"non-finite {what}")
    r, w, lev = result.fit.residuals, result.weights, result.fit.leverages()
    tables = []
    for values, fill in ((r, np.nan), (w, 0.0), (lev, np.nan)):
        table = np.full((n, G), fill)
        table[inv_k, inv_j] = values[nh:nh + ng]
        tables.append(table)
    return GlobalSolution(log_scales=y, log_scale_se=se, pair_scales=pair, offsets=offsets, bias=bias,
                          bias_se=bias_se, sigma_host=result.sigmas[0], sigma_invariant=sigma_invariant,
                          host_residuals=r[:nh], host_weights=w[:nh], invariant_residuals=tables[0],
                          invariant_weights=tables[1], invariant_leverage=tables[2], status=SolveStatus.GLOBAL,
                          iterations=result.iterations, converged=result.converged,
                          ms=(time.perf_counter() - t0) * 1e3)
