"""A chunk's invariants as the scale solves take them: (G,) log values and confidences."""

from __future__ import annotations

import math

import numpy as np

from sgia_plugin.geometry.invariants import Invariants

__all__ = ["invariant_kinds", "invariant_row"]


def invariant_kinds(use_width: bool) -> tuple[str, ...]:
    """Names of the solves' invariant columns: ground height, and road width with ``use_width``."""
    return ("ground", "width") if use_width else ("ground",)


def invariant_row(inv: Invariants | None, use_width: bool) -> tuple[np.ndarray, np.ndarray]:
    """``(logs (G,), confidences (G,))`` of one chunk: log g (log chunk units) and, with
    ``use_width``, log w; NaN / 0 where unusable."""
    G = len(invariant_kinds(use_width))
    logs, confs = np.full(G, np.nan), np.zeros(G)
    if inv is not None and inv.ok and inv.g is not None and inv.g > 0 and math.isfinite(inv.g):
        logs[0], confs[0] = math.log(inv.g), float(np.clip(inv.conf_g, 0.0, 1.0))
        if G == 2 and inv.width_ok and inv.w is not None and inv.w > 0 and math.isfinite(inv.w):
            logs[1], confs[1] = math.log(inv.w), float(np.clip(inv.conf_w, 0.0, 1.0))
    return logs, np.where(confs > 0, confs, 0.0)
