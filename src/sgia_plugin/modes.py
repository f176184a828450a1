"""The plugin's answers beyond the pairwise rule: the global solve (``mode = 'global'``,
``post_sequential_alignment``), the fixed-lag online solve (``mode = 'online'``) and the
loop edges (``post_loop_alignment``, every mode).

A mixin of :class:`sgia_plugin.plugin.SGIAPlugin`: it uses the plugin's state
(``config``, ``diagnostics``, ``chunk_invariants``, the pivots measured per pair and per loop
edge) and its ``invariants_for`` / ``_pivot`` / ``metric_scale``.  Never raises into the
host: every failure returns None (the host's transform) with a warning.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np

from chunk_adapters.core.hookspecs import hookimpl
from chunk_adapters.core.loop_edges import REJECT_LOOP, chain_between
from chunk_adapters.core.sim3 import Sim3
from sgia_plugin.geometry.invariants import Invariants
from sgia_plugin.solve.chain import settings_from_config, solve_chain
from sgia_plugin.solve.loop_gate import gate_loop, loop_pivot
from sgia_plugin.solve.online import FixedLagSolver
from sgia_plugin.solve.pairwise import decide_scale, inject_scale
from sgia_plugin.solve.with_loops import solve_with_loops

log = logging.getLogger("sgia_plugin.plugin")

__all__ = ["ModeHooks", "num_or_none"]


def num_or_none(v: Any) -> float | None:
    """``float(v)`` when finite, else None (JSON-friendly diagnostics)."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


_num = num_or_none


