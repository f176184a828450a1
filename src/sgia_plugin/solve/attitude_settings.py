"""Knobs of the attitude (pitch) anchoring: :class:`AttitudeSettings`, ``SGIAConfig.attitude``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from sgia_plugin.validation import field_checker, from_known_fields, is_number, plain_scalars

__all__ = ["AttitudeSettings", "ATTITUDE_CHOICES"]

#: what ``AttitudeSettings.enabled`` may be
ATTITUDE_CHOICES = (True, False, "auto")


@dataclass(frozen=True)
class AttitudeSettings:
    """Attitude anchoring (``SGIAConfig.attitude``; the method: docs/sgia.md, "Attitude anchoring").
    Angles in degrees; lengths in camera heights (the chunk's own g, so they hold at any scale).

    enabled: 'auto' (default): take out the pitch the chunks turn by inside themselves only
        when the run's own evidence says they turn systematically (the precision-weighted mean
        of the chunks' measured turns, its two-sided p-value below ``auto_p``); True: always
        (the correction is still shrunk by its significance, so a run without a systematic
        turn corrects nothing); False: never (and measure nothing).  Global mode only
        (``mode = 'global'``); 'auto' in another mode is off.
    profile_neighbours: each frame's road is compared with the cameras up to this many frames
        before and after it.
    profile_reach: ... at most this many camera heights of path away (the road near the car).
    profile_knot_frames: frames between the knots of a chunk's piecewise-linear pitch profile.
    profile_prior_deg: standard deviation of the change of a chunk's turn from one knot
        interval to the next (a steady turn costs nothing; it keeps a turn from mimicking a
        constant tilt of the road against the path, which the profile's lever cannot tell from
        a turn that fades as 1 / distance from the reference camera).
    min_path_heights: a chunk whose path is shorter than this many camera heights is not
        measured (a car that stands still gives no lever).
    outlier_z: a chunk whose measured turn is this many standard deviations from the run's
        distribution of turns is left out of it (and gets the run's systematic part only).
    bias_shrink: the run's systematic turn per chunk is applied as ``mu (1 - (k / z)^2)`` with
        ``z`` its own significance and ``k`` this (0 where ``|z| <= k``).
    auto_p: the largest p-value of the systematic turn at which 'auto' turns the correction on.
    correct_random: also take out each chunk's own random turn (its posterior mean); off by
        default: without roll, which the invariant does not measure, it does not reliably
        lower the trajectory's error (docs/sgia.md, "Attitude anchoring").
    min_chunks: fewer measured chunks than this: no correction, and 'auto' is off.
    max_correction_deg: a chunk's correction larger than this is taken for a failure: the
        attitude stays as the scale solve had it (with a warning).
    """

    enabled: bool | str = "auto"
    profile_neighbours: int = 3
    profile_reach: float = 1.5
    profile_knot_frames: int = 6
    profile_prior_deg: float = 0.1
    min_path_heights: float = 8.0
    outlier_z: float = 4.0
    bias_shrink: float = 3.0
    auto_p: float = 1e-3
    min_chunks: int = 4
    correct_random: bool = False
    max_correction_deg: float = 5.0

    def __post_init__(self) -> None:
        plain_scalars(self)
        check = field_checker(self, "AttitudeSettings")
        check(any(self.enabled is c for c in (True, False)) or self.enabled == "auto", "enabled",
              "True, False or 'auto'")
        check(isinstance(self.correct_random, bool), "correct_random", "True or False")
        for name in ("profile_neighbours", "profile_knot_frames", "min_chunks"):
            v = getattr(self, name)
            check(isinstance(v, int) and not isinstance(v, bool) and v >= 1, name, "an integer >= 1")
        check(self.min_chunks >= 2, "min_chunks", "an integer >= 2")
        for name in ("profile_reach", "profile_prior_deg", "outlier_z", "max_correction_deg"):
            check(is_number(getattr(self, name)) and getattr(self, name) > 0, name, "> 0")
        for name in ("min_path_heights", "bias_shrink"):
            check(is_number(getattr(self, name)) and getattr(self, name) >= 0, name, ">= 0")
        check(is_number(self.auto_p) and 0.0 < self.auto_p < 1.0, "auto_p", "in (0, 1)")

    @property
    def measures(self) -> bool:
        """Whether the chunks' pitch profiles are measured (``enabled`` True or 'auto')."""
        return self.enabled is not False

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], owner: str = "AttitudeSettings") -> "AttitudeSettings":
        """Build from a mapping of field names; unknown names raise ``TypeError`` naming them."""
        return from_known_fields(cls, values, owner)

    @classmethod
    def coerce(cls, value: Any, owner: str = "SGIAConfig.attitude") -> "AttitudeSettings":
        """An ``AttitudeSettings`` from itself, a mapping of its fields, or a bare choice
        (True, False, 'auto': ``enabled``).

        Raises:
            TypeError: anything else, or an unknown field name.
            ValueError: a bad value.
        """
        if isinstance(value, cls):
            return value
        if isinstance(value, Mapping):
            return cls.from_mapping(value, owner=owner)
        if value is True or value is False or value == "auto":
            return cls(enabled=value)
        raise TypeError(f"{owner}={value!r}: must be True, False, 'auto', an AttitudeSettings or a mapping of its "
                        f"fields")
