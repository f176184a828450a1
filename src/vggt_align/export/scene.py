"""What every export format writes, in one object: image names, camera poses, pinhole cameras
at the original image size, and the points (with tracks for COLMAP).

Cameras: the host's intrinsics of each frame (its owning chunk's, prediction pixels), moved to
COLMAP's pixel convention (pixel (0, 0)'s centre at (0.5, 0.5); the cache's own convention is
measured, :attr:`~vggt_align.export.run_folder.RunFolder.pixel_centre`) and mapped to the
frame's original image by the host's preprocessing rule (:mod:`vggt_align.export.preprocess`),
per axis, as a copy.  Frames whose width, height and four parameters are equal share one camera;
otherwise each frame has its own (VGGT predicts a field of view per frame; images of several
sizes).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from chunk_adapters.core.trajectory import Unit
from vggt_align.export.points import ExportPoints
from vggt_align.export.preprocess import PixelMap

log = logging.getLogger(__name__)

__all__ = ["PinholeCamera", "ExportScene", "export_intrinsics", "shared_cameras"]


@dataclass(frozen=True)
class PinholeCamera:
    """A PINHOLE camera: original image size and fx, fy, cx, cy in its pixels (COLMAP's convention)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def params(self) -> tuple[float, float, float, float]:
        return (self.fx, self.fy, self.cx, self.cy)

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def export_intrinsics(K_host: np.ndarray, pixel_centre: tuple[float, float], maps: Sequence[PixelMap]) -> np.ndarray:
    """(N,3,3) intrinsics at the original sizes (COLMAP's convention) from (N,3,3) host ones
    (prediction pixels, pixel (0,0)'s centre at ``pixel_centre``); a new array."""
    K = np.array(K_host, dtype=np.float64, copy=True)
    K[:, 0, 2] += 0.5 - pixel_centre[0]
    K[:, 1, 2] += 0.5 - pixel_centre[1]
    return np.stack([m.intrinsics_to_original(k) for m, k in zip(maps, K)])


def shared_cameras(K: np.ndarray, sizes: np.ndarray) -> tuple[list[PinholeCamera], np.ndarray]:
    """(cameras, (N,) camera index of each frame): frames with equal cameras share one."""
    if np.abs(K[:, 0, 1]).max(initial=0.0) > 1e-6 * np.abs(K[:, 0, 0]).max(initial=1.0):
        log.warning("the intrinsics have a skew term: PINHOLE cameras leave it out")
    cams: list[PinholeCamera] = []
    index: dict[PinholeCamera, int] = {}
    of = np.empty(len(K), dtype=np.int64)
    for i, (k, (w, h)) in enumerate(zip(K, sizes)):
        cam = PinholeCamera(int(w), int(h), float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))
        if cam not in index:
            index[cam] = len(cams)
            cams.append(cam)
        of[i] = index[cam]
    return cams, of


@dataclass
class ExportScene:
    """An export's content.

    Attributes:
        names: (N) image file names, relative to the export's ``images/``.
        sources: (N) the original image files (``--images``), or None (the cached images).
        cam_to_world: (N,4,4) camera-to-world poses (OpenCV axes), the run's frame, :attr:`unit`.
        cameras: the distinct cameras; ``camera_of`` (N,) indexes them.
        maps: (N) each frame's prediction <-> original pixel map.
        points: the points (and tracks) in the run's frame.
        unit: metres when the run knew the camera height, else chunk-0 units.
    """

    names: list[str]
    sources: list[Path] | None
    cam_to_world: np.ndarray
    cameras: list[PinholeCamera]
    camera_of: np.ndarray
    maps: list[PixelMap]
    points: ExportPoints
    unit: Unit
    chunk_of: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.names)

    def K(self, i: int) -> np.ndarray:
        """(3,3) frame i's exported intrinsics."""
        return self.cameras[int(self.camera_of[i])].matrix
