"""One-pass selections over a pair's overlap pixels, compiled with numba where it is installed.

numba is an optional accelerator (the ``accel`` and ``dev`` extras), never a requirement: each
function here returns None when the compiled kernels are not available (numba missing, failing
to compile, or ``VGGT_ALIGN_NO_NUMBA=1``), and its caller then takes its numpy path, which
gives the same answer.  The kernels themselves are in :mod:`chunk_adapters.core.pixel_kernels_numba`.

* :func:`count_and_gather`: how many values lie below ``lo`` and those in ``[lo, hi]``, in
  order (the bracket pass of an exact median);
* :func:`confident_chunk_pixels`: the flat indices of a chunk's pixels the hosts export
  (confident, finite point);
* :func:`count_pair_pixels` / :func:`pair_pixels_at`: of the pixels both chunks keep by the
  hosts' point rule (``conf >= threshold`` and ``conf > 1e-5`` in each) whose points are finite
  in both, how many there are, and the flat indices of those at given ranks (a seam's sample
  without an index array of every pixel);
* :func:`float32_signs`: whether a float32 array is all finite, has no negative and has a
  positive value (a chunk's value checks in one pass);
* :func:`weighted_point_sums`: over the pixels above a confidence threshold in both chunks and
  finite in both (a host's alignment pixels), ``sum w`` and ``sum w x`` of one side's points with
  ``w = sqrt(conf_a * conf_b)``, in float64.
"""

from __future__ import annotations

import numpy as np

from chunk_adapters.core.compiled import import_compiled

__all__ = ["kernels_enabled", "flat_pair", "count_and_gather", "confident_chunk_pixels", "count_pair_pixels",
           "pair_pixels_at", "weighted_point_sums",
           "float32_signs"]

_MODULE = None      # the compiled module once imported, False when it cannot be used


def _kernels():
    global _MODULE
    if _MODULE is None:
        _MODULE = import_compiled("chunk_adapters.core.pixel_kernels_numba", "the numpy paths are used") or False
    return _MODULE or None


def kernels_enabled() -> bool:
    """Whether the compiled kernels are used."""
    return _kernels() is not None


def _flat(a: np.ndarray, dtype=None) -> np.ndarray:
    a = np.asarray(a)
    return np.ascontiguousarray(a.reshape(-1) if dtype is None else a.reshape(-1).astype(dtype, copy=False))


def count_and_gather(values: np.ndarray, lo, hi) -> tuple[int, np.ndarray] | None:
    """``(count(values < lo), values[(values >= lo) & (values <= hi)])`` in two compiled passes
    (a vectorised count, then a gather into a buffer of that size), the
    gathered values in the array's order and dtype; None without the kernels or for a
    non-float array.  ``values``: any shape (read flat, C order)."""
    k = _kernels()
    v = np.asarray(values)
    if k is None or v.dtype not in (np.float32, np.float64):
        return None
    v = _flat(v)
    lo, hi = v.dtype.type(lo), v.dtype.type(hi)
    below, inside = k.count_bracket(v, lo, hi)      # a counting pass, then a gather into a buffer of that size
    out = np.empty(int(inside) + 1, dtype=v.dtype)
    n = k.gather_bracket(v, lo, hi, out)
    return int(below), out[:n]


def float32_signs(values: np.ndarray) -> tuple[bool, bool, bool] | None:
    """``(all finite, none negative, some positive)`` of a C-contiguous float32 array of any
    shape, in one pass; the last two only when all are finite (else both False).  -0.0 counts
    as neither negative nor positive, as ``v < 0`` and ``v > 0`` say.  None without the
    kernels, for another dtype or a non-contiguous array."""
    k = _kernels()
    v = np.asarray(values)
    if k is None or v.dtype != np.float32 or not v.flags.c_contiguous:
        return None
    if v.size == 0:
        return True, True, False
    top_abs, top = k.float32_bits_max(v.reshape(-1).view(np.uint32))
    if int(top_abs) >= 0x7F800000:          # an exponent of all ones: inf or NaN
        return False, False, False
    return True, int(top) <= 0x80000000, int(top_abs) > 0     # finite: a set sign bit with more is < 0


def _float32_pair(*arrays: np.ndarray) -> bool:
    return all(np.asarray(a).dtype == np.float32 for a in arrays)


def flat_pair(conf_a: np.ndarray, conf_b: np.ndarray, points_a: np.ndarray, points_b: np.ndarray,
              mask: np.ndarray | None = None) -> tuple | None:
    """A pair's overlap as the kernels read it: ``(conf_a (N,), conf_b (N,), points_a (N,3),
    points_b (N,3), mask)``, C-contiguous (views where the inputs are), ``mask`` (N,) bool or a
    one-element placeholder when None; None when not all four arrays are float32 or their pixel
    counts differ.  ``conf_*``: (O,H,W); ``points_*``: (O,H,W,3); ``mask``: (O,H,W[,1]) bool."""
    if not _float32_pair(conf_a, conf_b, points_a, points_b):
        return None
    ca, cb = _flat(conf_a), _flat(conf_b)
    pa = np.ascontiguousarray(np.asarray(points_a).reshape(-1, 3))
    pb = np.ascontiguousarray(np.asarray(points_b).reshape(-1, 3))
    m = np.ones(1, dtype=np.bool_) if mask is None else _flat(mask, np.bool_)
    if not (ca.shape[0] == cb.shape[0] == pa.shape[0] == pb.shape[0]) or (mask is not None and m.shape[0] != ca.shape[0]):
        return None
    return ca, cb, pa, pb, m


