"""The hosts' point-export rules: which points of a chunk (or frame) a host keeps, and their colours.

* **VGGT-Long** (``save_confident_pointcloud_batch``, called per chunk after alignment):
  keep a pixel when its confidence is at least ``mean(conf of the chunk) *
  conf_threshold_coef`` and above 1e-5, then keep ``int(n * sample_ratio)`` of those
  (all when the ratio is 1); config ``Model.Pointcloud_Save``: ``sample_ratio`` 0.015,
  ``conf_threshold_coef`` 0.75.
* **SwiftVGGT** (``align_chunks`` + ``confident_pointcloud``, with ``--save_points``): per
  frame, the points and depth confidences of every chunk that holds the frame are averaged
  (after alignment); threshold ``mean(conf of the frame) * point_conf_threshold`` (0.75),
  then ``int(n * sampling_ratio)`` (0.15) of the frame's points.
* **DA3-Streaming** (VGGT-Long's ``save_confident_pointcloud_batch`` and ``Pointcloud_Save``
  defaults, called for chunk 0 and for chunk i+1 after pair i: every chunk once, to
  ``{i}_pcd.ply``), on its stored ``conf`` (minus 1) and its uint8 ``processed_images``.

Colours are the host's: ``(images * 255).astype(uint8)`` (truncation) of the cached
(F,3,H,W) images in [0, 1] (DA3-Streaming: its uint8 images as stored, recovered by rounding
from the chunk's ``processed_images / 255``).  The hosts sample with numpy's global, unseeded generator
(reservoir sampling); here sampling is seeded and keeps the points in pixel order.  The
hosts write non-finite points as they come; here they are dropped (the mean of a chunk's
confidences skips non-finite values), which changes nothing on a finite chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from chunk_adapters.core.pixel_kernels import confident_chunk_pixels

__all__ = ["PointRule", "HOST_POINT_RULES", "point_rule", "confidence_threshold", "confident_mask",
           "confident_pixels", "sample_indices", "host_colours"]


@dataclass(frozen=True)
class PointRule:
    """One host's point export.

    Attributes:
        host: 'vggt-long', 'swiftvggt' or 'da3-streaming'.
        sample_ratio: fraction of the confident points kept, in (0, 1].
        conf_coef: confidence threshold as a factor of the mean confidence.
        per: 'chunk' (VGGT-Long, DA3-Streaming: one threshold and one sample per chunk) or
            'frame' (SwiftVGGT: per frame, chunks averaged).
        colours: 'truncate' (``(images * 255).astype(uint8)``) or 'round' (images that are
            uint8 colours / 255).
    """

    host: str
    sample_ratio: float
    conf_coef: float
    per: str
    colours: str = "truncate"

    def check(self) -> "PointRule":
        """``self``; ValueError naming the option and the value."""
        r, c = self.sample_ratio, self.conf_coef
        if isinstance(r, bool) or not (np.isfinite(r) and 0.0 < r <= 1.0):
            raise ValueError(f"--pcd-sample-ratio must be in (0, 1], got {r}")
        if isinstance(c, bool) or not (np.isfinite(c) and c >= 0.0):
            raise ValueError(f"--pcd-conf-coef must be a number >= 0, got {c}")
        return self

    def to_dict(self) -> dict:
        return {"host": self.host, "sample_ratio": float(self.sample_ratio), "conf_coef": float(self.conf_coef),
                "per": self.per, "colours": self.colours}


#: the hosts' defaults (VGGT-Long ``configs/base_config.yaml``, SwiftVGGT ``run.py``)
HOST_POINT_RULES = {
    "vggt-long": PointRule("vggt-long", sample_ratio=0.015, conf_coef=0.75, per="chunk"),
    "swiftvggt": PointRule("swiftvggt", sample_ratio=0.15, conf_coef=0.75, per="frame"),
    "da3-streaming": PointRule("da3-streaming", sample_ratio=0.015, conf_coef=0.75, per="chunk", colours="round"),
}


def point_rule(host: str, sample_ratio: float | None = None, conf_coef: float | None = None) -> PointRule:
    """``host``'s rule with the given overrides (None keeps the host's value), checked."""
    try:
        base = HOST_POINT_RULES[host]
    except KeyError:
        raise ValueError(f"no point-export rule for host {host!r} (have {', '.join(HOST_POINT_RULES)})") from None
    return PointRule(base.host, base.sample_ratio if sample_ratio is None else float(sample_ratio),
                     base.conf_coef if conf_coef is None else float(conf_coef), base.per, base.colours).check()


def confidence_threshold(conf: np.ndarray, coef: float):
    """``mean(conf) * coef`` as the hosts compute it (numpy's mean in the array's dtype); the
    mean skips non-finite confidences.  Returns a numpy scalar of ``conf``'s float dtype."""
    c = np.asarray(conf).reshape(-1)
    if not np.issubdtype(c.dtype, np.floating):
        c = c.astype(np.float32)
    with np.errstate(invalid="ignore", over="ignore"):
        mean = np.mean(c)                 # one pass: a finite mean means every value is finite
    if not np.isfinite(mean):             # a NaN/inf (or an overflow): the finite values' mean
        finite = np.isfinite(c)
        mean = np.mean(c[finite]) if finite.any() else c.dtype.type(np.inf)
    return mean * c.dtype.type(coef) if c.dtype != np.float64 else mean * float(coef)


