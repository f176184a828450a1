"""The one unpickler of every chunk cache: an allow-list of exact ``(module, name)`` globals.

A chunk file of VGGT-Long (and of SwiftVGGT, Pi3 and MapAnything through VGGT-Long, and its
loop chunks) is ``np.save`` of a dict of arrays; DA3-Streaming's is ``np.save`` of its
``Prediction`` dataclass.  Either way the file is an ``.npy`` header for a 0-d object array,
then a pickle, and a pickle runs whatever callable it names (``np.load(allow_pickle=True)``
runs ``os.system`` as readily as numpy's own array rebuilder).  Every reader of this package
therefore unpickles with :class:`AllowListUnpickler`, through :func:`load_pickled_npy` or (the
streamed read, which locates arrays without reading them) :mod:`chunk_adapters.io.npy_index`.
It admits only these names, exactly (no module prefix, no dotted attribute path such as
``numpy.ndarray.tofile``):

* :data:`NUMPY_GLOBALS`: what numpy's pickles of arrays, dtypes and numpy scalars name, in
  numpy 2's spelling (``numpy._core.multiarray``) and numpy 1's (``numpy.core.multiarray``):
  ``_reconstruct``, ``scalar``, ``numpy.ndarray``, ``numpy.dtype``.  They resolve to the
  installed numpy's own objects; no module is imported because a file names it.
* :data:`CONTAINER_GLOBALS`: ``builtins.set`` and ``builtins.frozenset``, which pickle
  protocol 3 (numpy 1's ``np.save``) writes as calls; dicts, lists, tuples, strings, numbers
  and None are pickle opcodes and need no global.
* :data:`STAND_IN_NAMES`: DA3-Streaming's ``depth_anything_3.specs.Prediction`` and
  ``Gaussians`` and the ``addict.addict.Dict`` of its ``aux`` field, each mapped to a
  stand-in class of :mod:`chunk_adapters.io.da3_cache` when that reader asks for them
  (never the real package, which need not be installed).

Any other global is refused in ``find_class``, before the unpickler can call it and before
anything the file carries has run: :class:`RefusedGlobalError` (a :class:`ChunkFileError`)
names the file and ``module.name``.  ``BUILD`` (setting an object's state) is allowed on
arrays, dtypes (a plain dtype's state only) and the stand-ins.  The names were read from real
files (``tests/data/host_pickles``): ``np.save`` of a VGGT-Long chunk dict with numpy 1.26
(protocol 3) and numpy 2 (protocol 4), and of DA3's own ``Prediction``, whose ``aux`` is an
``addict.Dict`` (DA3's ``OutputProcessor``).
"""

from __future__ import annotations

import os
import pickle
import re
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np
import numpy.lib.format as npy_format

from chunk_adapters.core.prediction import ChunkValidationError

try:  # numpy >= 1.26 (numpy 2's module; numpy 1.26 has it as an alias)
    from numpy._core import multiarray as _multiarray
except ImportError:  # pragma: no cover - numpy 1.23 .. 1.25
    from numpy.core import multiarray as _multiarray

__all__ = ["ChunkFileError", "RefusedGlobalError", "PlainArrayError", "NUMPY_GLOBALS", "CONTAINER_GLOBALS",
           "STAND_IN_NAMES", "AllowListUnpickler", "allowed_globals", "resolve_global", "load_pickled_npy",
           "read_npy_header", "one_line", "shown_global"]


class ChunkFileError(ChunkValidationError):
    """A chunk file is missing, truncated, not a chunk of the expected layout, or names a
    global outside the allow-list; the message names the file."""


class RefusedGlobalError(ChunkFileError):
    """A chunk file's pickle names a global that is not on the allow-list.

    :param path: the file.  :param module, name: the global, as the file spells it.
    """

    def __init__(self, path: str | os.PathLike, module: str, name: str):
        self.path, self.module, self.name = Path(path), str(module), str(name)
        super().__init__(f"chunk file {self.path} names {shown_global(module, name)}, which is not on the allow-list "
                         f"of a chunk cache (numpy arrays, dtypes and scalars, plain containers, None, DA3's "
                         f"Prediction): refused before anything in the file ran")

    def __reduce__(self):
        return type(self), (self.path, self.module, self.name)


class PlainArrayError(ChunkFileError):
    """The ``.npy`` file holds a plain array (``dtype``, ``shape``), not a pickled object."""

    def __init__(self, message: str, dtype: np.dtype, shape: tuple[int, ...]):
        super().__init__(message)
        self.dtype, self.shape = dtype, tuple(shape)

    def __reduce__(self):
        return type(self), (str(self), self.dtype, self.shape)


