"""Two CPU cores for the host's float32 IRLS at real size: the passes over the points that
split into halves without changing a value.

At real size (154x518 point maps, 30 overlap frames: ~2.2 M correspondences, 62 MB of float32
rows per pair) a pair's alignment is a few passes over memory; one core streams ~14 GB/s here,
two ~27 GB/s.  Two of those passes split into halves computed at once, one on the calling
thread and one on a single worker thread (compiled kernels that release the GIL):

* the correspondences (:func:`gather_split`): the two halves of the pixels, the second half's
  rows moved right after the first's: the host's rows in the host's order;
* the step's residuals and Huber weights (:class:`~chunk_adapters.align.irls_seq32.SequentialFloat32Engine`):
  the halves where numpy's pairwise sum cuts the array first (:func:`pairwise_cut`), each
  summing its half by numpy's tree, so their sum is ``np.sum`` of the whole, bit for bit.

The fit's float32 chains are not split: each is one sequential sum (the host's order), bound
by the latency of its adds, and runs on the calling thread while the other core reads the next
chunk.  Results do not depend on the threads: each kernel writes its own outputs, combined in
a fixed order (tests/test_irls_split.py: one thread and two give the same bits).
``VGGT_ALIGN_IRLS_THREADS=1`` runs both halves on the calling thread.  Needs numba
(:func:`available`); without it everything runs on one thread.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from chunk_adapters.core.compiled import import_compiled
from chunk_adapters.core.pixel_kernels import flat_pair
from chunk_adapters.core.two_cores import both, threads

log = logging.getLogger(__name__)

__all__ = ["Workspace", "available", "both", "gather_split", "pairwise_cut", "release_workspace", "threads",
           "workspace"]

_KERNELS = None        # the compiled module once imported, False when it cannot be used


def _kernels():
    global _KERNELS
    if _KERNELS is None:
        _KERNELS = import_compiled("chunk_adapters.align.irls_split_numba", "one core gathers") or False
    return _KERNELS or None


def available() -> bool:
    """Whether the compiled kernels can be used (numba installed, not disabled)."""
    return _kernels() is not None


class Workspace:
    """Buffers reused from pair to pair: the gathered rows and the step's weights (the compiled
    step keeps no losses).

    Fresh memory costs a page fault per 4 KiB on its first write, and two threads faulting
    in the same process wait for each other; a pair at real size would fault ~75 MB each
    time.  One workspace serves one alignment at a time (the rows and weights of the pair
    being aligned); :func:`workspace` gives each thread its own."""

    def __init__(self):
        self._rows = np.empty((7, 0), dtype=np.float32)
        self._weights = np.empty(0, dtype=np.float32)

    def rows(self, n: int) -> np.ndarray:
        """A (7, >= n) float32 buffer (its contents undefined)."""
        if self._rows.shape[1] < n:
            self._rows = np.empty((7, n), dtype=np.float32)
        return self._rows

    def weights(self, n: int) -> np.ndarray:
        """A contiguous (n,) float32 buffer (its contents undefined)."""
        if self._weights.shape[0] < n:
            self._weights = np.empty(n, dtype=np.float32)
        return self._weights[:n]


_LOCAL = threading.local()


def workspace() -> Workspace:
    """This thread's :class:`Workspace`."""
    ws = getattr(_LOCAL, "ws", None)
    if ws is None:
        ws = _LOCAL.ws = Workspace()
    return ws


def release_workspace() -> None:
    """Free this thread's :class:`Workspace` (its buffers are ~75 MB at real size); the next
    alignment on this thread makes a new one."""
    _LOCAL.ws = None


def pairwise_cut(n: int) -> int:
    """Where numpy's pairwise sum of ``n`` contiguous values cuts first (the two parts are
    summed independently, then added): ``n // 2`` rounded down to a multiple of 8; 0 for
    ``n <= 128`` (one leaf, no cut)."""
    if n <= 128:
        return 0
    n2 = n // 2
    return n2 - n2 % 8


def gather_split(p1: np.ndarray, c1: np.ndarray, p2: np.ndarray, c2: np.ndarray, threshold: float,
                 mask: np.ndarray | None, out: np.ndarray | None = None):
    """The correspondences of :func:`chunk_adapters.align.irls.overlap_correspondences`, two
    halves of the pixels at once: ``(src rows (3), dst rows (3), w0)`` with src the points of
    ``p2`` (chunk b), dst those of ``p1`` (chunk a), each a contiguous (N,) float32 row; None
    without the kernels or for inputs other than float32.  ``p1``, ``p2``: (B,H,W,3); ``c1``,
    ``c2``: (B,H,W); ``mask``: (B,H,W) bool or None; ``out``: a (7, >= B*H*W) float32
    buffer the rows are written to (e.g. :meth:`Workspace.rows`; None: a new one)."""
    k = _kernels()
    flat = None if k is None else flat_pair(c1, c2, p1, p2, mask)
    if flat is None:
        return None
    C1, C2, P1, P2, m = flat
    n = C1.shape[0]
    if out is None:
        out = np.empty((7, n), dtype=np.float32)
    if out.dtype != np.float32 or out.ndim != 2 or out.shape[0] != 7 or out.shape[1] < n:
        raise ValueError(f"out must be a (7, >= {n}) float32 array, got {out.dtype} {out.shape}")
    h = n // 2
    thr = np.float32(threshold)
    ka, kb = both(lambda: k.gather_range(P1, C1, P2, C2, thr, m, mask is not None, 0, h, out, 0),
                   lambda: k.gather_range(P1, C1, P2, C2, thr, m, mask is not None, h, n, out, h))
    ka, kb = int(ka), int(kb)
    if kb and ka < h:
        both(lambda: k.move_columns(out, 0, 4, h, ka, kb),    # the second half's rows right after the first's
              lambda: k.move_columns(out, 4, 7, h, ka, kb))
    rows = tuple(out[j, :ka + kb] for j in range(7))
    return rows[:3], rows[3:6], rows[6]
