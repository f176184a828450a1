"""Knobs of the global scale solve (:class:`GlobalSettings`) and the robust losses' tuning constants."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from sgia_plugin.config import check_global_fields, global_default

__all__ = ["GlobalSettings", "DEFAULT_K", "LOSSES", "settings_from_config"]

#: Robust losses of the solve.
LOSSES = ("cauchy", "huber", "l2")
#: Default tuning constant of each loss, in standard deviations (95 % efficiency at the normal).
DEFAULT_K = {"huber": 1.345, "cauchy": 2.385, "l2": math.inf}


@dataclass(frozen=True)
class GlobalSettings:
    """Knobs of the solve: :class:`sgia_plugin.SGIAConfig`'s fields ``global_<name>``, with
    their defaults and checks (one home: :mod:`sgia_plugin.config`).

    loss: 'huber', 'cauchy' (Huber start, then Cauchy) or 'l2' (no reweighting).
    robust_k: tuning constant in standard deviations (None: 1.345 Huber, 2.385 Cauchy).
    estimate_bias: estimate the host's per-step log-scale bias b (else b = 0).
    bias_prior: standard deviation of a zero-mean prior on b (log units).
    iterations: most IRLS iterations (both phases together).
    min_sigma: floor of every estimated noise level (log units).
    host_sigma0, invariant_sigma0, loop_sigma0: starting noise levels (log units) of the
        host's pair scales, the invariants and the loop edges, and the centres of weak priors
        on them.
    sigma_prior_obs: weight of those priors, in redundant observations.
    tol: convergence on the unknowns (log units); internal, not an ``SGIAConfig`` field.
    """

    loss: str = global_default("loss")
    robust_k: float | None = global_default("robust_k")
    estimate_bias: bool = global_default("estimate_bias")
    bias_prior: float = global_default("bias_prior")
    iterations: int = global_default("iterations")
    min_sigma: float = global_default("min_sigma")
    host_sigma0: float = global_default("host_sigma0")
    invariant_sigma0: float = global_default("invariant_sigma0")
    loop_sigma0: float = global_default("loop_sigma0")
    sigma_prior_obs: float = global_default("sigma_prior_obs")
    tol: float = 1e-9

    def __post_init__(self) -> None:
        check_global_fields(self, "GlobalSettings", "")
        if not (isinstance(self.tol, (int, float)) and math.isfinite(self.tol) and self.tol > 0):
            raise ValueError(f"GlobalSettings.tol={self.tol!r}: must be a finite number > 0")

    @property
    def k(self) -> float:
        """The final loss's tuning constant (standard deviations)."""
        return float(self.robust_k) if self.robust_k is not None else DEFAULT_K[self.loss]


def settings_from_config(config: Any) -> GlobalSettings:
    """:class:`GlobalSettings` from an :class:`~sgia_plugin.SGIAConfig`'s ``global_*`` fields."""
    from sgia_plugin.config import GLOBAL_KNOBS

    return GlobalSettings(**{knob: getattr(config, "global_" + knob) for knob in GLOBAL_KNOBS})
