"""COLMAP ``sparse/0/`` of an export, as pycolmap 4 writes it.

The five binary files are those of ``pycolmap.Reconstruction.write_binary`` (COLMAP >= 3.12's
layout: ``cameras.bin``, ``rigs.bin``, ``frames.bin``, ``images.bin``, ``points3D.bin``; one
trivial rig per camera, one frame per image), written here from numpy arrays in one pass:
pycolmap's object API costs a Python call per point and per observation, seconds for a
million-point export with its tracks, while the files are a few fixed-size records each.
:func:`to_pycolmap` builds the same reconstruction through pycolmap's API; the tests check
that both write the same bytes, and ``--text`` writes pycolmap's text files from it.

Frames and units: ``cam_from_world`` is the world-to-camera pose (OpenCV axes) of the run's
frame, in the export's unit; cameras are PINHOLE in original image pixels, COLMAP's pixel
convention (pixel (0, 0)'s centre at (0.5, 0.5)).  Point ids are 1..P, assigned in the order of
the points' track lengths (so each length's records are written as one array); image ids are
1..N in frame order, camera ids 1..C.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from vggt_align.export.compiled import LazyKernels

__all__ = ["write_binary", "write_text", "to_pycolmap", "layout", "quaternions", "COLMAP_FILES", "PINHOLE_MODEL_ID"]

#: COLMAP's model id of PINHOLE (fx, fy, cx, cy)
PINHOLE_MODEL_ID = 1
#: the files of a COLMAP >= 3.12 binary model
COLMAP_FILES = ("cameras.bin", "rigs.bin", "frames.bin", "images.bin", "points3D.bin")
_SENSOR_CAMERA = 0
_NO_POINT = -1


def quaternions(cam_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((N,4) qw qx qy qz, (N,3) t) of the world-to-camera poses of (N,4,4) camera-to-world ones."""
    T = np.asarray(cam_to_world, dtype=np.float64)
    R = np.transpose(T[:, :3, :3], (0, 2, 1))
    t = -np.einsum("nij,nj->ni", R, T[:, :3, 3])
    q = Rotation.from_matrix(R).as_quat()                 # x y z w
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    return np.concatenate([q[:, 3:], q[:, :3]], axis=1), t


def _point_order(track_start: np.ndarray) -> np.ndarray:
    """Points by track length (stable): their position in this order is their id - 1."""
    lengths = np.diff(track_start)
    key = lengths.astype(np.uint16) if lengths.size and lengths.max() < 1 << 16 else lengths
    return np.argsort(key, kind="stable")                         # a radix sort for uint16 keys


_kernel = LazyKernels("vggt_align.export.colmap_numba", "numpy lays out the COLMAP model")


def layout(scene):
    """How the points and observations go into the files:

    * ``order`` (P,): the points in id order (id = position + 1, points grouped by track length);
    * ``starts`` (N+1,): image i's observations are ``starts[i]:starts[i+1]`` of
    * ``img_x``, ``img_y``, ``img_pid`` (M,): each image's points2D, by point id;
    * ``el_img``, ``el_idx`` (M,) uint32: the tracks one after another in id order (image id,
      point2D index).
    """
    pts = scene.points
    start = np.asarray(pts.track_start, dtype=np.int64)
    order = _point_order(start)
    frame = np.asarray(pts.obs_frame, dtype=np.int64)
    starts = np.zeros(len(scene.names) + 1, dtype=np.int64)
    np.cumsum(np.bincount(frame, minlength=len(scene.names)), out=starts[1:])
    kern = _kernel()
    if kern is not None:
        img_x, img_y, img_pid, el_img, el_idx = kern.layout(start, order.astype(np.int64), frame,
                                                            np.ascontiguousarray(pts.obs_xy, dtype=np.float64), starts)
    else:
        L = np.diff(start)[order]
        by_id = np.repeat(start[order] - np.concatenate([[0], np.cumsum(L)[:-1]]), L) + np.arange(int(L.sum()))
        f = frame[by_id]
        key = f.astype(np.uint16) if len(scene.names) < 1 << 16 else f
        rank = np.argsort(key, kind="stable")                    # image order, then point id (radix sort)
        by_frame = by_id[rank]
        img_x, img_y = pts.obs_xy[by_frame, 0].astype(np.float64), pts.obs_xy[by_frame, 1].astype(np.float64)
        img_pid = np.repeat(np.arange(1, len(order) + 1), L)[rank]
        pos = np.empty(len(by_id), dtype=np.int64)
        pos[rank] = np.arange(len(by_id))
        el_img = (f + 1).astype(np.uint32)
        el_idx = (pos - starts[f]).astype(np.uint32)
    return {"order": order, "starts": starts, "img_x": img_x, "img_y": img_y, "img_pid": img_pid, "el_img": el_img,
            "el_idx": el_idx}


def _write(path: Path, *blocks) -> int:
    with open(path, "wb") as f:
        for b in blocks:
            f.write(b if isinstance(b, (bytes, bytearray)) else memoryview(np.ascontiguousarray(b)).cast("B"))
    return path.stat().st_size


