"""A camera trajectory that knows its frame convention and its unit (in the spirit of evo's
``PoseTrajectory3D``): metric scaling and the camera-to-world / world-to-camera switch happen
here and nowhere else."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

__all__ = ["Trajectory", "PoseFrame", "Unit"]


class PoseFrame(str, Enum):
    """What a pose maps: camera coordinates to the world (``c2w``) or the world to the camera (``w2c``)."""

    __str__ = str.__str__            # str() and f-strings give the value

    C2W = "c2w"
    W2C = "w2c"


class Unit(str, Enum):
    """The unit of the translations: a chunk's own arbitrary unit, or metres."""

    __str__ = str.__str__            # str() and f-strings give the value

    CHUNK = "chunk units"
    METRES = "m"


@dataclass(frozen=True)
class Trajectory:
    """(N,4,4) float64 poses with their frame convention and unit.

    :param poses: (N,4,4); rotation blocks rigid, last row [0, 0, 0, 1].
    :param frame: :class:`PoseFrame` of ``poses``.
    :param unit: :class:`Unit` of the translations.
    :param timestamps: optional (N,) seconds (or frame numbers).
    """

    poses: np.ndarray
    frame: PoseFrame = PoseFrame.C2W
    unit: Unit = Unit.CHUNK
    timestamps: np.ndarray | None = None

    def __post_init__(self) -> None:
        T = np.asarray(self.poses, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise ValueError(f"Trajectory: poses must be (N,4,4), got shape {T.shape}")
        if self.timestamps is not None and np.asarray(self.timestamps).shape != (T.shape[0],):
            raise ValueError(f"Trajectory: timestamps must be ({T.shape[0]},), got {np.asarray(self.timestamps).shape}")
        object.__setattr__(self, "poses", T)
        object.__setattr__(self, "frame", PoseFrame(self.frame))
        object.__setattr__(self, "unit", Unit(self.unit))

    def __len__(self) -> int:
        return int(self.poses.shape[0])

    def camera_to_world(self) -> "Trajectory":
        """The same trajectory as camera-to-world poses."""
        return self if self.frame is PoseFrame.C2W else self._inverted(PoseFrame.C2W)

    def world_to_camera(self) -> "Trajectory":
        """The same trajectory as world-to-camera poses."""
        return self if self.frame is PoseFrame.W2C else self._inverted(PoseFrame.W2C)

    def _inverted(self, frame: PoseFrame) -> "Trajectory":
        R = self.poses[:, :3, :3]
        t = self.poses[:, :3, 3]
        inv = np.tile(np.eye(4), (len(self), 1, 1))
        inv[:, :3, :3] = np.transpose(R, (0, 2, 1))
        inv[:, :3, 3] = -np.einsum("nji,nj->ni", R, t)
        return Trajectory(inv, frame, self.unit, self.timestamps)

    @property
    def centers(self) -> np.ndarray:
        """(N,3) camera centres in the world, in :attr:`unit`."""
        return self.camera_to_world().poses[:, :3, 3].copy()

    def to_metric(self, metres_per_unit: float) -> "Trajectory":
        """The trajectory in metres: camera centres scaled by ``metres_per_unit`` about the
        world origin, orientations unchanged.

        :raises ValueError: for a non-finite or non-positive factor, or a trajectory already in metres.
        """
        m = float(metres_per_unit)
        if not (math.isfinite(m) and m > 0):
            raise ValueError(f"metres_per_unit must be a finite positive number, got {metres_per_unit!r}")
        if self.unit is Unit.METRES:
            raise ValueError("the trajectory is already in metres")
        c2w = self.camera_to_world().poses.copy()
        c2w[:, :3, 3] *= m
        out = Trajectory(c2w, PoseFrame.C2W, Unit.METRES, self.timestamps)
        return out if self.frame is PoseFrame.C2W else out.world_to_camera()