#: numpy's names in a pickled array (``_reconstruct`` with ``ndarray`` and ``dtype``) and a
#: pickled numpy scalar (``scalar``), numpy 2 and numpy 1 spellings -> the installed objects.
NUMPY_GLOBALS: Mapping[tuple[str, str], Any] = MappingProxyType({
    ("numpy._core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy.core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy._core.multiarray", "scalar"): _multiarray.scalar,
    ("numpy.core.multiarray", "scalar"): _multiarray.scalar,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
})
#: containers that pickle protocol <= 3 writes as a call (protocol 4 has opcodes for them).
CONTAINER_GLOBALS: Mapping[tuple[str, str], Any] = MappingProxyType({
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
})
#: DA3-Streaming's classes as its pickles name them; a reader maps each to a stand-in class.
STAND_IN_NAMES = frozenset({("depth_anything_3.specs", "Prediction"), ("depth_anything_3.specs", "Gaussians"),
                            ("addict.addict", "Dict")})
_BASE = MappingProxyType({**NUMPY_GLOBALS, **CONTAINER_GLOBALS})
_PLAIN_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.]{0,99}")


def shown_global(module: str, name: str) -> str:
    """``module.name`` as one short line (a name that is not a plain identifier is quoted)."""
    text = f"{module}.{name}"
    if _PLAIN_NAME.fullmatch(str(module)) and _PLAIN_NAME.fullmatch(str(name)):
        return text
    quoted = ascii(text)
    return quoted if len(quoted) <= 120 else quoted[:117] + "..."


