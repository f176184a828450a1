"""Loop closure in the simulator: loop pairs from the ground truth, false loops on request.

Real hosts detect loops from the images (VGGT-Long: SALAD descriptors with NMS, or DBoW;
SwiftVGGT: reuse of its DINO tokens).  The simulated scene has no appearance to match,
so the loop pairs come from the ground-truth trajectory instead: frames within
``max_distance`` metres of each other, at least ``min_gap`` frames apart in time, looking
the same way (within ``max_heading_deg``), thinned by a non-maximum suppression of
``nms`` frames as VGGT-Long's detector does.  Pairs are ``(i, j)`` with i the later frame
(VGGT-Long's ``loop_closures.txt`` order).

A loop chunk is what the simulated model predicts for the frames of both places (its own
unknown scale, bias and noise; :meth:`SimulatedModel.chunk_rng` gives a chunk of two
places its own draws).  :class:`LoopSimulatedModel` wraps a model to inject *false*
loops: for a false pair (i, j) the loop chunk's frames around j are predicted as if they
were the frames around i (the model mistakes place B for place A, which looks alike: the
simulated street is the same everywhere), so the host's loop edge claims that two places
far apart coincide.
"""

from __future__ import annotations

import logging
from typing import Any, Sequence

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["loop_pairs_from_trajectory", "far_pair", "LoopSimulatedModel"]


def _headings(gt: np.ndarray) -> np.ndarray:
    """(N,3) unit viewing directions (camera z axes) in the world."""
    z = np.asarray(gt)[:, :3, 2]
    return z / np.linalg.norm(z, axis=1, keepdims=True)


def loop_pairs_from_trajectory(gt: np.ndarray, max_distance: float = 5.0, min_gap: int = 100,
                               max_heading_deg: float = 30.0, nms: int = 25, step: int = 1
                               ) -> list[tuple[int, int]]:
    """Revisits of a trajectory as frame pairs ``(i, j)``, i > j.

    Args:
        gt: (N,4,4) camera-to-world poses, metres.
        max_distance: largest distance between the two camera centres, metres.
        min_gap: smallest time gap, frames.
        max_heading_deg: largest angle between the two viewing directions.
        nms: after a pair is kept, pairs with either frame within ``nms`` frames of its
            frames are dropped (closest pairs first).
        step: look at every ``step``-th later frame only.

    Returns:
        Pairs sorted by the later frame.
    """
    T = np.asarray(gt, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"loop_pairs_from_trajectory: expected (N,4,4) poses, got shape {T.shape}")
    c = T[:, :3, 3]
    h = _headings(T)
    cos_max = np.cos(np.radians(max_heading_deg))
    cands = []
    for i in range(min_gap, len(T), max(1, int(step))):
        j_all = np.arange(0, i - min_gap + 1)
        d = np.linalg.norm(c[j_all] - c[i], axis=1)
        ok = (d < max_distance) & (h[j_all] @ h[i] > cos_max)
        if ok.any():
            j = int(j_all[ok][np.argmin(d[ok])])
            cands.append((float(d[ok].min()), i, j))
    cands.sort()
    kept: list[tuple[int, int]] = []
    for _, i, j in cands:
        if any(abs(i - a) <= nms or abs(j - b) <= nms for a, b in kept):
            continue
        kept.append((i, j))
    return sorted(kept)


def far_pair(gt: np.ndarray, min_distance: float = 150.0, min_gap: int = 200, seed: int = 0) -> tuple[int, int]:
    """A frame pair ``(i, j)``, i > j, at least ``min_distance`` metres and ``min_gap``
    frames apart: the place a false loop claims to be the same (seeded choice).

    Raises:
        ValueError: the trajectory has no such pair.
    """
    T = np.asarray(gt, dtype=np.float64)
    c = T[:, :3, 3]
    rng = np.random.default_rng([int(seed), 31337])
    n = len(T)
    for _ in range(2000):
        i = int(rng.integers(min(min_gap, n - 1), n))
        j = int(rng.integers(0, max(1, i - min_gap + 1)))
        if i - j >= min_gap and np.linalg.norm(c[i] - c[j]) >= min_distance:
            return i, j
    raise ValueError(f"no frame pair {min_distance} m and {min_gap} frames apart in a trajectory of {n} frames")


class LoopSimulatedModel:
    """A simulated model (``SimulatedModel``) that also reports loop pairs and can fake loops.

    :param model: the :class:`~chunk_adapters.sim.model.SimulatedModel` to wrap; every other
        attribute is the wrapped model's.
    :param loop_pairs: the true loop pairs (default: :func:`loop_pairs_from_trajectory` of
        the model's trajectory).
    :param false_loops: frame pairs ``(i, j)`` that are *not* the same place but are
        reported (and predicted) as loops.
    """

    def __init__(self, model: Any, loop_pairs: Sequence[Sequence[int]] | None = None,
                 false_loops: Sequence[Sequence[int]] = ()):
        self.base = model
        self.true_pairs = [tuple(int(x) for x in p) for p in
                           (loop_pairs if loop_pairs is not None else loop_pairs_from_trajectory(model.gt))]
        self.false_loops = [tuple(int(x) for x in p) for p in false_loops]

    def __getattr__(self, name: str) -> Any:
        return getattr(self.base, name)

    def loop_pairs(self) -> list[tuple[int, int]]:
        """Every pair the host's loop detection would report: the true ones and the false ones."""
        return sorted(self.true_pairs + [(max(i, j), min(i, j)) for i, j in self.false_loops])

    def _aliased(self, frames: list[int]) -> list[int]:
        """Frames of a loop chunk with the false loops' second place swapped for the first."""
        if len(frames) < 2 or frames[-1] - frames[0] == len(frames) - 1:
            return frames
        breaks = [k for k in range(1, len(frames)) if frames[k] != frames[k - 1] + 1]
        cut = breaks[0]
        first, second = frames[:cut], frames[cut:]
        for i, j in self.false_loops:
            i, j = max(i, j), min(i, j)
            for near, far in ((i, j), (j, i)):
                if first[0] - 1 <= near <= first[-1] + 1 and second[0] - 1 <= far <= second[-1] + 1:
                    shift = near - far
                    moved = [min(max(f + shift, 0), self.base.num_frames - 1) for f in second]
                    log.info("false loop (%d, %d): loop chunk frames %d..%d predicted as %d..%d", i, j, second[0],
                             second[-1], moved[0], moved[-1])
                    return first + moved
        return frames

    def predict_chunk(self, frames: Sequence[int]) -> dict:
        return self.base.predict_chunk(self._aliased([int(f) for f in frames]))

    def infer_chunk(self, image_paths: Sequence[Any]) -> dict:
        from chunk_adapters.sim.model import frame_number

        if len(image_paths) == 0:
            raise ValueError("infer_chunk: empty list of image paths")
        return self.predict_chunk([frame_number(p) for p in image_paths])
