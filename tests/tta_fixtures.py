"""Shared helpers for the TTA tests: rendered sequences, a fitted tiny model, truth dicts.

Everything is cached per test session (renders and the brief supervised fit are the
only slow parts) and seeded, so every test sees the same bytes.
"""

from __future__ import annotations

import contextlib
import functools
from typing import Any, Iterator

import numpy as np
import torch

from tta_plugin.decoding import extri_intri_to_pose_encoding, invert_rigid
from tta_plugin.testing.synthetic import RenderedSequence, relative_to_first, render_sequence
from tta_plugin.testing.tiny_model import TinyVGGT, fit_to_scene

HW = (28, 56)           # test image size: 2 x 4 patches of 14 px
RES = HW[1]             # TTAConfig.resolution that keeps HW
SEQ_LEN = 48            # frames of the session's rendered drive
FIT_STEPS = 200         # supervised steps of the tiny model's brief fit
CHUNK = 6               # frames per chunk in the sequence tests


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Run torch on one intra-op thread, restoring the previous setting.

    The tiny model's tensors are far too small to gain from two threads, and on a shared
    2-core machine the second thread's spin-waiting makes a run up to 10x slower.
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@functools.lru_cache(maxsize=None)
def sequence(n: int = SEQ_LEN, hw: tuple[int, int] = HW, seed: int = 0) -> RenderedSequence:
    """A rendered drive (cached; do not modify the arrays)."""
    return render_sequence(n, hw=hw, seed=seed)


def tensor(a: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(a)).to(dtype)


def random_model(seed: int = 0, **kw: Any) -> TinyVGGT:
    """A freshly initialised tiny model (seeded)."""
    torch.manual_seed(seed)
    return TinyVGGT(**kw).eval()


@functools.lru_cache(maxsize=None)
def _fitted_state() -> dict[str, torch.Tensor]:
    seq = sequence()
    model = random_model(0)
    with single_thread():
        fit_to_scene(model, tensor(seq.images), tensor(seq.depth), tensor(seq.cam_from_world, torch.float64),
                     tensor(seq.intrinsics), steps=FIT_STEPS, lr=3e-3, seed=0)
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def fitted_model() -> TinyVGGT:
    """The tiny model after a brief supervised fit on the clean rendered drive (a new copy)."""
    model = random_model(0)
    model.load_state_dict(_fitted_state())
    return model.eval()


def truth_outputs(seq: RenderedSequence, frames: slice | list[int]) -> dict[str, torch.Tensor]:
    """A VGGT-format output dict (batch axis, VGGT key names) from the rendered truth."""
    idx = np.arange(len(seq))[frames]
    rel = tensor(relative_to_first(seq.cam_from_world[idx]), torch.float64)
    K = tensor(seq.intrinsics[idx], torch.float64)
    depth = tensor(seq.depth[idx])
    enc = extri_intri_to_pose_encoding(rel, K, seq.image_hw).float()
    from tta_plugin.decoding import unproject_depth
    pts = unproject_depth(depth.double(), K, invert_rigid(rel)).float()
    ones = torch.ones_like(depth)
    return {"pose_enc": enc[None], "depth": depth[None, ..., None], "depth_conf": ones[None] * 2.0,
            "world_points": pts[None], "world_points_conf": ones[None] * 2.0}


def norm_and_other_params(model: torch.nn.Module, norm_names: list[str]) -> tuple[dict, dict]:
    """Copies of the model's parameters split into (norm, other) by name."""
    norm, other = {}, {}
    for name, p in model.named_parameters():
        (norm if name in norm_names else other)[name] = p.detach().clone()
    return norm, other


class FakeVGGTLongModel:
    """Stand-in for VGGT-Long's model adapter object: the torch module sits in ``.model``."""

    def __init__(self, model: torch.nn.Module) -> None:
        self.model = model


class FakePipeline:
    """Just enough of a host for the hook-level tests (``pipeline.model.model``)."""

    def __init__(self, model: Any = None) -> None:
        self.model = model


# ------------------------------------------------------------------ the VGGT-architecture model
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def vggt_arch(seed: int = 0, dtype: torch.dtype = torch.float32, **cfg: Any) -> torch.nn.Module:
    """The VGGT-architecture test model at its small default size, seeded, in ``dtype``."""
    from tta_plugin.testing.vggt_arch import VGGTArch

    torch.manual_seed(seed)
    return VGGTArch(**cfg).to(dtype).eval()


def trained_vggt_arch(dtype: torch.dtype = torch.float32) -> torch.nn.Module:
    """The shipped trained weights of the VGGT-architecture model, in ``dtype``."""
    from tta_plugin.testing.vggt_arch import load_trained_small

    return load_trained_small(dtype)


def norm_module_params(model: torch.nn.Module) -> set[str]:
    """Names of the parameters held directly by a normalisation module (by module type)."""
    from tta_plugin.params import NORM_TYPES

    return {f"{mn}.{pn}" if mn else pn for mn, m in model.named_modules() if isinstance(m, NORM_TYPES)
            for pn, _ in m.named_parameters(recurse=False)}


def changed_parameters(model: torch.nn.Module, before: dict[str, torch.Tensor]) -> list[str]:
    """Names of the parameters whose values differ (bitwise) from ``before``."""
    return [n for n, p in model.named_parameters() if not torch.equal(p.detach(), before[n])]