def one_line(exc: BaseException, limit: int = 300) -> str:
    """``Type: message`` of ``exc`` on one line, at most ``limit`` characters."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def allowed_globals(stand_ins: Mapping[tuple[str, str], type] | None = None) -> Mapping[tuple[str, str], Any]:
    """The allow-list: :data:`NUMPY_GLOBALS`, :data:`CONTAINER_GLOBALS` and ``stand_ins``.

    :param stand_ins: a class for some of :data:`STAND_IN_NAMES` (DA3's reader); no other
        name can be added.
    :raises ValueError: a stand-in for a name outside :data:`STAND_IN_NAMES`.
    """
    if not stand_ins:
        return _BASE
    extra = set(stand_ins) - STAND_IN_NAMES
    if extra:
        raise ValueError(f"stand-ins are for DA3's classes only ({sorted(STAND_IN_NAMES)}), not {sorted(extra)}")
    return MappingProxyType({**_BASE, **stand_ins})


def resolve_global(table: Mapping[tuple[str, str], Any], module: str, name: str, path: str | os.PathLike) -> Any:
    """The object ``table`` admits for ``module.name``.

    :raises RefusedGlobalError: the name is not in ``table`` (naming ``path`` and the global)."""
    found = table.get((module, name))
    if found is None:
        raise RefusedGlobalError(path, module, name)
    return found


def _plain_dtype_state(dtype: np.dtype, state: Any) -> bool:
    """Whether ``state`` is what numpy pickles for a plain (number, bool, object, bytes) dtype:
    ``(3, byteorder, None, None, None, elsize, alignment, flags)`` with the flags numpy gave
    ``dtype`` when it built it.  numpy takes a pickled dtype's flags as they are, so another
    value (e.g. "holds references" on float32) would make numpy misread the array's memory."""
    return (type(state) is tuple and len(state) == 8 and type(state[0]) is int and state[0] == 3
            and all(x is None for x in state[2:5]) and type(state[7]) is int and state[7] == dtype.flags)


class _Exact:
    """A binary file whose ``read(n)`` gives ``n`` bytes or raises "truncated" (the pure-Python
    unpickler takes a short read as it comes, then fails later with a bare ``EOFError``)."""

    __slots__ = ("_file", "readline")

    def __init__(self, file: Any):
        self._file = file
        self.readline = file.readline

    def read(self, n: int = -1) -> bytes:
        data = self._file.read(n)
        if 0 <= n != len(data):
            raise pickle.UnpicklingError("pickle data was truncated")
        return data

    def readinto(self, buf: Any) -> int:
        n = self._file.readinto(buf)
        if n != len(memoryview(buf).cast("B")):
            raise pickle.UnpicklingError("pickle data was truncated")
        return n


class AllowListUnpickler(pickle._Unpickler):  # noqa: SLF001 - the pure-Python unpickler, see below
    """The standard library's pure-Python unpickler with every global looked up in an
    allow-list (nothing is imported because a file names it) and ``BUILD`` (which sets an
    object's state) allowed only on arrays, dtypes and the stand-in classes, never on a class
    or a function the allow-list returned.

    The pure-Python unpickler, not the C one: its memo is a dict, where the C unpickler's is
    an array grown to the largest index a ``LONG_BINPUT`` names, so one flipped byte of a file
    (``MEMOIZE`` becoming ``LONG_BINPUT`` with four bytes of array data as its index) makes it
    allocate and zero gigabytes.  A chunk dict is a few hundred opcodes around a few large byte
    strings, so both read a file at the same speed.

    :param file: binary file positioned at the pickle.  :param path: the file's name (messages).
    :param table: the allow-list (:func:`allowed_globals`).
    """

    dispatch = dict(pickle._Unpickler.dispatch)  # noqa: SLF001

    def __init__(self, file: Any, path: str | os.PathLike, table: Mapping[tuple[str, str], Any]):
        super().__init__(_Exact(file))
        self.path = Path(path)
        self._table = table
        self._build_types = (np.ndarray, np.dtype, *(v for k, v in table.items() if k in STAND_IN_NAMES))

    def find_class(self, module: str, name: str) -> Any:
        return resolve_global(self._table, module, name, self.path)

    def _name_line(self, encoding: str) -> str:
        """One newline-terminated line of a ``GLOBAL`` / ``INST`` name (the pure-Python
        unpickler would take a cut file's last bytes as a shortened name)."""
        line = self.readline()
        if not line.endswith(b"\n"):
            raise pickle.UnpicklingError("pickle data was truncated")
        return line[:-1].decode(encoding)

    def load_global(self) -> None:
        module = self._name_line("utf-8")
        self.append(self.find_class(module, self._name_line("utf-8")))

    def load_inst(self) -> None:
        module = self._name_line("ascii")
        klass = self.find_class(module, self._name_line("ascii"))
        self._instantiate(klass, self.pop_mark())

    def load_build(self) -> None:
        inst, state = self.stack[-2], self.stack[-1]
        if not isinstance(inst, self._build_types):
            raise pickle.UnpicklingError(f"BUILD (set the state) of a {type(inst).__name__}: only arrays, dtypes and "
                                         f"DA3's classes have a state in a chunk file")
        if isinstance(inst, np.dtype) and not _plain_dtype_state(inst, state):
            raise pickle.UnpicklingError(f"the state of dtype {inst} is not a plain dtype's (structured, sub-array or "
                                         f"datetime, or flags other than the dtype's own): not part of a chunk file")
        pickle._Unpickler.load_build(self)  # noqa: SLF001

    dispatch[pickle.GLOBAL[0]] = load_global
    dispatch[pickle.INST[0]] = load_inst
    dispatch[pickle.BUILD[0]] = load_build


def read_npy_header(fp: Any) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran_order, dtype) of an ``.npy`` file's header (format 1.0 or 2.0); ``fp``
    is left at the start of the data.  :raises ValueError: not an ``.npy`` file."""
    version = npy_format.read_magic(fp)
    if version == (1, 0):
        return npy_format.read_array_header_1_0(fp)
    if version == (2, 0):
        return npy_format.read_array_header_2_0(fp)
    raise ValueError(f".npy format version {version[0]}.{version[1]} is not one np.save writes for a pickled object")


def load_pickled_npy(path: str | os.PathLike, stand_ins: Mapping[tuple[str, str], type] | None = None,
                     layout: str = "") -> Any:
    """The object an ``.npy`` file of a pickled object holds (a 0-d object array unwrapped),
    unpickled through the allow-list (:func:`allowed_globals` of ``stand_ins``).

    :param layout: words for the "cannot be read" message (e.g. ``" as a DA3-Streaming chunk"``).
    :raises RefusedGlobalError: a global outside the allow-list (nothing of the file ran).
    :raises PlainArrayError: the file holds a plain (not pickled) array; it is not read.
    :raises ChunkFileError: a missing, truncated or malformed file (one line, naming it).
    """
    path = Path(path)
    table = allowed_globals(stand_ins)
    try:
        with open(path, "rb") as fp:
            if fp.read(4) == b"PK\x03\x04":
                raise ChunkFileError(f"chunk file {path} is an .npz archive, not a .npy file")
            fp.seek(0)
            shape, _, dtype = read_npy_header(fp)
            if not dtype.hasobject:
                raise PlainArrayError(f"chunk file {path} holds a plain {dtype} array of shape {tuple(shape)}, not a "
                                      f"pickled object", dtype, shape)
            obj = AllowListUnpickler(fp, path, table).load()
    except ChunkFileError:
        raise
    except (EOFError, ValueError, OSError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise ChunkFileError(f"chunk file not found: {path}") from None
        raise ChunkFileError(f"chunk file {path} is truncated or not a .npy file ({one_line(exc)})") from None
    except Exception as exc:  # noqa: BLE001 - unpickling errors of a cut or altered file, of any type
        raise ChunkFileError(f"chunk file {path} cannot be read{layout} ({one_line(exc)})") from None
    if isinstance(obj, np.ndarray) and obj.dtype == object and obj.shape == ():
        obj = obj.item()
    return obj
