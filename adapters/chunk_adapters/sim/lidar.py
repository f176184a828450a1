"""A simulated 64-beam LiDAR along the simulator's path: the dense ground truth ``gt_cloud.ply``.

Every ``frame_stride``-th frame, a spinning LiDAR mounted at ``mount_offset`` from the camera
(KITTI's Velodyne HDL-64E: 8 cm above and 27 cm behind camera 0) casts ``n_beams`` beams
spread evenly over a narrow vertical field of view (``elevation_min_deg`` to
``elevation_max_deg`` about the camera's horizontal plane; the HDL-64E's +2 to -24.8 deg)
times ``azimuth_steps`` directions over 360 deg against that frame's true surfaces
(:mod:`chunk_adapters.sim.scene`: road, facades, obstacle; the sky returns nothing).  Returns
between ``min_range`` and ``max_range`` metres are mapped into the world by the frame's
ground-truth camera-to-world pose (the frame of the GT pose file, metres) and merged into
``voxel``-metre cell centroids.  Like a real LiDAR it sees less than the camera: nothing above
+2 deg, so the upper facades that the camera sees are absent.
"""

from __future__ import annotations

import logging
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from chunk_adapters.core.voxels import VoxelAccumulator
from chunk_adapters.io.atomic import atomic_write
from chunk_adapters.sim.scene import cast_rays

log = logging.getLogger(__name__)

__all__ = ["LidarConfig", "lidar_directions", "scan_frame", "lidar_cloud", "write_gt_cloud"]


@dataclass(frozen=True)
class LidarConfig:
    """The simulated LiDAR.  Lengths in metres, angles in degrees (camera axes: x right, y down, z forward)."""

    n_beams: int = 64
    elevation_max_deg: float = 2.0
    elevation_min_deg: float = -24.8
    azimuth_steps: int = 1024
    min_range: float = 2.0
    max_range: float = 80.0
    frame_stride: int = 5
    mount_offset: tuple = (0.0, -0.08, -0.27)
    voxel: float = 0.1

    def validate(self) -> "LidarConfig":
        """``self``; ValueError naming the field and the value."""
        for name in ("n_beams", "azimuth_steps", "frame_stride"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"LidarConfig.{name} must be a positive integer, got {v!r}")
        for name in ("elevation_max_deg", "elevation_min_deg", "min_range", "max_range", "voxel"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
                raise ValueError(f"LidarConfig.{name} must be a finite number, got {v!r}")
        if not -90.0 < self.elevation_min_deg < self.elevation_max_deg < 90.0:
            raise ValueError(f"LidarConfig: need -90 < elevation_min_deg ({self.elevation_min_deg}) < "
                             f"elevation_max_deg ({self.elevation_max_deg}) < 90")
        if not 0.0 <= self.min_range < self.max_range:
            raise ValueError(f"LidarConfig: need 0 <= min_range ({self.min_range}) < max_range ({self.max_range})")
        if self.voxel <= 0:
            raise ValueError(f"LidarConfig.voxel must be positive, got {self.voxel}")
        off = np.asarray(self.mount_offset, dtype=np.float64)
        if off.shape != (3,) or not np.all(np.isfinite(off)):
            raise ValueError(f"LidarConfig.mount_offset must be 3 finite numbers (metres), got {self.mount_offset!r}")
        return self

    def to_dict(self) -> dict:
        d = asdict(self)
        d["mount_offset"] = [float(x) for x in self.mount_offset]
        return d


def lidar_directions(config: LidarConfig) -> np.ndarray:
    """(n_beams * azimuth_steps, 3) unit beam directions in camera coordinates; elevation is
    positive up (-y), azimuth 0 is forward (+z), 90 deg is right (+x)."""
    el = np.radians(np.linspace(config.elevation_min_deg, config.elevation_max_deg, config.n_beams))
    az = 2.0 * np.pi * np.arange(config.azimuth_steps) / config.azimuth_steps
    E, A = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(E) * np.sin(A), -np.sin(E), np.cos(E) * np.cos(A)], -1).reshape(-1, 3)


def scan_frame(model, frame: int, config: LidarConfig, directions: np.ndarray | None = None) -> np.ndarray:
    """(M,3) float64 world points (GT pose frame, metres) of one LiDAR scan at ``frame``.

    :param model: a :class:`~chunk_adapters.sim.model.SimulatedModel` (its ``frame_scene`` and ``gt``).
    """
    d = lidar_directions(config) if directions is None else directions
    origin = np.asarray(config.mount_offset, dtype=np.float64)
    t, _ = cast_rays(model.frame_scene(frame), d, origin)
    keep = np.isfinite(t) & (t >= config.min_range) & (t <= config.max_range)
    P_cam = origin + t[keep, None] * d[keep]
    T = model.gt[frame]
    return P_cam @ T[:3, :3].T + T[:3, 3]


def lidar_cloud(model, config: LidarConfig | None = None, frames: Sequence[int] | None = None) -> tuple[np.ndarray, dict]:
    """The accumulated LiDAR ground truth along the path: ((P,3) float64 world metres, info).

    :param frames: the frames to scan (default every ``frame_stride``-th, and the last).
    """
    cfg = (config or LidarConfig()).validate()
    n = model.num_frames
    if frames is None:
        frames = sorted(set(range(0, n, cfg.frame_stride)) | {n - 1})
    d = lidar_directions(cfg)
    acc = VoxelAccumulator(cfg.voxel)
    from tqdm import tqdm

    for frame in tqdm(frames, desc="LiDAR scans", unit="scan", disable=None, leave=False):   # a bar on a terminal
        acc.add(scan_frame(model, int(frame), cfg, d))
    pts = acc.centroids()
    return pts, {"n_scans": len(frames), "n_returns": acc.n_added, "n_points": int(pts.shape[0]),
                 "lidar": cfg.to_dict()}


def write_gt_cloud(path: str | os.PathLike, model, config: LidarConfig | None = None) -> dict:
    """Write :func:`lidar_cloud` as a binary PLY (x y z float32, metres, the GT pose file's frame)
    through trimesh, atomically; returns the info dict (with ``path``)."""
    import trimesh

    pts, info = lidar_cloud(model, config)
    if pts.shape[0] == 0:
        raise ValueError("the simulated LiDAR saw nothing (every beam left the scene)")
    data = trimesh.PointCloud(pts).export(file_type="ply")
    atomic_write(Path(path), lambda f: f.write(data))
    log.info("gt cloud: %d points from %d scans (%d returns) -> %s", info["n_points"], info["n_scans"],
             info["n_returns"], path)
    return {**info, "path": str(path)}
