"""DA3-Streaming's chunk files, read and written without the ``depth_anything_3`` package.

DA3-Streaming saves each chunk with ``np.save(path, predictions)``: a 0-d object array holding
a pickled ``depth_anything_3.specs.Prediction`` (a dataclass).  Its fields, as the host leaves
them (``da3_streaming.py``, ``process_single_chunk``):

* ``depth`` (N,H,W) float32 (``np.squeeze`` of the model's (N,H,W,1)), chunk units along z;
* ``conf`` (N,H,W) float32, the model's confidence minus 1 (>= 0);
* ``extrinsics`` (N,3,4) float32 **world-to-camera** (chunk frame to camera);
* ``intrinsics`` (N,3,3) float32, pixels of the H x W maps;
* ``processed_images`` (N,H,W,3) uint8, the model's input frames;
* ``is_metric``, ``sky``, ``gaussians``, ``aux``, ``scale_factor`` (not used for alignment;
  the host's ``aux`` is an ``addict.Dict``, DA3's ``OutputProcessor._extract_aux``).

No world points are stored: the host unprojects the depth itself
(:func:`chunk_adapters.align.da3.depth_to_points`).

Reading goes through the allow-list unpickler of :mod:`chunk_adapters.io.safe_pickle`, with
the package's classes mapped to :class:`Da3Prediction` (``Gaussians`` to :class:`Da3Gaussians`,
``addict.addict.Dict`` to :class:`Da3Aux`) and numpy's array globals admitted, nothing else;
so neither ``depth_anything_3`` nor ``addict`` is ever imported (nor needed).  Writing
produces the host's byte layout naming ``depth_anything_3.specs.Prediction``, so the real
host (and ``np.load`` with the package installed) reads our files as its own.
"""

from __future__ import annotations

import io
import os
import pickle
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from chunk_adapters.io.atomic import atomic_write
from chunk_adapters.io.safe_pickle import ChunkFileError, PlainArrayError, load_pickled_npy

__all__ = ["Da3Prediction", "Da3Gaussians", "Da3Aux", "load_da3_chunk_file", "save_da3_chunk_file",
           "dumps_da3_prediction", "DA3_MODULE", "ADDICT_MODULE"]

#: The module of DA3's classes, as named inside its pickles.
DA3_MODULE = "depth_anything_3.specs"
#: The module of ``addict.Dict`` (the class of the host's ``Prediction.aux``), as its pickles name it.
ADDICT_MODULE = "addict.addict"


