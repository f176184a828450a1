"""Choosing, loading and resizing the frames a chunk is adapted on.

A host hands the hook either image paths (VGGT-Long) or a (F,3,H,W) tensor in [0,1]
(SwiftVGGT).  Only the ``n`` selected frames are loaded.  They are resized the way
VGGT preprocesses ('crop' mode): width = ``resolution`` (a multiple of 14), height from
the aspect ratio rounded to a multiple of 14, centre-cropped to ``resolution`` if taller.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["PATCH", "PreparedFrames", "select_frames", "target_size", "load_image", "prepare_frames"]

PATCH = 14


@dataclass
class PreparedFrames:
    """Frames ready for the model.

    Attributes:
        images: (n,3,H,W) float32 in [0,1], H and W multiples of 14.
        positions: index of each frame within the chunk's image list/tensor.
    """

    images: torch.Tensor
    positions: list[int]

    @property
    def image_hw(self) -> tuple[int, int]:
        return int(self.images.shape[-2]), int(self.images.shape[-1])


def select_frames(total: int, n: int, selection: str = "center", stride: int = 1) -> list[int]:
    """Positions of ``min(n, total)`` frames out of ``total``.

    'center' / 'start' / 'end': a contiguous run with step ``stride`` (reduced if the run
    would not fit) in the middle / at the start / at the end; 'uniform': spread evenly.
    """
    if total <= 0:
        return []
    n = min(n, total)
    if n == 1:
        return [total // 2] if selection == "center" else [0 if selection == "start" else total - 1]
    if selection == "uniform":
        return sorted({int(round(x)) for x in np.linspace(0, total - 1, n)})
    stride = max(1, min(stride, (total - 1) // (n - 1)))
    span = (n - 1) * stride + 1
    if selection == "start":
        start = 0
    elif selection == "end":
        start = total - span
    elif selection == "center":
        start = (total - span) // 2
    else:
        raise ValueError(f"selection: expected center/start/end/uniform, got {selection!r}")
    return [start + i * stride for i in range(n)]


def target_size(height: int, width: int, resolution: int) -> tuple[tuple[int, int], int]:
    """Resized (H, W) before cropping and the final height after the centre crop.

    :return: ((resized_h, resized_w), final_h) with resized_w = resolution rounded down to
        a multiple of 14 and final_h = min(resized_h, resized_w).
    """
    new_w = max(PATCH, (int(resolution) // PATCH) * PATCH)
    new_h = max(PATCH, int(round(height * new_w / width / PATCH)) * PATCH)
    return (new_h, new_w), min(new_h, new_w)


def load_image(path: str) -> torch.Tensor:
    """An RGB image file as a (3,H,W) float32 tensor in [0,1] (PIL, else scikit-image)."""
    try:
        from PIL import Image
        with Image.open(path) as im:
            arr = np.asarray(im.convert("RGB"))
    except ImportError:  # pragma: no cover - PIL is normally installed
        import skimage.io
        arr = skimage.io.imread(path)
        if arr.ndim == 2:
            arr = np.repeat(arr[..., None], 3, axis=-1)
        arr = arr[..., :3]
    scale = float(np.iinfo(arr.dtype).max) if np.issubdtype(arr.dtype, np.integer) else 1.0
    t = torch.from_numpy(np.ascontiguousarray(arr).astype(np.float32)) / scale
    return t.permute(2, 0, 1).contiguous()


def _resize(img: torch.Tensor, resolution: int, no_upscale: bool = False) -> torch.Tensor:
    """(N,3,h,w) -> (N,3,H,W) VGGT-style resize + centre crop.

    :param no_upscale: cap the width at the frames' own width (rounded down to 14 px).
    """
    if no_upscale:
        resolution = min(int(resolution), max(PATCH, (img.shape[-1] // PATCH) * PATCH))
    (new_h, new_w), final_h = target_size(img.shape[-2], img.shape[-1], resolution)
    if (new_h, new_w) != tuple(img.shape[-2:]):
        img = F.interpolate(img, size=(new_h, new_w), mode="bilinear", align_corners=False, antialias=True)
    if final_h < new_h:
        top = (new_h - final_h) // 2
        img = img[..., top:top + final_h, :]
    return img.clamp(0.0, 1.0)


def _as_frame_tensor(images: torch.Tensor) -> torch.Tensor:
    if images.dim() == 5:
        if images.shape[0] != 1:
            raise ValueError(f"images: expected one sequence, got a batch of {images.shape[0]}")
        images = images[0]
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"images: expected (F,3,H,W), got {tuple(images.shape)}")
    return images


def prepare_frames(images: Any, n: int, resolution: int, selection: str = "center", stride: int = 1,
                   device: torch.device | str | None = None, no_upscale: bool = False) -> PreparedFrames:
    """Select ``n`` frames of a chunk and resize them.

    :param no_upscale: never resize above the frames' own width: the width used is
        ``min(resolution, frame width)`` (rounded down to a multiple of 14).  A host that
        infers on 182 px frames is adapted at 182 px, not upscaled to 336.

    :param images: a sequence of image paths, or a (F,3,H,W) / (1,F,3,H,W) tensor (float
        in [0,1] or uint8).  The input is never modified.
    :return: :class:`PreparedFrames` on ``device`` (default: the tensor's own device, or CPU).
    """
    if isinstance(images, torch.Tensor):
        frames = _as_frame_tensor(images)
        pos = select_frames(frames.shape[0], n, selection, stride)
        sel = frames[pos].detach()
        sel = sel.float() / 255.0 if sel.dtype == torch.uint8 else sel.float()
        if device is not None:
            sel = sel.to(device)
        return PreparedFrames(_resize(sel, resolution, no_upscale), pos)
    if isinstance(images, (str, bytes)) or not isinstance(images, Sequence):
        raise TypeError(f"images: expected a list of paths or a tensor, got {type(images).__name__}")
    pos = select_frames(len(images), n, selection, stride)
    loaded = [load_image(str(images[i])) for i in pos]
    h, w = loaded[0].shape[-2:]
    loaded = [im if im.shape[-2:] == (h, w) else
              F.interpolate(im[None], size=(h, w), mode="bilinear", align_corners=False, antialias=True)[0]
              for im in loaded]
    batch = torch.stack(loaded)
    if device is not None:
        batch = batch.to(device)
    return PreparedFrames(_resize(batch, resolution, no_upscale), pos)
