"""numba as an optional accelerator: the one switch and the one way to load a compiled module.

Each module with compiled kernels (``*_numba.py``) is imported only through
:func:`import_compiled`, which answers None where numba is missing, fails on this machine, or is
switched off with ``VGGT_ALIGN_NO_NUMBA=1``; its caller then takes its numpy path, which gives
the same numbers.
"""

from __future__ import annotations

import importlib
import logging
import os
from typing import Any, Callable

log = logging.getLogger(__name__)

__all__ = ["numba_disabled", "import_compiled"]


def numba_disabled() -> bool:
    """Whether ``VGGT_ALIGN_NO_NUMBA`` asks for the numpy paths (any value but '' and '0')."""
    return os.environ.get("VGGT_ALIGN_NO_NUMBA", "").strip() not in ("", "0")


def import_compiled(module: str, instead: str, build: Callable[[Any], Any] | None = None) -> Any:
    """The compiled module ``module`` (dotted name), or ``build(module)`` when given, or None.

    None when numba is switched off or not installed (silently) or when importing, compiling or
    ``build`` fails (logged as a warning ending with ``instead``: what runs in its place)."""
    if numba_disabled():
        return None
    try:
        mod = importlib.import_module(module)
        return build(mod) if build is not None else mod
    except Exception as exc:  # ImportError, or numba failing to compile on this machine
        if not isinstance(exc, ImportError):
            log.warning("numba kernels of %s unavailable (%s: %s); %s", module, type(exc).__name__, exc, instead)
        return None
