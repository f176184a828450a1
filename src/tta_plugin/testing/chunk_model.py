"""A VGGT-Long-style model adapter around any VGGT-format torch model.

VGGT-Long's pipeline calls ``self.model.infer_chunk(image_paths)`` on an adapter object
whose ``.model`` is the torch VGGT.  :class:`TorchChunkModel` is that object for the
in-tree loop (with :class:`~tta_plugin.testing.tiny_model.TinyVGGT`, or a real VGGT): it loads
and resizes the chunk's images, runs the model without gradients and returns the chunk
dict in VGGT-Long's format (frames F, maps H x W):

- ``world_points`` (F,H,W,3) float32, ``world_points_conf`` (F,H,W);
- ``extrinsic`` (F,4,4) float64 camera-to-world (VGGT-Long's convention; VGGT itself
  predicts world-to-camera, inverted here); ``intrinsic`` (F,3,3);
- ``depth`` (F,H,W), ``depth_conf`` (F,H,W), ``images`` (F,3,H,W) in [0,1], ``mask`` None.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from ..decoding import OutputAdapter, decode_vggt_outputs
from ..frames import prepare_frames

__all__ = ["TorchChunkModel"]


class TorchChunkModel:
    """``infer_chunk(image_paths) -> dict`` with ``.model`` = the torch module.

    :param model: a VGGT-format torch module (``model(images (1,S,3,H,W))`` -> VGGT dict).
    :param resolution: inference width (VGGT: 518), a multiple of 14.
    :param output_adapter: decoder for other output formats.
    :param autocast: run inference under ``torch.autocast`` as VGGT-Long's
        ``VGGTAdapter.infer_chunk`` does (bfloat16 where supported, else float16); None:
        on CUDA only; True: also on CPU (bfloat16).  Inputs go to the model's dtype.
    """

    def __init__(self, model: nn.Module, resolution: int = 518, output_adapter: OutputAdapter | None = None,
                 autocast: bool | None = None) -> None:
        self.model = model
        self.resolution = int(resolution)
        self.output_adapter = output_adapter or decode_vggt_outputs
        self.autocast = autocast
        self.calls = 0

    def _device(self) -> torch.device:
        for p in self.model.parameters():
            return p.device
        return torch.device("cpu")

    def infer_chunk(self, image_paths: Sequence[Any]) -> dict[str, Any]:
        if len(image_paths) == 0:
            raise ValueError("infer_chunk: empty list of image paths")
        device = self._device()
        frames = prepare_frames(list(image_paths), len(image_paths), self.resolution, "start", 1, device)
        was_training = self.model.training
        self.model.eval()
        try:
            dtype = next((p.dtype for p in self.model.parameters() if p.is_floating_point()), torch.float32)
            x = frames.images[None].to(dtype)
            use_ac = device.type == "cuda" if self.autocast is None else bool(self.autocast)
            with torch.no_grad():
                if use_ac:
                    if dtype in (torch.bfloat16, torch.float16):
                        ac = dtype                  # a half-precision model: autocast in its dtype
                    elif device.type == "cuda":
                        ac = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
                    else:
                        ac = torch.bfloat16
                    with torch.autocast(device.type, dtype=ac):
                        out = self.model(x)
                else:
                    out = self.model(x)
                dec = self.output_adapter(out, frames.image_hw).float()
        finally:
            self.model.train(was_training)
        self.calls += 1

        def np32(t: torch.Tensor | None) -> np.ndarray | None:
            return None if t is None else t[0].detach().float().cpu().numpy().astype(np.float32)

        wp = dec.world_points
        return {
            "world_points": np32(wp) if wp is not None else np32(_unproject(dec)),
            "world_points_conf": np32(dec.world_points_conf if dec.world_points_conf is not None else dec.depth_conf),
            "extrinsic": dec.world_from_cam[0].detach().double().cpu().numpy(),
            "intrinsic": np32(dec.intrinsics),
            "depth": np32(dec.depth),
            "depth_conf": np32(dec.depth_conf),
            "images": frames.images.detach().float().cpu().numpy(),
            "mask": None,
        }


def _unproject(dec: Any) -> torch.Tensor:
    from ..decoding import unproject_depth

    return unproject_depth(dec.depth, dec.intrinsics, dec.world_from_cam)
