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
from sgia_plugin.solve.loop_gate import EdgeUncertainty
from sgia_plugin.solve.pairwise import inject_scale
from sgia_plugin.solve.solution import GlobalSolution, num_or_none
from sgia_plugin.solve.with_loops import LoopFit, solve_with_loops

__all__ = ["GlobalAnswer", "GlobalMode"]


def _up(inv: Invariants | None) -> np.ndarray | None:
    """A chunk's ground normal (its frame, up), None without one."""
    n = getattr(inv, "normal", None) if inv is not None and inv.ok else None
    if n is None:
        return None
    n = np.asarray(n, dtype=np.float64).reshape(3)
    return n if np.all(np.isfinite(n)) and np.linalg.norm(n) > 0.5 else None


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
        if self.config.attitude.measures and not exact:
            pairs, attitude, _ = correct_attitude(pairs, invs, lambda i: self._pivot(i, state, chunk_store),
                                                  lambda i: self._overlap(i, state, chunk_store, invs),
                                                  self.config.attitude)
            state.attitude_on = attitude.get("chosen") == "on"
        unc = self._edge_uncertainty(sol, fit, attitude)
        loop_out, loop_recs = global_loop_answers(loops, fit, pairs, exact, state, chunk_store, self.config, unc,
                                                  lambda k: _up(invs[k]) if k < len(invs) else None)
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

    def _edge_uncertainty(self, sol: GlobalSolution, fit: LoopFit | None, attitude: dict | None
                          ) -> EdgeUncertainty | None:
        """What a loop edge and the solved chain may disagree by in this run: in log scale the
        loops' noise level, at least the host pairs' noise and per-step bias together (a loop
        chunk is the same model at another time); in tilt the chunks' measured turns per seam
        (None without the attitude measurement: no tilt check)."""
        if fit is None:
            return None
        c = self.config
        host = math.hypot(float(sol.sigma_host or 0.0), float(sol.bias or 0.0))
        scale_sigma = max(float(fit.sigma_loop), host, 1e-6)
        tilt = None
        ev = (attitude or {}).get("evidence") or {}
        if ev.get("tau_deg") is not None and ev.get("mu_deg") is not None:
            tilt = math.radians(math.hypot(float(ev["tau_deg"]), float(ev["mu_deg"])))
        return EdgeUncertainty(scale_sigma=scale_sigma, tilt_per_seam=tilt,
                               tilt_floor=math.radians(c.loop_tilt_floor_deg), z_max=c.loop_check_z)

    def _overlap(self, i: int, state: RunState, chunk_store: Any, invs: Sequence[Invariants | None]) -> int:
        """The number of frames pair i's chunks share: measured this run, else the chunk
        store's overlap, else half of chunk i+1's frames."""
        n = state.overlaps.get(i)
        if n is None and chunk_store is not None:
            try:
                n = int(chunk_store.overlap(i).num_frames)
            except Exception:  # noqa: BLE001 - a chunk store without overlaps: half a chunk
                n = None
        if n is None:
            inv = invs[i + 1] if i + 1 < len(invs) else None
            prof = getattr(inv, "tilt_profile", None)
            n = max(1, prof.n_frames // 2) if prof is not None else 1
        state.overlaps[i] = int(n)
        return int(n)

    def _pair_transform(self, i: int, T: Sim3, sol: GlobalSolution, state: RunState, chunk_store: Any) -> Sim3:
        """Pair i with the solved scale, the host's rotation and its pivot kept in place."""
        pivot = self._pivot(i, state, chunk_store)
        R = inject_scale(T, float(sol.pair_scales[i]), pivot)
        if not R.is_finite():
            raise ValueError(f"pair {i}: non-finite transform")
        return R
