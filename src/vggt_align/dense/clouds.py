"""Point clouds read for evaluation: PLY, PCD, LAS/LAZ, ``.npy``, and a KITTI velodyne folder
accumulated into one cloud.

Every reader returns (N,3) float64 points and refuses, with :class:`CloudError` naming the
file, a cloud that is empty, holds NaN/inf points (the first bad index is given), or cannot be
parsed.  KITTI velodyne scans (``NNNNNN.bin``: float32 x y z reflectance, 16 bytes a point, in
the sensor's frame) are mapped into the ground-truth pose file's frame by
``T_world<-cam0[frame] @ Tr`` (``Tr`` from the sequence's ``calib.txt``: velodyne -> camera 0)
and merged into voxel centroids (:class:`~chunk_adapters.core.voxels.VoxelAccumulator`), so the
accumulated cloud's memory is bounded by the occupied cells, not by the scans.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import numpy as np

from chunk_adapters.core.voxels import VoxelAccumulator

log = logging.getLogger(__name__)

__all__ = ["CloudError", "read_cloud", "read_kitti_calib", "read_velodyne_scan", "accumulate_velodyne",
           "CLOUD_SUFFIXES"]

CLOUD_SUFFIXES = (".ply", ".pcd", ".las", ".laz", ".npy")


class CloudError(ValueError):
    """A point cloud that cannot be used; the message names the file and the problem."""


def _checked(points: np.ndarray, path: Path) -> np.ndarray:
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise CloudError(f"{path}: expected (N,3) points, got shape {P.shape}")
    if P.shape[0] == 0:
        raise CloudError(f"{path}: the cloud is empty (0 points)")
    bad = ~np.isfinite(P).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise CloudError(f"{path}: {int(bad.sum())} of {P.shape[0]} points are NaN/inf (first: point {i}, "
                         f"{P[i].tolist()}); remove them before evaluating")
    return P


def read_cloud(path: str | os.PathLike) -> np.ndarray:
    """(N,3) float64 points of a ``.ply``, ``.pcd``, ``.las``/``.laz`` or ``.npy`` file."""
    p = Path(path)
    if not p.is_file():
        raise CloudError(f"{p}: no such file" + (" (a folder: give a KITTI velodyne folder as the GT cloud)"
                                                  if p.is_dir() else ""))
    suffix = p.suffix.lower()
    try:
        if suffix == ".ply":
            pts = _read_ply(p)
        elif suffix == ".pcd":
            pts = _read_pcd(p)
        elif suffix in (".las", ".laz"):
            pts = _read_las(p)
        elif suffix == ".npy":
            pts = _read_npy(p)
        else:
            raise CloudError(f"{p}: unknown point-cloud format {suffix!r} (supported: {', '.join(CLOUD_SUFFIXES)}, "
                             f"or a KITTI velodyne folder)")
    except CloudError:
        raise
    except (ValueError, OSError, KeyError, IndexError, TypeError) as exc:
        raise CloudError(f"{p}: cannot read the {suffix[1:].upper()} file ({type(exc).__name__}: {exc})") from None
    return _checked(pts, p)


def _read_ply(p: Path) -> np.ndarray:
    import trimesh

    obj = trimesh.load(p, process=False)
    vertices = getattr(obj, "vertices", None)
    if vertices is None:
        raise CloudError(f"{p}: the PLY holds no vertices")
    return np.asarray(vertices)


_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
              ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}


def _read_pcd(p: Path) -> np.ndarray:
    """PCL's PCD (v0.7): DATA ascii or binary; the x, y, z fields."""
    header: dict[str, list[str]] = {}
    with open(p, "rb") as f:
        while True:
            line = f.readline()
            if not line:
                raise CloudError(f"{p}: no DATA line in the PCD header")
            text = line.decode("ascii", errors="replace").strip()
            if not text or text.startswith("#"):
                continue
            key, *vals = text.split()
            header[key.upper()] = vals
            if key.upper() == "DATA":
                break
        body = f.read()
    fields = header.get("FIELDS", [])
    if not {"x", "y", "z"} <= set(fields):
        raise CloudError(f"{p}: the PCD has fields {fields}, not x y z")
    sizes = [int(v) for v in header.get("SIZE", [])]
    types = header.get("TYPE", [])
    counts = [int(v) for v in header.get("COUNT", ["1"] * len(fields))]
    n = int(header.get("POINTS", [header.get("WIDTH", ["0"])[0]])[0])
    kind = header["DATA"][0].lower()
    if kind == "ascii":
        rows = np.loadtxt(body.decode("ascii").splitlines(), ndmin=2) if n else np.zeros((0, sum(counts)))
        cols = np.cumsum([0] + counts)
        return np.stack([rows[:, cols[fields.index(c)]] for c in "xyz"], axis=1)
    if kind == "binary":
        dtype = np.dtype([(name, _PCD_TYPES[(t.upper(), s)], (c,) if c > 1 else ())
                          for name, s, t, c in zip(fields, sizes, types, counts)])
        if len(body) < n * dtype.itemsize:
            raise CloudError(f"{p}: truncated PCD: {len(body)} bytes of data for {n} points of {dtype.itemsize} bytes")
        rec = np.frombuffer(body, dtype=dtype, count=n)
        return np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
    raise CloudError(f"{p}: PCD DATA {kind!r} is not supported (ascii and binary are); convert it, e.g. with PCL's "
                     f"pcl_convert_pcd_ascii_binary {p.name} out.pcd 1")


