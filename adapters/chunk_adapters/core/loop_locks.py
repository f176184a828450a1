"""What a plugin may hold fixed in the host's loop pose graph (``loop_optimizer_locks``).

A plugin that has fixed the chunk scales (SGIA) answers :class:`LoopLocks`; the adapter then
runs the loop pose graph over SE(3) with every chunk's scale held (or over 4-DoF, yaw and
x, y, z, with roll and pitch held too) instead of the host's Sim(3) optimiser
(:mod:`chunk_adapters.hosts.loop_lock`, :func:`chunk_adapters.align.posegraph.optimize_pose_graph`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

__all__ = ["LoopLocks", "loop_locks_problem"]


@dataclass(frozen=True)
class LoopLocks:
    """The degrees of freedom the loop pose graph holds.

    Attributes:
        scale: every chunk's absolute scale is held (always True in an answer: an answer that
            holds nothing is None, the host's optimiser).
        attitude: roll and pitch are held too (a turn about ``up`` only per chunk: 4-DoF).
        up: the world's up direction in chunk 0's frame (unit or not), needed with ``attitude``.
        reason: why (for the ledger and realign's report).
    """

    scale: bool = True
    attitude: bool = False
    up: tuple[float, float, float] | None = None
    reason: str = ""

    @property
    def hold(self) -> str:
        """The pose graph's ``hold``: 'scale' or 'scale+attitude'."""
        return "scale+attitude" if self.attitude else "scale"

    @property
    def held(self) -> list[str]:
        """The held degrees of freedom, by name."""
        return ["scale", "roll", "pitch"] if self.attitude else ["scale"]


def loop_locks_problem(value: Any) -> str | None:
    """Why ``value`` is not a usable ``loop_optimizer_locks`` answer, or None when it is."""
    if not isinstance(value, LoopLocks):
        return f"expected a LoopLocks, got {type(value).__name__}"
    if value.scale is not True:
        return "LoopLocks.scale must be True (answer None to keep the host's optimiser)"
    if value.attitude:
        try:
            up = [float(x) for x in value.up]  # type: ignore[union-attr]
        except (TypeError, ValueError):
            return f"LoopLocks.up must be 3 numbers with attitude held, got {value.up!r}"
        if len(up) != 3 or not all(math.isfinite(x) for x in up) or math.hypot(*up) < 1e-12:
            return f"LoopLocks.up must be a finite non-zero 3-vector, got {value.up!r}"
    return None
