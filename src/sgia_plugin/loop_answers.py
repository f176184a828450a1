"""SGIA's answers to loop edges (chunk b into chunk a): the scale, then the gate against the chain.

:class:`LoopEdgeAnswerer` answers ``post_loop_alignment`` in the sequential and online modes;
:func:`global_loop_answers` gives the global solve's answer to each edge.  A rejected edge
is answered ``REJECT_LOOP``.  The gate: :mod:`sgia_plugin.solve.loop_gate`.
"""

from __future__ import annotations

import logging
import math
from typing import Any, Callable, Sequence

import numpy as np

from chunk_adapters.core.loop_edges import REJECT_LOOP, chain_between
from chunk_adapters.core.sim3 import Sim3
from sgia_plugin.config import SGIAConfig
from sgia_plugin.geometry.invariants import Invariants
from sgia_plugin.run_state import RunState
from sgia_plugin.solve.loop_gate import EdgeUncertainty, GateResult, edge_check, edge_tilt, gate_loop
from sgia_plugin.solve.pairwise import decide_scale, inject_scale
from sgia_plugin.solve.solution import num_or_none
from sgia_plugin.solve.with_loops import LoopFit
from sgia_plugin.status import Decision

log = logging.getLogger("sgia_plugin.plugin")         # the plugin's logger, for every hook's messages

__all__ = ["LoopEdgeAnswerer", "global_loop_answers"]


def _gate(fixed: Sim3, chain: Sequence[Sim3], a: int, b: int, pivot: np.ndarray, config: SGIAConfig,
          rec: dict[str, Any]) -> GateResult:
    """The gate's verdict on the corrected edge ``fixed``, its numbers written into ``rec``."""
    verdict = gate_loop(fixed, chain, a, b, pivot, config.loop_max_rotation_deg, config.loop_max_translation_ratio)
    rec.update(gate_rotation_deg=verdict.rotation_deg, gate_translation_ratio=verdict.translation_ratio)
    return verdict


def _reject(rec: dict[str, Any], why: str) -> Any:
    rec.update(source=Decision.REJECTED, reason=why, s_final=None)
    log.warning("SGIA loop edge %d (chunks %d, %d) rejected: %s", rec["loop"], rec["a"], rec["b"], why)
    return REJECT_LOOP


class LoopEdgeAnswerer:
    """``mode = 'sequential'``: the edge gets the invariant ratio g_a / g_b (``decide_scale``);
    ``mode = 'online'``: the committed chain's scale between a and b.  Either way the
    rotation is the host's, the translation keeps the pivot, and the gate may reject it."""

    def __init__(self, config: SGIAConfig) -> None:
        self.config = config

    def answer(self, host: Sim3, a: int, b: int, pivot: np.ndarray, inv_a: Invariants, inv_b: Invariants,
               sequential: Sequence[Any], rec: dict[str, Any]) -> Any:
        """The answer to edge ``rec['loop']`` (``None``: the host's, a ``Sim3`` or
        ``REJECT_LOOP``); ``rec`` gains source, reason, s_sgia, s_final and the gate's numbers."""
        seq = [T if isinstance(T, Sim3) else Sim3.from_tuple(T) for T in sequential]
        if self.config.mode == "online":
            s_new, source = chain_between(seq, a, b).s, Decision.CHAIN
        else:
            decision = decide_scale(host, inv_a, inv_b, self.config)
            s_new, source = (None, decision.source) if decision.fallback else (decision.s_final, decision.source)
            rec.update(reason=decision.reason)
        fixed = host if s_new is None else inject_scale(host, float(s_new), pivot)
        rec.update(s_sgia=num_or_none(s_new), source=source)
        if self.config.loop_gate and len(seq) >= max(a, b):
            verdict = _gate(fixed, seq, a, b, pivot, self.config, rec)
            if not verdict.ok:
                return _reject(rec, verdict.reason)
        result = None if fixed is host else fixed
        if result is not None and not result.is_finite():
            raise ValueError("non-finite loop transform")
        rec["s_final"] = float(fixed.s)
        return result


def global_loop_answers(loops: Sequence[Any], fit: LoopFit | None, pairs: Sequence[Sim3], exact: bool,
                        state: RunState, chunk_store: Any, config: SGIAConfig,
                        uncertainty: EdgeUncertainty | None = None,
                        up: Callable[[int], np.ndarray | None] | None = None) -> tuple[list[Any], list[dict]]:
    """``(answers, records)`` of the global solve's loop edges (``LoopEdge`` s, b into a).

    An edge keeps the host's rotation, gets the solved scale ``exp(y_a - y_b)`` and keeps its
    pivot (measured in ``post_loop_alignment``, else chunk b's mean camera centre); it is
    rejected when the solve down-weighted it below 0.5, the gate fails against ``pairs``
    (the solved chain), or (with ``uncertainty`` and ``config.loop_gate``) its scale or its
    tilt against chunk a's up (``up(a)``) disagrees with the chain beyond
    ``uncertainty.z_max`` standard deviations (:func:`~sgia_plugin.solve.loop_gate.edge_check`).
    With ``exact`` (the solve kept the host's chain) the host's edge is kept.
    """
    answers: list[Any] = []
    records: list[dict] = []
    for l, e in enumerate(loops):
        w = float(fit.weights[l]) if fit is not None else 1.0
        rec: dict[str, Any] = {"loop": e.index, "a": e.chunk_a, "b": e.chunk_b, "s_host": e.host.s,
                               "residual": num_or_none(fit.residuals[l]) if fit is not None else None, "weight": w}
        pivot = state.loop_pivots.get(e.index)
        if pivot is None:
            pivot = np.asarray(chunk_store.get(e.chunk_b).cam_to_world)[:, :3, 3].mean(axis=0)
        fixed = e.host if exact else inject_scale(e.host, math.exp(float(fit.log_scales[l])), pivot)
        verdict = None
        if config.loop_gate and not exact:
            verdict = _gate(fixed, pairs, e.chunk_a, e.chunk_b, pivot, config, rec)
        disagree = None
        if config.loop_gate and not exact and uncertainty is not None and fit is not None:
            disagree = _check(e, fixed, fit, l, pairs, uncertainty, up, rec)
        if w < 0.5:
            answers.append(_reject(rec, f"scale overruled by the solve (weight {w:.3f})"))
        elif verdict is not None and not verdict.ok:
            answers.append(_reject(rec, verdict.reason))
        elif disagree is not None:
            answers.append(_reject(rec, disagree))
        else:
            rec.update(source=Decision.GLOBAL, reason=None, s_final=fixed.s)
            answers.append(fixed)
        records.append(rec)
    return answers, records


def _check(e: Any, fixed: Sim3, fit: LoopFit, l: int, pairs: Sequence[Sim3], unc: EdgeUncertainty,
           up: Callable[[int], np.ndarray | None] | None, rec: dict[str, Any]) -> str | None:
    """Edge ``e``'s scale and tilt against the chain, in standard deviations (into ``rec``);
    why it disagrees, or None."""
    u = up(e.chunk_a) if up is not None else None
    tilt = None
    if u is not None and len(pairs) >= max(e.chunk_a, e.chunk_b):
        tilt = edge_tilt(fixed, chain_between(list(pairs), e.chunk_a, e.chunk_b), u)
    z_s, z_t, why = edge_check(float(fit.residuals[l]), float(fit.leverage[l]), tilt, e.chunk_a, e.chunk_b, unc)
    rec.update(check_scale_z=num_or_none(z_s), check_tilt_deg=None if tilt is None else math.degrees(tilt),
               check_tilt_z=num_or_none(z_t) if z_t is not None else None)
    return why
