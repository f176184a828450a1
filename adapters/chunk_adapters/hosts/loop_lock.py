"""The seam around a host's loop optimiser: the scale-locked loop pose graph.

Every host keeps its loop optimiser in ``self.loop_optimizer`` (VGGT-Long's and DA3-Streaming's
``Sim3LoopOptimizer(config)`` from ``loop_utils/sim3loop.py``, SwiftVGGT's
``Sim3LoopOptimizer(args)`` from ``utils/loop_optimizer.py``, the in-tree loops'
:class:`chunk_adapters.align.posegraph.Sim3LoopOptimizer`) and calls
``self.loop_optimizer.optimize(sim3_list, loop_sim3_list)`` once per run.  While an adapter is
installed that attribute is a :class:`LoopOptimizerSeam`: every other attribute (the host's
``sequential_to_absolute_poses``, its config) is the original object's; ``optimize`` first
asks the plugins ``loop_optimizer_locks``.  No answer: the host's own ``optimize`` runs with
the host's arguments, unchanged.  An answer (:class:`~chunk_adapters.core.loop_locks.LoopLocks`):
:func:`~chunk_adapters.align.posegraph.optimize_pose_graph` with the scales (and roll / pitch)
held, on the same transforms; if that fails on the data, the host's ``optimize`` runs and a
warning says why.  The choice goes to ``ledger.loop_graph``.  ``uninstall`` puts the host's
own object back (the same object).
"""

from __future__ import annotations

import logging
import time
from typing import Any, Sequence

import numpy as np

from chunk_adapters.align.posegraph import edge_residuals, optimize_pose_graph
from chunk_adapters.core.guards import validator
from chunk_adapters.core.loop_edges import LoopEdge, parse_host_loop_entry
from chunk_adapters.core.loop_locks import LoopLocks, loop_locks_problem
from chunk_adapters.core.sim3 import Sim3

log = logging.getLogger(__name__)

__all__ = ["LoopOptimizerSeam", "install_loop_seam", "LOCKED_MAX_ITERATIONS"]

#: Levenberg-Marquardt iterations of the locked solve (the in-tree optimiser's default).
LOCKED_MAX_ITERATIONS = 50

_valid_locks = validator(loop_locks_problem)


def _loop_rms(sequential: Sequence, loops: Sequence) -> tuple[float, float]:
    """RMS over the loop edges of the rotation (degrees) and translation (chunk units) residuals."""
    r = edge_residuals(sequential, loops)[len(sequential):]
    rot = np.degrees(np.linalg.norm(r[:, :3], axis=1))
    tr = np.linalg.norm(r[:, 3:6], axis=1)
    return float(np.sqrt(np.mean(rot ** 2))), float(np.sqrt(np.mean(tr ** 2)))


