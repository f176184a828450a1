"""One cached run of chunk files, read once: what it holds, checked, with its overlap inferred.

:func:`scan_chunk_run` reads every ``chunk_<i>.npy`` of a folder exactly once and returns a
:class:`ChunkRun`:

* each file is validated (shapes, dtypes, confidences >= 0, finite rigid camera poses; NaN
  points or zero confidences are accepted: the pair falls back later);
* the run must be *one* run: every chunk's point-map size (H x W), its intrinsics (principal
  point, focal lengths) and its confidence scale must agree with ``chunk_0.npy``, or the
  error names the first file that differs and how;
* the overlap is inferred from the cached preprocessed input images (``images``,
  (F,3,H,W)): the last ``overlap`` frames of chunk i and the first ``overlap`` frames of
  chunk i+1 are the same inputs, so their images are equal.  A given ``overlap`` is
  checked against it; where the images are absent or never repeat (another model's cache)
  the given one is used, and the log says so;
* the frame counts must match VGGT-Long's chunking for that chunk size and overlap.

The chunk dicts stay in memory when the folder's files total at most ``max_cache_bytes``,
so an alignment that asks for them again (:attr:`ChunkRun.storage`, VGGT-Long's
``temp_storage`` layout) reads nothing more; above that budget only the camera poses and
intrinsics are kept and each chunk is read again, once, when a pair asks for it (a 2-chunk
cache).  :attr:`ChunkRun.reads` counts the reads of every file.
"""

from __future__ import annotations

import logging
import os
import threading
from collections import OrderedDict
from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from chunk_adapters.core.chunking import chunk_windows
from chunk_adapters.core.prediction import ChunkPrediction, ChunkValidationError, is_absent
from chunk_adapters.io.chunk_io import ChunkFileError, list_chunk_files, load_chunk_file
from chunk_adapters.io.npy_index import ArrayRef, index_chunk_file

log = logging.getLogger(__name__)

__all__ = ["ChunkRun", "scan_chunk_run", "infer_overlap", "DEFAULT_CACHE_BYTES", "OverlapMismatchError"]

#: Chunk files totalling at most this many bytes are kept in memory after the scan; a larger
#: folder is streamed (each file read once, when its pairs need it, three chunks in memory).
DEFAULT_CACHE_BYTES = 512 * 1024 ** 2
#: The arrays a streamed chunk reads into memory; the others are mapped from the file and
#: read only if something uses them.  VGGT-Long's alignment uses these two; SwiftVGGT's
#: also ``depth`` and ``depth_conf`` (:data:`SWIFT_HOT_KEYS`).
HOT_KEYS = ("world_points", "world_points_conf")
SWIFT_HOT_KEYS = HOT_KEYS + ("depth", "depth_conf")
#: Streamed chunks held at once: the pair's two and the next one, read ahead in a thread.
STREAM_CHUNKS = 3
#: Images of two frames count as the same input when they differ by at most this (RGB in [0, 1]).
IMAGE_ATOL = 1e-6
#: Largest factor between two chunks' median focal lengths / median confidences of one run.
FOCAL_FACTOR = 1.5
CONF_FACTOR = 10.0
_SMALL_KEYS = ("extrinsic", "intrinsic")


class OverlapMismatchError(ValueError):
    """The overlap given does not match the one the cached images show."""


