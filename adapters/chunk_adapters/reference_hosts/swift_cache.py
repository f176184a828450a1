"""SwiftVGGT's model outputs formed from cached chunk files, for re-running its loop on a cache.

``depth``/``depth_conf`` come from the chunk file; ``pose_enc`` is VGGT's encoding
(:mod:`chunk_adapters.core.pose_encoding`) of the stored poses, decoded as SwiftVGGT decodes
it.  :class:`CachedSwiftModel` serves them through the in-tree SwiftVGGT's model protocol
(docs/hosts.md, realign on a SwiftVGGT cache).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any, Callable, Sequence

import numpy as np

from chunk_adapters.align.swift import to_numpy
from chunk_adapters.core.pose_encoding import extri_intri_to_pose_encoding, pose_encoding_to_extri_intri
from chunk_adapters.io.chunk_io import chunk_path, load_chunk_file

__all__ = ["swift_outputs_from_chunk", "CachedSwiftModel"]


def swift_outputs_from_chunk(chunk: Mapping[str, Any]) -> dict:
    """SwiftVGGT's decoded model outputs for one cached chunk, with the batch axis.

    :return: ``extrinsic`` (1,F,3,4) world-to-camera, ``intrinsic`` (1,F,3,3), ``depth``
        (1,F,H,W,1) and ``depth_conf`` (1,F,H,W), all float32, chunk units.
    :raises ValueError: naming the key, when one is missing or has the wrong shape.
    """
    for key in ("depth", "depth_conf", "extrinsic", "intrinsic"):
        if key not in chunk or chunk[key] is None:
            raise ValueError(f"chunk: missing '{key}' (SwiftVGGT's outputs are formed from depth, depth_conf, "
                             f"extrinsic and intrinsic)")
    depth = np.asarray(chunk["depth"], dtype=np.float32)
    if depth.ndim == 4 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    conf = np.asarray(chunk["depth_conf"], dtype=np.float32)
    c2w = np.asarray(chunk["extrinsic"], dtype=np.float64)
    K = np.asarray(chunk["intrinsic"], dtype=np.float64)
    if depth.ndim != 3 or conf.shape != depth.shape:
        raise ValueError(f"chunk: depth {depth.shape} and depth_conf {conf.shape} must both be (F,H,W)")
    F, H, W = depth.shape
    if c2w.shape != (F, 4, 4) or K.shape != (F, 3, 3):
        raise ValueError(f"chunk: extrinsic {c2w.shape} must be ({F},4,4) camera-to-world and intrinsic "
                         f"{K.shape} ({F},3,3)")
    w2c = np.linalg.inv(c2w)[:, :3, :4]
    E, K_dec = pose_encoding_to_extri_intri(extri_intri_to_pose_encoding(w2c, K, (H, W)), (H, W))
    return {"extrinsic": E[None].astype(np.float32), "intrinsic": K_dec[None].astype(np.float32),
            "depth": depth[None, ..., None], "depth_conf": conf[None]}


class CachedSwiftModel:
    """The in-tree SwiftVGGT's model, answering from cached chunks (no inference).

    :param chunks: where the chunks come from: a folder of ``chunk_{i}.npy`` files, a mapping
        ``{'chunk_{i}': dict}`` (VGGT-Long's ``temp_storage`` layout), or a callable
        ``i -> dict``.  Each chunk is read when its temporal chunk is asked for, once.
    :param chunk_size: the cache's chunk size (frames).  :param overlap: its overlap (frames).
    :param num_frames: the sequence length (frames).

    The frames of a temporal chunk are found from the patch tokens (frame numbers), so the
    loop must run with the same chunk size and overlap as the cache: chunk i starts at
    ``i * (chunk_size - overlap)``.
    """

    def __init__(self, chunks: str | os.PathLike | Mapping[str, Mapping] | Callable[[int], Mapping],
                 chunk_size: int, overlap: int, num_frames: int):
        if isinstance(chunks, (str, os.PathLike)):
            folder = chunks
            self._get = lambda i: load_chunk_file(chunk_path(folder, i))
        elif isinstance(chunks, Mapping):
            store = chunks
            self._get = lambda i: store[f"chunk_{i}"]
        elif callable(chunks):
            self._get = chunks
        else:
            raise TypeError(f"chunks: expected a folder, a mapping or a callable, got {type(chunks).__name__}")
        self.chunk_size, self.overlap, self.num_frames = int(chunk_size), int(overlap), int(num_frames)
        if not 1 <= self.overlap < self.chunk_size:
            raise ValueError(f"overlap ({self.overlap}) must be in [1, chunk_size={self.chunk_size})")
        self.model = None  # no torch module: nothing for a TTA plugin to adapt
        self.reads: dict[int, int] = {}

    def _chunk(self, i: int) -> Mapping:
        self.reads[i] = self.reads.get(i, 0) + 1
        return self._get(i)

    def load_images(self, image_paths: Sequence[str]) -> np.ndarray:
        """(N,3,1,1) placeholders: SwiftVGGT's temporal loop uses the images only for the model."""
        return np.zeros((len(image_paths), 3, 1, 1), dtype=np.float32)

    def patch_tokens(self, images: Any, frame_indices: Sequence[int]) -> np.ndarray:
        """(F,1,1) frame numbers (stand-in for DINOv2 tokens: they tell the model its frames)."""
        return np.asarray(list(frame_indices), dtype=np.float32).reshape(-1, 1, 1)

    def infer_temporal_chunk(self, patch_tokens_chunk: Any, images_chunk: Any) -> dict:
        """The decoded outputs of the cached chunk that starts at the first token's frame."""
        frames = to_numpy(patch_tokens_chunk).reshape(len(patch_tokens_chunk), -1)[:, 0].round().astype(int)
        step = self.chunk_size - self.overlap
        start = int(frames[0])
        if start % step:
            raise ValueError(f"temporal chunk starting at frame {start} is not a cached chunk (chunks start every "
                             f"{step} frames)")
        i = start // step
        out = swift_outputs_from_chunk(self._chunk(i))
        if out["depth"].shape[1] != len(frames):
            raise ValueError(f"chunk {i}: cached with {out['depth'].shape[1]} frames, the loop asks for "
                             f"{len(frames)} (frames {start}..{int(frames[-1])}); chunk size or overlap differ")
        return out
