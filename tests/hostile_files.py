"""Hostile chunk files for the tests: pickles that name any global, and payloads that would
create a marker file if anything ran them.

:class:`Global` writes a ``module.name`` into a pickle without importing it, :class:`Call`
a call of one (``REDUCE``), so a payload such as ``os.system("touch MARKER")`` can be put in
a VGGT-Long chunk dict, a DA3-Streaming ``Prediction`` or a loop chunk exactly as an attacker
would, and :func:`npy_bytes` writes the result as ``np.save`` does (an ``.npy`` header for a
0-d object array, then the pickle, protocol 4 as numpy 2 writes it).  Each payload of
:data:`PAYLOADS` is checked to be live (:func:`run_unsafely` creates its marker), so a test
that finds no marker after the safe readers refused the file proves something.
"""

from __future__ import annotations

import hashlib
import io
import pickle
import shlex
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from chunk_adapters.io.da3_cache import _STAND_INS, _Da3Pickler

__all__ = ["Global", "Call", "npy_bytes", "PAYLOADS", "payload", "run_unsafely", "folder_hashes"]


class Global:
    """``module.name`` as a pickle names it (a ``GLOBAL`` opcode); never imported here."""

    def __init__(self, module: str, name: str):
        self.module, self.name = module, name

    def __call__(self, *args: Any) -> Any:  # save_reduce wants a callable; only the unpickler calls it
        raise RuntimeError("a stand-in for a pickled global")


class Call:
    """``func(*args)`` in a pickle (``REDUCE``): ``func`` a :class:`Global` or another Call."""

    def __init__(self, func: Any, *args: Any):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args

    def __call__(self, *args: Any) -> Any:
        raise RuntimeError("a stand-in for a pickled call")


class _HostilePickler(_Da3Pickler):
    """The pure-Python pickler, with DA3's class names and :class:`Global` names written as given."""

    dispatch = dict(_Da3Pickler.dispatch)

    def save_named(self, obj: Global) -> None:
        self.write(pickle.GLOBAL + f"{obj.module}\n{obj.name}\n".encode("utf-8"))
        self.memoize(obj)

    dispatch[Global] = save_named


def npy_bytes(obj: Any, protocol: int = 4) -> bytes:
    """What ``np.save(path, obj)`` writes, for an ``obj`` that may hold :class:`Call` payloads."""
    arr = np.empty((), dtype=object)
    arr[()] = obj
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, np.lib.format.header_data_from_array_1_0(arr))
    _HostilePickler(buf, protocol=protocol).dump(arr)
    return buf.getvalue()


def _touch(marker: Path) -> str:
    return f"touch {shlex.quote(str(marker))}"


def _import_os() -> Call:
    return Call(Global("builtins", "__import__"), "os")


def _numpy_load(marker: Path) -> Call:
    inner = marker.with_name(marker.name + ".inner.npy")   # outside every cache folder
    inner.write_bytes(npy_bytes({"x": Call(Global("os", "system"), _touch(marker))}))
    return Call(Global("numpy", "load"), str(inner), None, True)        # np.load(inner, None, allow_pickle=True)


def _import_module(marker: Path) -> Call:
    module = f"hostile_{hashlib.sha256(str(marker).encode()).hexdigest()[:12]}"  # its import makes the marker
    (marker.parent / f"{module}.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    return Call(Global("builtins", "__import__"), module)


#: name of the first global the payload names (what a refusal shows) -> payload(marker)
PAYLOADS: dict[str, Callable[[Path], Call]] = {
    "os.system": lambda m: Call(Global("os", "system"), _touch(m)),
    "posix.system": lambda m: Call(Global("posix", "system"), _touch(m)),
    "builtins.exec": lambda m: Call(Global("builtins", "exec"), f"open({str(m)!r}, 'w').close()"),
    "builtins.eval": lambda m: Call(Global("builtins", "eval"), f"open({str(m)!r}, 'w').close()"),
    "builtins.getattr": lambda m: Call(Call(Global("builtins", "getattr"), _import_os(), "system"), _touch(m)),
    "builtins.__import__": _import_module,
    "subprocess.Popen": lambda m: Call(Global("subprocess", "Popen"), ["touch", str(m)]),
    "functools.partial": lambda m: Call(Call(Global("functools", "partial"), Global("posix", "system"), _touch(m))),
    "operator.attrgetter": lambda m: Call(Call(Call(Global("operator", "attrgetter"), "system"), _import_os()),
                                          _touch(m)),
    # numpy names that reach the file system: a name of numpy is not enough to be admitted
    "numpy.load": _numpy_load,
    "numpy.lib.format.open_memmap": lambda m: Call(Global("numpy.lib.format", "open_memmap"), str(m), "w+",
                                                   np.dtype("u1"), (1,)),
    "numpy.ndarray.tofile": lambda m: Call(Global("numpy", "ndarray.tofile"), np.zeros(1), str(m)),
}


def payload(name: str, marker: Path) -> Call:
    return PAYLOADS[name](marker)


class _NoAllowList(pickle.Unpickler):
    """An unpickler without an allow-list (DA3's classes as the stand-ins): what a careless reader does."""

    def find_class(self, module: str, name: str) -> Any:
        return _STAND_INS.get((module, name)) or super().find_class(module, name)


def run_unsafely(path: Path, marker: Path, wait: float = 5.0) -> bool:
    """Load ``path`` without an allow-list; True when the payload made ``marker`` (within ``wait`` s)."""
    sys.path.insert(0, str(marker.parent))               # where the builtins.__import__ payload's module lies
    try:
        with open(path, "rb") as f:
            np.lib.format.read_magic(f)
            np.lib.format.read_array_header_1_0(f)
            _NoAllowList(f).load()
    finally:
        sys.path.remove(str(marker.parent))
    end = time.monotonic() + wait
    while not marker.exists() and time.monotonic() < end:   # subprocess.Popen runs in the background
        time.sleep(0.02)
    return marker.exists()


def folder_hashes(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder`` (relative path -> hex digest)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}
