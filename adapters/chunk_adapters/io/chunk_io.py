"""VGGT-Long chunk files (``chunk_{i}.npy``: a pickled dict) and a lazy chunk store."""

from __future__ import annotations

import os
import re
from collections import OrderedDict
from pathlib import Path
from typing import Callable, Mapping, Sequence

from chunk_adapters.core.prediction import ChunkPrediction, ChunkValidationError
from chunk_adapters.io.safe_pickle import ChunkFileError, PlainArrayError, RefusedGlobalError, load_pickled_npy

__all__ = ["chunk_path", "load_chunk_file", "list_chunk_files", "ChunkStore", "MemoryChunkStore", "ChunkFileError"]

_CHUNK_RE = re.compile(r"^chunk_(\d+)\.npy$")


def chunk_path(folder: str | os.PathLike, index: int) -> Path:
    return Path(folder) / f"chunk_{int(index)}.npy"


def load_chunk_file(path: str | os.PathLike) -> dict:
    """Load one VGGT-Long chunk dict (also SwiftVGGT's, Pi3's, MapAnything's and a loop
    chunk's), unpickled through the allow-list of :mod:`chunk_adapters.io.safe_pickle`.

    :raises ChunkFileError: missing, truncated or malformed file, or one that names a global
        outside the allow-list (:class:`~chunk_adapters.io.safe_pickle.RefusedGlobalError`,
        refused before anything in it ran); the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise ChunkFileError(f"chunk file not found: {path}")
    try:
        obj = load_pickled_npy(path)
    except PlainArrayError:
        raise ChunkFileError(f"chunk file {path} does not hold a VGGT-Long chunk dict (got ndarray)") from None
    except RefusedGlobalError as exc:
        if exc.module == "depth_anything_3.specs":
            raise ChunkFileError(f"chunk file {path} holds a DA3-Streaming Prediction (a pickled depth_anything_3 "
                                 f"object), not a VGGT-Long chunk dict: use --host da3-streaming") from None
        raise
    if not isinstance(obj, dict):
        raise ChunkFileError(f"chunk file {path} does not hold a VGGT-Long chunk dict (got {type(obj).__name__})")
    for key in ("world_points", "world_points_conf", "extrinsic"):
        if key not in obj:
            raise ChunkFileError(f"chunk file {path}: missing key '{key}'")
    return obj


def list_chunk_files(folder: str | os.PathLike) -> list[Path]:
    """``chunk_0.npy .. chunk_{n-1}.npy`` of a folder, in order.

    :raises ChunkFileError: when the folder is missing, has no chunk files or has a gap.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ChunkFileError(f"chunk folder not found: {folder}")
    found = {}
    for p in folder.iterdir():
        m = _CHUNK_RE.match(p.name)
        if m:
            found[int(m.group(1))] = p
    if not found:
        raise ChunkFileError(f"no chunk_<i>.npy files in {folder}")
    n = max(found) + 1
    missing = [i for i in range(n) if i not in found]
    if missing:
        raise ChunkFileError(f"missing chunk file {chunk_path(folder, missing[0])} ({len(missing)} missing of {n})")
    return [found[i] for i in range(n)]


class MemoryChunkStore:
    """:class:`ChunkStore` for chunks a host keeps in memory instead of on disk.

    Used for VGGT-Long's ``temp_files_location: cpu_memory`` (``temp_storage['chunk_{i}']``)
    and SwiftVGGT's ``temporal_chunk_list``.  Same interface as :class:`ChunkStore`.

    :param fetch: ``fetch(i) -> host dict`` of chunk i (raises KeyError/IndexError if absent).
    :param chunk_indices: the host's ``[(start, end), ...]`` frame ranges.
    :param convert: ``convert(host_dict, frame_range) -> ChunkPrediction`` (default:
        :meth:`ChunkPrediction.from_vggt_long`).
    :param capacity: converted chunks kept (2 covers one pair).
    """

    def __init__(self, fetch: Callable[[int], Mapping], chunk_indices: Sequence[tuple[int, int]],
                 convert: Callable[[Mapping, range], ChunkPrediction] | None = None, capacity: int = 2,
                 name: str = "host memory"):
        self.fetch = fetch
        self.chunk_indices = [tuple(map(int, r)) for r in chunk_indices]
        self.convert = convert or (lambda d, rng: ChunkPrediction.from_vggt_long(d, rng))
        self.capacity = max(1, int(capacity))
        self.name = name
        self._cache: "OrderedDict[int, ChunkPrediction]" = OrderedDict()

    def __len__(self) -> int:
        return len(self.chunk_indices)

    def get(self, index: int) -> ChunkPrediction:
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        if not 0 <= index < len(self.chunk_indices):
            raise IndexError(f"chunk {index} outside 0..{len(self.chunk_indices) - 1}")
        a, b = self.chunk_indices[index]
        try:
            data = self.fetch(index)
        except (KeyError, IndexError) as exc:
            raise ChunkFileError(f"chunk {index} not found in {self.name} ({exc})") from None
        try:
            chunk = self.convert(data, range(a, b))
        except ChunkValidationError as exc:
            raise ChunkFileError(f"chunk {index} in {self.name}: {exc}") from None
        self.put(index, chunk)
        return chunk

    __getitem__ = get

    def put(self, index: int, chunk: ChunkPrediction) -> None:
        self._cache[index] = chunk
        self._cache.move_to_end(index)
        while len(self._cache) > self.capacity:
            self._cache.popitem(last=False)


class ChunkStore(MemoryChunkStore):
    """Loads chunks of a VGGT-Long run from its chunk files on demand, as
    :class:`ChunkPrediction` (a small LRU cache); errors name the file.

    :param folder: the host's ``result_unaligned_dir``.
    :param chunk_indices: the host's ``[(start, end), ...]`` frame ranges.
    :param capacity: chunks kept in memory (2 covers one pair).
    """

    def __init__(self, folder: str | os.PathLike, chunk_indices: Sequence[tuple[int, int]], capacity: int = 2):
        self.folder = Path(folder)
        super().__init__(lambda i: load_chunk_file(chunk_path(self.folder, i)), chunk_indices, capacity=capacity,
                         name=str(self.folder))
