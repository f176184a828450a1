"""Knobs of the global scale solve (:class:`GlobalSettings`, ``SGIAConfig.solve``) and the losses' constants."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from sgia_plugin.validation import check_iterations, field_checker, from_known_fields, is_number, plain_scalars

__all__ = ["GlobalSettings", "DEFAULT_K", "LOSSES"]

#: Robust losses of the solve.
LOSSES = ("cauchy", "huber", "l2")
#: Default tuning constant of each loss, in standard deviations (95 % efficiency at the normal).
DEFAULT_K = {"huber": 1.345, "cauchy": 2.385, "l2": math.inf}


@dataclass(frozen=True)
class GlobalSettings:
    """Knobs of the global, loop and online scale solves (``SGIAConfig.solve``), validated on
    construction.  Noise levels and the bias prior are in log units.

    loss: 'cauchy' (a Huber start, then Cauchy: a wrong invariant gets a weight near 0),
        'huber' or 'l2' (no reweighting).
    robust_k: the loss's tuning constant in standard deviations (None: 1.345 Huber, 2.385 Cauchy).
    estimate_bias: estimate the host's per-step log-scale bias b (else b = 0).
    bias_prior: standard deviation of the zero-mean prior on b.
    iterations: most reweighting iterations (both phases together).
    min_sigma: floor of every estimated noise level.
    host_sigma0, invariant_sigma0, loop_sigma0: starting noise levels of the host's log pair
        scales, the log invariants and the loop edges' log scales (a loop chunk is aligned to
        both chunks: two alignment errors, no per-step bias), re-estimated from the
        residuals; also the centres of weak priors on them.
    sigma_prior_obs: weight of those priors, in redundant observations.
    tol: convergence on the unknowns.
    """

    loss: str = "cauchy"
    robust_k: float | None = None
    estimate_bias: bool = True
    bias_prior: float = 0.1
    iterations: int = 60
    min_sigma: float = 1e-5
    host_sigma0: float = 0.01
    invariant_sigma0: float = 0.01
    loop_sigma0: float = 0.02
    sigma_prior_obs: float = 4.0
    tol: float = 1e-9

    def __post_init__(self) -> None:
        plain_scalars(self)
        check = field_checker(self, "GlobalSettings")
        check(self.loss in LOSSES, "loss", "'cauchy', 'huber' or 'l2'")
        check(self.robust_k is None or (is_number(self.robust_k) and self.robust_k > 0), "robust_k", "None or > 0")
        check(isinstance(self.estimate_bias, bool), "estimate_bias", "True or False")
        for name in ("bias_prior", "min_sigma", "host_sigma0", "invariant_sigma0", "loop_sigma0"):
            check(is_number(getattr(self, name)) and getattr(self, name) > 0, name, "> 0")
        check_iterations(self, check)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], owner: str = "GlobalSettings") -> "GlobalSettings":
        """Build from a mapping of field names; unknown names raise ``TypeError`` naming them (and ``owner``)."""
        return from_known_fields(cls, values, owner)

    @property
    def k(self) -> float:
        """The final loss's tuning constant (standard deviations)."""
        return float(self.robust_k) if self.robust_k is not None else DEFAULT_K[self.loss]