def _read_las(p: Path) -> np.ndarray:
    try:
        import laspy
    except ImportError:  # pragma: no cover - depends on the environment
        raise CloudError(f"{p}: LAS/LAZ needs laspy (pip install laspy lazrs, or '.[dense]' from a checkout of "
                         f"this repository)") from None
    las = laspy.read(p)
    return np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)


def _read_npy(p: Path) -> np.ndarray:
    a = np.load(p, mmap_mode="r", allow_pickle=False)
    if a.dtype.names and {"x", "y", "z"} <= set(a.dtype.names):
        return np.stack([a["x"], a["y"], a["z"]], axis=1)
    if a.ndim == 2 and a.shape[1] >= 3:
        return np.asarray(a[:, :3])
    raise CloudError(f"{p}: expected an (N,3) or (N,>=3) array (x y z first) or x/y/z fields, got shape {a.shape}")


# --------------------------------------------------------------------------- KITTI velodyne
def read_kitti_calib(path: str | os.PathLike) -> np.ndarray:
    """(4,4) velodyne -> camera 0 from KITTI's ``calib.txt`` (odometry: ``Tr:`` 12 numbers) or
    ``calib_velo_to_cam.txt`` (raw data: ``R:`` 9 and ``T:`` 3 numbers)."""
    p = Path(path)
    if not p.is_file():
        raise CloudError(f"{p}: calibration file not found (give --calib)")
    vals: dict[str, list[float]] = {}
    for line in p.read_text(errors="replace").splitlines():
        key, sep, rest = line.partition(":")
        if sep:
            try:
                vals[key.strip()] = [float(x) for x in rest.split()]
            except ValueError:
                continue
    T = np.eye(4)
    if len(vals.get("Tr", [])) == 12:
        T[:3, :4] = np.reshape(vals["Tr"], (3, 4))
    elif len(vals.get("R", [])) == 9 and len(vals.get("T", [])) == 3:
        T[:3, :3] = np.reshape(vals["R"], (3, 3))
        T[:3, 3] = vals["T"]
    else:
        raise CloudError(f"{p}: no velodyne -> camera transform (a 'Tr:' line of 12 numbers, or 'R:' 9 and 'T:' 3)")
    if not np.all(np.isfinite(T)) or abs(np.linalg.det(T[:3, :3]) - 1.0) > 1e-3:
        raise CloudError(f"{p}: the velodyne -> camera rotation is not a rotation (det {np.linalg.det(T[:3, :3]):.4g})")
    return T


def read_velodyne_scan(path: str | os.PathLike) -> np.ndarray:
    """(N,3) float64 points of one KITTI ``.bin`` scan (sensor frame, metres)."""
    p = Path(path)
    size = p.stat().st_size
    if size % 16:
        raise CloudError(f"{p}: {size} bytes is not a multiple of 16 (a KITTI velodyne scan holds float32 x y z "
                         f"reflectance per point); the file is truncated or not a scan")
    a = np.fromfile(p, dtype="<f4").reshape(-1, 4)[:, :3].astype(np.float64)
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise CloudError(f"{p}: {int(bad.sum())} of {a.shape[0]} points are NaN/inf (first: point "
                         f"{int(np.flatnonzero(bad)[0])})")
    return a


_SCAN = re.compile(r"^(\d+)\.bin$")


def accumulate_velodyne(folder: str | os.PathLike, cam_poses: np.ndarray, calib: str | os.PathLike | None = None,
                        voxel: float = 0.1, stride: int = 1, max_range: float | None = None) -> np.ndarray:
    """One cloud (M,3) in the pose file's frame from a KITTI velodyne folder.

    :param folder: ``.../sequences/NN/velodyne`` (or the sequence folder holding ``velodyne/``).
    :param cam_poses: (N,4,4) camera-0-to-world poses (KITTI's ground-truth pose file), one per scan number.
    :param calib: the calibration file (default: ``calib.txt`` in the sequence folder).
    :param voxel: cell size of the merge (metres).
    :param stride: use every ``stride``-th scan.
    :param max_range: drop returns farther than this from the sensor (metres).
    """
    d = Path(folder)
    if (d / "velodyne").is_dir():
        d = d / "velodyne"
    scans = sorted((int(m.group(1)), f) for f in d.iterdir() if (m := _SCAN.match(f.name))) if d.is_dir() else []
    if not scans:
        raise CloudError(f"{folder}: no KITTI velodyne scans (NNNNNN.bin) found")
    if calib is None:
        tries = [d.parent / "calib.txt", d / "calib.txt"]
        calib = next((t for t in tries if t.is_file()), tries[0])
    Tr = read_kitti_calib(calib)
    poses = np.asarray(cam_poses, dtype=np.float64)
    last = scans[-1][0]
    if last >= poses.shape[0]:
        raise CloudError(f"{d}: scan {last:06d}.bin has no pose (the pose file has {poses.shape[0]} poses); give the "
                         f"sequence's ground-truth poses")
    from tqdm import tqdm

    acc = VoxelAccumulator(voxel)
    for i, f in tqdm(scans[::max(1, int(stride))], desc="velodyne scans", unit="scan", disable=None, leave=False):
        P = read_velodyne_scan(f)
        if max_range is not None:
            P = P[np.linalg.norm(P, axis=1) <= max_range]
        T = poses[i] @ Tr
        acc.add(P @ T[:3, :3].T + T[:3, 3])
    pts = acc.centroids()
    log.info("velodyne: %d scans of %s -> %d points (%.3g m cells)", len(scans[::max(1, int(stride))]), d,
             pts.shape[0], voxel)
    if pts.shape[0] == 0:
        raise CloudError(f"{d}: the scans hold no point within range")
    return pts