@dataclass
class ChunkRun:
    """A scanned chunk folder.

    Attributes:
        folder: the chunk folder (only ever read).
        files: ``chunk_0.npy .. chunk_{n-1}.npy``.
        frame_counts: frames per chunk.
        image_shape: (H, W) of every chunk's point maps, pixels.
        chunk_size: chunk_0's frame count.
        overlap: frames shared by neighbouring chunks.
        overlap_source: 'images' (inferred from the cached images, a given value agreed),
            'given' (the images could not tell; the given value is used) or 'single chunk'.
        overlap_note: why the images could not tell, or None.
        n_frames: frames of the sequence.
        windows: VGGT-Long's ``[(start, end), ...]`` per chunk.
        storage: ``{'chunk_<i>': chunk dict}``, VGGT-Long's ``temp_storage`` layout; values
            are read-only mappings served from memory (or re-read once, above the budget).
        reads: how often each file was read (index = chunk).
        cached: whether every chunk dict stayed in memory after the scan.
    """

    folder: Path
    files: list[Path]
    frame_counts: list[int]
    image_shape: tuple[int, int]
    chunk_size: int
    overlap: int
    overlap_source: str
    overlap_note: str | None
    n_frames: int
    windows: list[tuple[int, int]]
    storage: dict = field(repr=False, default_factory=dict)
    reads: list[int] = field(default_factory=list)
    cached: bool = True
    streamed: bool = False
    _reader: Any = field(default=None, repr=False)

    @property
    def n_chunks(self) -> int:
        return len(self.files)

    def release(self) -> None:
        """Drop the chunk dicts held in memory (:attr:`storage` empties) and stop reading
        ahead; after this the run only describes its folder.  Whoever still holds a chunk
        dict keeps that one alive."""
        if self._reader is not None:
            self._reader.release()
        for chunk in self.storage.values():
            chunk.release()
        self.storage.clear()

    def raise_deferred(self) -> None:
        """Raise the first problem found in a streamed chunk's values while the run was
        aligned (the scan checks them only when the chunk is read); nothing when there is none.

        :raises ChunkFileError: naming the file, as the scan would have."""
        errors = getattr(self._reader, "errors", None)
        if errors:
            raise errors[min(errors)]

    def warm_with(self, fn: Callable[[int, dict], None] | None) -> None:
        """Streaming: call ``fn(i, chunk dict)`` for every chunk read from now on, in the
        read-ahead thread, right after the chunk's checks (e.g. to take medians the next pair
        will need while the current pair is aligned).  ``fn`` may only fill caches keyed by
        the arrays' values: a failure is logged and ignored.  No effect on a run held in memory."""
        if self._reader is not None:
            self._reader.warm = fn

    def keys_set(self, index: int) -> tuple[str, ...]:
        """The keys of chunk ``index``'s dict whose value is not None (known from the scan)."""
        return self.storage[f"chunk_{index}"].keys_set()

    def summary(self) -> dict:
        """The run's facts for a diagnostics file (JSON-ready)."""
        return {"chunk_dir": str(self.folder), "chunk_size": self.chunk_size, "overlap": self.overlap,
                "overlap_source": self.overlap_source, "overlap_note": self.overlap_note,
                "n_chunks": self.n_chunks, "n_frames": self.n_frames, "image_hw": list(self.image_shape),
                "chunk_reads": list(self.reads), "chunks_in_memory": self.cached, "streamed": self.streamed}


