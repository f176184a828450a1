"""Where each array of a pickled chunk file lies, found without reading the big ones.

VGGT-Long writes a chunk as ``np.save(path, dict)``: an ``.npy`` header for a 0-d object array,
then a pickle of it, in which every numpy array of the dict is stored as its raw bytes (C or
Fortran order) after a short description (shape, dtype).  :func:`index_chunk_file` walks that
pickle with the standard library's own (pure-Python) unpickler, but seeks past every large
byte string instead of reading it, and records where it lies: an :class:`ArrayRef`.  Small
arrays and other values are read as usual.  Every global the pickle names is looked up in
the allow-list of :mod:`chunk_adapters.io.safe_pickle` (numpy's array rebuilder is replaced
by a stub that records the array); any other name refuses the file before the unpickler
calls anything (:class:`~chunk_adapters.io.safe_pickle.RefusedGlobalError`).  A reader can
then read exactly the arrays (and the frames) it needs, straight into aligned memory
(:meth:`ArrayRef.read`), or map one lazily (:meth:`ArrayRef.memmap`), and read every byte of
a file at most once.

Anything else the walk does not expect (another pickle layout, a truncated file, a payload
past the end of the file) makes :func:`index_chunk_file` return None: the caller then loads
the file whole (:func:`~chunk_adapters.io.chunk_io.load_chunk_file`, through the same
allow-list), which raises the usual error for a broken file.
"""

from __future__ import annotations

import os
import pickle
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from chunk_adapters.io.safe_pickle import AllowListUnpickler, RefusedGlobalError, allowed_globals, read_npy_header

__all__ = ["ArrayRef", "index_chunk_file", "SMALL_BYTES"]

#: Byte strings up to this size are read during the walk; longer ones are indexed.
SMALL_BYTES = 1 << 16
_RECONSTRUCT = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct")}
_GLOBALS = allowed_globals()


@dataclass(frozen=True)
class ArrayRef:
    """A numpy array stored as raw bytes at ``offset`` of ``path``.

    :param shape: the array's shape (the first axis is the chunk's frames).
    :param dtype: its dtype.  :param fortran: stored in Fortran order.
    """

    path: Path
    offset: int
    shape: tuple[int, ...]
    dtype: np.dtype
    fortran: bool = False

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize

    @property
    def frame_bytes(self) -> int:
        """Bytes of one entry of the first axis (C order)."""
        return int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize

    def read(self, frames: slice | None = None) -> np.ndarray:
        """The array (or ``frames`` of its first axis, C order only) read into fresh, aligned
        memory: one ``readinto`` of a contiguous byte range.

        :raises FileNotFoundError: the file vanished.  :raises OSError: a short read (the file
            was cut since it was indexed).
        """
        shape = self.shape
        offset = self.offset
        if frames is not None:
            if self.fortran:
                return self.read()[frames].copy()
            start, stop, step = frames.indices(shape[0])
            if step != 1:
                return self.read()[frames].copy()
            shape = (max(stop - start, 0),) + tuple(shape[1:])
            offset += start * self.frame_bytes
        out = np.empty(shape, dtype=self.dtype, order="F" if self.fortran else "C")
        view = memoryview(out.reshape(-1, order="A").view(np.uint8))
        with open(self.path, "rb", buffering=0) as f:
            f.seek(offset)
            got = 0
            while got < len(view):
                n = f.readinto(view[got:])
                if not n:
                    raise OSError(f"chunk file {self.path}: {len(view) - got} bytes missing at offset {offset + got} "
                                  f"(the file was cut since it was indexed)")
                got += n
        return out

    def memmap(self) -> np.ndarray:
        """The array mapped read-only from the file: nothing is read until an element is used."""
        return np.memmap(self.path, dtype=self.dtype, mode="r", offset=self.offset, shape=self.shape,
                         order="F" if self.fortran else "C")


class _Payload:
    """A large byte string left in the file: where it starts and how long it is."""

    __slots__ = ("offset", "length")

    def __init__(self, offset: int, length: int):
        self.offset = offset
        self.length = length


