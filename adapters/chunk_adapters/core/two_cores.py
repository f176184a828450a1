"""Two CPU cores for one pass: :func:`both` runs two halves of a computation at once.

The passes split this way (the IRLS correspondences and steps, :mod:`chunk_adapters.align.irls_split`;
a pair's centroid, :mod:`chunk_adapters.core.overlap`; the seams, :mod:`vggt_align.dense.recorder`)
are compiled kernels that release the GIL, each half writing its own outputs, combined by the
caller in a fixed order: the results do not depend on the threads.
``VGGT_ALIGN_IRLS_THREADS=1`` runs both halves on the calling thread.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

__all__ = ["both", "halves", "threads"]

_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def threads() -> int:
    """Kernels run at once per pass: 2, or 1 with ``VGGT_ALIGN_IRLS_THREADS=1`` (or a one-CPU machine)."""
    raw = os.environ.get("VGGT_ALIGN_IRLS_THREADS", "").strip()
    if raw:
        try:
            return 1 if int(raw) <= 1 else 2
        except ValueError:
            raise ValueError(f"VGGT_ALIGN_IRLS_THREADS must be an integer, got {raw!r}") from None
    return 2 if (os.cpu_count() or 1) > 1 else 1


def both(first: Callable, second: Callable):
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


def halves(fn: Callable[[int, int], Any], n: int, split: bool = True) -> list:
    """``[fn(0, h), fn(h, n)]`` with ``h = n // 2``, the two at once (:func:`both`), or
    ``[fn(0, n)]`` when not ``split`` or ``n < 2``: a pass over ``n`` items (pixels, frames) as
    two ranges whose results the caller combines, first range first."""
    if not split or n < 2:
        return [fn(0, n)]
    h = n // 2
    return list(both(lambda: fn(0, h), lambda: fn(h, n)))