class _Reader:
    """Reads chunk files, counting reads; keeps the small arrays of every chunk and either
    the whole dicts (``keep``) or, streaming, the last :data:`STREAM_CHUNKS` chunks.

    Streaming, each file was indexed by the scan (:func:`~chunk_adapters.io.npy_index.index_chunk_file`);
    a chunk is loaded when first used: its ``hot_keys`` arrays read into memory, the other
    large arrays mapped from the file, then checked by ``check(i, dict)`` (the scan's value
    checks, which the scan could not do without reading the file).  Loading chunk i starts
    reading chunk i+1 in a background thread (file reads release the GIL), so the alignment
    of one pair and the reading of the next chunk overlap.  A chunk whose check fails is
    recorded in :attr:`errors`; the run is then refused at its end (:meth:`ChunkRun.raise_deferred`).
    """

    def __init__(self, files: list[Path], keep: bool, hot_keys: tuple[str, ...] = HOT_KEYS,
                 loader: Callable[[Path], dict] = load_chunk_file):
        self.files = files
        self.keep = keep
        self.hot_keys = tuple(hot_keys)
        self.loader = loader
        self.reads = [0] * len(files)
        self.small: dict[int, dict] = {}
        self.full: dict[int, dict] = {}
        self.index: dict[int, dict | None] = {}
        self.errors: dict[int, ChunkFileError] = {}
        self.check = None                      # check(i, d): raises ChunkFileError (streaming)
        self.warm = None                       # warm(i, d): fills caches of the chunk's values (streaming)
        self.checked: set[int] = set()
        self.lru: "OrderedDict[int, dict]" = OrderedDict()
        self._pending: dict[int, Future] = {}
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

    def release(self) -> None:
        """Forget every cached chunk dict (the small arrays stay) and stop reading ahead."""
        for fut in self._pending.values():
            fut.cancel()
        self._pending.clear()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self.full.clear()
        self.lru.clear()

    def read(self, i: int) -> dict:
        self.reads[i] += 1
        return self.loader(self.files[i])

    def _load(self, i: int) -> dict:
        """Chunk i's dict, read (hot keys) or mapped (the rest) through its index, then checked."""
        idx = self.index.get(i)
        if idx is None:
            d = self.read(i)
        else:
            if not self.files[i].is_file():
                raise ChunkFileError(f"chunk file not found: {self.files[i]}")
            with self._lock:
                self.reads[i] += 1
            d = {}
            try:
                for key, value in idx.items():
                    if isinstance(value, ArrayRef):
                        value = value.read() if key in self.hot_keys else value.memmap()
                    d[key] = value
            except FileNotFoundError:
                raise ChunkFileError(f"chunk file not found: {self.files[i]}") from None
            except (OSError, ValueError) as exc:
                raise ChunkFileError(f"chunk file {self.files[i]} cannot be read ({exc})") from None
        for v in d.values():
            if isinstance(v, np.ndarray):
                v.flags.writeable = False
        if self.check is not None and i not in self.checked:
            try:
                self.check(i, d)
            except ChunkFileError as exc:
                self.errors.setdefault(i, exc)
                raise
            self.checked.add(i)
            if self.warm is not None:
                try:
                    self.warm(i, d)
                except Exception as exc:  # noqa: BLE001 - a cache left cold costs time, never the run
                    log.warning("warming chunk %d's caches failed (%s: %s); they are computed when used",
                                i, type(exc).__name__, exc)
        return d

    def _prefetch(self, i: int) -> None:
        if i >= len(self.files) or i in self.lru or i in self._pending or i in self.errors:
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="chunk-read-ahead")
        self._pending[i] = self._pool.submit(self._load, i)

    def full_dict(self, i: int) -> dict:
        if i in self.full:
            return self.full[i]
        if i in self.lru:
            self.lru.move_to_end(i)
            return self.lru[i]
        fut = self._pending.pop(i, None)
        d = fut.result() if fut is not None else self._load(i)
        self.lru[i] = d
        while len(self.lru) > (STREAM_CHUNKS - 1 if self.check is not None else 2):
            self.lru.popitem(last=False)
        if self.check is not None:
            self._prefetch(i + 1)
        return d


class _CachedChunk(Mapping):
    """Chunk i's dict, read-only: camera poses and intrinsics from the scan, the rest from
    memory or (above the cache budget) from its file, read once per use window.  The scan
    validated it (``validated``: converters do not check it again)."""

    validated = True

    @property
    def unusable(self) -> str | None:
        """Why the chunk has no usable pixel (its pairs fall back), or None (a streamed chunk
        is read and checked first)."""
        if self._reader.check is not None and self._index not in self._reader.checked:
            self._reader.full_dict(self._index)
        return self._reader.small[self._index]["_unusable"]

    def __init__(self, reader: _Reader, index: int):
        self._reader = reader
        self._index = index

    def __getitem__(self, key: str) -> Any:
        small = self._reader.small[self._index]
        if key in small:
            return small[key]
        return self._reader.full_dict(self._index)[key]

    def release(self) -> None:
        """Drop the reader's cached dicts (shared by every chunk of the run)."""
        self._reader.release()

    def keys_set(self) -> tuple[str, ...]:
        """Keys whose value is not None, known without reading the file again."""
        return tuple(self._reader.small[self._index]["_set"])

    def _keys(self) -> list[str]:
        return list(self._reader.small[self._index]["_keys"])

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys())

    def __len__(self) -> int:
        return len(self._keys())

    def __contains__(self, key: object) -> bool:
        return key in self._keys()


