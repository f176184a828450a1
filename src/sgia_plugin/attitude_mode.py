"""Attitude anchoring in the global answer: the pitch each chunk turns by inside itself, taken out of the chain.

Runs inside :class:`~sgia_plugin.global_mode.GlobalMode` after the scale solve, on its pair
transforms (chunk i+1 into chunk i, each chunk's own units): every chunk's pitch profile
(``Invariants.tilt_profile``) gives its turn between the frames it shares with its
neighbours (``overlap(i)``: the frames pair i's chunks share); the turns go to
:func:`~sgia_plugin.solve.attitude.solve_attitude`; with ``enabled = 'auto'`` the corrections
are applied only when the solve's evidence says the chunks turn systematically (p below
``auto_p``).  The
corrected rotations are applied about each pair's pivot (:mod:`sgia_plugin.pivots`).  A
failed or implausible solve leaves the scale solve's transforms, with a warning and the
reason in the diagnostics.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from chunk_adapters.core.sim3 import Sim3
from sgia_plugin.geometry.invariants import Invariants
from sgia_plugin.geometry.tilt_profile import pooled_offset
from sgia_plugin.solve.attitude import AttitudeSolution, apply_attitude, solve_attitude
from sgia_plugin.solve.attitude_settings import AttitudeSettings

log = logging.getLogger(__name__)

__all__ = ["correct_attitude", "chunk_turns", "ChunkTurns"]

_X = np.array([1.0, 0.0, 0.0])


@dataclass(frozen=True)
class ChunkTurns:
    """What the chunks measured: ``turns`` (n entries ``(d, se)``, radians, or None), their
    pitch ``axes`` (chunk frames), ``sensitivity`` (d turn / d offset), the run's pooled
    road-against-path tilt ``offset`` (radians, None without profiles) and its variance."""

    turns: list
    axes: list
    sensitivity: list
    offset: float | None
    offset_var: float


def chunk_turns(invs: Sequence[Invariants | None], overlap: Callable[[int], int]) -> ChunkTurns:
    """Each chunk's measured turn ``(d, se)`` (radians) between its leading overlap (shared
    with chunk k-1) and its trailing one (shared with chunk k+1; the first and last chunks
    use their one overlap for both ends), read at the run's pooled road-against-path tilt."""
    n = len(invs)
    profiles = [getattr(inv, "tilt_profile", None) if inv is not None and inv.ok else None for inv in invs]
    pooled = pooled_offset([p for p in profiles if p is not None])
    offset = None if pooled is None else pooled[0]
    turns: list[tuple[float, float] | None] = []
    axes: list[np.ndarray] = []
    beta: list[float] = []
    for k, prof in enumerate(profiles):
        if prof is None or n < 2:
            turns.append(None)
            axes.append(_X if prof is None else prof.axis)
            beta.append(0.0)
            continue
        lead = overlap(k - 1) if k > 0 else overlap(0)
        trail = overlap(k) if k < n - 1 else overlap(n - 2)
        turns.append(prof.change(lead, trail, offset))
        axes.append(prof.axis)
        beta.append(prof.offset_sensitivity(lead, trail))
    return ChunkTurns(turns, axes, beta, offset, 0.0 if pooled is None else pooled[1])


def _decide(settings: AttitudeSettings, sol: AttitudeSolution) -> tuple[bool, str]:
    """(apply, why) for the setting and the solve's evidence."""
    e = (f"the chunks turn by {math.degrees(sol.mu):+.3f} +- {math.degrees(sol.mu_se):.3f} deg each "
         f"(systematic; {math.degrees(sol.mu_applied):+.3f} applied), random spread {math.degrees(sol.tau):.3f} deg "
         f"(LR {sol.lr:.1f}), {sol.n_used} of {sol.n_measured} measured chunks")
    p = sol.p_systematic
    if settings.enabled is True:
        return True, f"forced on (p {p:.2g}; {e})"
    if p < settings.auto_p:
        return True, f"auto: on, the chunks turn systematically (p {p:.2g} < {settings.auto_p:g}; {e})"
    return False, f"auto: off, no evidence of a systematic turn (p {p:.2g} >= {settings.auto_p:g}; {e})"


