"""Checks shared by SGIA's configuration dataclasses: a bad value raises ``ValueError`` naming ``Owner.field``."""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any, Callable, Mapping, TypeVar

import numpy as np

__all__ = ["is_number", "plain_scalars", "field_checker", "check_iterations", "from_known_fields"]

T = TypeVar("T")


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


def check_iterations(obj: Any, check: Callable[[bool, str, str], None]) -> None:
    """The robust solves' shared loop knobs of ``obj``: ``iterations`` an integer >= 1,
    ``sigma_prior_obs`` >= 0 and ``tol`` a finite number > 0."""
    check(isinstance(obj.iterations, int) and not isinstance(obj.iterations, bool) and obj.iterations >= 1,
          "iterations", "an integer >= 1")
    check(is_number(obj.sigma_prior_obs) and obj.sigma_prior_obs >= 0, "sigma_prior_obs", ">= 0")
    check(is_number(obj.tol) and obj.tol > 0, "tol", "a finite number > 0")


def from_known_fields(cls: type[T], values: Mapping[str, Any], owner: str) -> T:
    """``cls(**values)`` for the dataclass ``cls``; unknown names raise ``TypeError`` naming them
    (and ``owner``) with the known ones."""
    known = sorted(f.name for f in fields(cls))
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise TypeError(f"{owner}: unknown field(s) {unknown}; known fields are {known}")
    return cls(**values)
