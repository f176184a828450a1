"""Pitch and roll drift of the simulated VGGT: a bend inside each chunk and a rotation error at each seam.

A real chunk model's attitude (pitch about the camera's x axis, roll about its z axis) is
not exact: it bends slowly across a chunk's frames, and the host's overlap fit between two
chunks carries a rotation error of its own.  Both accumulate along a chained trajectory like
the scale error does.  :class:`AttitudeDrift` (``SimConfig.attitude_drift``) describes both;
:func:`attitude_errors` draws one chunk's per-frame rotations.

Frames: the rotations act in the chunk's own frame (its first camera's: x right, y down,
z forward) about the chunk origin, on the frame's camera pose *and* on its point map, so a
chunk stays self-consistent (its ground plane turns with its cameras), as a model's
prediction does.  Angles in degrees.

Seeding: a chunk's draws come from their own generator (the simulator's seed, the chunk's
first frame and length, and a constant), never from the chunk's main stream, so turning the
drift on changes only the attitude and turning it off (the default) leaves every chunk
bit-identical to a simulator without this module.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["AttitudeDrift", "attitude_errors"]

_STREAM = 52361          # separates the attitude draws from the chunk's main generator


@dataclass(frozen=True)
class AttitudeDrift:
    """Pitch/roll error model of the simulated chunks (degrees).  All zero (the default): off.

    Attributes:
        pitch_bend_deg: mean pitch change across one chunk, degrees per chunk: frame j of F is
            pitched by ``b_k (j/(F-1) - 1/2)`` about the chunk's x axis, ``b_k ~ N(pitch_bend_deg,
            bend_std_deg)``.  The host's overlap fit chains the chunks' last and first frames,
            so each seam adds about ``b_k / 2`` of pitch drift (a systematic part, like the
            +4 % scale bias).
        roll_bend_deg: the same for roll (about the chunk's z axis).
        bend_std_deg: per-chunk spread (standard deviation) of both bends, degrees.
        seam_pitch_std_deg: the rotation error at each seam, standard deviation in degrees:
            the chunk's leading ``seam_frames`` frames (those the host aligns to the previous
            chunk) are pitched by ``e_k ~ N(0, seam_pitch_std_deg)`` against its other frames,
            so the host's seam rotation is off by ``e_k`` (a zero-mean random walk).
        seam_roll_std_deg: the same for roll.
        seam_frames: how many leading frames carry the seam error; None: half the chunk
            (the overlap of VGGT-Long's defaults, 60 / 30).
    """

    pitch_bend_deg: float = 0.0
    roll_bend_deg: float = 0.0
    bend_std_deg: float = 0.0
    seam_pitch_std_deg: float = 0.0
    seam_roll_std_deg: float = 0.0
    seam_frames: int | None = None

    @property
    def active(self) -> bool:
        """Whether any pitch or roll error is drawn."""
        return any(getattr(self, n) != 0 for n in ("pitch_bend_deg", "roll_bend_deg", "bend_std_deg",
                                                      "seam_pitch_std_deg", "seam_roll_std_deg"))

    def validate(self) -> "AttitudeDrift":
        """Check every field; return ``self``.

        Raises:
            ValueError: ``AttitudeDrift.<field> must be ..., got ...``.
        """
        for name in ("pitch_bend_deg", "roll_bend_deg", "bend_std_deg", "seam_pitch_std_deg", "seam_roll_std_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
                raise ValueError(f"AttitudeDrift.{name} must be a finite number of degrees, got {v!r}")
            if abs(float(v)) > 20.0:
                raise ValueError(f"AttitudeDrift.{name} must be within +-20 degrees, got {v}")
        for name in ("bend_std_deg", "seam_pitch_std_deg", "seam_roll_std_deg"):
            if getattr(self, name) < 0:
                raise ValueError(f"AttitudeDrift.{name} must be >= 0, got {getattr(self, name)}")
        if self.seam_frames is not None and (isinstance(self.seam_frames, bool) or not isinstance(
                self.seam_frames, (int, np.integer)) or self.seam_frames < 1):
            raise ValueError(f"AttitudeDrift.seam_frames must be None or an integer >= 1, got {self.seam_frames!r}")
        return self

    def to_dict(self) -> dict:
        return asdict(self)


def attitude_errors(drift: AttitudeDrift, frames: Sequence[int], seed: int) -> tuple[np.ndarray, dict]:
    """One chunk's attitude errors: ((F,3,3) rotations, chunk frame, applied to frame j's pose
    and points about the chunk origin; the drawn values in degrees).

    :param frames: the chunk's global frame numbers (their first and count seed the draws).
    :param seed: the simulator's seed.
    """
    F = len(frames)
    rng = np.random.default_rng([int(seed), int(frames[0]), int(F), _STREAM])
    spread = drift.bend_std_deg
    pitch_bend = float(rng.normal(drift.pitch_bend_deg, spread)) if spread > 0 else float(drift.pitch_bend_deg)
    roll_bend = float(rng.normal(drift.roll_bend_deg, spread)) if spread > 0 else float(drift.roll_bend_deg)
    seam_pitch = float(rng.normal(0.0, drift.seam_pitch_std_deg)) if drift.seam_pitch_std_deg > 0 else 0.0
    seam_roll = float(rng.normal(0.0, drift.seam_roll_std_deg)) if drift.seam_roll_std_deg > 0 else 0.0
    lead = F // 2 if drift.seam_frames is None else min(int(drift.seam_frames), F)
    u = np.arange(F) / max(F - 1, 1) - 0.5
    leading = np.arange(F) < lead
    pitch = pitch_bend * u + np.where(leading, seam_pitch, 0.0)
    roll = roll_bend * u + np.where(leading, seam_roll, 0.0)
    rotvec = np.radians(np.stack([pitch, np.zeros(F), roll], axis=1))
    R = Rotation.from_rotvec(rotvec).as_matrix()
    return R, {"pitch_bend_deg": pitch_bend, "roll_bend_deg": roll_bend, "seam_pitch_deg": seam_pitch,
               "seam_roll_deg": seam_roll, "seam_frames": int(lead)}
