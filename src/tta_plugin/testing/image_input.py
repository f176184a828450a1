"""The test models' input check: (S,3,H,W) or (B,S,3,H,W) images whose size is a multiple of the patch."""

from __future__ import annotations

import torch

__all__ = ["batched_images"]


def batched_images(images: torch.Tensor, model: str, patch: int) -> torch.Tensor:
    """``images`` as (B,S,3,H,W) (a batch axis added to (S,3,H,W)).

    :raises ValueError: naming ``model``, for another shape or an H, W not a multiple of ``patch`` px.
    """
    if images.dim() == 4:
        images = images[None]
    if images.dim() != 5 or images.shape[2] != 3:
        raise ValueError(f"{model}: expected (S,3,H,W) or (B,S,3,H,W) images, got {tuple(images.shape)}")
    H, W = images.shape[-2:]
    if H % patch or W % patch:
        raise ValueError(f"{model}: H and W must be multiples of {patch}, got {H}x{W}")
    return images
