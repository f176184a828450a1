"""The export's compiled kernels, each loaded on first use (:func:`chunk_adapters.core.compiled.import_compiled`)."""

from __future__ import annotations

from typing import Any

from chunk_adapters.core.compiled import import_compiled

__all__ = ["LazyKernels"]


class LazyKernels:
    """``kernels()`` is the compiled module ``module``, or None (numba missing, failing or switched
    off with ``VGGT_ALIGN_NO_NUMBA=1``: the caller's numpy path, ``instead``, runs)."""

    def __init__(self, module: str, instead: str):
        self.module = module
        self.instead = instead
        self._loaded: Any = None

    def __call__(self) -> Any:
        if self._loaded is None:
            self._loaded = import_compiled(self.module, self.instead) or False
        return self._loaded or None