# --------------------------------------------------------------------------- overlap
def _image_overlaps(prev: np.ndarray, cur: np.ndarray) -> set[int]:
    """Every k in [1, len(prev)), k <= len(cur), with ``prev[-k:] == cur[:k]`` (the same inputs).

    :param prev, cur: (F,3,H,W) cached images of chunk i and chunk i+1.
    """
    a = np.asarray(prev, dtype=np.float32).reshape(len(prev), -1)
    b = np.asarray(cur, dtype=np.float32).reshape(len(cur), -1)
    if a.shape[1] != b.shape[1]:
        return set()
    cols = slice(None, None, 97)          # a sparse sample of each frame: a necessary condition, cheap
    out = set()
    for j in np.flatnonzero(np.abs(a[:, cols] - b[0, cols]).max(axis=1) <= IMAGE_ATOL):
        k = len(a) - int(j)               # a candidate, confirmed on every value
        if 1 <= k < len(a) and k <= len(b) and (np.array_equal(a[-k:], b[:k])
                                                 or np.abs(a[-k:] - b[:k]).max() <= IMAGE_ATOL):
            out.add(k)
    return out


def infer_overlap(per_pair: list[set[int] | None], files: list[Path]) -> tuple[int | None, str | None]:
    """The one overlap every pair's images agree on, or (None, why not).

    :param per_pair: for pair i (files i, i+1), the overlaps its images allow, or None when
        either chunk has no ``images``.
    :raises ChunkFileError: when some pairs' images show an overlap and another pair's
        show none or a different one (the folder mixes runs).
    """
    known = [(i, s) for i, s in enumerate(per_pair) if s is not None]
    if not known:
        return None, "the chunk files hold no 'images'"
    matched = [(i, s) for i, s in known if s]
    if not matched:
        return None, ("no chunk's first frame repeats a frame of the chunk before it in the cached 'images' "
                      "(another model's cache?)")
    for i, s in known:
        if not s:
            j, sj = matched[0]
            raise ChunkFileError(
                f"chunk file {files[i + 1]}: its first frames repeat no frame of {files[i].name} (cached 'images'), "
                f"while {files[j + 1].name} repeats the last {min(sj)} frames of {files[j].name}: the chunk folder "
                f"mixes runs (one folder must hold the chunk files of one run)")
    common = set.intersection(*[s for _, s in matched])
    if not common:
        i0, s0 = matched[0]
        for i, s in matched[1:]:
            if not (s & s0):
                raise ChunkFileError(
                    f"chunk file {files[i + 1]}: it shares {sorted(s)} frames with {files[i].name}, but "
                    f"{files[i0 + 1].name} shares {sorted(s0)} with {files[i0].name} (cached 'images'): the chunk "
                    f"folder mixes runs with different overlaps")
    if len(common) > 1:
        return None, f"the cached images allow several overlaps {sorted(common)} (repeated frames)"
    return next(iter(common)), None


# --------------------------------------------------------------------------- consistency
#: At most this many confidences (a fixed stride through the array) decide a chunk's confidence scale.
CONF_SAMPLE = 1 << 16


