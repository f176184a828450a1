"""The images beside an export: the user's originals in the host's order, or the cached ones.

Each host lists its image folder its own way (read from their code):

* VGGT-Long and DA3-Streaming: ``sorted(glob('*.jpg') + glob('*.png'))`` -- those two
  extensions only, case-sensitive, sorted by path (``vggt_long.py`` ``run()``,
  ``da3_streaming.py``);
* SwiftVGGT: every file whose lower-cased name ends in ``.png``, ``.jpg`` or ``.jpeg``,
  sorted by path (``swiftvggt.py`` ``load_images``).

Frame i of the run is image i of that list.  :func:`check_order` compares a few frames'
cached prediction-size images with the originals brought to the prediction by the host's rule
(:mod:`vggt_align.export.preprocess`): a folder whose order differs from the run's is refused
with both numbers (which frame, which image).
"""

from __future__ import annotations

import logging
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from vggt_align.export.preprocess import VGGT_WIDTH, PixelMap, PreprocessRule, crop_size, pixel_map

log = logging.getLogger(__name__)

__all__ = ["host_image_files", "image_sizes", "pixel_maps", "check_order", "write_png", "copy_images",
           "ImageOrderError", "cached_name"]


class ImageOrderError(ValueError):
    """``--images`` does not hold the run's images in the run's order (count, order or size)."""


def _pil():
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow comes with the [export] extra
        raise RuntimeError("reading and writing images needs Pillow: pip install 'vggt-align-plugins[export]'") from None
    return Image


