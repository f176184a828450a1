"""Checks shared by SGIA's configuration dataclasses: a bad value raises ``ValueError`` naming ``Owner.field``."""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any, Callable

import numpy as np

__all__ = ["is_number", "plain_scalars", "field_checker"]


def is_number(x: Any) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def plain_scalars(obj: Any) -> None:
    """Replace numpy scalars (``np.int64(10)``, ``np.float32(0.3)``, ``np.bool_``) in the
    fields of the frozen dataclass ``obj`` by Python values."""
    for f in fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, np.generic):
            object.__setattr__(obj, f.name, v.item())


def field_checker(obj: Any, owner: str) -> Callable[[bool, str, str], None]:
    """``check(ok, name, rule)``: raise ``ValueError("<owner>.<name>=<value>: must be <rule>")`` unless ``ok``."""
    def check(ok: bool, name: str, rule: str) -> None:
        if not ok:
            raise ValueError(f"{owner}.{name}={getattr(obj, name)!r}: must be {rule}")

    return check
