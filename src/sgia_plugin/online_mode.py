"""``mode = 'online'``: each pair's scale from the fixed-lag window solve (lag 0), one solver per run."""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np

from chunk_adapters.core.sim3 import Sim3
from sgia_plugin.config import SGIAConfig
from sgia_plugin.geometry.invariants import Invariants
from sgia_plugin.invariant_rows import invariant_kinds, invariant_row
from sgia_plugin.solve.online import FixedLagSolver
from sgia_plugin.solve.pairwise import inject_scale
from sgia_plugin.solve.solution import num_or_none
from sgia_plugin.status import Decision, SolveStatus

log = logging.getLogger("sgia_plugin.plugin")         # the plugin's logger, for every hook's messages

__all__ = ["OnlineMode"]


class OnlineMode:
    """The online solve of one run: pair 0 starts a :class:`FixedLagSolver` over the last
    ``online_window`` chunks, each later pair pushes one chunk and commits it.  After a
    failure (a pair out of order, a non-finite result) the run keeps the per-pair answers."""

    def __init__(self, config: SGIAConfig) -> None:
        self.config = config
        self.solver: FixedLagSolver | None = None
        self.failed = False

    def answer(self, host: Sim3, pair_index: int, inv_a: Invariants, inv_b: Invariants, pivot: np.ndarray | None,
               record: dict[str, Any], sequential: Sim3 | None) -> tuple[Sim3 | None, dict[str, Any] | None]:
        """``(answer, global diagnostics)`` for pair ``pair_index``: the committed scale
        injected at ``pivot`` (None: the host's transform when the window's chain is the
        host's), or ``sequential`` (the per-pair answer) once the solve has failed; ``record``
        gains source, s_final and the window solve's numbers.  Never raises."""
        if self.failed:
            return sequential, None
        try:
            return self._answer(host, pair_index, inv_a, inv_b, pivot, record)
        except Exception as exc:  # noqa: BLE001 - never raise into the host
            self.failed, self.solver = True, None
            log.warning("SGIA online solve failed at pair %d (%s: %s); per-pair results from here on", pair_index,
                        type(exc).__name__, exc)
            why = f"{type(exc).__name__}: {exc}"
            record.update(online_status=Decision.ERROR, online_reason=why)
            return sequential, {"mode": "online", "status": Decision.ERROR, "reason": why, "summary": None,
                                "chunks": None}

    def _answer(self, host: Sim3, pair_index: int, inv_a: Invariants, inv_b: Invariants, pivot: np.ndarray | None,
                record: dict[str, Any]) -> tuple[Sim3 | None, dict[str, Any]]:
        use_width = self.config.global_use_width
        if pair_index == 0:
            row0, conf0 = invariant_row(inv_a, use_width)
            self.solver = FixedLagSolver(row0, conf0, window=self.config.online_window, lag=0,
                                         settings=self.config.solve)
        solver = self.solver
        if solver is None or len(solver.lh) != pair_index:
            raise RuntimeError(f"pairs out of order (solver has {0 if solver is None else len(solver.lh)} "
                               f"pairs, pair {pair_index} arrived)")
        if not (math.isfinite(host.s) and host.s > 0):
            raise ValueError(f"host scale {host.s!r}")
        row, conf = invariant_row(inv_b, use_width)
        t0 = time.perf_counter()
        solver.push(math.log(host.s), row, conf)
        ms = (time.perf_counter() - t0) * 1e3
        sol = solver.last
        if solver.exact[-1]:
            s_new, result = float(host.s), None
        else:
            s_new = math.exp(solver.y[-2] - solver.y[-1])
            if pivot is None:
                raise ValueError("no pivot for this pair")
            result = inject_scale(host, s_new, pivot)
            if not (result.is_finite() and math.isfinite(s_new) and s_new > 0):
                raise ValueError("non-finite online transform")
        record.update(source=Decision.ONLINE, s_final=float(s_new), reason=None, online_ms=ms,
                      online_status=None if sol is None else sol.status)
        if sol is not None and sol.status is SolveStatus.GLOBAL:
            record.update(online_bias=num_or_none(sol.bias), online_sigma_host=num_or_none(sol.sigma_host),
                          online_sigma_invariant=num_or_none(sol.sigma_invariant[0]),
                          online_weight_b=num_or_none(sol.invariant_weights[-1, 0])
                          if math.isfinite(sol.invariant_residuals[-1, 0]) else None)
        return result, {"mode": "online", "status": "ok", "window": self.config.online_window,
                        "summary": None if sol is None else sol.summary(invariant_kinds(use_width)),
                        "committed_log_scales": [float(v) for v in solver.y]}