def write_binary(folder: str | os.PathLike, scene) -> dict:
    """Write ``scene`` (:class:`~vggt_align.export.scene.ExportScene`, with tracks) as COLMAP's
    binary model into ``folder``; ``{file: bytes}``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cams = scene.cameras
    n_cam, n_img = len(cams), len(scene.names)
    cam_dt = np.dtype([("id", "<u4"), ("model", "<i4"), ("w", "<u8"), ("h", "<u8"), ("p", "<f8", 4)])
    c = np.zeros(n_cam, cam_dt)
    c["id"] = np.arange(1, n_cam + 1)
    c["model"] = PINHOLE_MODEL_ID
    c["w"] = [cam.width for cam in cams]
    c["h"] = [cam.height for cam in cams]
    c["p"] = [cam.params for cam in cams]
    sizes = {"cameras.bin": _write(folder / "cameras.bin", np.uint64(n_cam).tobytes(), c)}
    rig_dt = np.dtype([("rig", "<u4"), ("n", "<u4"), ("type", "<i4"), ("sensor", "<u4")])
    r = np.zeros(n_cam, rig_dt)
    r["rig"] = r["sensor"] = np.arange(1, n_cam + 1)
    r["n"] = 1
    r["type"] = _SENSOR_CAMERA
    sizes["rigs.bin"] = _write(folder / "rigs.bin", np.uint64(n_cam).tobytes(), r)
    q, t = quaternions(scene.cam_to_world)
    cam_id = np.asarray(scene.camera_of, dtype=np.int64) + 1
    fr_dt = np.dtype([("frame", "<u4"), ("rig", "<u4"), ("q", "<f8", 4), ("t", "<f8", 3), ("n", "<u4"),
                      ("type", "<i4"), ("sensor", "<u4"), ("data", "<u8")])
    fr = np.zeros(n_img, fr_dt)
    fr["frame"] = fr["data"] = np.arange(1, n_img + 1)
    fr["rig"] = fr["sensor"] = cam_id
    fr["q"], fr["t"] = q, t
    fr["n"] = 1
    fr["type"] = _SENSOR_CAMERA
    sizes["frames.bin"] = _write(folder / "frames.bin", np.uint64(n_img).tobytes(), fr)

    pts = scene.points
    lay = layout(scene)
    order, starts = lay["order"], lay["starts"]
    head_dt = np.dtype([("id", "<u4"), ("q", "<f8", 4), ("t", "<f8", 3), ("cam", "<u4")])
    p2 = np.empty(len(lay["img_x"]), np.dtype([("x", "<f8"), ("y", "<f8"), ("p", "<i8")]))
    p2["x"], p2["y"], p2["p"] = lay["img_x"], lay["img_y"], lay["img_pid"]
    blocks = [np.uint64(n_img).tobytes()]
    for i, name in enumerate(scene.names):
        h = np.zeros(1, head_dt)
        h["id"], h["q"], h["t"], h["cam"] = i + 1, q[i], t[i], cam_id[i]
        blocks += [h, name.encode("utf-8") + b"\0", np.uint64(starts[i + 1] - starts[i]).tobytes(),
                   p2[starts[i]:starts[i + 1]]]
    sizes["images.bin"] = _write(folder / "images.bin", *blocks)
    del p2, blocks

    lengths = np.diff(pts.track_start)[order]
    el = np.empty(len(lay["el_img"]), np.dtype([("img", "<u4"), ("idx", "<u4")]))
    el["img"], el["idx"] = lay["el_img"], lay["el_idx"]
    blocks = [np.uint64(len(order)).tobytes()]
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(lengths)) + 1, [len(order)]])
    e0 = 0
    for a, b in zip(bounds[:-1], bounds[1:]):                     # the points of one track length at a time
        if b == a:
            continue
        L = int(lengths[a])
        rec = np.zeros(b - a, np.dtype([("id", "<u8"), ("xyz", "<f8", 3), ("rgb", "u1", 3), ("err", "<f8"),
                                        ("n", "<u8"), ("el", el.dtype, (L,))]))
        members = order[a:b]
        rec["id"] = np.arange(a + 1, b + 1)
        rec["xyz"] = pts.xyz[members]
        rec["rgb"] = pts.rgb[members]
        rec["err"] = pts.error[members]
        rec["n"] = L
        if L:
            rec["el"] = el[e0:e0 + (b - a) * L].reshape(b - a, L)
        e0 += (b - a) * L
        blocks.append(rec)
    sizes["points3D.bin"] = _write(folder / "points3D.bin", *blocks)
    return sizes


def to_pycolmap(scene):
    """The same reconstruction through pycolmap's object API (one call per point and observation)."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    for i, cam in enumerate(scene.cameras):
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=int(cam.width), height=int(cam.height),
                                                        params=list(cam.params), camera_id=i + 1))
    pts = scene.points
    lay = layout(scene)
    starts = lay["starts"]
    q, t = quaternions(scene.cam_to_world)
    for i, name in enumerate(scene.names):
        a, b = starts[i], starts[i + 1]
        p2 = pycolmap.Point2DList([pycolmap.Point2D(np.array([x, y])) for x, y in zip(lay["img_x"][a:b],
                                                                                      lay["img_y"][a:b])])
        image = pycolmap.Image(name=name, points2D=p2, camera_id=int(scene.camera_of[i]) + 1, image_id=i + 1)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.r_[q[i, 1:], q[i, :1]]), t[i])
        rec.add_image_with_trivial_frame(image, pose)
    e = 0
    for rank, p in enumerate(lay["order"]):
        track = pycolmap.Track()
        for _ in range(int(pts.track_start[p + 1] - pts.track_start[p])):
            track.add_element(int(lay["el_img"][e]), int(lay["el_idx"][e]))
            e += 1
        point = pycolmap.Point3D()
        point.xyz = pts.xyz[p]
        point.color = pts.rgb[p]
        point.error = float(pts.error[p])
        point.track = track
        rec.add_point3D_with_id(rank + 1, point)
    return rec


def write_text(folder: str | os.PathLike, binary_folder: str | os.PathLike) -> None:
    """pycolmap's text model (``*.txt``) in ``folder`` of the binary model in ``binary_folder``."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    rec.read_binary(str(binary_folder))
    Path(folder).mkdir(parents=True, exist_ok=True)
    rec.write_text(str(folder))