def confident_chunk_pixels(conf: np.ndarray, threshold, points: np.ndarray) -> np.ndarray | None:
    """Flat indices (C order; int32 below 2**31 pixels, else int64) of the pixels with
    ``conf >= threshold``, ``conf > 1e-5`` (float32 comparisons) and a finite point
    (``isfinite((x + y) + z)``): the hosts' exported points of one chunk.  None without the
    kernels or for inputs other than float32.  ``conf``: (F,H,W); ``points``: (F,H,W,3)."""
    k = _kernels()
    if k is None or not _float32_pair(conf, points):
        return None
    c = _flat(conf)
    p = np.ascontiguousarray(np.asarray(points).reshape(-1, 3))
    if p.shape[0] != c.shape[0]:
        return None
    out = np.empty(c.shape[0], dtype=np.int32 if c.shape[0] < 2 ** 31 else np.int64)
    n = k.confident_pixels(c, np.float32(threshold), p, out)
    return out[:n].copy()


def count_pair_pixels(conf_a: np.ndarray, conf_b: np.ndarray, threshold_a, threshold_b,
                      points_a: np.ndarray, points_b: np.ndarray) -> int | None:
    """How many pixels have ``conf_a >= threshold_a``, ``conf_a > 1e-5``, ``conf_b >= threshold_b``,
    ``conf_b > 1e-5`` (float32 comparisons) and both points finite (``isfinite((x + y) + z)``),
    in one pass that stores nothing; None without the kernels or for inputs other than float32.
    ``conf_*``: (O,H,W); ``points_*``: (O,H,W,3), pixel for pixel."""
    k = _kernels()
    flat = None if k is None else flat_pair(conf_a, conf_b, points_a, points_b)
    if flat is None:
        return None
    ca, cb, pa, pb, _ = flat
    return int(k.count_pair_pixels(ca, cb, np.float32(threshold_a), np.float32(threshold_b), pa, pb))


def pair_pixels_at(conf_a: np.ndarray, conf_b: np.ndarray, threshold_a, threshold_b, points_a: np.ndarray,
                   points_b: np.ndarray, ranks: np.ndarray) -> np.ndarray | None:
    """The flat indices (C order, int64) of the :func:`count_pair_pixels` pixels at ``ranks``
    (increasing, each below their count), in one pass that keeps only those.  None without the
    kernels or for inputs other than float32.

    :raises ValueError: a rank at or above the number of selected pixels."""
    k = _kernels()
    flat = None if k is None else flat_pair(conf_a, conf_b, points_a, points_b)
    if flat is None:
        return None
    ca, cb, pa, pb, _ = flat
    r = np.ascontiguousarray(ranks, dtype=np.int64)
    out = np.empty(r.shape[0], dtype=np.int64)
    got = k.pair_pixels_at(ca, cb, np.float32(threshold_a), np.float32(threshold_b), pa, pb, r, out)
    if got != r.shape[0]:
        raise ValueError(f"pair_pixels_at: {r.shape[0] - got} of {r.shape[0]} ranks are past the selected pixels")
    return out


def weighted_point_sums(points_a: np.ndarray, points_b: np.ndarray, conf_a: np.ndarray, conf_b: np.ndarray,
                        threshold: float, mask: np.ndarray | None, side: str) -> tuple[int, float, np.ndarray] | None:
    """Over the pixels with ``conf_a > threshold`` and ``conf_b > threshold`` (float32
    comparisons: numpy 2 rounds a Python float threshold to the array's float32), ``mask`` where given, and both points finite: ``(count, sum w, sum w p)``
    with ``w = float64(sqrt(max(conf_a, 0) * max(conf_b, 0)))`` (the product and root in
    float32) and ``p`` the float64 points of ``side`` ('a' or 'b'), summed in pixel order;
    None without the kernels or for inputs other than float32.  Shapes as
    :func:`count_pair_pixels`; ``mask``: (O,H,W) bool."""
    k = _kernels()
    flat = None if k is None else flat_pair(conf_a, conf_b, points_a, points_b, mask)
    if flat is None:
        return None
    ca, cb, pa, pb, m = flat
    out = np.zeros(4, dtype=np.float64)
    n = k.weighted_point_sums(pa, pb, ca, cb, np.float32(threshold), m, mask is not None, side == "a", out)
    return int(n), float(out[0]), out[1:].copy()