class LoopOptimizerSeam:
    """Stands in for a host's ``loop_optimizer`` while an adapter is installed.

    :param original: the host's loop optimiser object (kept, restored on uninstall).
    :param adapter: the host adapter (its attachment, ledger and pipeline).
    """

    def __init__(self, original: Any, adapter: Any) -> None:
        vars(self)["_original"] = original
        vars(self)["_adapter"] = adapter
        #: the last locked solve's :class:`~chunk_adapters.align.posegraph.PoseGraphResult`, or None
        self.locked_result = None

    def __getattr__(self, name: str) -> Any:       # everything else is the host's
        try:
            original = vars(self)["_original"]
        except KeyError:
            raise AttributeError(name) from None
        return getattr(original, name)

    @property
    def original(self) -> Any:
        """The host's own loop optimiser object."""
        return vars(self)["_original"]

    def optimize(self, sequential_transforms: Any, loop_constraints: Any, *args: Any, **kwargs: Any) -> Any:
        """The host's call: ``(sim3_list, loop_sim3_list)`` (entry i: chunk i+1 into chunk i; loop
        entries ``(a, b, (s, R, t))``, a into b) -> the optimised sequential transforms."""
        ad = self._adapter
        ledger = ad.ledger
        self.locked_result = None
        plan = None
        if len(loop_constraints):
            plan = ad.shielded("loop_optimizer_locks", None, self._ask, sequential_transforms, loop_constraints)
        if plan is None:
            ledger.record_loop_graph("host", [], reason="no plugin holds a degree of freedom",
                                     edges=len(loop_constraints))
            return self.original.optimize(sequential_transforms, loop_constraints, *args, **kwargs)
        locks, by = plan
        t0 = time.perf_counter()
        try:
            seq = [tuple(x) for x in sequential_transforms]
            loops = [tuple(x) for x in loop_constraints]
            before = _loop_rms(seq, loops)
            result = optimize_pose_graph(seq, loops, max_nfev=LOCKED_MAX_ITERATIONS, hold=locks.hold, up=locks.up)
            out = [Sim3.from_tuple(x).as_tuple() for x in result.sequential]   # raises on a non-finite result
            if not np.isfinite(result.cost):
                raise FloatingPointError("non-finite cost")
            after = _loop_rms(out, loops)
        except Exception as exc:  # noqa: BLE001 - a data failure: the host's own optimiser
            log.warning("%s loop closure: the scale-locked pose graph failed (%s: %s); running the host's own "
                        "optimiser", ad.host_name, type(exc).__name__, exc)
            ledger.record_fallback("loop_optimizer_locks", None, f"locked solve: {exc}", plugin=by)
            ledger.record_loop_graph("fallback", [], by=by, reason=f"locked solve failed: {type(exc).__name__}: {exc}",
                                     edges=len(loop_constraints))
            return self.original.optimize(sequential_transforms, loop_constraints, *args, **kwargs)
        self.locked_result = result
        ms = (time.perf_counter() - t0) * 1e3
        ledger.record_loop_graph("locked", locks.held, by=by, reason=locks.reason, edges=len(loops),
                                 cost0=result.cost0, cost=result.cost, iterations_nfev=result.nfev, ms=ms,
                                 loop_rotation_deg_before=before[0], loop_rotation_deg_after=after[0],
                                 loop_translation_before=before[1], loop_translation_after=after[1])
        log.info("%s loop closure: pose graph with %s held (asked by %s), %d edges, loop residual %.3g deg / %.3g "
                 "-> %.3g deg / %.3g", ad.host_name, "+".join(locks.held), by, len(loops), before[0], before[1],
                 after[0], after[1])
        return out

    def _ask(self, sequential_transforms: Any, loop_constraints: Any) -> tuple[LoopLocks, str | None] | None:
        ad = self._adapter
        if not ad.att.pm.hook.loop_optimizer_locks.get_hookimpls():
            return None
        seq = [Sim3.from_tuple(x) for x in sequential_transforms]
        edges = []
        for k, entry in enumerate(loop_constraints):
            a, b, T = parse_host_loop_entry(entry)
            edges.append(LoopEdge(index=k, chunk_a=a, chunk_b=b, host=T, alignment=T))
        result, by = ad.att.answer("loop_optimizer_locks", None, validate=_valid_locks, pipeline=ad.pipeline,
                                   sequential=seq, loop_edges=edges, ledger=ad.ledger)
        return None if result is None else (result, by)


def install_loop_seam(adapter: Any, saved: dict[str, Any]) -> None:
    """Put a :class:`LoopOptimizerSeam` around the pipeline's ``loop_optimizer`` instance
    attribute (the original goes to ``saved['loop_optimizer']``, which the adapter's uninstall
    sets back); nothing when the host has none."""
    p = adapter.pipeline
    opt = vars(p).get("loop_optimizer")
    if opt is None or isinstance(opt, LoopOptimizerSeam) or not callable(getattr(opt, "optimize", None)):
        return
    saved["loop_optimizer"] = opt
    p.loop_optimizer = LoopOptimizerSeam(opt, adapter)