class ModeHooks:
    """The global, online and loop-edge hooks of ``SGIAPlugin``."""

    # ------------------------------------------------------------------ global / online
    def _invariant_row(self, inv: Invariants | None) -> tuple[np.ndarray, np.ndarray]:
        """(G,) log invariants (ground height; road width with ``global_use_width``) and
        their confidences of one chunk; NaN / 0 where unusable."""
        G = 2 if self.config.global_use_width else 1
        logs, confs = np.full(G, np.nan), np.zeros(G)
        if inv is not None and inv.ok and inv.g is not None and inv.g > 0 and math.isfinite(inv.g):
            logs[0], confs[0] = math.log(inv.g), float(np.clip(inv.conf_g, 0.0, 1.0))
            if G == 2 and inv.width_ok and inv.w is not None and inv.w > 0 and math.isfinite(inv.w):
                logs[1], confs[1] = math.log(inv.w), float(np.clip(inv.conf_w, 0.0, 1.0))
        return logs, np.where(confs > 0, confs, 0.0)

    def _kinds(self) -> tuple[str, ...]:
        return ("ground", "width") if self.config.global_use_width else ("ground",)

    def _online_pair(self, host: Sim3, pair_index: int, inv_a: Invariants, inv_b: Invariants,
                     record: dict[str, Any], sequential: Sim3 | None) -> Sim3 | None:
        """``mode = 'online'``: the pair's scale from the fixed-lag window solve (lag 0)."""
        if self._online_failed:
            return sequential
        try:
            if pair_index == 0:
                row0, conf0 = self._invariant_row(inv_a)
                self._online = FixedLagSolver(row0, conf0, window=self.config.online_window, lag=0,
                                              settings=settings_from_config(self.config))
            solver = self._online
            if solver is None or len(solver.lh) != pair_index:
                raise RuntimeError(f"pairs out of order (solver has {0 if solver is None else len(solver.lh)} "
                                   f"pairs, pair {pair_index} arrived)")
            if not (math.isfinite(host.s) and host.s > 0):
                raise ValueError(f"host scale {host.s!r}")
            row, conf = self._invariant_row(inv_b)
            t0 = time.perf_counter()
            solver.push(math.log(host.s), row, conf)
            ms = (time.perf_counter() - t0) * 1e3
            sol = solver.last
            if solver.exact[-1]:
                s_new, result = float(host.s), None
            else:
                s_new = math.exp(solver.y[-2] - solver.y[-1])
                c2 = self._pivots.get(pair_index)
                if c2 is None:
                    raise ValueError("no pivot for this pair")
                result = inject_scale(host, s_new, c2)
                if not (result.is_finite() and math.isfinite(s_new) and s_new > 0):
                    raise ValueError("non-finite online transform")
            record.update(source="online", s_final=float(s_new), reason=None, online_ms=ms,
                          online_status=None if sol is None else sol.status)
            if sol is not None and sol.status == "global":
                record.update(online_bias=_num(sol.bias), online_sigma_host=_num(sol.sigma_host),
                              online_sigma_invariant=_num(sol.sigma_invariant[0]),
                              online_weight_b=_num(sol.invariant_weights[-1, 0])
                              if math.isfinite(sol.invariant_residuals[-1, 0]) else None)
            self.global_diagnostics = {"mode": "online", "status": "ok", "window": self.config.online_window,
                                       "summary": None if sol is None else sol.summary(self._kinds()),
                                       "committed_log_scales": [float(v) for v in solver.y]}
            return result
        except Exception as exc:  # noqa: BLE001 - never raise into the host
            self._online_failed = True
            self._online = None
            log.warning("SGIA online solve failed at pair %d (%s: %s); per-pair results from here on", pair_index,
                        type(exc).__name__, exc)
            self.global_diagnostics = {"mode": "online", "status": f"fallback: {type(exc).__name__}: {exc}",
                                       "summary": None, "chunks": None}
            record["online_status"] = f"fallback: {type(exc).__name__}: {exc}"
            return sequential

    def post_sequential_alignment(self, pipeline: Any, alignments: Any, host_alignments: Any = None,
                                  chunk_store: Any = None, loop_edges: Any = (), ledger: Any = None) -> list[Sim3] | None:
        """``mode = 'global'``: every pair's scale (and every loop edge's) from one robust solve.

        Starts from ``host_alignments`` (the host's own transforms, handed over by the hook;
        ``alignments`` are not used: in global mode this plugin wrote no per-pair answer);
        invariants and pivots measured in ``post_irls_alignment`` / ``post_loop_alignment``,
        or read from ``chunk_store`` for a chunk or pair those hooks did not see.  Returns
        None (the host keeps its transforms, with a warning) when anything is missing or fails.

        Registered as a hook implementation only when the plugin is built with
        ``mode = 'global'`` (see ``__init__``): in the other modes SGIA leaves the hook to
        other plugins.  A direct call in another mode returns None.
        """
        if self.config.mode != "global":
            return None
        if ledger is not None and any(getattr(r, "host_fit", None) == "se3" for r in ledger.pair_list()):
            log.info("SGIA: SE(3) run (the host's scales are 1, not measured): the pairs keep the invariant "
                     "ratios of post_irls_alignment; no joint solve")
            return None
        t0 = time.perf_counter()
        try:
            if host_alignments is None:
                raise ValueError("the host's own transforms (host_alignments) were not handed over")
            result = self._global(list(host_alignments), chunk_store, list(loop_edges or ()), ledger)
            ms = (time.perf_counter() - t0) * 1e3
            if self.global_diagnostics is not None:
                self.global_diagnostics["hook_ms"] = ms
            log.info("SGIA global solve: %d pairs, %d loop edges, bias %.4g, %.1f ms", len(host_alignments),
                     len(loop_edges or ()), self.global_solution.bias if self.global_solution is not None
                     else float("nan"), ms)
            return result
        except Exception as exc:  # noqa: BLE001 - never raise into the host
            log.warning("SGIA global solve failed (%s: %s); keeping the host's transforms", type(exc).__name__, exc)
            self.global_solution = None
            self.global_diagnostics = {"mode": "global", "status": f"fallback: {type(exc).__name__}: {exc}",
                                       "summary": None, "chunks": None,
                                       "hook_ms": (time.perf_counter() - t0) * 1e3}
            return None

    def _chunk_invariants(self, k: int, chunk_store: Any) -> Invariants | None:
        inv = self.chunk_invariants.get(k)
        if inv is None and chunk_store is not None:
            inv = self.invariants_for(chunk_store.get(k), k)
        return inv

    def _pair_pivot(self, i: int, chunk_store: Any) -> np.ndarray:
        """Pair i's pivot: measured in ``post_irls_alignment``, else from the overlap the host
        aligned (``chunk_store.overlap(i)``)."""
        c2 = self._pivots.get(i)
        if c2 is not None:
            return c2
        if chunk_store is None:
            raise ValueError(f"pair {i}: no pivot (not seen by post_irls_alignment, no chunk_store)")
        c2 = self._pivot(chunk_store.get(i + 1), chunk_store.overlap(i))
        self._pivots[i] = c2
        return c2

    def _global(self, host: list, chunk_store: Any, loop_edges: list, ledger: Any = None) -> list | None:
        n_pairs = len(host)
        if n_pairs == 0:
            return None
        host = [T if isinstance(T, Sim3) else Sim3.from_tuple(T) for T in host]
        invs = [self._chunk_invariants(k, chunk_store) for k in range(n_pairs + 1)]
        rows = [self._invariant_row(inv) for inv in invs]
        log_inv = np.array([r[0] for r in rows])
        conf = np.array([r[1] for r in rows])
        s_host = np.array([T.s for T in host], dtype=np.float64)
        if not (np.all(np.isfinite(s_host)) and np.all(s_host > 0)):
            raise ValueError("non-finite or non-positive host scale")
        settings = settings_from_config(self.config)
        loops = [e for e in loop_edges if self.config.loop_edges]
        fit = None
        if loops:
            sol, fit = solve_with_loops(np.log(s_host), log_inv, conf, [e.chunk_a for e in loops],
                                        [e.chunk_b for e in loops], [math.log(e.host.s) for e in loops], settings)
        else:
            sol = solve_chain(np.log(s_host), log_inv, conf, settings)
        exact = sol.status.startswith("host chain")
        out: list[Sim3] = []
        for i, T in enumerate(host):
            if exact:
                out.append(T)
                continue
            R = inject_scale(T, float(sol.pair_scales[i]), self._pair_pivot(i, chunk_store))
            if not R.is_finite():
                raise ValueError(f"pair {i}: non-finite transform")
            out.append(R)
        loop_out: list[Sim3] = []
        loop_recs: list[dict[str, Any]] = []
        for l, e in enumerate(loops):
            w = float(fit.weights[l]) if fit is not None else 1.0
            rec: dict[str, Any] = {"loop": e.index, "a": e.chunk_a, "b": e.chunk_b, "s_host": e.host.s,
                                   "residual": _num(fit.residuals[l]) if fit is not None else None, "weight": w}
            pivot = self._loop_pivots.get(e.index)
            if pivot is None:
                pivot = np.asarray(chunk_store.get(e.chunk_b).cam_to_world)[:, :3, 3].mean(axis=0)
            fixed = e.host if exact else inject_scale(e.host, math.exp(float(fit.log_scales[l])), pivot)
            verdict = gate_loop(fixed, out, e.chunk_a, e.chunk_b, pivot, self.config.loop_max_rotation_deg,
                                self.config.loop_max_translation_ratio) if self.config.loop_gate and not exact else None
            if verdict is not None:
                rec.update(gate_rotation_deg=verdict.rotation_deg, gate_translation_ratio=verdict.translation_ratio)
            if w < 0.5 or (verdict is not None and not verdict.ok):
                why = f"scale overruled by the solve (weight {w:.3f})" if w < 0.5 else verdict.reason
                rec.update(source="rejected", reason=why, s_final=None)
                log.warning("SGIA loop edge %d (chunks %d, %d) rejected: %s", e.index, e.chunk_a, e.chunk_b, why)
                loop_out.append(REJECT_LOOP)
            else:
                rec.update(source="global", reason=None, s_final=fixed.s)
                loop_out.append(fixed)
            loop_recs.append(rec)
            if ledger is not None and e.index in ledger.loops:
                ledger.loops[e.index].details[self.plugin_key] = rec
        self.global_solution = sol
        kinds = self._kinds()
        chunks = sol.chunk_records(kinds)
        for k, rec in enumerate(chunks):
            inv = invs[k]
            rec["g"] = _num(inv.g) if inv is not None else None
            rec["conf_g"] = _num(inv.conf_g) if inv is not None else None
            rec["invariant_reason"] = None if inv is None else inv.reason
        self.global_diagnostics = {"mode": "global", "status": sol.status, "summary": sol.summary(kinds),
                                   "chunks": chunks, "loops": loop_recs,
                                   "sigma_loop": _num(fit.sigma_loop) if fit is not None else None}
        self.loop_diagnostics = loop_recs
        by_pair = {rec["pair"]: rec for rec in self.diagnostics if isinstance(rec, dict) and "pair" in rec}
        for i in range(n_pairs):
            rec = by_pair.get(i)
            if rec is None:
                continue
            s_new = float(out[i].s)
            rec.update(s_sequential=rec.get("s_pairwise", rec.get("s_final")), s_final=s_new, s_global=s_new,
                       mode="global", global_host_residual=_num(sol.host_residuals[i]),
                       global_host_weight=_num(sol.host_weights[i]), global_log_scale_b=_num(sol.log_scales[i + 1]),
                       global_ground_residual_b=chunks[i + 1].get("ground_residual"),
                       global_ground_weight_b=chunks[i + 1].get("ground_weight"),
                       global_bias=_num(sol.bias), global_status=sol.status)
        return out + loop_out

    # ------------------------------------------------------------------ loop edges
    @hookimpl
    def post_loop_alignment(self, pipeline: Any, loop_index: int, chunk_a_index: int, chunk_b_index: int,
                            alignment: Any, chunk_a: Any, chunk_b: Any, loop_chunk: Any, overlap_a: Any,
                            overlap_b: Any, sequential: Any, record: Any = None) -> Any:
        """A loop edge (b into a): SGIA's scale, then the gate against the chain (see
        :mod:`sgia_plugin.solve.loop_gate`); a rejected edge is answered ``REJECT_LOOP`` (dropped).
        Global mode only measures here (the solve answers)."""
        if not self.config.loop_edges:
            return None
        t0 = time.perf_counter()
        a, b = int(chunk_a_index), int(chunk_b_index)
        rec: dict[str, Any] = {"loop": int(loop_index), "a": a, "b": b, "s_host": None, "s_sgia": None,
                               "s_final": None, "source": "fallback:error", "reason": None}
        if record is not None:
            record.details[self.plugin_key] = rec
        result: Sim3 | None = None
        try:
            host = alignment if isinstance(alignment, Sim3) else Sim3.from_tuple(alignment)
            rec["s_host"] = rec["s_final"] = float(host.s)
            pivot = loop_pivot(overlap_b, chunk_b, self.config.pivot)
            if not np.all(np.isfinite(pivot)):
                raise ValueError("non-finite loop pivot")
            self._loop_pivots[int(loop_index)] = pivot
            inv_a = self.chunk_invariants.get(a) or self.invariants_for(chunk_a, a)
            inv_b = self.chunk_invariants.get(b) or self.invariants_for(chunk_b, b)
            rec.update(g_a=_num(inv_a.g), g_b=_num(inv_b.g))
            if self.config.mode == "global":
                rec.update(source="global (answered by post_sequential_alignment)")
            else:
                seq = [T if isinstance(T, Sim3) else Sim3.from_tuple(T) for T in sequential]
                if self.config.mode == "online":
                    s_new, source = chain_between(seq, a, b).s, "online (committed chain)"
                else:
                    decision = decide_scale(host, inv_a, inv_b, self.config)
                    s_new, source = (None, decision.source) if decision.fallback else (decision.s_final, "sgia")
                    rec.update(reason=decision.reason)
                fixed = host if s_new is None else inject_scale(host, float(s_new), pivot)
                rec.update(s_sgia=_num(s_new), source=source)
                if self.config.loop_gate and len(seq) >= max(a, b):
                    verdict = gate_loop(fixed, seq, a, b, pivot, self.config.loop_max_rotation_deg,
                                        self.config.loop_max_translation_ratio)
                    rec.update(gate_rotation_deg=verdict.rotation_deg,
                               gate_translation_ratio=verdict.translation_ratio)
                    if not verdict.ok:
                        rec.update(source="rejected", reason=verdict.reason, s_final=None, ms=0.0)
                        log.warning("SGIA loop edge %d (chunks %d, %d) rejected: %s", loop_index, a, b,
                                    verdict.reason)
                        rec["ms"] = (time.perf_counter() - t0) * 1e3
                        self.loop_diagnostics.append(rec)
                        return REJECT_LOOP
                result = None if fixed is host else fixed
                if result is not None and not result.is_finite():
                    raise ValueError("non-finite loop transform")
                rec["s_final"] = float(fixed.s)
        except Exception as exc:  # noqa: BLE001 - never raise into the host
            log.warning("SGIA loop edge %s failed (%s: %s); keeping the host's transform", loop_index,
                        type(exc).__name__, exc)
            result = None
            rec.update(source=f"fallback:error: {type(exc).__name__}: {exc}", s_final=rec["s_host"])
        rec["ms"] = (time.perf_counter() - t0) * 1e3
        self.loop_diagnostics.append(rec)
        return result

