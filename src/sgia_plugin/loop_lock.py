"""SGIA's answer to ``loop_optimizer_locks``: hold the chunk scales in the host's loop pose graph
once SGIA has fixed them (docs/sgia.md, "Loop closure").

The host's Sim(3) pose graph gives every edge unit weight and frees every chunk's scale, so a
loop edge re-opens the scales SGIA anchored on the ground.  When the scales are SGIA's, the
graph should move only rotations and translations (SE(3)); with the attitude anchored
(``config.attitude.enabled``) roll and pitch are held too and the
graph turns each chunk about the world's up axis only (4-DoF, as VINS-Mono's pose graph).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from chunk_adapters.core.loop_locks import LoopLocks
from chunk_adapters.core.sim3 import Sim3, accumulate
from sgia_plugin.config import SGIAConfig
from sgia_plugin.geometry.invariants import Invariants
from sgia_plugin.solve.solution import GlobalSolution
from sgia_plugin.status import Decision, SolveStatus

__all__ = ["attitude_enabled", "decide_locks", "world_up"]


def attitude_enabled(config: SGIAConfig) -> bool:
    """Whether SGIA anchors the attitude (``config.attitude.enabled``)."""
    return bool(config.attitude.enabled)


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


def decide_locks(config: SGIAConfig, sequential: Sequence[Any], diagnostics: Sequence[dict],
                 global_solution: GlobalSolution | None, invariants: dict[int, Invariants]
                 ) -> tuple[LoopLocks | None, str]:
    """``(locks, why)``: the degrees of freedom to hold (None: the host's own optimiser) and why
    (the answer's ``reason``, or why SGIA leaves the host's graph)."""
    if not config.loop_lock:
        return None, "loop_lock is off"
    seq = [T if isinstance(T, Sim3) else Sim3.from_tuple(T) for T in sequential]
    why = _scales_fixed(config, diagnostics, global_solution, len(seq))
    if why is not None:
        return None, f"scales not fixed by SGIA: {why}"
    mode = "global solve" if config.mode == "global" else f"{config.mode} mode, every pair"
    locks = LoopLocks(scale=True, reason=f"scales fixed by SGIA ({mode})")
    if attitude_enabled(config):
        up = world_up(seq, invariants)
        if up is None:
            locks = LoopLocks(scale=True, reason=f"{locks.reason}; attitude not held: no ground normal")
        else:
            locks = LoopLocks(scale=True, attitude=True, up=tuple(float(x) for x in up),
                              reason=f"{locks.reason}; attitude anchored")
    return locks, locks.reason