def host_image_files(folder: str | os.PathLike, host: str) -> list[Path]:
    """The images of ``folder`` in ``host``'s order (see the module docstring).

    :raises ImageOrderError: the folder does not exist or holds no image the host would read.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ImageOrderError(f"--images {folder} is not a folder")
    if host == "swiftvggt":
        files = sorted(str(p) for p in folder.iterdir() if p.name.lower().endswith((".png", ".jpg", ".jpeg")))
        rule = "*.png, *.jpg, *.jpeg (any case)"
    else:
        files = sorted([str(p) for p in folder.glob("*.jpg")] + [str(p) for p in folder.glob("*.png")])
        rule = "*.jpg and *.png"
    if not files:
        raise ImageOrderError(f"--images {folder} holds no image {host} reads ({rule})")
    return [Path(f) for f in files]


def image_sizes(paths: Sequence[Path]) -> np.ndarray:
    """(N,2) width, height of each image (headers only)."""
    Image = _pil()
    out = np.empty((len(paths), 2), dtype=np.int64)
    for i, p in enumerate(paths):
        try:
            with Image.open(p) as im:
                out[i] = im.size
        except (OSError, ValueError) as exc:
            raise ImageOrderError(f"image {p} cannot be read ({type(exc).__name__}: {exc})") from None
    return out


def pixel_maps(sizes: np.ndarray, rule: PreprocessRule | str, pred_size: tuple[int, int],
               windows: Sequence[tuple[int, int]], paths: Sequence[Path]) -> list[PixelMap]:
    """One :class:`PixelMap` per frame: image ``sizes[i]`` onto the (H, W) ``pred_size``.  With
    several sizes in one chunk, the crop rule pads (each chunk to its largest image).

    :raises ImageOrderError: an image the rule does not bring to the prediction size (named).
    """
    H, W = pred_size
    rule = PreprocessRule(rule)
    padded = np.zeros(len(sizes), dtype=bool)
    if rule is PreprocessRule.CROP:
        for a, b in windows:
            finals = {crop_size(int(w), int(h))[2] for w, h in sizes[a:b]}
            if len(finals) > 1:
                padded[a:b] = True
    maps = []
    for i, (w, h) in enumerate(sizes):
        try:
            maps.append(pixel_map(rule, int(w), int(h), W, H, padded=bool(padded[i])))
        except ValueError as exc:
            raise ImageOrderError(f"image {paths[i]} (frame {i}): {exc}") from None
    return maps


def _to_prediction(path: Path, m: PixelMap, rule: PreprocessRule) -> np.ndarray:
    """(3,H,W) float32 in [0,1]: the original brought to the prediction by the host's rule
    (bicubic, as VGGT's and DA3's loaders; padding white)."""
    Image = _pil()
    with Image.open(path) as im:
        im = im.convert("RGB")
        if rule is PreprocessRule.CROP:
            resized, crop, final = crop_size(*im.size)
            arr = np.asarray(im.resize((VGGT_WIDTH, resized), Image.BICUBIC), np.float32)[crop:crop + final]
            top = int(round(m.oy)) + crop
        else:
            arr = np.asarray(im.resize((m.pred_width, m.pred_height), Image.BICUBIC), np.float32)
            top = 0
    out = np.ones((3, m.pred_height, m.pred_width), dtype=np.float32)
    left = int(round(m.ox))
    out[:, top:top + arr.shape[0], left:left + arr.shape[1]] = arr.transpose(2, 0, 1) / 255.0
    return out


def check_order(paths: Sequence[Path], maps: Sequence[PixelMap], rule: PreprocessRule | str,
                cached_image: Callable[[int], np.ndarray | None], n_samples: int = 6) -> dict:
    """Check that image i is frame i on ``n_samples`` frames spread over the run: each sampled
    frame's cached image must be closer to its own original (brought to the prediction size)
    than to the other sampled originals.

    :param cached_image: ``cached_image(i) -> (3,H,W)`` the cache's image of frame i in [0,1], or None.
    :return: ``{"frames": [...], "mean_abs_diff": [...]}`` of the sampled frames (empty where the
        cache has no images).
    :raises ImageOrderError: a sampled frame whose cached image matches another image better.
    """
    rule = PreprocessRule(rule)
    n = len(paths)
    frames = sorted({int(round(x)) for x in np.linspace(0, n - 1, min(n, n_samples))})
    cached = {i: cached_image(i) for i in frames}
    if any(c is None for c in cached.values()):
        log.info("the cache holds no images: the order of --images is not checked")
        return {"frames": [], "mean_abs_diff": []}
    with ThreadPoolExecutor(max_workers=2) as pool:
        originals = dict(zip(frames, pool.map(lambda i: _to_prediction(paths[i], maps[i], rule), frames)))
    diffs = {}
    for i in frames:
        c = np.asarray(cached[i], dtype=np.float32)
        for j in frames:
            o = originals[j]
            diffs[i, j] = float(np.mean(np.abs(c - o))) if o.shape == c.shape else np.inf
    for i in frames:
        best = min(frames, key=lambda j: diffs[i, j])
        if best != i and diffs[i, best] < diffs[i, i]:
            raise ImageOrderError(f"--images order disagrees with the run: frame {i}'s cached image matches image "
                                  f"{best} ({paths[best].name}) better than image {i} ({paths[i].name}) (mean "
                                  f"difference {diffs[i, best]:.3f} against {diffs[i, i]:.3f}); the host reads the "
                                  f"folder in its own order (sorted names)")
    return {"frames": frames, "mean_abs_diff": [diffs[i, i] for i in frames]}


def cached_name(i: int) -> str:
    """The file name of frame ``i``'s cached image in an export without ``--images``."""
    return f"{i:06d}.png"


def write_png(path: Path, chw: np.ndarray) -> None:
    """Write one (3,H,W) image (floats in [0,1], rounded to 8 bits, or uint8) as an RGB PNG."""
    Image = _pil()
    a = np.asarray(chw)
    if np.issubdtype(a.dtype, np.floating):
        a = np.clip(np.rint(np.nan_to_num(a) * 255.0), 0, 255).astype(np.uint8)
    Image.fromarray(np.ascontiguousarray(a.transpose(1, 2, 0))).save(path, compress_level=1)


def copy_images(paths: Sequence[Path], out_dir: Path) -> list[str]:
    """Copy the originals into ``out_dir`` under their own names.

    :raises ImageOrderError: two images with the same name (from one folder they cannot be).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    names = [p.name for p in paths]
    if len(set(names)) != len(names):
        raise ImageOrderError("--images: two images have the same name")
    with ThreadPoolExecutor(max_workers=2) as pool:
        list(pool.map(lambda p: shutil.copyfile(p, out_dir / p.name), paths))
    return names
