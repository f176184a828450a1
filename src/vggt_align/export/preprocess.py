"""The hosts' image preprocessing as a pixel map: prediction pixels <-> original image pixels.

A host does not predict at the size of the user's images: it resizes (and crops) each image
first, so the cached intrinsics, point maps and images are at the *prediction size*.  An export
that puts the user's own images beside the cameras needs the map from one to the other.  Each
rule below is written from the host's documented preprocessing:

* ``crop`` -- VGGT's ``load_and_preprocess_images(mode="crop")`` (VGGT-Long with VGGT, and
  SwiftVGGT's ``process_one``, the same rule): the width becomes 518 px; the height keeps the
  aspect ratio and is rounded to a multiple of 14 (``round(H * 518 / W / 14) * 14``, Python's
  ``round``); a height above 518 is centre-cropped to 518 (the first ``(h - 518) // 2`` rows
  dropped).  When one chunk holds images of several sizes, each is padded (white) to the
  largest, ``(H_max - h) // 2`` rows on top and ``(W_max - w) // 2`` columns on the left.
  KITTI's 1241 x 376 becomes 518 x 154.
* ``resize`` -- a plain per-axis resize to the prediction size (DA3-Streaming's default
  ``upper_bound_resize``: the longer side to 504 px, then each side rounded to a multiple of 14
  by a second resize; VGGT-Long's Pi3 loader: every image to one size); no crop, no padding.

Resizing (PIL's and OpenCV's, both centre-aligned) is a pure scale of *continuous* pixel
coordinates whose origin is the top-left corner of pixel (0, 0) -- pixel (i, j)'s centre at
(j + 0.5, i + 0.5), COLMAP's and nerfstudio's convention -- so every rule is a per-axis affine
map ``x_pred = sx * x_orig + ox``, ``y_pred = sy * y_orig + oy`` (:class:`PixelMap`).  The two
axes scale differently whenever the height is rounded (KITTI: 518 / 1241 = 0.4174 across,
154 / 376 = 0.4096 down), so the principal point is mapped, never replaced by the image centre,
and never guessed from ``cx``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

__all__ = ["PreprocessRule", "PixelMap", "pixel_map", "crop_size", "HOST_RULES", "VGGT_WIDTH", "PATCH"]

#: VGGT's input width (``target_size`` of ``load_and_preprocess_images``) and patch size
VGGT_WIDTH = 518
PATCH = 14


class PreprocessRule(str, Enum):
    """How a host turned an original image into its prediction-size input."""

    __str__ = str.__str__

    CROP = "crop"
    RESIZE = "resize"


#: each host's rule (see the module docstring)
HOST_RULES: dict[str, PreprocessRule] = {
    "vggt-long": PreprocessRule.CROP,
    "swiftvggt": PreprocessRule.CROP,
    "da3-streaming": PreprocessRule.RESIZE,
}


@dataclass(frozen=True)
class PixelMap:
    """``x_pred = sx * x_orig + ox``, ``y_pred = sy * y_orig + oy``: continuous pixel coordinates
    (origin at the top-left image corner, pixel centres at +0.5) of one original image and the
    prediction it was turned into.

    Attributes:
        width, height: the original image's size, pixels.
        pred_width, pred_height: the prediction's size (the cached point maps), pixels.
        sx, sy: prediction pixels per original pixel, per axis.
        ox, oy: prediction-pixel offsets (padding minus crop).
    """

    width: int
    height: int
    pred_width: int
    pred_height: int
    sx: float
    sy: float
    ox: float = 0.0
    oy: float = 0.0

    @classmethod
    def identity(cls, width: int, height: int) -> "PixelMap":
        """The map of an image that *is* the prediction (the cached images written out)."""
        return cls(int(width), int(height), int(width), int(height), 1.0, 1.0)

    def to_original(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) prediction pixels -> original pixels (a new array)."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([(xy[..., 0] - self.ox) / self.sx, (xy[..., 1] - self.oy) / self.sy], axis=-1)

    def to_prediction(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) original pixels -> prediction pixels (a new array)."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([xy[..., 0] * self.sx + self.ox, xy[..., 1] * self.sy + self.oy], axis=-1)

    def intrinsics_to_original(self, K_pred: np.ndarray) -> np.ndarray:
        """(3,3) or (N,3,3) pinhole matrices in prediction pixels (this module's convention) ->
        the same cameras in original pixels; a copy, the input is never changed."""
        K = np.array(K_pred, dtype=np.float64, copy=True)
        K[..., 0, 0] /= self.sx
        K[..., 0, 1] /= self.sx
        K[..., 0, 2] = (K[..., 0, 2] - self.ox) / self.sx
        K[..., 1, 1] /= self.sy
        K[..., 1, 2] = (K[..., 1, 2] - self.oy) / self.sy
        return K

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "pred_width": self.pred_width,
                "pred_height": self.pred_height, "sx": self.sx, "sy": self.sy, "ox": self.ox, "oy": self.oy}


def crop_size(width: int, height: int) -> tuple[int, int, int]:
    """VGGT's crop rule for one image: ``(resized height, crop rows on top, final height)``; the
    width is always :data:`VGGT_WIDTH`.

    >>> crop_size(1241, 376)
    (154, 0, 154)
    """
    resized = round(height * (VGGT_WIDTH / width) / PATCH) * PATCH
    if resized > VGGT_WIDTH:
        return resized, (resized - VGGT_WIDTH) // 2, VGGT_WIDTH
    return resized, 0, resized


def pixel_map(rule: PreprocessRule | str, width: int, height: int, pred_width: int, pred_height: int,
              padded: bool = False) -> PixelMap:
    """The map of an original ``width`` x ``height`` image onto a ``pred_width`` x ``pred_height``
    prediction by ``rule``.

    :param padded: the image's chunk held images of several sizes (the crop rule pads each to the
        chunk's largest); False requires the rule's size to be the prediction's exactly.
    :raises ValueError: the rule does not turn this image into a prediction of that size
        (another run's images, or another rule), naming both sizes.
    """
    rule = PreprocessRule(rule)
    width, height, pred_width, pred_height = int(width), int(height), int(pred_width), int(pred_height)
    if min(width, height, pred_width, pred_height) <= 0:
        raise ValueError(f"image size {width}x{height} / prediction size {pred_width}x{pred_height}: must be positive")
    if rule is PreprocessRule.RESIZE:
        return PixelMap(width, height, pred_width, pred_height, pred_width / width, pred_height / height)
    resized, crop, final = crop_size(width, height)
    fits = (pred_width >= VGGT_WIDTH and pred_height >= final) if padded else (pred_width, pred_height) == (VGGT_WIDTH,
                                                                                                           final)
    if not fits:
        raise ValueError(f"an image of {width}x{height} becomes {VGGT_WIDTH}x{final} by VGGT's crop rule, but the "
                         f"predictions are {pred_width}x{pred_height}: these are not the run's images (or the host "
                         f"preprocessed them otherwise: see --preprocess)")
    pad_top = (pred_height - final) // 2
    pad_left = (pred_width - VGGT_WIDTH) // 2
    return PixelMap(width, height, pred_width, pred_height, VGGT_WIDTH / width, resized / height,
                    ox=float(pad_left), oy=float(pad_top - crop))
