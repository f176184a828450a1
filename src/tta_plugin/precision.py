"""Precision of the adaptation: float32 master copies of half-precision norm parameters,
the dtype inputs go to, and which autocast region the forward runs under.

A bf16 LayerNorm weight near 1.0 has a spacing of 2^-7, so Adam's 1e-4 steps applied to it
directly would round to no change at all: the optimiser steps float32 masters instead, and
each step is written back rounded to the parameter's own dtype.
"""

from __future__ import annotations

import contextlib
from typing import Iterator, Sequence

import torch
from torch import nn

__all__ = ["MasterCopies", "model_dtype", "autocast_dtype", "use_autocast", "autocast_in_use", "autocast"]


class MasterCopies:
    """float32 masters of the non-float32 tensors among ``params`` (float32 ones are stepped
    directly).  :attr:`opt_params` is what the optimiser steps, one entry per parameter."""

    def __init__(self, params: Sequence[torch.Tensor]) -> None:
        self.params = list(params)
        self.masters: list[torch.Tensor | None] = [
            None if p.dtype == torch.float32 else p.detach().float().clone() for p in self.params]
        self.opt_params: list[torch.Tensor] = [p if m is None else m for p, m in zip(self.params, self.masters)]

    def sync(self) -> None:
        """Master copies := the parameters' current values."""
        with torch.no_grad():
            for p, m in zip(self.params, self.masters):
                if m is not None:
                    m.copy_(p.detach().float())

    def write_back(self) -> None:
        """Parameters := their master copies, rounded to the parameters' dtype."""
        with torch.no_grad():
            for p, m in zip(self.params, self.masters):
                if m is not None:
                    p.copy_(m.to(p.dtype))

    def grads_to_masters(self) -> list[torch.Tensor]:
        """Move half-precision gradients onto the float32 masters; return the gradient of
        every optimised tensor (a zero placeholder where there is none: a parameter the loss
        does not reach keeps ``grad = None`` and is not stepped)."""
        grads = []
        for p, m in zip(self.params, self.masters):
            g = p.grad
            if m is not None:
                m.grad = None if g is None else g.detach().float()
                p.grad = None
                g = m.grad
            grads.append(g if g is not None else torch.zeros((), device=p.device))
        return grads


def model_dtype(model: nn.Module | None) -> torch.dtype:
    """The dtype inputs are cast to: that of the model's first floating-point parameter."""
    for p in (model.parameters() if model is not None else ()):
        if p.is_floating_point():
            return p.dtype
    return torch.float32


def use_autocast(mixed_precision: bool | str, device: torch.device) -> bool:
    """Whether our own autocast is on: ``'auto'`` means on CUDA only."""
    return device.type == "cuda" if mixed_precision == "auto" else bool(mixed_precision)


def autocast_dtype(device: torch.device, dtype: torch.dtype = torch.float32) -> torch.dtype:
    """Our autocast dtype: a half-precision model's own; else bfloat16 where supported, float16
    on a CUDA device without bf16."""
    if dtype in (torch.bfloat16, torch.float16):
        return dtype
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return torch.bfloat16


def autocast_in_use(mixed_precision: bool | str, device: torch.device, dtype: torch.dtype) -> torch.dtype | None:
    """The autocast dtype the forward runs under: ours, else the host's active one, else None."""
    if use_autocast(mixed_precision, device):
        return autocast_dtype(device, dtype)
    try:
        if torch.is_autocast_enabled(device.type):
            return torch.get_autocast_dtype(device.type)
    except (TypeError, AttributeError, RuntimeError):  # older torch: no per-device query
        pass
    return None


@contextlib.contextmanager
def autocast(mixed_precision: bool | str, device: torch.device, dtype: torch.dtype = torch.float32) -> Iterator[None]:
    """Our autocast region when it is on; otherwise nothing (a host's active region still applies)."""
    if use_autocast(mixed_precision, device):
        with torch.autocast(device_type=device.type, dtype=autocast_dtype(device, dtype)):
            yield
    else:
        yield
