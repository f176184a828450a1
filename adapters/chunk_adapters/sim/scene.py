"""The simulated street's true surfaces in one frame, and rays cast against them.

The simulator (:mod:`chunk_adapters.sim.model`) defines its scene per frame, in that
frame's camera coordinates (KITTI axes: x right, y down, z forward; metres): a road plane,
two building facades parallel to the camera's y-z plane, an optional crossing obstacle, and
sky wherever nothing is hit.  :class:`FrameScene` holds those surfaces; :func:`cast_rays`
intersects rays from any origin with them.  The camera model (rays through the pixels from
the camera centre) and the simulated LiDAR (:mod:`chunk_adapters.sim.lidar`, rays from the
sensor's mount point) both call it, so both see the same surfaces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FrameScene", "cast_rays", "GROUND", "FACADE", "SKY", "OBSTACLE", "OBSTACLE_HEIGHT"]

GROUND, FACADE, SKY, OBSTACLE = 0, 1, 2, 3
#: the crossing obstacle's height above the camera's nominal ground (metres)
OBSTACLE_HEIGHT = 3.5


@dataclass(frozen=True)
class FrameScene:
    """One frame's surfaces in its camera coordinates (metres).

    Attributes:
        down: (3,) unit normal of the road, pointing down (away from the camera).
        road_height: distance from the camera centre to the road along ``down``.
        right, left: the facades are the planes x = ``right`` and x = -``left``.
        facade_top_y: the facades exist where y >= this (y points down).
        occluder_z: the obstacle is the plane z = ``occluder_z`` (any x), or None.
        occluder_top_y: the obstacle exists where y >= this.
    """

    down: np.ndarray
    road_height: float
    right: float
    left: float
    facade_top_y: float
    occluder_z: float | None = None
    occluder_top_y: float = 0.0


def cast_rays(scene: FrameScene, dirs: np.ndarray, origin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameter and surface label of the first hit of each ray.

    :param dirs: (..., 3) ray directions in the frame's camera coordinates (any length: the
        parameter ``t`` is in units of that length, so z-normalised camera rays give depth).
    :param origin: (3,) ray origin in camera coordinates (metres); None: the camera centre.
    :return: ``t`` (...) float64, ``inf`` where nothing is hit, and ``label`` (...) int8
        (:data:`GROUND`, :data:`FACADE`, :data:`OBSTACLE`; :data:`SKY` where ``t`` is inf).
    """
    d = np.asarray(dirs, dtype=np.float64)
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
    big = np.inf
    along_down = d @ scene.down
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(along_down > 1e-9, (scene.road_height - o @ scene.down) / along_down, big)
        t_right = np.where(d[..., 0] > 1e-9, (scene.right - o[0]) / d[..., 0], big)
        t_left = np.where(d[..., 0] < -1e-9, (-scene.left - o[0]) / d[..., 0], big)
    t_wall = np.minimum(t_right, t_left)
    with np.errstate(invalid="ignore"):      # inf * 0 for a ray along a facade: no hit (NaN >= y is False)
        wall_y = o[1] + t_wall * d[..., 1]
        t_wall = np.where(wall_y >= scene.facade_top_y, t_wall, big)
    t = np.minimum(t_ground, t_wall)
    label = np.where(t_ground <= t_wall, GROUND, FACADE).astype(np.int8)
    if scene.occluder_z is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            t_occ = np.where(d[..., 2] > 1e-9, (scene.occluder_z - o[2]) / d[..., 2], big)
        with np.errstate(invalid="ignore"):
            occ_y = o[1] + t_occ * d[..., 1]
            hit = (occ_y >= scene.occluder_top_y) & (t_occ < t)
        t = np.where(hit, t_occ, t)
        label = np.where(hit, OBSTACLE, label).astype(np.int8)
    label = np.where(np.isfinite(t), label, SKY).astype(np.int8)
    return t, label
