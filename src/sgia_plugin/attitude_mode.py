"""Attitude anchoring in the global answer: the pairs' pitch and roll corrected from the ground normals.

Runs inside :class:`~sgia_plugin.global_mode.GlobalMode` after the scale solve, on its pair
transforms (chunk i+1 into chunk i, each chunk's own units): the chunks' ground normals
(``Invariants.normal``, chunk frame, pointing up) and the pairs' rotations go to
:func:`~sgia_plugin.solve.attitude.solve_attitude`; the corrected rotations are applied about
each pair's pivot (:mod:`sgia_plugin.pivots`).  A failed or implausible solve leaves the
scale solve's transforms, with a warning and the reason in the diagnostics.
"""

from __future__ import annotations

import logging
import time
from typing import Any, Callable, Sequence

import numpy as np

from chunk_adapters.core.sim3 import Sim3
from sgia_plugin.geometry.invariants import Invariants
from sgia_plugin.solve.attitude import AttitudeSolution, apply_attitude, solve_attitude
from sgia_plugin.solve.attitude_settings import AttitudeSettings

log = logging.getLogger(__name__)

__all__ = ["correct_attitude"]


def _normal(inv: Invariants | None, settings: AttitudeSettings) -> tuple[np.ndarray | None, float]:
    if inv is None or not inv.ok or inv.normal is None or inv.conf_g < settings.min_ground_conf:
        return None, 0.0
    n = np.asarray(inv.normal, dtype=np.float64)
    return (n, float(inv.conf_g)) if np.all(np.isfinite(n)) and np.linalg.norm(n) > 0.5 else (None, 0.0)


def correct_attitude(pairs: Sequence[Sim3], invs: Sequence[Invariants | None],
                     pivot: Callable[[int], np.ndarray], settings: AttitudeSettings
                     ) -> tuple[list[Sim3], dict[str, Any], AttitudeSolution | None]:
    """The pairs with the solved attitude, the JSON-ready diagnostics and the solution.

    :param pairs: the scale solve's pair transforms (chunk i+1 -> chunk i).
    :param invs: every chunk's invariants (None where none were measured).
    :param pivot: ``pivot(i)`` (3,) pair i's pivot, a point of chunk i+1 (its units).
    :return: (pairs, diagnostics, solution): on a failure the input pairs, ``status``
        'fallback' with the ``reason``, and None.  Never raises.
    """
    t0 = time.perf_counter()
    diag: dict[str, Any] = {"enabled": True, "status": "fallback", "reason": None}
    try:
        got = [_normal(inv, settings) for inv in invs]
        sol = solve_attitude([T.R for T in pairs], [g[0] for g in got], [g[1] for g in got], settings)
        biggest = sol.max_correction_deg()
        if not biggest <= settings.max_correction_deg:
            raise ValueError(f"largest chunk correction {biggest:.3g} deg exceeds max_correction_deg "
                             f"({settings.max_correction_deg} deg)")
        out = apply_attitude(list(pairs), sol.corrections, [pivot(i) for i in range(len(pairs))])
        if not all(T.is_finite() for T in out):
            raise ValueError("non-finite corrected transform")
    except Exception as exc:  # noqa: BLE001 - the scale solve's answer stands
        diag["reason"] = f"{type(exc).__name__}: {exc}"
        diag["ms"] = (time.perf_counter() - t0) * 1e3
        log.warning("SGIA attitude: keeping the scale solve's rotations (%s)", diag["reason"])
        return list(pairs), diag, None
    diag.update(status="solved", summary=sol.summary(), chunks=sol.chunk_records(),
                ms=(time.perf_counter() - t0) * 1e3)
    log.info("SGIA attitude: %d chunks (%d normals), bias %s deg per seam, largest correction %.3g deg",
             len(invs), sol.n_normals, np.round(sol.bias_deg, 4).tolist(), diag["summary"]["max_correction_deg"])
    return out, diag, sol