def correct_attitude(pairs: Sequence[Sim3], invs: Sequence[Invariants | None], pivot: Callable[[int], np.ndarray],
                     overlap: Callable[[int], int], settings: AttitudeSettings
                     ) -> tuple[list[Sim3], dict[str, Any], AttitudeSolution | None]:
    """The pairs with the chunks' pitch turns taken out (when on), the JSON-ready diagnostics
    and the solution.

    :param pairs: the scale solve's pair transforms (chunk i+1 -> chunk i).
    :param invs: every chunk's invariants (None where none were measured).
    :param pivot: ``pivot(i)`` (3,) pair i's pivot, a point of chunk i+1 (its units).
    :param overlap: ``overlap(i)`` the number of frames pair i's chunks share.
    :return: (pairs, diagnostics, solution).  ``diagnostics``: ``setting`` (True or 'auto'),
        ``chosen`` ('on' / 'off'), ``reason`` (why, with the evidence), ``evidence`` (LR,
        p-value, the turn distribution), ``status`` ('solved': applied; 'measured': measured,
        not applied; 'fallback': failed, nothing applied), per-chunk records.  On a failure the
        input pairs and None.  Never raises.
    """
    t0 = time.perf_counter()
    diag: dict[str, Any] = {"enabled": settings.enabled, "setting": settings.enabled, "chosen": "off",
                            "status": "fallback", "reason": None, "evidence": None}
    sol = None
    try:
        ct = chunk_turns(invs, overlap)
        axes = ct.axes
        sol = solve_attitude(ct.turns, settings, ct.sensitivity, ct.offset_var)
        diag["evidence"] = {"path_tilt_deg": None if ct.offset is None else math.degrees(ct.offset),
                            "path_tilt_se_deg": math.degrees(math.sqrt(ct.offset_var)),
                            "p_systematic": sol.p_systematic, "lr": sol.lr, "p_value": sol.p_value, "auto_p": settings.auto_p,
                            "mu_deg": math.degrees(sol.mu), "mu_se_deg": math.degrees(sol.mu_se),
                            "tau_deg": math.degrees(sol.tau), "n_measured": sol.n_measured, "n_used": sol.n_used}
        diag.update(summary=sol.summary(), chunks=sol.chunk_records())
        on, why = _decide(settings, sol)
        diag["reason"] = why
        if not on:
            diag.update(status="measured", ms=(time.perf_counter() - t0) * 1e3)
            log.info("SGIA attitude: %s", why)
            return list(pairs), diag, sol
        biggest = sol.max_correction_deg()
        if not biggest <= settings.max_correction_deg:
            raise ValueError(f"a chunk's correction of {biggest:.3g} deg exceeds max_correction_deg "
                             f"({settings.max_correction_deg} deg)")
        out = apply_attitude(list(pairs), sol.corrections, axes, [pivot(i) for i in range(len(pairs))])
        if not all(T.is_finite() for T in out):
            raise ValueError("non-finite corrected transform")
    except Exception as exc:  # noqa: BLE001 - the scale solve's answer stands
        diag.update(status="fallback", chosen="off", ms=(time.perf_counter() - t0) * 1e3)
        diag["reason"] = f"{type(exc).__name__}: {exc}"
        level = logging.INFO if isinstance(exc, ValueError) and "measured turn" in str(exc) else logging.WARNING
        log.log(level, "SGIA attitude: keeping the scale solve's rotations (%s)", diag["reason"])
        return list(pairs), diag, None
    diag.update(status="solved", chosen="on", ms=(time.perf_counter() - t0) * 1e3)
    log.info("SGIA attitude: %s; largest chunk correction %.3g deg", why, sol.max_correction_deg())
    return out, diag, sol
