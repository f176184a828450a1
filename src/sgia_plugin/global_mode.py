"""``mode = 'global'``: every pair's (and loop edge's) transform from one robust scale solve.

Inputs are the host's own transforms, the chunks' invariants, the pivots measured this run
(or read from the chunk store) and the loop edges; scales are ratios of chunk units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from chunk_adapters.core.sim3 import Sim3
from sgia_plugin.attitude_mode import correct_attitude
from sgia_plugin.config import SGIAConfig
from sgia_plugin.geometry.invariants import Invariants
from sgia_plugin.invariant_rows import invariant_kinds, invariant_row
from sgia_plugin.loop_answers import global_loop_answers
from sgia_plugin.pivots import pivot_from_chunk_store
from sgia_plugin.run_state import RunState
from sgia_plugin.solve.chain import solve_chain
from sgia_plugin.solve.pairwise import inject_scale
from sgia_plugin.solve.solution import GlobalSolution, num_or_none
from sgia_plugin.solve.with_loops import LoopFit, solve_with_loops

__all__ = ["GlobalAnswer", "GlobalMode"]


@dataclass(frozen=True)
class GlobalAnswer:
    """The global solve's answer: ``transforms`` (one ``Sim3`` per pair, then one ``Sim3`` or
    ``REJECT_LOOP`` per loop edge), the ``solution``, the JSON-ready ``diagnostics``
    (``SGIAPlugin.global_diagnostics``) and ``loop_records`` (one dict per loop edge)."""

    transforms: list
    solution: GlobalSolution
    diagnostics: dict[str, Any]
    loop_records: list[dict[str, Any]]

    def annotate(self, records: Sequence[Any]) -> None:
        """Write the solve's numbers into the per-pair records (the last record of each pair)."""
        sol, chunks = self.solution, self.diagnostics["chunks"]
        by_pair = {rec["pair"]: rec for rec in records if isinstance(rec, dict) and "pair" in rec}
        for i in range(sol.n_chunks - 1):
            rec = by_pair.get(i)
            if rec is None:
                continue
            s_new = float(self.transforms[i].s)
            rec.update(s_sequential=rec.get("s_pairwise", rec.get("s_final")), s_final=s_new, s_global=s_new,
                       mode="global", global_host_residual=num_or_none(sol.host_residuals[i]),
                       global_host_weight=num_or_none(sol.host_weights[i]),
                       global_log_scale_b=num_or_none(sol.log_scales[i + 1]),
                       global_ground_residual_b=chunks[i + 1].get("ground_residual"),
                       global_ground_weight_b=chunks[i + 1].get("ground_weight"),
                       global_bias=num_or_none(sol.bias), global_status=sol.status)


class GlobalMode:
    """Runs the global solve for ``post_sequential_alignment`` (stateless between calls)."""

    def __init__(self, config: SGIAConfig) -> None:
        self.config = config

    def solve(self, host: Sequence[Any], state: RunState, invariants: Callable[[int], Invariants | None],
              chunk_store: Any, loop_edges: Sequence[Any]) -> GlobalAnswer | None:
        """The answer for the host's transforms ``host`` (pair i: chunk i+1 into chunk i),
        ``invariants(k)`` of each chunk and the ``LoopEdge`` s; None without pairs.  Pivots
        missing from ``state`` are read from ``chunk_store`` and kept in ``state``.

        Raises:
            ValueError, FloatingPointError, numpy.linalg.LinAlgError: bad input or a failed solve.
        """
        if len(host) == 0:
            return None
        host = [T if isinstance(T, Sim3) else Sim3.from_tuple(T) for T in host]
        invs = [invariants(k) for k in range(len(host) + 1)]
        loops = [e for e in loop_edges if self.config.loop_edges]
        sol, fit = self._solve(host, invs, loops)
        exact = sol.status.host_chain
        pairs = host if exact else [self._pair_transform(i, T, sol, state, chunk_store) for i, T in enumerate(host)]
        attitude = None
        if self.config.attitude.enabled:
            pairs, attitude, _ = correct_attitude(pairs, invs, lambda i: self._pivot(i, state, chunk_store),
                                                  self.config.attitude)
        loop_out, loop_recs = global_loop_answers(loops, fit, pairs, exact, state, chunk_store, self.config)
        kinds = invariant_kinds(self.config.global_use_width)
        chunks = sol.chunk_records(kinds)
        for rec, inv in zip(chunks, invs):
            rec["g"] = num_or_none(inv.g) if inv is not None else None
            rec["conf_g"] = num_or_none(inv.conf_g) if inv is not None else None
            rec["invariant_reason"] = None if inv is None else inv.reason
        diagnostics = {"mode": "global", "status": sol.status, "summary": sol.summary(kinds), "chunks": chunks,
                       "loops": loop_recs, "sigma_loop": num_or_none(fit.sigma_loop) if fit is not None else None}
        if attitude is not None:
            diagnostics["attitude"] = attitude
        return GlobalAnswer(transforms=list(pairs) + loop_out, solution=sol, diagnostics=diagnostics,
                            loop_records=loop_recs)

    def _solve(self, host: list[Sim3], invs: list[Invariants | None], loops: list[Any]
               ) -> tuple[GlobalSolution, LoopFit | None]:
        rows = [invariant_row(inv, self.config.global_use_width) for inv in invs]
        log_inv = np.array([r[0] for r in rows])
        conf = np.array([r[1] for r in rows])
        s_host = np.array([T.s for T in host], dtype=np.float64)
        if not (np.all(np.isfinite(s_host)) and np.all(s_host > 0)):
            raise ValueError("non-finite or non-positive host scale")
        if not loops:
            return solve_chain(np.log(s_host), log_inv, conf, self.config.solve), None
        return solve_with_loops(np.log(s_host), log_inv, conf, [e.chunk_a for e in loops], [e.chunk_b for e in loops],
                                [math.log(e.host.s) for e in loops], self.config.solve)

    def _pivot(self, i: int, state: RunState, chunk_store: Any) -> np.ndarray:
        """Pair i's pivot: measured this run, else read from ``chunk_store`` (and kept)."""
        pivot = state.pivots.get(i)
        if pivot is None:
            if chunk_store is None:
                raise ValueError(f"pair {i}: no pivot (not seen by post_irls_alignment, no chunk_store)")
            pivot = state.pivots[i] = pivot_from_chunk_store(i, chunk_store, self.config.pivot)
        return pivot

    def _pair_transform(self, i: int, T: Sim3, sol: GlobalSolution, state: RunState, chunk_store: Any) -> Sim3:
        """Pair i with the solved scale, the host's rotation and its pivot kept in place."""
        pivot = self._pivot(i, state, chunk_store)
        R = inject_scale(T, float(sol.pair_scales[i]), pivot)
        if not R.is_finite():
            raise ValueError(f"pair {i}: non-finite transform")
        return R
