"""The in-tree SwiftVGGT loop's model protocol around any VGGT-format torch module.

The in-tree ``SwiftVGGT`` (``chunk_adapters.reference_hosts.swiftvggt``) calls its model object as
``load_images(paths) -> (N,3,H,W)``, ``patch_tokens(images, frame_indices)`` once for the
whole sequence, and ``infer_temporal_chunk(patch_tokens_chunk, images_chunk) -> dict``
per chunk.  :class:`TorchSwiftModel` implements that with a real torch model: the frames
come from an array given up front (a rendered drive), the patch tokens are the frame
numbers (the real SwiftVGGT computes DINOv2 tokens once; the heads here run the whole
model on the chunk's images), and ``infer_temporal_chunk`` runs the model in its own
dtype (SwiftVGGT casts its model with ``model.to(dtype)``: bfloat16 or float16 on GPU)
and returns SwiftVGGT's layout: ``extrinsic`` (1,F,3,4) world-to-camera (world = the
chunk's first camera), ``intrinsic`` (1,F,3,3) with VGGT's integer pixel centres,
``depth`` (1,F,H,W,1), ``depth_conf`` (1,F,H,W), all float32.

The torch module is exposed as ``.model``: what ``tta_plugin`` finds and adapts.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from ..decoding import OutputAdapter, decode_vggt_outputs

__all__ = ["TorchSwiftModel"]


class TorchSwiftModel:
    """SwiftVGGT-protocol model object around ``model``.

    :param model: VGGT-format torch module (any dtype).
    :param images: (N,3,H,W) float RGB in [0,1], H and W multiples of 14: frame i of the
        run is ``images[i]`` (``load_images`` returns the first ``len(paths)``).
    :param autocast: run the forward under ``torch.autocast`` (bfloat16 on CPU); None: on
        CUDA only.
    """

    def __init__(self, model: nn.Module, images: np.ndarray, output_adapter: OutputAdapter | None = None,
                 autocast: bool | None = None) -> None:
        self.model = model
        self.images = np.asarray(images, dtype=np.float32)
        self.output_adapter = output_adapter or decode_vggt_outputs
        self.autocast = autocast
        self.calls = 0

    def image_paths(self, root: str = "frames") -> list[str]:
        """Virtual paths ``root/000000.png``, one per frame."""
        return [f"{root}/{i:06d}.png" for i in range(len(self.images))]

    def load_images(self, image_paths: Sequence[Any]) -> np.ndarray:
        n = len(image_paths)
        if n > len(self.images):
            raise ValueError(f"{n} paths but only {len(self.images)} frames")
        return self.images[:n].copy()

    def patch_tokens(self, images: Any, frame_indices: Sequence[int]) -> np.ndarray:
        return np.asarray(list(frame_indices), dtype=np.float32).reshape(-1, 1, 1)

    def infer_temporal_chunk(self, patch_tokens_chunk: Any, images_chunk: Any) -> dict[str, Any]:
        p0 = next((p for p in self.model.parameters() if p.is_floating_point()), None)
        dtype = p0.dtype if p0 is not None else torch.float32
        device = p0.device if p0 is not None else torch.device("cpu")
        x = torch.as_tensor(np.asarray(images_chunk) if not isinstance(images_chunk, torch.Tensor) else images_chunk)
        x = x.to(device=device, dtype=dtype)[None]
        use_ac = device.type == "cuda" if self.autocast is None else bool(self.autocast)
        was_training = self.model.training
        self.model.eval()
        try:
            with torch.no_grad():
                if use_ac:
                    ac = dtype if dtype in (torch.bfloat16, torch.float16) else (
                        torch.bfloat16 if device.type != "cuda" or torch.cuda.is_bf16_supported() else torch.float16)
                    with torch.autocast(device.type, dtype=ac):
                        out = self.model(x)
                else:
                    out = self.model(x)
                dec = self.output_adapter(out, tuple(x.shape[-2:])).float()
        finally:
            self.model.train(was_training)
        self.calls += 1
        K = dec.intrinsics.clone()
        K[..., 0, 2] -= 0.5                      # VGGT's integer pixel centres (SwiftVGGT's convention)
        K[..., 1, 2] -= 0.5
        return {
            "extrinsic": dec.cam_from_world[..., :3, :4].cpu().numpy().astype(np.float32),
            "intrinsic": K.cpu().numpy().astype(np.float32),
            "depth": dec.depth[..., None].cpu().numpy().astype(np.float32),
            "depth_conf": (dec.depth_conf if dec.depth_conf is not None else torch.ones_like(dec.depth)
                           ).cpu().numpy().astype(np.float32),
        }
