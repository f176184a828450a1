"""What the plugin measured during one run of the host (a run starts at pair 0)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["RunState"]


@dataclass
class RunState:
    """Per-run measurements, in each chunk's own units.

    Attributes:
        scales: pair i -> the scale handed back for it (in global mode the pairwise rule's
            scale; the bridge rule chains them).
        pivots: pair i -> (3,) its pivot, a point of chunk i+1 (``config.pivot``), for the
            global and online solves.
        loop_pivots: loop index -> (3,) the loop edge's pivot, a point of its chunk b.
        overlaps: pair i -> the number of frames its two chunks share (the attitude solve's
            leading and trailing frames of each chunk).
        attitude_on: whether the global answer of this run corrected the attitude.
    """

    scales: dict[int, float] = field(default_factory=dict)
    pivots: dict[int, np.ndarray] = field(default_factory=dict)
    loop_pivots: dict[int, np.ndarray] = field(default_factory=dict)
    overlaps: dict[int, int] = field(default_factory=dict)
    attitude_on: bool = False
