"""Which parameters test-time adaptation may change, and how to put them back.

Only the affine parameters (``weight`` and ``bias``, where present) of normalisation
layers are adapted: LayerNorm, GroupNorm, every BatchNorm (``_BatchNorm`` covers 1d/2d/3d,
SyncBatchNorm and the lazy variants) and RMSNorm where this torch has it.  Everything
else stays frozen.  Buffers (BatchNorm running statistics) are never touched: the model
is run in eval mode while it adapts.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Iterator, Sequence

import torch
from torch import nn

__all__ = [
    "NORM_TYPES",
    "NormParameters",
    "ParameterSnapshot",
    "select_norm_parameters",
    "frozen_except",
]


def _norm_types() -> tuple[type, ...]:
    types: list[type] = [nn.LayerNorm, nn.GroupNorm, nn.modules.batchnorm._BatchNorm]
    rms = getattr(nn, "RMSNorm", None)
    if rms is not None:
        types.append(rms)
    return tuple(types)


NORM_TYPES: tuple[type, ...] = _norm_types()


@dataclass
class NormParameters:
    """The adaptable parameters of a model, in module order.

    Attributes:
        names: qualified parameter names (``blocks.0.norm1.weight``), as in
            ``model.named_parameters()``.
        params: the ``nn.Parameter`` objects themselves (shared with the model).
    """

    names: list[str]
    params: list[nn.Parameter]

    def __len__(self) -> int:
        return len(self.params)

    def numel(self) -> int:
        return sum(p.numel() for p in self.params)

    def snapshot(self) -> "ParameterSnapshot":
        """Copies of the current values and requires_grad flags."""
        return ParameterSnapshot.take(self.params)

    def all_finite(self) -> bool:
        return all(bool(torch.isfinite(p).all()) for p in self.params)


@dataclass
class ParameterSnapshot:
    """Detached copies of some parameters' values plus their requires_grad flags."""

    params: list[nn.Parameter]
    values: list[torch.Tensor]
    requires_grad: list[bool]

    @classmethod
    def take(cls, params: Sequence[nn.Parameter]) -> "ParameterSnapshot":
        with torch.no_grad():
            values = [p.detach().clone() for p in params]
        return cls(list(params), values, [bool(p.requires_grad) for p in params])

    def restore_values(self) -> None:
        """Copy the saved values back in place (bit-exact; the Parameter objects stay)."""
        with torch.no_grad():
            for p, v in zip(self.params, self.values):
                p.copy_(v)

    def restore_flags(self) -> None:
        for p, flag in zip(self.params, self.requires_grad):
            p.requires_grad_(flag)

    def restore(self) -> None:
        self.restore_values()
        self.restore_flags()

    def equals_current(self) -> bool:
        """True when every parameter still holds exactly the saved value."""
        return all(torch.equal(p.detach(), v) for p, v in zip(self.params, self.values))


def select_norm_parameters(model: nn.Module, extra_types: Sequence[type] = ()) -> NormParameters:
    """The affine parameters of ``model``'s normalisation layers.

    :param extra_types: further module classes to treat as normalisation layers (for a
        model with its own RMSNorm or LayerNorm2d class).
    :return: parameters named ``weight`` or ``bias`` held directly by a normalisation
        module, each once (shared parameters are de-duplicated), in module order.
    """
    types = NORM_TYPES + tuple(extra_types)
    names: list[str] = []
    params: list[nn.Parameter] = []
    seen: set[int] = set()
    for mod_name, module in model.named_modules():
        if not isinstance(module, types):
            continue
        for p_name, p in module.named_parameters(recurse=False):
            if p_name not in ("weight", "bias") or p is None or id(p) in seen:
                continue
            seen.add(id(p))
            names.append(f"{mod_name}.{p_name}" if mod_name else p_name)
            params.append(p)
    return NormParameters(names, params)


@contextlib.contextmanager
def frozen_except(model: nn.Module, trainable: Sequence[nn.Parameter]) -> Iterator[None]:
    """Within the block only ``trainable`` require grad; all flags are restored on exit.

    Also puts the model in eval mode (no dropout, BatchNorm uses its running statistics,
    which are therefore never updated) and restores each submodule's training flag.
    """
    all_params = list(model.parameters())
    flags = [bool(p.requires_grad) for p in all_params]
    modes = [(m, m.training) for m in model.modules()]
    keep = {id(p) for p in trainable}
    try:
        for p in all_params:
            p.requires_grad_(id(p) in keep)
        model.eval()
        yield
    finally:
        for p, flag in zip(all_params, flags):
            p.requires_grad_(flag)
        for m, mode in modes:
            m.training = mode
