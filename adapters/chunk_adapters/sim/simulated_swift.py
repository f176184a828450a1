"""The simulated VGGT behind SwiftVGGT's model interface (tests, demo, benchmarks)."""

from __future__ import annotations

import os
from typing import Any, Sequence

import numpy as np

from chunk_adapters.align.swift import to_numpy

__all__ = ["SimulatedSwiftModel"]


class SimulatedSwiftModel:
    """The simulated VGGT behind SwiftVGGT's interface (SwiftVGGT-like outputs).

    Protocol of a model for the in-tree :class:`SwiftVGGT`:

    * ``load_images(image_paths) -> (N,3,H,W)`` float32 RGB in [0,1] (here rendered from the
      frame number in each path's name);
    * ``patch_tokens(images, frame_indices) -> (F, ...)`` tokens of each frame, computed
      once for the whole sequence (stand-in for DINOv2 patch tokens; here (F,1,1) holding
      the frame number);
    * ``infer_temporal_chunk(patch_tokens_chunk, images_chunk) -> dict`` with a batch axis:
      ``extrinsic`` (1,F,3,4) world-to-camera (world = the chunk's first camera),
      ``intrinsic`` (1,F,3,3), ``depth`` (1,F,H,W,1), ``depth_conf`` (1,F,H,W), as
      ``pose_encoding_to_extri_intri`` and VGGT's depth head give them.

    Intrinsics use VGGT's pixel convention (pixel centres at integer coordinates), so that
    unprojecting the returned depth reproduces the simulator's points exactly.

    :param sim: a :class:`~chunk_adapters.sim.model.SimulatedModel`.
    :param torch_module: optional torch module exposed as ``.model`` (what a TTA plugin
        adapts); it does not change the predictions.
    """

    def __init__(self, sim: Any, torch_module: Any = None):
        self.sim = sim
        self.model = torch_module

    @property
    def num_frames(self) -> int:
        return self.sim.num_frames

    def image_paths(self, root: str = "sim") -> list[str]:
        return self.sim.image_paths(root)

    def intrinsics(self) -> np.ndarray:
        K = np.array(self.sim.K, dtype=np.float64)
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        return K

    def load_images(self, image_paths: Sequence[str | os.PathLike]) -> np.ndarray:
        from chunk_adapters.sim.model import frame_number

        frames = [frame_number(p) for p in image_paths]
        c = self.sim.config
        out = np.empty((len(frames), 3, c.height, c.width), dtype=np.float32)
        colour = getattr(self.sim, "_colour", None)
        for i, fr in enumerate(frames):
            depth, label = self.sim.render_frame(fr)
            out[i] = colour(fr, depth, label) if colour is not None else 0.5
        return out

    def patch_tokens(self, images: Any, frame_indices: Sequence[int]) -> np.ndarray:
        return np.asarray(list(frame_indices), dtype=np.float32).reshape(-1, 1, 1)

    def infer_temporal_chunk(self, patch_tokens_chunk: Any, images_chunk: Any) -> dict:
        frames = [int(round(float(x))) for x in to_numpy(patch_tokens_chunk).reshape(len(patch_tokens_chunk), -1)[:, 0]]
        d = self.sim.predict_chunk(frames)
        w2c = np.linalg.inv(np.asarray(d["extrinsic"], dtype=np.float64))[:, :3, :4]
        F = len(frames)
        K = np.repeat(self.intrinsics()[None], F, axis=0)
        return {
            "extrinsic": w2c[None].astype(np.float32),
            "intrinsic": K[None].astype(np.float32),
            "depth": np.asarray(d["depth"], dtype=np.float32)[None, ..., None],
            "depth_conf": np.asarray(d["depth_conf"], dtype=np.float32)[None],
            "sim_meta": d.get("sim_meta"),
        }
