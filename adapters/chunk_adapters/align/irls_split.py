"""The host's float32 IRLS on two CPU cores: the same sums as :mod:`~chunk_adapters.align.irls_seq32`,
each computed once, two at a time.

At real size (154x518 point maps, 30 overlap frames: ~2.2 M correspondences, 62 MB of float32
rows per pair) one IRLS step is a few passes over memory, each bound by memory bandwidth or by
the latency of a float32 add chain; one core streams ~14 GB/s here, two ~27 GB/s.  So each pass
runs as two compiled kernels at once (numba, ``nogil``), one on the calling thread and one on a
single worker thread, and every value they produce is the one a single thread would produce:

* the correspondences (:func:`gather_split`) and the step (residuals, Huber weights ``C``,
  losses ``L``): the two halves of the points; ``sum(C)`` and ``sum(L)`` are numpy's over
  the whole arrays, the latter beside the weight total;
* the fit's float32 chains, each still one thread's element-by-element sum in order: the
  source means beside the target means, the source spread beside the target spread;
* the cross-covariance ``H`` (a BLAS product in the host, with an order of its own): the
  float32 sums of centred products over blocks of 256 points, the first half's blocks beside
  the source spread and the second half's beside the target spread, then added in order in
  float64, as :mod:`irls_seq32` adds them: the same ``H``.

Every fit and every Huber error equal those of :class:`~chunk_adapters.align.irls_seq32.SequentialFloat32Engine`
bit for bit (the same operations in the same order; tests/test_irls_split.py), so the scale of
every fit and the Huber error of every step are the host's to the last bit.  The result does not
depend on how the threads are scheduled: each kernel writes its own outputs, combined in a
fixed order.  ``VGGT_ALIGN_IRLS_THREADS=1`` runs both kernels of a pass on the calling thread
(the same numbers, one core).  Needs numba (:func:`available`); without it the engine of
:mod:`irls_seq32` runs.
"""

from __future__ import annotations

import logging
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np

from chunk_adapters.align.irls_seq32 import finish_fit
from chunk_adapters.core.pixel_kernels import numba_disabled

log = logging.getLogger(__name__)

__all__ = ["SplitFloat32Engine", "Workspace", "available", "gather_split", "threads", "workspace"]

_KERNELS = None        # the compiled module once imported, False when it cannot be used
_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _kernels():
    global _KERNELS
    if _KERNELS is None:
        _KERNELS = False
        if numba_disabled():
            return None
        try:
            from chunk_adapters.align import irls_split_numba
            _KERNELS = irls_split_numba
        except Exception as exc:  # ImportError, or numba failing to compile here
            if not isinstance(exc, ImportError):
                log.warning("numba IRLS kernels unavailable (%s: %s); the single-core engine runs",
                            type(exc).__name__, exc)
    return _KERNELS or None


def available() -> bool:
    """Whether the compiled kernels can be used (numba installed, not disabled)."""
    return _kernels() is not None


def threads() -> int:
    """Kernels run at once per pass: 2, or 1 with ``VGGT_ALIGN_IRLS_THREADS=1`` (or a one-CPU machine)."""
    raw = os.environ.get("VGGT_ALIGN_IRLS_THREADS", "").strip()
    if raw:
        try:
            return 1 if int(raw) <= 1 else 2
        except ValueError:
            raise ValueError(f"VGGT_ALIGN_IRLS_THREADS must be an integer, got {raw!r}") from None
    return 2 if (os.cpu_count() or 1) > 1 else 1


def _both(first: Callable, second: Callable):
    """``(first(), second())``, ``second`` on the worker thread while ``first`` runs here."""
    if threads() < 2:
        return first(), second()
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="irls-split")
        fut = _POOL.submit(second)
    try:
        a = first()
    finally:
        b = fut.result()
    return a, b


