"""Attitude drift of the simulated VGGT: a bend inside each chunk, a random walk frame by frame, a seam error.

A real chunk model's attitude (pitch about the camera's x axis, roll about its z axis, yaw
about its y axis) is not exact.  :class:`AttitudeDrift` (``SimConfig.attitude_drift``)
describes four error forms, any mix of them: a bend that grows steadily across a chunk's
frames (a systematic part per chunk), a random walk that accumulates frame by frame inside
each chunk (pitch, roll and yaw steps of their own sizes), and a rotation error of the
chunk's leading frames against the rest (what the host's overlap fit then carries into the
chain: a seam-only error).  All of them accumulate along a chained trajectory like the
scale error does.  :func:`attitude_errors` draws one chunk's per-frame rotations.

Frames: the rotations act in the chunk's own frame (its first camera's: x right, y down,
z forward) about the chunk origin, on the frame's camera pose *and* on its point map, so a
chunk stays self-consistent (its ground plane turns with its cameras), as a model's
prediction does.  Angles in degrees.

Seeding: a chunk's draws come from their own generator (the simulator's seed, the chunk's
first frame and length, and a constant), never from the chunk's main stream, so turning the
drift on changes only the attitude and turning it off (the default) leaves every chunk
bit-identical to a simulator without this module.  A loop chunk (frames of two places, not
consecutive) is the same model run at another time: its generator also takes its last frame,
so its errors are drawn independently of every sequential chunk's and of other loop chunks'.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["AttitudeDrift", "attitude_errors"]

_STREAM = 52361          # separates the attitude draws from the chunk's main generator
_WALK_STREAM = 61463     # the random walk's own generator (the other draws stay as they were)
_WALKS = ("walk_pitch_std_deg", "walk_roll_std_deg", "walk_yaw_std_deg")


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
        walk_pitch_std_deg: a random walk inside each chunk: frame j is pitched by the sum of j
            independent steps ``N(0, walk_pitch_std_deg)`` (frame 0, the chunk's reference
            camera, by none), degrees per frame; the chunk's last frames are then off by about
            ``walk_pitch_std_deg * sqrt(F)`` against its first, in a different direction in
            every chunk (no systematic part).
        walk_roll_std_deg: the same for roll.
        walk_yaw_std_deg: the same for yaw (about the chunk's y axis: the ground does not see it).
    """

    pitch_bend_deg: float = 0.0
    roll_bend_deg: float = 0.0
    bend_std_deg: float = 0.0
    seam_pitch_std_deg: float = 0.0
    seam_roll_std_deg: float = 0.0
    seam_frames: int | None = None
    walk_pitch_std_deg: float = 0.0
    walk_roll_std_deg: float = 0.0
    walk_yaw_std_deg: float = 0.0

    @property
    def active(self) -> bool:
        """Whether any attitude error is drawn."""
        return any(getattr(self, n) != 0 for n in ("pitch_bend_deg", "roll_bend_deg", "bend_std_deg",
                                                      "seam_pitch_std_deg", "seam_roll_std_deg") + _WALKS)

    def validate(self) -> "AttitudeDrift":
        """Check every field; return ``self``.

        Raises:
            ValueError: ``AttitudeDrift.<field> must be ..., got ...``.
        """
        for name in ("pitch_bend_deg", "roll_bend_deg", "bend_std_deg", "seam_pitch_std_deg", "seam_roll_std_deg")\
                + _WALKS:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
                raise ValueError(f"AttitudeDrift.{name} must be a finite number of degrees, got {v!r}")
            if abs(float(v)) > 20.0:
                raise ValueError(f"AttitudeDrift.{name} must be within +-20 degrees, got {v}")
        for name in ("bend_std_deg", "seam_pitch_std_deg", "seam_roll_std_deg") + _WALKS:
            if getattr(self, name) < 0:
                raise ValueError(f"AttitudeDrift.{name} must be >= 0, got {getattr(self, name)}")
        if self.seam_frames is not None and (isinstance(self.seam_frames, bool) or not isinstance(
                self.seam_frames, (int, np.integer)) or self.seam_frames < 1):
            raise ValueError(f"AttitudeDrift.seam_frames must be None or an integer >= 1, got {self.seam_frames!r}")
        return self

    def to_dict(self) -> dict:
        """The fields, JSON-ready; the random-walk fields only when one is on (so a drift
        without them records what it recorded before they existed)."""
        d = asdict(self)
        if not any(getattr(self, n) for n in _WALKS):
            for n in _WALKS:
                d.pop(n)
        return d


def attitude_errors(drift: AttitudeDrift, frames: Sequence[int], seed: int) -> tuple[np.ndarray, dict]:
    """One chunk's attitude errors: ((F,3,3) rotations, chunk frame, applied to frame j's pose
    and points about the chunk origin; the drawn values in degrees).

    :param frames: the chunk's global frame numbers (their first and count seed the draws).
    :param seed: the simulator's seed.
    """
    F = len(frames)
    key = [int(seed), int(frames[0]), int(F)]
    if F > 1 and int(frames[-1]) - int(frames[0]) != F - 1:     # a loop chunk: its own draws
        key += [int(frames[-1]), 104729]
    rng = np.random.default_rng(key + [_STREAM])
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
    yaw = np.zeros(F)
    drawn = {"pitch_bend_deg": pitch_bend, "roll_bend_deg": roll_bend, "seam_pitch_deg": seam_pitch,
             "seam_roll_deg": seam_roll, "seam_frames": int(lead)}
    stds = np.array([getattr(drift, n) for n in _WALKS], dtype=np.float64)
    if np.any(stds > 0):
        walk_rng = np.random.default_rng(key + [_WALK_STREAM])
        steps = walk_rng.standard_normal((F, 3)) * stds
        steps[0] = 0.0                                  # the chunk's reference frame
        walk = np.cumsum(steps, axis=0)                 # (F,3) pitch, roll, yaw in degrees
        pitch, roll, yaw = pitch + walk[:, 0], roll + walk[:, 1], walk[:, 2]
        drawn.update(walk_end_deg=[float(v) for v in walk[-1]])
    rotvec = np.radians(np.stack([pitch, yaw, roll], axis=1))
    R = Rotation.from_rotvec(rotvec).as_matrix()
    return R, drawn