def confident_mask(conf: np.ndarray, threshold, points: np.ndarray | None = None) -> np.ndarray:
    """The hosts' kept pixels: ``conf >= threshold`` and ``conf > 1e-5``; with ``points``
    (..., 3) also finite points (see :func:`confident_pixels` for the flat indices, faster)."""
    c = np.asarray(conf)
    with np.errstate(invalid="ignore"):
        m = (c >= threshold) & (c > 1e-5)
    if points is not None:
        p = np.asarray(points)
        with np.errstate(invalid="ignore", over="ignore"):
            m &= np.isfinite(p[..., 0] + p[..., 1] + p[..., 2])
    return m


def confident_pixels(conf: np.ndarray, threshold, points: np.ndarray) -> np.ndarray:
    """Flat indices (C order) of :func:`confident_mask`'s pixels; the points are checked for
    finiteness only where the confidence passes (one compiled pass where numba is installed)."""
    fast = confident_chunk_pixels(conf, threshold, points)
    if fast is not None:
        return fast
    flat = np.flatnonzero(confident_mask(conf, threshold).reshape(-1))
    p = np.asarray(points).reshape(-1, 3)[flat]
    with np.errstate(invalid="ignore", over="ignore"):
        return flat[np.isfinite(p[:, 0] + p[:, 1] + p[:, 2])]


def sample_indices(n_valid: int, ratio: float, rng: np.random.Generator) -> np.ndarray | None:
    """Which of ``n_valid`` confident points to keep: ``int(n_valid * ratio)`` of them drawn
    without replacement by ``rng``, in increasing order; None (all) when ``ratio >= 1``."""
    if ratio >= 1.0:
        return None
    k = int(n_valid * ratio)
    return np.sort(rng.choice(int(n_valid), size=k, replace=False)) if k else np.zeros(0, dtype=np.int64)


def host_colours(images: np.ndarray | None, flat_index: np.ndarray, n_pixels: int,
                 rounding: str = "truncate") -> np.ndarray:
    """(P,3) uint8 RGB of the pixels ``flat_index`` (into the C-order (F*H*W) pixels) of
    (F,3,H,W) ``images`` in [0, 1], the hosts' ``(images * 255).astype(uint8)`` (``rounding``
    'round': rounded, for images that are uint8 colours / 255); grey (128) when there are no
    images.  Only the P pixels are read (no copy of the whole image stack)."""
    if images is None:
        return np.full((len(flat_index), 3), 128, dtype=np.uint8)
    img = np.asarray(images)
    F = img.shape[0]
    hw = n_pixels // F
    idx = np.asarray(flat_index, dtype=np.int64)
    rgb = img.reshape(F, 3, hw)[idx // hw, :, idx % hw]            # (P,3)
    if not np.issubdtype(img.dtype, np.floating):  # already 0..255 colour values
        return np.clip(rgb, 0, 255).astype(np.uint8)
    scaled = np.nan_to_num(rgb * img.dtype.type(255))
    return np.clip(np.rint(scaled) if rounding == "round" else scaled, 0, 255).astype(np.uint8)
