"""Gradient checkpointing of a model's transformer blocks, patched in for one block of code.

Every element of an ``nn.ModuleList`` named ``*block*`` gets an instance-level ``forward``
that recomputes its activations in the backward pass (non-reentrant); the patch is removed
on exit, leaving the modules exactly as they were.
"""

from __future__ import annotations

import contextlib
from typing import Any, Iterator

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

__all__ = ["gradient_checkpointing", "checkpointable_blocks", "use_checkpointing"]

_MISSING = object()


def checkpointable_blocks(model: nn.Module) -> list[tuple[str, nn.Module]]:
    """(name, module) of the blocks :func:`gradient_checkpointing` would wrap."""
    found: list[tuple[str, nn.Module]] = []
    for name, module in model.named_modules():
        if not isinstance(module, nn.ModuleList) or "block" not in name.rsplit(".", 1)[-1].lower():
            continue
        if any(name.startswith(prefix + ".") for prefix, _ in found):
            continue
        for i, blk in enumerate(module):
            found.append((f"{name}.{i}", blk))
    return found


def _wrap(module: nn.Module) -> Any:
    previous = module.__dict__.get("forward", _MISSING)
    inner = module.forward

    def forward(*args: Any, **kwargs: Any) -> Any:
        if torch.is_grad_enabled():
            return checkpoint(inner, *args, use_reentrant=False, **kwargs)
        return inner(*args, **kwargs)

    module.forward = forward  # type: ignore[method-assign]
    return previous


def use_checkpointing(setting: bool | str, device: torch.device) -> bool:
    """Whether the blocks are checkpointed (``TTAConfig.gradient_checkpointing``): ``'auto'``
    means on CUDA only."""
    return device.type == "cuda" if setting == "auto" else bool(setting)


@contextlib.contextmanager
def gradient_checkpointing(model: nn.Module, enabled: bool = True) -> Iterator[int]:
    """Within the block, checkpoint ``model``'s blocks; yields how many were wrapped."""
    if not enabled:
        yield 0
        return
    blocks = checkpointable_blocks(model)
    saved = []
    try:
        for _, blk in blocks:
            saved.append((blk, _wrap(blk)))
        yield len(saved)
    finally:
        for blk, previous in saved:
            if previous is _MISSING:
                blk.__dict__.pop("forward", None)
            else:
                blk.forward = previous  # type: ignore[method-assign]