@dataclass
class Da3Prediction:
    """Stand-in for ``depth_anything_3.specs.Prediction`` (same fields, same order).

    Shapes: N frames, H x W pixels; see the module docstring for units and frames.
    ``extra`` keeps any field a later version of the class adds (not written back).
    """

    depth: np.ndarray
    is_metric: int = 0
    sky: np.ndarray | None = None
    conf: np.ndarray | None = None
    extrinsics: np.ndarray | None = None
    intrinsics: np.ndarray | None = None
    processed_images: np.ndarray | None = None
    gaussians: Any = None
    aux: dict | None = None
    scale_factor: float | None = None
    extra: dict = field(default_factory=dict, repr=False, compare=False)

    def __setstate__(self, state: dict) -> None:
        names = {f.name for f in fields(self)} - {"extra"}
        for f in fields(self):
            if f.name != "extra":
                setattr(self, f.name, state.get(f.name, None if f.name != "is_metric" else 0))
        self.extra = {k: v for k, v in state.items() if k not in names}

    def __getstate__(self) -> dict:
        """The real class's ``__dict__``: its ten fields, nothing of ours."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "extra"}


@dataclass
class Da3Gaussians:
    """Stand-in for ``depth_anything_3.specs.Gaussians`` (3DGS output; never used here)."""

    means: Any = None
    scales: Any = None
    rotations: Any = None
    harmonics: Any = None
    opacities: Any = None

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)


class Da3Aux(dict):
    """Stand-in for ``addict.Dict`` (a dict subclass; the host's ``Prediction.aux``): a dict.

    addict pickles a ``Dict`` as the class, its items and itself as the state (its
    ``__setstate__`` updates the dict with it); this class reads that back."""

    def __setstate__(self, state: dict) -> None:
        self.update(state)


#: what DA3's pickles name -> the stand-ins (the names are :data:`~chunk_adapters.io.safe_pickle.STAND_IN_NAMES`)
_STAND_INS = {(DA3_MODULE, "Prediction"): Da3Prediction, (DA3_MODULE, "Gaussians"): Da3Gaussians,
              (ADDICT_MODULE, "Dict"): Da3Aux}


def load_da3_chunk_file(path: str | os.PathLike) -> Da3Prediction:
    """One DA3-Streaming chunk file as a :class:`Da3Prediction` (arrays as stored).

    :raises ChunkFileError: missing, truncated, not a pickled ``Prediction`` (a VGGT-Long chunk
        dict is named as such), missing ``depth``/``conf``/``extrinsics``/``intrinsics``, or
        naming a global outside the allow-list (a torch tensor, or code: refused before anything
        in the file ran, :class:`~chunk_adapters.io.safe_pickle.RefusedGlobalError`).
    """
    path = Path(path)
    if not path.is_file():
        raise ChunkFileError(f"chunk file not found: {path}")
    try:
        obj = load_pickled_npy(path, stand_ins=_STAND_INS, layout=" as a DA3-Streaming chunk")
    except PlainArrayError as exc:
        raise ChunkFileError(f"chunk file {path} holds a plain {exc.dtype} array, not a DA3-Streaming "
                             f"Prediction") from None
    if isinstance(obj, dict):
        raise ChunkFileError(f"chunk file {path} holds a VGGT-Long chunk dict, not a DA3-Streaming Prediction "
                             f"(use --host vggt-long or swiftvggt)")
    if not isinstance(obj, Da3Prediction):
        raise ChunkFileError(f"chunk file {path} does not hold a DA3-Streaming Prediction (got {type(obj).__name__})")
    for name in ("depth", "conf", "extrinsics", "intrinsics"):
        if getattr(obj, name) is None:
            raise ChunkFileError(f"chunk file {path}: the Prediction has no '{name}' (DA3-Streaming's alignment "
                                 f"needs depth, conf, extrinsics and intrinsics)")
    return obj


class _Da3Pickler(pickle._Pickler):  # noqa: SLF001 - the pure-Python pickler lets save_global be overridden
    """Pickles :class:`Da3Prediction` / :class:`Da3Gaussians` / :class:`Da3Aux` under the
    host's own class names."""

    _NAMES = {cls: key for key, cls in _STAND_INS.items()}

    def save_global(self, obj: Any, name: str | None = None) -> None:
        if obj in self._NAMES:
            module, qualname = self._NAMES[obj]
            self.write(pickle.GLOBAL + f"{module}\n{qualname}\n".encode("ascii"))
            self.memoize(obj)
            return
        super().save_global(obj, name)

    dispatch = dict(pickle._Pickler.dispatch)  # noqa: SLF001
    dispatch[type] = save_global


def dumps_da3_prediction(pred: Da3Prediction) -> bytes:
    """The bytes ``np.save(path, prediction)`` writes for DA3's ``Prediction`` (format 1.0
    header, then the protocol-3 pickle of the 0-d object array ``np.save`` builds)."""
    if not isinstance(pred, Da3Prediction):
        raise TypeError(f"expected a Da3Prediction, got {type(pred).__name__}")
    arr = np.empty((), dtype=object)
    arr[()] = pred
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, np.lib.format.header_data_from_array_1_0(arr))
    _Da3Pickler(buf, protocol=3).dump(arr)
    return buf.getvalue()


def save_da3_chunk_file(path: str | os.PathLike, pred: Da3Prediction) -> Path:
    """Write ``pred`` as DA3-Streaming's ``chunk_{i}.npy`` (atomically); the path."""
    data = dumps_da3_prediction(pred)
    return atomic_write(Path(path), lambda fp: fp.write(data))