def _conf_scale(conf: np.ndarray) -> tuple[float, bool] | None:
    """(median of the positive finite confidences, whether they are VGGT-style >= 1: their 1st
    percentile at least 0.999), or None; both taken on a fixed-stride sample of at most
    :data:`CONF_SAMPLE` values (a 10x factor and a 1 % tail need no more; every value would
    cost two partitions of the whole chunk per file)."""
    c = np.asarray(conf).reshape(-1)
    c = np.asarray(c[::max(1, c.size // CONF_SAMPLE)], dtype=np.float32)
    with np.errstate(invalid="ignore"):
        c = c[np.isfinite(c) & (c > 0)]
    if c.size == 0:
        return None
    return float(np.median(c)), bool(np.percentile(c, 1) >= 1.0 - 1e-3)


def _intrinsics_summary(K: np.ndarray | None) -> tuple[float, float, float, float] | None:
    """(median fx, median fy, median cx, median cy) in pixels, or None."""
    if K is None:
        return None
    K = np.asarray(K, dtype=np.float64)
    if K.ndim != 3 or K.shape[1:] != (3, 3) or not np.all(np.isfinite(K)):
        return None
    return (float(np.median(K[:, 0, 0])), float(np.median(K[:, 1, 1])), float(np.median(K[:, 0, 2])),
            float(np.median(K[:, 1, 2])))


def _check_same_run(path: Path, ref_path: Path, chunk: ChunkPrediction, ref: dict) -> None:
    """Raise :class:`ChunkFileError` when ``chunk`` cannot come from the run of ``ref``."""
    mixed = "the chunk folder mixes runs (one folder must hold the chunk files of one run)"
    hw = chunk.image_shape
    if hw != ref["hw"]:
        raise ChunkFileError(f"chunk file {path}: point maps are {hw[0]}x{hw[1]} pixels, but {ref_path.name} has "
                             f"{ref['hw'][0]}x{ref['hw'][1]}: {mixed}")
    K = _intrinsics_summary(chunk.intrinsics)
    K0 = ref["K"]
    if (K is None) != (K0 is None):
        has, lacks = (path.name, ref_path.name) if K is not None else (ref_path.name, path.name)
        raise ChunkFileError(f"chunk file {path}: {has} has intrinsics and {lacks} has none: {mixed}")
    if K is not None:
        H, W = hw
        tol = max(1.0, 0.02 * max(H, W))
        if abs(K[2] - K0[2]) > tol or abs(K[3] - K0[3]) > tol:
            raise ChunkFileError(f"chunk file {path}: principal point ({K[2]:.2f}, {K[3]:.2f}) px, but "
                                 f"{ref_path.name} has ({K0[2]:.2f}, {K0[3]:.2f}) px: {mixed}")
        for name, v, v0 in (("fx", K[0], K0[0]), ("fy", K[1], K0[1])):
            if not (v0 / FOCAL_FACTOR <= v <= v0 * FOCAL_FACTOR):
                raise ChunkFileError(f"chunk file {path}: focal length {name} {v:.2f} px, but {ref_path.name} has "
                                     f"{v0:.2f} px (more than {FOCAL_FACTOR}x apart): {mixed}")
    cs, cs0 = _conf_scale(chunk.conf), ref["conf"]
    if cs is not None and cs0 is not None:
        (m, vggt), (m0, vggt0) = cs, cs0
        if vggt != vggt0 or not (m0 / CONF_FACTOR <= m <= m0 * CONF_FACTOR):
            def kind(v: bool) -> str:
                return ">= 1 (VGGT-style)" if v else "partly < 1"
            raise ChunkFileError(f"chunk file {path}: confidences have median {m:.4g} and are {kind(vggt)}, but "
                                 f"{ref_path.name}'s have median {m0:.4g} and are {kind(vggt0)}: {mixed}")


# --------------------------------------------------------------------------- the scan
def _checked(path: Path, d: dict) -> tuple[ChunkPrediction, str | None]:
    """Chunk dict ``d`` validated: (the prediction, why its pixels are unusable or None).

    :raises ChunkFileError: a fatal problem (shapes, dtypes, negative confidences, poses)."""
    chunk = ChunkPrediction.from_vggt_long(d, validate=False)
    try:
        chunk.validate()
    except ChunkValidationError as exc:
        try:
            chunk.validate(require_usable=False)     # fatal unless only the pixels are unusable
        except ChunkValidationError as fatal:
            raise ChunkFileError(f"chunk file {path}: {fatal}") from None
        return chunk, str(exc)
    return chunk, None


def _run_ref(chunk: ChunkPrediction) -> dict:
    """What every chunk of a run must share with chunk 0 (see :func:`_check_same_run`)."""
    return {"hw": chunk.image_shape, "K": _intrinsics_summary(chunk.intrinsics), "conf": _conf_scale(chunk.conf)}


def _small(d: dict, unusable: str | None) -> dict:
    return {"extrinsic": d["extrinsic"], "intrinsic": d.get("intrinsic"), "_keys": tuple(d),
            "_set": tuple(k for k, v in d.items() if not is_absent(v)), "_unusable": unusable}


def _scan_in_memory(files: list[Path], reader: _Reader) -> tuple[list[int], list, dict]:
    """Read and check every file once, keeping the dicts when ``reader.keep`` (else only the
    small arrays: the pairs read the files again).  (frame counts, per-pair overlaps, chunk 0's ref)."""
    counts: list[int] = []
    per_pair: list[set[int] | None] = []
    ref: dict | None = None
    prev_images = None
    for i, p in enumerate(files):
        d = reader.read(i)
        chunk, unusable = _checked(p, d)
        if ref is None:
            ref = _run_ref(chunk)
        else:
            _check_same_run(p, files[0], chunk, ref)
        counts.append(chunk.num_frames)
        images = chunk.images
        if i > 0:
            per_pair.append(None if images is None or prev_images is None else _image_overlaps(prev_images, images))
        prev_images = images
        reader.small[i] = _small(d, unusable)
        if reader.keep:
            reader.full[i] = d
        del d, chunk
    return counts, per_pair, ref


def _placeholder(value: Any) -> Any:
    """An :class:`ArrayRef` as a zero-memory array of its shape and dtype (structure checks)."""
    if isinstance(value, ArrayRef):
        return np.broadcast_to(np.zeros((), dtype=value.dtype), value.shape)
    return value


def _images_entry(reader: _Reader, i: int) -> Any:
    """Chunk i's ``images`` entry as stored: an :class:`ArrayRef` (from its index), an array,
    or None where it has none."""
    idx = reader.index.get(i)
    value = reader.loader(reader.files[i]).get("images") if idx is None else idx.get("images")
    return None if value is None or is_absent(value) else value


def _images(reader: _Reader, i: int, frames: slice | None = None) -> np.ndarray | None:
    """Chunk i's cached ``images`` (or ``frames`` of them), read from its index."""
    value = _images_entry(reader, i)
    if isinstance(value, ArrayRef):
        return value.read(frames)
    if value is None:
        return None
    value = np.asarray(value)
    return value if frames is None else value[frames]


#: The streamed overlap check compares, per frame, one in :data:`IMAGE_SAMPLE_EVERY` blocks of
#: :data:`IMAGE_SAMPLE_BLOCK` values of the cached images (a quarter of the file's pages).
IMAGE_SAMPLE_BLOCK = 1024
IMAGE_SAMPLE_EVERY = 4


def _sampled_images(reader: _Reader, i: int, frames: slice) -> np.ndarray | None:
    """``frames`` of chunk i's cached ``images``, each frame's values in blocks of
    :data:`IMAGE_SAMPLE_BLOCK` of which every :data:`IMAGE_SAMPLE_EVERY`-th is kept, copied
    from the file's mapping (only those pages are read); (frames, kept values) float32."""
    value = _images_entry(reader, i)
    if value is None:
        return None
    mapped = value.memmap() if isinstance(value, ArrayRef) else np.asarray(value)
    try:
        sel = mapped[frames]
        nf = sel.shape[0]
        flat = sel.reshape(nf, -1)
        b = IMAGE_SAMPLE_BLOCK
        usable = flat.shape[1] // b * b
        if usable == 0:
            return np.array(flat, dtype=np.float32)
        return np.array(flat[:, :usable].reshape(nf, -1, b)[:, ::IMAGE_SAMPLE_EVERY], dtype=np.float32)
    finally:
        del mapped


def _scan_streamed(files: list[Path], reader: _Reader) -> tuple[list[int], list, dict]:
    """Index every file (structure, shapes, camera poses, intrinsics: a few kB each) and
    infer the overlap from the first pair's images; the values of each chunk are checked when
    the chunk is first read (:meth:`_Reader._load`).  Returns as :func:`_scan_in_memory`,
    with per-pair overlaps for the first pair only (all pairs when that one cannot tell)."""
    counts: list[int] = []
    for i, p in enumerate(files):
        idx = index_chunk_file(p) if reader.loader is load_chunk_file else None
        if idx is None:                           # not indexable (or another host's cache): the ordinary load
            d = reader.read(i)
            _, unusable = _checked(p, d)
            reader.small[i] = _small(d, unusable)
            counts.append(int(np.asarray(d["world_points"]).shape[0]))
            reader.index[i] = None
            del d
            continue
        for key in ("world_points", "world_points_conf", "extrinsic"):
            if key not in idx:
                raise ChunkFileError(f"chunk file {p}: missing key '{key}'")
        shapes = {k: _placeholder(v) for k, v in idx.items()}
        chunk = ChunkPrediction.from_vggt_long(shapes, validate=False)
        try:
            chunk.validate(require_usable=False)  # structure and camera poses; the values on first read
        except ChunkValidationError as fatal:
            raise ChunkFileError(f"chunk file {p}: {fatal}") from None
        reader.index[i] = idx
        reader.small[i] = _small(idx, None)
        counts.append(chunk.num_frames)
    per_pair: list[set[int] | None] = []
    if len(files) > 1:
        first = [_images(reader, 0), _images(reader, 1)]
        per_pair.append(None if first[0] is None or first[1] is None else _image_overlaps(*first))
        if per_pair[0] is not None and len(per_pair[0]) != 1:   # the first pair cannot tell: ask every pair
            prev = first[1]
            for i in range(2, len(files)):
                cur = _images(reader, i)
                per_pair.append(None if cur is None or prev is None else _image_overlaps(prev, cur))
                prev = cur
        del first
    return counts, per_pair, {}


def _stream_check(files: list[Path], reader: _Reader, ref: dict, overlap: int, pair_checked: set[int]):
    """The value checks of a streamed chunk, run when it is first read: validity, the same run
    as chunk 0, and that its first ``overlap`` cached images are its predecessor's last."""

    def check(i: int, d: dict) -> None:
        p = files[i]
        chunk, unusable = _checked(p, d)
        reader.small[i]["_unusable"] = unusable
        if i == 0:
            ref.update(_run_ref(chunk))
        else:
            if not ref:
                reader.full_dict(0)
            _check_same_run(p, files[0], chunk, ref)
        if i > 0 and (i - 1) not in pair_checked and chunk.images is not None:
            # a sample of both overlaps (a mixed folder differs nearly everywhere), copied from
            # short-lived mappings: the images are neither read whole nor kept resident
            prev = _sampled_images(reader, i - 1, slice(-overlap, None))
            if prev is not None:
                cur = _sampled_images(reader, i, slice(0, overlap))
                if cur is None or prev.shape != cur.shape or not (np.array_equal(prev, cur)
                                                                  or np.abs(prev - cur).max() <= IMAGE_ATOL):
                    raise ChunkFileError(
                        f"chunk file {p}: its first {overlap} frames are not the last {overlap} of {files[i - 1].name} "
                        f"(cached 'images'), while the first chunks of the folder overlap by {overlap}: the chunk "
                        f"folder mixes runs (one folder must hold the chunk files of one run)")
            pair_checked.add(i - 1)

    return check


def scan_chunk_run(folder: str | os.PathLike, overlap: int | None = None,
                   max_cache_bytes: int = DEFAULT_CACHE_BYTES, hot_keys: tuple[str, ...] = HOT_KEYS,
                   loader: Callable[[Path], dict] | None = None) -> ChunkRun:
    """Read, check and describe a chunk folder; see the module docstring.

    :param loader: ``loader(path) -> chunk dict`` in VGGT-Long's keys (default
        :func:`~chunk_adapters.io.chunk_io.load_chunk_file`; another host's cache supplies its own,
        e.g. DA3-Streaming's :func:`chunk_adapters.align.da3.load_da3_chunk_dict`; such a cache
        above the budget is read whole when its pairs need it, not indexed).

    :param overlap: the overlap the user expects, in frames, or None to infer it.
    :param max_cache_bytes: keep the chunk dicts in memory when the files total at most
        this; above it the run is streamed (each file read once, when its pairs need it;
        its values checked then, and a failed check refuses the run at its end).
    :param hot_keys: the arrays a streamed chunk reads into memory (the others are mapped).
    :raises ChunkFileError: a missing, truncated, malformed or foreign chunk file (named).
    :raises OverlapMismatchError: ``overlap`` disagrees with the cached images (both numbers).
    :raises ValueError: ``overlap`` outside [1, chunk size), or no overlap can be known.
    """
    folder = Path(folder)
    files = list_chunk_files(folder)
    total = sum(p.stat().st_size for p in files)
    reader = _Reader(files, keep=total <= int(max_cache_bytes), hot_keys=hot_keys, loader=loader or load_chunk_file)
    streamed = not reader.keep and int(max_cache_bytes) > 0
    counts, per_pair, ref = (_scan_streamed if streamed else _scan_in_memory)(files, reader)
    chunk_size = counts[0]
    if chunk_size < 2:
        raise ChunkFileError(f"chunk file {files[0]} has {chunk_size} frame: a chunk needs at least 2 frames "
                             f"(pairs are aligned on an overlap of >= 1 frame, fewer than the chunk size)")
    if overlap is not None and not (1 <= int(overlap) < chunk_size):
        raise ValueError(f"--overlap {overlap} must be in [1, chunk size {chunk_size}) (chunk size from chunk_0.npy)")
    note = None
    if len(files) == 1:
        ov, source = (int(overlap) if overlap is not None else chunk_size - 1), "single chunk"
    else:
        inferred, note = infer_overlap(per_pair, files)
        if inferred is not None:
            if overlap is not None and int(overlap) != inferred:
                raise OverlapMismatchError(
                    f"--overlap {overlap} does not match the cache in {folder}: the last {inferred} frames of each "
                    f"chunk are the first {inferred} of the next (identical cached images), so the run used "
                    f"overlap {inferred}; drop --overlap or pass {inferred}")
            ov, source = inferred, "images"
        elif overlap is not None:
            ov, source = int(overlap), "given"
            log.warning("overlap not inferred from %s (%s): using the given overlap %d", folder, note, ov)
        else:
            raise ValueError(f"cannot infer the overlap of the chunks in {folder} ({note}); give it with --overlap")
    n = len(files)
    step = chunk_size - ov
    n_frames = (n - 1) * step + counts[-1] if n > 1 else counts[0]
    windows = chunk_windows(n_frames, chunk_size, ov)
    if len(windows) != n or any(b - a != c for (a, b), c in zip(windows, counts)):
        raise ChunkFileError(
            f"chunk files in {folder} have frame counts {counts[:6]}{'...' if n > 6 else ''}, which do not match "
            f"VGGT-Long chunking with chunk size {chunk_size} and overlap {ov}")
    storage = {f"chunk_{i}": _CachedChunk(reader, i) for i in range(n)}
    if streamed:
        reader.check = _stream_check(files, reader, ref, ov, {0} if per_pair and per_pair[0] else set())
        reader.full_dict(0)                       # chunk 0: the run's reference (and chunk 1 read ahead)
    hw = ref["hw"]
    log.info("chunk folder %s: %d chunks of %d frames, overlap %d (%s), %d frames, %dx%d point maps%s", folder, n,
             chunk_size, ov, source, n_frames, *hw, "" if reader.keep else
             f"; {total / 2 ** 20:.0f} MiB of files: " + ("streamed, each read once" if streamed else
                                                           "re-read per pair"))
    return ChunkRun(folder=folder, files=files, frame_counts=counts, image_shape=hw, chunk_size=chunk_size,
                    overlap=ov, overlap_source=source, overlap_note=note, n_frames=n_frames, windows=windows,
                    storage=storage, reads=reader.reads, cached=reader.keep, streamed=streamed, _reader=reader)