class Workspace:
    """Buffers reused from pair to pair: the gathered rows and the step's weights and losses.

    Fresh memory costs a page fault per 4 KiB on its first write, and two threads faulting
    in the same process wait for each other; a pair at real size would fault ~90 MB each
    time.  One workspace serves one alignment at a time (the rows and weights of the pair
    being aligned); :func:`workspace` gives each thread its own."""

    def __init__(self):
        self._rows = np.empty((7, 0), dtype=np.float32)
        self._weights = np.empty((2, 0), dtype=np.float32)

    def rows(self, n: int) -> np.ndarray:
        """A (7, >= n) float32 buffer (its contents undefined)."""
        if self._rows.shape[1] < n:
            self._rows = np.empty((7, n), dtype=np.float32)
        return self._rows

    def weights(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Two contiguous (n,) float32 buffers (contents undefined)."""
        if self._weights.shape[1] < n:
            self._weights = np.empty((2, n), dtype=np.float32)
        return self._weights[0, :n], self._weights[1, :n]


_LOCAL = threading.local()


def workspace() -> Workspace:
    """This thread's :class:`Workspace`."""
    ws = getattr(_LOCAL, "ws", None)
    if ws is None:
        ws = _LOCAL.ws = Workspace()
    return ws


def gather_split(p1: np.ndarray, c1: np.ndarray, p2: np.ndarray, c2: np.ndarray, threshold: float,
                 mask: np.ndarray | None, out: np.ndarray | None = None):
    """The correspondences of :func:`chunk_adapters.align.irls.overlap_correspondences`, two
    halves of the pixels at once: ``(src rows (3), dst rows (3), w0)`` with src the points of
    ``p2`` (chunk b), dst those of ``p1`` (chunk a), each a contiguous (N,) float32 row; None
    without the kernels or for inputs other than float32.  ``p1``, ``p2``: (B,H,W,3); ``c1``,
    ``c2``: (B,H,W); ``mask``: (B,H,W) bool or None; ``out``: a (7, >= B*H*W) float32
    buffer the rows are written to (e.g. :meth:`Workspace.rows`; None: a new one)."""
    k = _kernels()
    if k is None or any(np.asarray(a).dtype != np.float32 for a in (p1, c1, p2, c2)):
        return None
    n = int(np.asarray(c1).size)
    P1 = np.ascontiguousarray(np.asarray(p1).reshape(n, 3))
    P2 = np.ascontiguousarray(np.asarray(p2).reshape(n, 3))
    C1 = np.ascontiguousarray(np.asarray(c1).reshape(n))
    C2 = np.ascontiguousarray(np.asarray(c2).reshape(n))
    m = np.ones(1, dtype=np.bool_) if mask is None else np.ascontiguousarray(np.asarray(mask, dtype=bool).reshape(n))
    if out is None:
        out = np.empty((7, n), dtype=np.float32)
    if out.dtype != np.float32 or out.ndim != 2 or out.shape[0] != 7 or out.shape[1] < n:
        raise ValueError(f"out must be a (7, >= {n}) float32 array, got {out.dtype} {out.shape}")
    h = n // 2
    thr = np.float32(threshold)
    ka, kb = _both(lambda: k.gather_range(P1, C1, P2, C2, thr, m, mask is not None, 0, h, out, 0),
                   lambda: k.gather_range(P1, C1, P2, C2, thr, m, mask is not None, h, n, out, h))
    ka, kb = int(ka), int(kb)
    if kb and ka < h:
        _both(lambda: k.move_columns(out, 0, 4, h, ka, kb),    # the second half's rows right after the first's
              lambda: k.move_columns(out, 4, 7, h, ka, kb))
    rows = tuple(out[j, :ka + kb] for j in range(7))
    return rows[:3], rows[3:6], rows[6]


class SplitFloat32Engine:
    """The IRLS steps of the host's float32 path on two cores (see the module docstring).

    :param src: three contiguous (N,) float32 rows, chunk b's points (the fit's source).
    :param dst: three rows, chunk a's points (the target).
    :param w0: (N,) float32 prior weights (the host's ``sqrt(conf1 * conf2)``).
    :param workspace: where the step's weights and losses live (None: new arrays).
    """

    def __init__(self, src, dst, w0: np.ndarray, workspace: Workspace | None = None):
        self.k = _kernels()
        if self.k is None:
            raise RuntimeError("SplitFloat32Engine needs numba (the compiled kernels)")
        self.src = tuple(np.ascontiguousarray(r, dtype=np.float32) for r in src)
        self.dst = tuple(np.ascontiguousarray(r, dtype=np.float32) for r in dst)
        self.w0 = np.ascontiguousarray(np.asarray(w0, dtype=np.float32).reshape(-1))
        n = self.w0.shape[0]
        if not all(r.shape == (n,) for r in self.src + self.dst):
            raise ValueError(f"rows must all have the weights' length {n}")
        self.n = n
        B = self.k.BLOCK
        self.block_cut = min(n, (n // 2) // B * B)         # the H blocks' halves meet at a block boundary
        self._blocks = np.zeros((max(1, -(-n // B)), 9))
        if workspace is None:
            self._combined = np.empty(n, dtype=np.float32)
            self._loss = np.empty(n, dtype=np.float32)
        else:
            self._combined, self._loss = workspace.weights(n)

    # ------------------------------------------------------------------ one fit
    def _fit(self, w: np.ndarray, total, using_sim3: bool, scale_rule: str):
        """The host's fit on weights ``w`` whose float32 total is ``total``."""
        k = self.k
        total = np.float32(total)
        if not total >= 1e-6:
            raise ValueError("Total weight too small for meaningful estimation")
        mu_s = np.empty(3, dtype=np.float32)
        mu_d = np.empty(3, dtype=np.float32)
        _both(lambda: k.mean_chains(w, total, *self.src, mu_s), lambda: k.mean_chains(w, total, *self.dst, mu_d))
        ms = tuple(np.float32(v) for v in mu_s)
        md = tuple(np.float32(v) for v in mu_d)
        blocks = self._blocks
        h = self.block_cut
        var_s, var_d = _both(
            lambda: k.spread_and_cross(w, total, *self.src, *ms, *self.dst, *md, True, 0, h, blocks),
            lambda: k.spread_and_cross(w, total, *self.src, *ms, *self.dst, *md, False, h, self.n, blocks))
        H = np.cumsum(blocks, axis=0)[-1].reshape(3, 3)   # the blocks' float32 sums added in order, float64
        return finish_fit(total, mu_s, mu_d, np.float32(var_s), np.float32(var_d), H, using_sim3, scale_rule)

    # ------------------------------------------------------------------ the engine protocol
    def first_fit(self, using_sim3: bool, scale_rule: str):
        total = self.k.total_chain(self.w0, np.float32(1.0), False)
        return self._fit(self.w0, total, using_sim3, scale_rule)

    def step(self, fit, delta: float, using_sim3: bool, scale_rule: str):
        """(the next fit, the Huber error of ``fit``), as the host's loop computes them."""
        error = self.step_error(fit, delta)
        return self.step_fit(using_sim3, scale_rule), error

    def step_error(self, fit, delta: float) -> float:
        """The first half of :meth:`step`: the residuals of ``fit``, the Huber weights of the
        next fit (kept for :meth:`step_fit`) and the Huber error of ``fit`` (returned).  The
        host's loop may stop on that error alone, and then never needs the next fit."""
        s, R, t = fit
        R = np.ascontiguousarray(R, dtype=np.float32)
        t = np.ascontiguousarray(t, dtype=np.float32)
        C, L, k = self._combined, self._loss, self.k
        args = (*self.src, *self.dst, self.w0, float(s), R, t, float(delta), C, L)
        h = self.n // 2
        _both(lambda: k.step_range(*args, 0, h), lambda: k.step_range(*args, h, self.n))
        self._denom = C.sum() + np.float32(1e-12)     # numpy's sums of the whole arrays, as the host's
        return float(L.sum())

    def step_fit(self, using_sim3: bool, scale_rule: str):
        """The second half of :meth:`step`: the fit on the weights of the last :meth:`step_error`."""
        C = self._combined
        total = self.k.total_chain(C, self._denom, True)
        return self._fit(C, total, using_sim3, scale_rule)

    @staticmethod
    def raw(fit):
        s, R, t = fit
        return float(s), np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
