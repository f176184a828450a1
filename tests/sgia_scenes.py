"""Synthetic chunk predictions for the SGIA tests and benchmarks (ray-cast street scenes).

World frame: KITTI camera axes (x right, y down, z forward), cameras at y = 0 and the
ground plane at y = +camera_height (1.65 m below the camera).  Optional facades at
x = +-road_half_width bound the road strip, an optional vertical obstacle (a truck's back,
a wall) stands across the road, everything else is sky: far points with low confidence.
A chunk is expressed like VGGT's output: in its first camera's frame, in chunk units
(metres times ``unit_scale``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from chunk_adapters.core.overlap import Overlap
from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.sim3 import Sim3

CAMERA_HEIGHT = 1.65
SKY, GROUND, WALL, OBSTACLE, OUTLIER = 0, 1, 2, 3, 4


def intrinsics(H: int, W: int, fx_per_width: float = 0.58) -> np.ndarray:
    """(3,3) pinhole matrix, KITTI-like field of view (fx ~ 0.58 W)."""
    f = fx_per_width * W
    return np.array([[f, 0.0, W / 2.0], [0.0, f, H / 2.0], [0.0, 0.0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def trajectory(F: int, step: float = 0.8, yaw_rate_deg: float = 0.0, pitch_deg: float = 0.0,
               start: tuple[float, float, float] = (0.0, 0.0, 0.0), start_yaw_deg: float = 0.0) -> np.ndarray:
    """(F,4,4) camera-to-world poses driving forward ``step`` metres per frame at y = 0.

    ``yaw_rate_deg`` turns the heading per frame (about the down axis); ``pitch_deg``
    tilts every camera up (positive) about its x axis.
    """
    poses = np.tile(np.eye(4), (F, 1, 1))
    pos = np.array(start, dtype=np.float64)
    yaw = np.radians(start_yaw_deg)
    for f in range(F):
        R = _rot_y(yaw) @ _rot_x(np.radians(pitch_deg))
        poses[f, :3, :3] = R
        poses[f, :3, 3] = pos
        yaw += np.radians(yaw_rate_deg)
        pos = pos + step * np.array([np.sin(yaw), 0.0, np.cos(yaw)])
    return poses


@dataclass
class Obstacle:
    """A vertical plane z = z (world) across x in [x0, x1], from the ground up to ``height``."""

    z: float
    x0: float = -50.0
    x1: float = 50.0
    height: float = 4.0


def render(poses: np.ndarray, H: int, W: int, *, K: np.ndarray | None = None, camera_height: float = CAMERA_HEIGHT,
           road_half_width: float | None = None, wall_height: float = 8.0, obstacle: Obstacle | None = None,
           far: float = 80.0, sky_distance: float = 400.0, noise_std: float = 0.01, outlier_ratio: float = 0.0,
           seed: int = 0) -> dict[str, np.ndarray]:
    """Ray-cast the scene for every pose.

    Returns a dict: world_points (F,H,W,3) float32 world metres, conf (F,H,W) float32,
    labels (F,H,W) int8 (SKY, GROUND, WALL, OBSTACLE, OUTLIER).
    """
    rng = np.random.default_rng(seed)
    K = intrinsics(H, W) if K is None else K
    F = poses.shape[0]
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    d_cam = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    pts_all = np.empty((F, H, W, 3), np.float32)
    conf_all = np.empty((F, H, W), np.float32)
    lab_all = np.empty((F, H, W), np.int8)
    inf = np.inf
    for fi in range(F):
        R, c = poses[fi, :3, :3], poses[fi, :3, 3]
        d = d_cam @ R.T                                    # (H,W,3), t = depth along camera z
        best = np.full((H, W), inf)
        lab = np.zeros((H, W), np.int8)
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = np.where(d[..., 1] > 1e-9, (camera_height - c[1]) / d[..., 1], inf)
            if road_half_width is not None:
                xg = c[0] + tg * d[..., 0]
                tg = np.where(np.abs(xg) <= road_half_width, tg, inf)
            upd = tg < best
            best[upd], lab[upd] = tg[upd], GROUND
            if road_half_width is not None:
                for side in (-1.0, 1.0):
                    tw = np.where(np.abs(d[..., 0]) > 1e-9, (side * road_half_width - c[0]) / d[..., 0], inf)
                    tw = np.where(tw > 0, tw, inf)
                    yw = c[1] + tw * d[..., 1]
                    tw = np.where((yw <= camera_height) & (yw >= camera_height - wall_height), tw, inf)
                    upd = tw < best
                    best[upd], lab[upd] = tw[upd], WALL
            if obstacle is not None:
                to = np.where(np.abs(d[..., 2]) > 1e-9, (obstacle.z - c[2]) / d[..., 2], inf)
                to = np.where(to > 0, to, inf)
                xo = c[0] + to * d[..., 0]
                yo = c[1] + to * d[..., 1]
                ok = (xo >= obstacle.x0) & (xo <= obstacle.x1) & (yo <= camera_height) & (
                    yo >= camera_height - obstacle.height)
                to = np.where(ok, to, inf)
                upd = to < best
                best[upd], lab[upd] = to[upd], OBSTACLE
        best = np.where(best <= far, best, inf)
        lab[~np.isfinite(best)] = SKY
        surf = np.isfinite(best)
        pts = np.empty((H, W, 3))
        pts[surf] = c + best[surf][:, None] * d[surf]
        dn = d[~surf] / np.linalg.norm(d[~surf], axis=1, keepdims=True)
        pts[~surf] = c + sky_distance * dn
        pts[surf] += rng.normal(0.0, noise_std, size=(int(surf.sum()), 3))
        conf = np.where(surf, 2.0 + 3.0 * np.exp(-np.where(surf, best, 0.0) / 20.0), 1.0)
        conf = conf + rng.uniform(0.0, 0.3, size=(H, W))
        if outlier_ratio > 0:
            mask = rng.random((H, W)) < outlier_ratio
            n = int(mask.sum())
            box = np.stack([rng.uniform(-15, 15, n), rng.uniform(-8, camera_height + 2, n), rng.uniform(0.5, 40, n)], 1)
            pts[mask] = box @ R.T + c
            conf[mask] = rng.uniform(2.0, 5.3, n)         # as confident as real surfaces
            lab[mask] = OUTLIER
        pts_all[fi], conf_all[fi], lab_all[fi] = pts, conf, lab
    return {"world_points": pts_all, "conf": conf_all, "labels": lab_all}


def to_chunk(poses: np.ndarray, rendered: dict[str, np.ndarray], unit_scale: float = 1.0,
             frame_indices: np.ndarray | None = None) -> ChunkPrediction:
    """Express a rendered window in its first camera's frame, in chunk units (metres * unit_scale)."""
    T0inv = np.linalg.inv(poses[0])
    F = poses.shape[0]
    pts = rendered["world_points"].astype(np.float64) @ T0inv[:3, :3].T + T0inv[:3, 3]
    pts = (pts * unit_scale).astype(np.float32)
    c2w = T0inv @ poses
    c2w[:, :3, 3] *= unit_scale
    idx = np.arange(F) if frame_indices is None else np.asarray(frame_indices)
    return ChunkPrediction(world_points=pts, conf=rendered["conf"].copy(), cam_to_world=c2w,
                           frame_indices=idx.astype(np.int64), meta={"unit_scale": unit_scale})


