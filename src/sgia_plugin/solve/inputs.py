"""The scale solves' inputs: host pair scales and invariants checked and turned into log arrays."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

__all__ = ["chain_inputs", "log_inputs"]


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


def log_inputs(host_scales: Sequence[float], invariants: Any, confidences: Any, n: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(log host scales (n-1,), log invariants (n, G), confidences (n, G))`` of a chain of n chunks.

    Host scales must be finite and > 0 (``ValueError`` naming the pair otherwise); an
    invariant that is missing, not finite or <= 0 (or whose confidence is) becomes NaN with
    confidence 0; confidences are clipped to 1 (None: all 1).
    """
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
