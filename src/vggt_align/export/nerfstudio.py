"""nerfstudio's ``transforms.json`` as ``ns-process-data`` writes it (``colmap_to_json``), and its reader.

Written (read from nerfstudio's ``process_data/colmap_utils.py``):

* ``camera_model`` "OPENCV" (what nerfstudio writes for a PINHOLE camera) with ``fl_x fl_y cx cy
  w h`` and zero ``k1 k2 p1 p2``, at the top when every frame shares one camera, else per frame;
* ``frames[]``: ``file_path`` (``images/<name>``), ``transform_matrix`` (camera-to-world in
  nerfstudio's OpenGL camera axes: the OpenCV pose with its y and z columns negated, then the
  world rotated by ``applied_transform``), ``colmap_im_id`` (1..N);
* ``applied_transform`` (3x4): the world rotation nerfstudio applies to a COLMAP world,
  ``x' = x, y' = z, z' = -y`` (rows 0, 2, 1 of the identity, the last negated): for the hosts'
  worlds (the first camera's OpenCV axes: x right, y down, z forward) it puts +z up, as
  nerfstudio's viewer expects;
* ``ply_file_path`` "sparse_pc.ply": the points in the same rotated world (Splatfacto starts
  from them).

Units: the run's (metres when it knew the camera height).  :func:`read_transforms` inverts both
steps and gives back the OpenCV camera-to-world poses of the run's frame.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from chunk_adapters.io.atomic import atomic_write_json

__all__ = ["APPLIED_TRANSFORM", "write_transforms", "read_transforms", "write_ply", "PLY_FILE", "TRANSFORMS_FILE"]

TRANSFORMS_FILE = "transforms.json"
PLY_FILE = "sparse_pc.ply"
#: ns-process-data's world rotation of a COLMAP world (3x4)
APPLIED_TRANSFORM = np.eye(4)[:3, :][[0, 2, 1], :] * np.array([[1.0], [1.0], [-1.0]])
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def _camera_dict(cam) -> dict:
    return {"w": int(cam.width), "h": int(cam.height), "fl_x": float(cam.fx), "fl_y": float(cam.fy),
            "cx": float(cam.cx), "cy": float(cam.cy), "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}


def _applied44() -> np.ndarray:
    A = np.eye(4)
    A[:3, :] = APPLIED_TRANSFORM
    return A


def write_ply(path: str | os.PathLike, xyz: np.ndarray, rgb: np.ndarray) -> Path:
    """A binary PLY of (P,3) points and (P,3) uint8 colours (trimesh's writer)."""
    import trimesh

    from chunk_adapters.io.atomic import atomic_write

    cloud = trimesh.PointCloud(np.asarray(xyz, dtype=np.float64),
                               colors=np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1))
    data = cloud.export(file_type="ply")
    return atomic_write(path, lambda f: f.write(data))


def write_transforms(folder: str | os.PathLike, scene) -> dict:
    """Write ``transforms.json`` and ``sparse_pc.ply`` of ``scene`` into ``folder``; the JSON dict."""
    folder = Path(folder)
    A = _applied44()
    shared = len(scene.cameras) == 1
    out: dict = {"camera_model": "OPENCV"}
    if shared:
        out.update(_camera_dict(scene.cameras[0]))
    frames = []
    for i, name in enumerate(scene.names):
        c2w = A @ (np.asarray(scene.cam_to_world[i], dtype=np.float64) @ _GL_FROM_CV)
        frame = {"file_path": f"images/{name}", "transform_matrix": c2w.tolist(), "colmap_im_id": i + 1}
        if not shared:
            frame.update(_camera_dict(scene.cameras[int(scene.camera_of[i])]))
        frames.append(frame)
    out["frames"] = frames
    out["applied_transform"] = APPLIED_TRANSFORM.tolist()
    pts = scene.points
    write_ply(folder / PLY_FILE, pts.xyz @ APPLIED_TRANSFORM[:, :3].T + APPLIED_TRANSFORM[:, 3], pts.rgb)
    out["ply_file_path"] = PLY_FILE
    atomic_write_json(folder / TRANSFORMS_FILE, out)
    return out


def read_transforms(path: str | os.PathLike) -> tuple[list[str], np.ndarray, list[dict]]:
    """(file paths, (N,4,4) OpenCV camera-to-world poses in the world before ``applied_transform``,
    per-frame camera dicts) of a ``transforms.json``, frames in file order.

    :raises ValueError: a file that is not a nerfstudio transforms.json (named field missing).
    """
    path = Path(path)
    meta = json.loads(path.read_text())
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise ValueError(f"{path}: not a nerfstudio transforms.json (no 'frames' list)")
    A = np.eye(4)
    if "applied_transform" in meta:
        A[:3, :] = np.asarray(meta["applied_transform"], dtype=np.float64)
    A_inv = np.linalg.inv(A)
    names, poses, cams = [], [], []
    for j, fr in enumerate(meta["frames"]):
        for key in ("file_path", "transform_matrix"):
            if key not in fr:
                raise ValueError(f"{path}: frame {j} has no '{key}'")
        T = np.asarray(fr["transform_matrix"], dtype=np.float64)
        if T.shape == (3, 4):
            T = np.vstack([T, [0, 0, 0, 1.0]])
        names.append(fr["file_path"])
        poses.append(A_inv @ T @ _GL_FROM_CV)
        cams.append({k: fr.get(k, meta.get(k)) for k in ("fl_x", "fl_y", "cx", "cy", "w", "h")})
    return names, np.stack(poses) if poses else np.zeros((0, 4, 4)), cams