def make_chunk(poses: np.ndarray, H: int = 48, W: int = 96, unit_scale: float = 1.0,
               frame_indices: np.ndarray | None = None, **render_kw) -> ChunkPrediction:
    """Render ``poses`` and return the chunk prediction (see :func:`render` for options)."""
    return to_chunk(poses, render(poses, H, W, **render_kw), unit_scale, frame_indices)


def true_alignment(poses: np.ndarray, start_a: int, start_b: int, scale_a: float, scale_b: float) -> Sim3:
    """The exact transform mapping chunk b (first frame start_b) into chunk a (first frame start_a)."""
    T = np.linalg.inv(poses[start_a]) @ poses[start_b]
    return Sim3(scale_a / scale_b, T[:3, :3], scale_a * T[:3, 3])


def overlap_of(chunk_a: ChunkPrediction, chunk_b: ChunkPrediction, n: int) -> Overlap:
    """The host's overlap: chunk a's last n frames and chunk b's first n frames."""
    ca, cb = chunk_a.conf[-n:], chunk_b.conf[:n]
    thr = 0.1 * min(float(np.median(ca)), float(np.median(cb)))
    return Overlap(points_a=chunk_a.world_points[-n:], conf_a=ca, points_b=chunk_b.world_points[:n], conf_b=cb,
                   conf_threshold=thr, frame_indices=chunk_b.frame_indices[:n])


def make_chain(num_chunks: int, chunk_size: int = 12, overlap: int = 6, scales: list[float] | None = None,
               H: int = 48, W: int = 96, seed: int = 0, **render_kw
               ) -> tuple[list[ChunkPrediction], list[Sim3], list[Overlap], np.ndarray]:
    """Consecutive overlapping chunks of one drive, each with its own unit scale.

    Returns (chunks, true relative alignments (entry i maps chunk i+1 into chunk i),
    overlaps, world poses of all frames).
    """
    step = chunk_size - overlap
    N = step * (num_chunks - 1) + chunk_size
    poses = trajectory(N, **{k: render_kw.pop(k) for k in ("step", "yaw_rate_deg", "pitch_deg") if k in render_kw})
    rng = np.random.default_rng(seed)
    scales = list(rng.uniform(0.3, 3.0, num_chunks)) if scales is None else list(scales)
    chunks, truths, overlaps = [], [], []
    for k in range(num_chunks):
        s0 = k * step
        idx = np.arange(s0, s0 + chunk_size)
        chunks.append(make_chunk(poses[idx], H, W, unit_scale=scales[k], frame_indices=idx, seed=seed + 17 * k,
                                 **render_kw))
    for k in range(num_chunks - 1):
        truths.append(true_alignment(poses, k * step, (k + 1) * step, scales[k], scales[k + 1]))
        overlaps.append(overlap_of(chunks[k], chunks[k + 1], overlap))
    return chunks, truths, overlaps, poses