class _ArrayStub:
    """Stands for ``numpy.ndarray`` while walking: records shape, dtype, order and bytes."""

    def __init__(self, *args: Any):
        self.state = None

    def __setstate__(self, state: tuple) -> None:
        self.state = state


class _IndexUnpickler(AllowListUnpickler):
    """The allow-list unpickler (pure Python: its loaders can be overridden) with numpy's
    array rebuilder replaced by :class:`_ArrayStub` and large byte strings left in the file."""

    dispatch = dict(AllowListUnpickler.dispatch)

    def __init__(self, file, size: int, path: Path):
        super().__init__(file, path, _GLOBALS)
        self._raw = file
        self._size = size
        self._build_types = (*self._build_types, _ArrayStub)

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _RECONSTRUCT:
            return lambda cls, shape, dtype: _ArrayStub()
        return super().find_class(module, name)

    def _bytes(self, n: int) -> Any:
        frame = self._unframer.current_frame
        if n <= SMALL_BYTES or (frame is not None and frame.tell() < len(frame.getbuffer())):
            return self.read(n)
        offset = self._raw.tell()
        if offset + n > self._size:
            raise EOFError(f"payload of {n} bytes at {offset} runs past the end of the file ({self._size} bytes)")
        self._raw.seek(n, os.SEEK_CUR)
        return _Payload(offset, n)

    def load_binbytes(self) -> None:
        (n,) = struct.unpack("<I", self.read(4))
        self.append(self._bytes(n))

    def load_binbytes8(self) -> None:
        (n,) = struct.unpack("<Q", self.read(8))
        self.append(self._bytes(n))

    dispatch[pickle.BINBYTES[0]] = load_binbytes
    dispatch[pickle.BINBYTES8[0]] = load_binbytes8


def _resolve(value: Any, path: Path) -> Any:
    """A stub becomes an :class:`ArrayRef` (payload left in the file) or a real array."""
    if not isinstance(value, _ArrayStub):
        return value
    version, shape, dtype, fortran, raw = value.state
    shape = tuple(int(d) for d in shape)
    if isinstance(raw, _Payload):
        ref = ArrayRef(Path(path), raw.offset, shape, np.dtype(dtype), bool(fortran))
        if ref.nbytes != raw.length:
            raise ValueError(f"array of {shape} {dtype} has {raw.length} bytes")
        return ref
    if isinstance(raw, (bytes, bytearray)):
        arr = np.frombuffer(raw, dtype=dtype)
        return arr.reshape(shape, order="F" if fortran else "C").copy()
    arr = np.empty(shape, dtype=dtype)   # an object array: its items are the list
    arr.reshape(-1)[:] = [_resolve(v, path) for v in raw]
    return arr


def index_chunk_file(path: str | os.PathLike) -> dict[str, Any] | None:
    """The chunk dict of ``path`` with every large array as an :class:`ArrayRef`, or None
    when the file is not a pickled dict this walk understands (load it whole).

    Reads the ``.npy`` header, the pickle's opcodes and the small values (a few kB for a
    VGGT-Long chunk); nothing of the point maps.

    :raises RefusedGlobalError: the pickle names a global outside the allow-list (nothing ran).
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            shape, _, dtype = read_npy_header(f)
            if dtype != np.dtype(object) or shape != ():
                return None
            outer = _IndexUnpickler(f, size, path).load()
    except RefusedGlobalError:
        raise
    except Exception:  # noqa: BLE001 - any surprise: the caller loads the file the ordinary way
        return None
    if not isinstance(outer, _ArrayStub):
        return None
    raw = outer.state[4] if outer.state is not None and len(outer.state) == 5 else None
    if not isinstance(raw, list) or len(raw) != 1 or not isinstance(raw[0], dict):
        return None
    try:
        return {str(k): _resolve(v, path) for k, v in raw[0].items()}
    except Exception:  # noqa: BLE001
        return None
