"""The solves' scipy modules, imported on a background thread while the host aligns its pairs.

The global and online solves (banded Cholesky, :mod:`sgia_plugin.solve.chain`) and the
attitude solve (:mod:`sgia_plugin.solve.attitude`) import scipy where they first use it, so
``import sgia_plugin`` stays light (~0.25 s less).  :func:`preload_solver_modules`, called when
a run starts, imports them on a daemon thread meanwhile: the host's alignment kernels release
the GIL, so the import costs no time on the run's own thread by the time the solve needs it.
An import that fails there is left to fail, with its own error, where the solve imports it.
"""

from __future__ import annotations

import importlib
import threading

__all__ = ["preload_solver_modules", "SOLVER_MODULES", "ATTITUDE_MODULES"]

#: What the global / online solves import on first use.
SOLVER_MODULES = ("scipy.linalg",)
#: What the attitude solve adds.
ATTITUDE_MODULES = ("scipy.spatial.transform", "scipy.optimize")

_STARTED: set[str] = set()
_LOCK = threading.Lock()


def _import_all(names: tuple[str, ...]) -> None:
    for name in names:
        try:
            importlib.import_module(name)
        except Exception:  # noqa: BLE001 - the solve imports it again and reports the error
            return


def preload_solver_modules(attitude: bool = False) -> threading.Thread | None:
    """Start importing :data:`SOLVER_MODULES` (and :data:`ATTITUDE_MODULES` with ``attitude``)
    on a daemon thread, once per process; returns the thread, or None when there is nothing
    left to import."""
    names = SOLVER_MODULES + (ATTITUDE_MODULES if attitude else ())
    with _LOCK:
        todo = tuple(n for n in names if n not in _STARTED)
        _STARTED.update(todo)
    if not todo:
        return None
    thread = threading.Thread(target=_import_all, args=(todo,), name="sgia-preload", daemon=True)
    thread.start()
    return thread
