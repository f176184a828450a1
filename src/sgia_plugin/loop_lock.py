"""SGIA's answer to ``loop_optimizer_locks``: hold the chunk scales in the host's loop pose graph
once SGIA has fixed them (docs/sgia.md, "Loop closure").

The host's Sim(3) pose graph gives every edge unit weight and frees every chunk's scale, so a
loop edge re-opens the scales SGIA anchored on the ground.  When the scales are SGIA's, the
graph should move only rotations and translations (SE(3)).  ``loop_lock='auto'`` (the
default) holds them only when the run's loop edges agree with SGIA's scales; with
``loop_lock=True`` and the attitude corrected in the run, roll and pitch are held too and the
graph turns each chunk about the world's up axis only (4-DoF, as VINS-Mono's pose graph).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from chunk_adapters.core.loop_locks import LoopLocks
from chunk_adapters.core.sim3 import Sim3, accumulate
from sgia_plugin.config import SGIAConfig
from sgia_plugin.geometry.invariants import Invariants
from sgia_plugin.solve.loop_gate import chi2_quantile
from sgia_plugin.solve.solution import GlobalSolution
from sgia_plugin.status import Decision, SolveStatus

__all__ = ["attitude_enabled", "decide_locks", "world_up"]


def attitude_enabled(config: SGIAConfig, attitude_on: bool = False) -> bool:
    """Whether the locked graph holds roll and pitch too: only with ``loop_lock=True`` and the
    attitude corrected in this run (``attitude_on``)."""
    return config.loop_lock is True and bool(attitude_on) and config.attitude.enabled is not False


def _scales_fixed(config: SGIAConfig, diagnostics: Sequence[dict], global_solution: GlobalSolution | None,
                  n_pairs: int) -> str | None:
    """None when SGIA's scales are the ones the host holds; else why not."""
    if config.mode == "global":
        if global_solution is None:
            return "the global solve did not answer"
        if global_solution.status is not SolveStatus.GLOBAL:
            return f"the global solve kept the host's chain ({global_solution.status})"
        return None
    last = {rec["pair"]: rec for rec in diagnostics if isinstance(rec, dict) and "pair" in rec}
    if len(last) < n_pairs or n_pairs == 0:
        return f"SGIA saw {len(last)} of {n_pairs} pairs"
    kept = [i for i, rec in sorted(last.items()) if Decision(rec["source"]).kept_host or "s_reported" in rec]
    if kept:
        return f"{len(kept)} of {n_pairs} pairs keep the host's scale (first: pair {kept[0]})"
    return None


def world_up(sequential: Sequence[Sim3], invariants: dict[int, Invariants]) -> np.ndarray | None:
    """The world's up direction in chunk 0's frame: the ground normal (oriented towards the
    cameras) of the first chunk that has one, turned into chunk 0's frame by the chain; None
    when no chunk has a ground normal."""
    chain = [Sim3()] + accumulate(list(sequential))
    for k in sorted(invariants):
        n = getattr(invariants[k], "normal", None)
        if n is None or k >= len(chain):
            continue
        n = np.asarray(n, dtype=np.float64).reshape(3)
        if np.all(np.isfinite(n)) and np.linalg.norm(n) > 0:
            up = chain[k].R @ n
            return up / np.linalg.norm(up)
    return None


def _edges_agree(loop_records: Sequence[dict]) -> tuple[bool | None, dict | None, str]:
    """Whether the kept loop edges agree with the chain in scale: ``sum z^2`` over their scale
    checks against the chi-square 99 % quantile (``None``: no edge was checked)."""
    z = [float(r["check_scale_z"]) for r in loop_records
         if isinstance(r, dict) and r.get("check_scale_z") is not None and Decision(r.get("source")) is not
         Decision.REJECTED]
    if not z:
        return None, None, "no loop edge's scale was checked against the chain"
    chi2 = float(np.sum(np.square(z)))
    limit = chi2_quantile(0.99, len(z))
    evidence = {"chi2": chi2, "df": len(z), "limit_99": limit, "max_abs_z": float(np.max(np.abs(z)))}
    agree = chi2 <= limit
    text = (f"{len(z)} kept loop edge(s) {'agree' if agree else 'disagree'} with SGIA's scales (chi2 {chi2:.1f} "
            f"{'<=' if agree else '>'} {limit:.1f}, the 99 % quantile)")
    return agree, evidence, text


def decide_locks(config: SGIAConfig, sequential: Sequence[Any], diagnostics: Sequence[dict],
                 global_solution: GlobalSolution | None, invariants: dict[int, Invariants],
                 loop_records: Sequence[dict] = (), attitude_on: bool = False
                 ) -> tuple[LoopLocks | None, str, dict | None]:
    """``(locks, why, evidence)``: the degrees of freedom to hold (None: the host's own
    optimiser), why (the answer's ``reason``, or why SGIA leaves the host's graph), and for
    ``loop_lock='auto'`` the scale check's numbers (:func:`_edges_agree`).

    ``loop_lock``: False never holds; True holds the scales whenever SGIA fixed them (and roll
    and pitch when the attitude was corrected this run); 'auto' holds the scales when SGIA
    fixed them and the kept loop edges agree with them (the edges' scale residuals against
    the solved chain within their uncertainty: chi-square at 99 %); edges that disagree say
    the chain's scale is off where the loops are, and the host's Sim(3) graph then runs.
    """
    if config.loop_lock is False:
        return None, "loop_lock is off", None
    seq = [T if isinstance(T, Sim3) else Sim3.from_tuple(T) for T in sequential]
    why = _scales_fixed(config, diagnostics, global_solution, len(seq))
    if why is not None:
        return None, f"scales not fixed by SGIA: {why}", None
    mode = "global solve" if config.mode == "global" else f"{config.mode} mode, every pair"
    evidence = None
    reason = f"scales fixed by SGIA ({mode})"
    if config.loop_lock == "auto":
        agree, evidence, text = _edges_agree(loop_records)
        if agree is False:
            return None, f"auto: {text}: the host's Sim(3) graph", evidence
        reason = f"auto: {reason}; {text}"
    locks = LoopLocks(scale=True, reason=reason)
    if attitude_enabled(config, attitude_on):
        up = world_up(seq, invariants)
        if up is None:
            locks = LoopLocks(scale=True, reason=f"{locks.reason}; attitude not held: no ground normal")
        else:
            locks = LoopLocks(scale=True, attitude=True, up=tuple(float(x) for x in up),
                              reason=f"{locks.reason}; attitude anchored")
    return locks, locks.reason, evidence
