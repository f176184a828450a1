"""``scene.glb``: the run as one trimesh scene -- the point cloud, the camera frustums coloured
per chunk, and the trajectory as a polyline.

glTF's axes are y up and a camera looking down -z; the run's frame is its first camera's
(OpenCV: x right, y down, z forward), so every coordinate is written as ``(x, -y, -z)``
(:data:`GLTF_FROM_RUN`; DA3's GLB export flips the same two axes), not moved or centred: a
coordinate read from the file is the run's with two signs changed, in the run's unit.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["GLTF_FROM_RUN", "chunk_colours", "frustum_segments", "build_scene", "write_glb", "GLB_FILE"]

GLB_FILE = "scene.glb"
#: run frame (OpenCV axes) -> glTF axes
GLTF_FROM_RUN = np.diag([1.0, -1.0, -1.0])


def chunk_colours(n: int) -> np.ndarray:
    """(n,3) uint8 distinct colours, one per chunk (hues around the circle, neighbours far apart)."""
    import colorsys

    golden = 0.618033988749895
    return np.array([[int(255 * c) for c in colorsys.hsv_to_rgb((k * golden) % 1.0, 0.75, 0.95)] for k in range(n)],
                    dtype=np.uint8).reshape(n, 3)


def frustum_segments(cam_to_world: np.ndarray, K: np.ndarray, size: tuple[int, int], depth: float) -> np.ndarray:
    """(8,2,3) line segments of one camera's frustum: centre to the four image corners and the
    rectangle, the image plane at ``depth`` (run units) in front of the camera, the run's frame.

    :param size: (width, height) of the image the intrinsics ``K`` (3,3) belong to.
    """
    w, h = size
    corners = np.array([[0, 0, 1.0], [w, 0, 1.0], [w, h, 1.0], [0, h, 1.0]])
    rays = corners @ np.linalg.inv(K).T
    plane = rays / rays[:, 2:3] * depth @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]
    c = cam_to_world[:3, 3]
    segs = [np.stack([c, plane[i]]) for i in range(4)] + [np.stack([plane[i], plane[(i + 1) % 4]]) for i in range(4)]
    return np.stack(segs)


def frustum_depth(centres: np.ndarray) -> float:
    """A frustum depth that neither hides the drive nor vanishes: twice the median camera step
    (at least a thousandth of the drive's extent)."""
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    extent = float(np.ptp(centres, axis=0).max()) if len(centres) else 1.0
    return max(2.0 * float(np.median(steps)) if steps.size else 0.0, 1e-3 * max(extent, 1e-9))


def build_scene(xyz: np.ndarray, rgb: np.ndarray, cam_to_world: np.ndarray, Ks: np.ndarray, sizes: np.ndarray,
                chunk_of: np.ndarray, n_chunks: int, every: int = 1):
    """The trimesh scene (see the module docstring).

    :param xyz: (P,3) points, run frame; ``rgb`` (P,3) uint8.
    :param cam_to_world: (N,4,4) camera poses, run frame; ``Ks`` (N,3,3) and ``sizes`` (N,2) their cameras.
    :param chunk_of: (N,) each frame's chunk (its frustum's colour).
    :param every: draw every ``every``-th frame's frustum.
    """
    import trimesh

    M = GLTF_FROM_RUN
    scene = trimesh.Scene()
    if len(xyz):
        scene.add_geometry(trimesh.PointCloud(np.asarray(xyz, dtype=np.float64) @ M.T,
                                              colors=np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1)),
                           geom_name="points")
    centres = cam_to_world[:, :3, 3]
    depth = frustum_depth(centres)
    colours = chunk_colours(n_chunks)
    for k in range(n_chunks):
        frames = np.flatnonzero(chunk_of == k)
        frames = frames[frames % max(1, int(every)) == 0]
        if frames.size == 0:
            continue
        segs = np.concatenate([frustum_segments(cam_to_world[f], Ks[f], tuple(sizes[f]), depth) for f in frames])
        path = trimesh.load_path(segs @ M.T)
        path.colors = np.tile(np.r_[colours[k], 255], (len(path.entities), 1))
        scene.add_geometry(path, geom_name=f"frustums_chunk_{k}")
    if len(centres) > 1:
        traj = trimesh.load_path(centres @ M.T)
        traj.colors = np.tile([20, 20, 20, 255], (len(traj.entities), 1))
        scene.add_geometry(traj, geom_name="trajectory")
    return scene


def write_glb(path: str | os.PathLike, scene) -> Path:
    """Write the trimesh scene as a binary glTF (atomically)."""
    from chunk_adapters.io.atomic import atomic_write

    data = scene.export(file_type="glb")
    return atomic_write(path, lambda f: f.write(data))
