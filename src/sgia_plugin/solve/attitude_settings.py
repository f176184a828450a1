"""Knobs of the attitude (pitch and roll) anchoring: :class:`AttitudeSettings`, ``SGIAConfig.attitude``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from sgia_plugin.solve.settings import LOSSES
from sgia_plugin.validation import check_iterations, field_checker, from_known_fields, is_number, plain_scalars

__all__ = ["AttitudeSettings"]


@dataclass(frozen=True)
class AttitudeSettings:
    """Attitude anchoring (``SGIAConfig.attitude``; the method: docs/sgia.md, "Attitude anchoring").
    Angles in degrees.

    enabled: solve every chunk's pitch and roll from the ground normals and the host's seam
        rotations, and hand the corrected rotations back with the global scale solve's answer
        (``mode = 'global'`` only).  Off by default.
    loss: robust loss of the ground-normal and seam observations: 'cauchy', 'huber' or 'l2'.
    normal_sigma0_deg: starting noise level of a chunk's ground normal (re-estimated).
    seam_sigma0_deg: starting noise level of the host's seam rotation (re-estimated).
    grade_step_deg: standard deviation of the road's grade (and bank) change from one chunk to
        the next, in the chunk's own axes (the grade varies slowly; a fixed prior, not
        re-estimated; 1 degree: a 4 % rolling road of 400 m period changes by about that much
        per 30-frame step at KITTI's speeds).
    grade_limit_deg: standard deviation of a chunk's grade and bank around their mean over the
        sequence (grades stay within a few degrees; a steady climb costs nothing); None: no
        such prior.
    estimate_bias: estimate a systematic pitch and roll change per seam (in each chunk's own
        axes), the attitude counterpart of the scale solve's per-step bias.
    bias_prior_deg: standard deviation of the zero-mean prior on that bias (degrees per seam;
        small, because a real road's slow grade changes look like a bias over short stretches:
        benchmarks/bench_attitude.py).
    max_correction_deg: a solved chunk correction larger than this is taken for a failure:
        the attitude is left as the scale solve had it (with a warning).
    min_ground_conf: a chunk's ground normal is used when its invariants are usable and its
        ground confidence is at least this.
    iterations, sigma_prior_obs, tol: as in :class:`~sgia_plugin.solve.settings.GlobalSettings`.
    """

    enabled: bool = False
    loss: str = "cauchy"
    normal_sigma0_deg: float = 0.1
    seam_sigma0_deg: float = 0.1
    grade_step_deg: float = 1.0
    grade_limit_deg: float | None = 3.0
    estimate_bias: bool = True
    bias_prior_deg: float = 0.05
    max_correction_deg: float = 15.0
    min_ground_conf: float = 0.2
    iterations: int = 40
    sigma_prior_obs: float = 4.0
    tol: float = 1e-10

    def __post_init__(self) -> None:
        plain_scalars(self)
        check = field_checker(self, "AttitudeSettings")
        for name in ("enabled", "estimate_bias"):
            check(isinstance(getattr(self, name), bool), name, "True or False")
        check(self.loss in LOSSES, "loss", "'cauchy', 'huber' or 'l2'")
        for name in ("normal_sigma0_deg", "seam_sigma0_deg", "grade_step_deg", "bias_prior_deg",
                     "max_correction_deg"):
            check(is_number(getattr(self, name)) and getattr(self, name) > 0, name, "> 0 degrees")
        check(self.grade_limit_deg is None or (is_number(self.grade_limit_deg) and self.grade_limit_deg > 0),
              "grade_limit_deg", "None or > 0 degrees")
        check(is_number(self.min_ground_conf) and 0.0 <= self.min_ground_conf <= 1.0, "min_ground_conf", "in [0, 1]")
        check_iterations(self, check)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], owner: str = "AttitudeSettings") -> "AttitudeSettings":
        """Build from a mapping of field names; unknown names raise ``TypeError`` naming them."""
        return from_known_fields(cls, values, owner)
