"""The exported 3D points and their multi-view tracks, from the chunk cache.

**Points.**  The host's confident pixels: a pixel of frame f is a candidate when its
confidence passes the host's threshold (``conf_coef`` x the mean confidence of its chunk,
:func:`~vggt_align.dense.host_rules.confidence_threshold`; VGGT-Long's 0.75) and its point is
finite.  Every frame gives its candidates once, from the chunk whose pose it has (the chunk
that *owns* it, :attr:`~vggt_align.export.run_folder.RunFolder.owner`), and at most
``ceil(max_points / N)`` of them, drawn without replacement by a generator seeded with
``(seed, f)``, so the cap spreads evenly along the drive and the same run gives the same points.
Colours are the host's (``images * 255`` truncated; DA3-Streaming's uint8 images as stored).

**Tracks.**  A point of chunk k is observed in every frame g of chunk k where it lands inside
the image in front of the camera with a *consistent depth*: the point's depth in camera g is
within ``depth_tolerance`` (relative) of the depth of g's own point map at the pixel it lands
on (so a point hidden behind a nearer surface in g, or off the surface g sees there, is not
observed).  The test uses chunk k's own cameras and point maps (one consistent geometry); the
observation written is the point's projection with the *exported* camera of g, at the
original image size.  The point's own pixel is observed at that pixel's centre.  Points seen
in fewer than ``min_track_length`` frames are left out (COLMAP's tools and gsplat's depth loss
read tracks; a one-image track constrains nothing).

The tracks are found in one compiled pass per chunk where numba is installed (two threads,
:mod:`vggt_align.export.tracks_numba`), else frame by frame with numpy: the same observations at
the same coordinates, bit for bit (``VGGT_ALIGN_NO_NUMBA=1`` takes the numpy path).

Shapes: P points, M observations; observations grouped by point, in frame order.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from chunk_adapters.core.prediction import ChunkPrediction
from vggt_align.dense.host_rules import confidence_threshold, confident_pixels, host_colours
from vggt_align.export.compiled import LazyKernels

log = logging.getLogger(__name__)

__all__ = ["PointConfig", "ExportPoints", "chunk_points", "concatenate", "frame_quotas", "project"]


@dataclass(frozen=True)
class PointConfig:
    """Which points an export keeps and how their tracks are found."""

    max_points: int = 1_000_000
    """Cap on the exported points (3DGS trainers load all of them; DA3's export has no cap and a
    12.8M-point export crashed one)."""
    conf_coef: float | None = None
    """Confidence threshold as a factor of the chunk's mean confidence (None: the host's, 0.75)."""
    depth_tolerance: float = 0.05
    """Largest relative depth difference between a point and the point map of a frame that
    observes it."""
    min_track_length: int = 2
    """Fewest frames a point must be observed in to be exported (tracks only)."""
    seed: int = 0
    """Seeds the per-frame draws."""

    def check(self) -> "PointConfig":
        if isinstance(self.max_points, bool) or not isinstance(self.max_points, (int, np.integer)) or self.max_points < 1:
            raise ValueError(f"--max-points must be a positive integer, got {self.max_points!r}")
        if not (np.isfinite(self.depth_tolerance) and self.depth_tolerance > 0):
            raise ValueError(f"depth_tolerance must be a positive number, got {self.depth_tolerance}")
        if self.min_track_length < 1:
            raise ValueError(f"min_track_length must be >= 1, got {self.min_track_length}")
        return self


@dataclass
class ExportPoints:
    """Points in the run's frame (run units) with colours and, optionally, tracks.

    Attributes:
        xyz: (P,3) float64 positions, the run's frame.
        rgb: (P,3) uint8 colours.
        conf: (P,) float32 the host's confidence of each point's pixel.
        chunk: (P,) int32 the chunk each point came from.
        frame: (P,) int32 the frame whose pixel it is.
        error: (P,) float64 mean reprojection error over the track (original pixels; 0 without tracks).
        track_start: (P+1,) int64 point p's observations are ``track_start[p]:track_start[p+1]``
            of ``obs_frame`` / ``obs_xy`` (None without tracks).
        obs_frame: (M,) int32 the observing frame.
        obs_xy: (M,2) float64 the observation, original pixels (COLMAP's convention).
        dropped_short: points left out for a track shorter than ``min_track_length``.
    """

    xyz: np.ndarray
    rgb: np.ndarray
    conf: np.ndarray
    chunk: np.ndarray
    frame: np.ndarray
    error: np.ndarray
    track_start: np.ndarray | None = None
    obs_frame: np.ndarray | None = None
    obs_xy: np.ndarray | None = None
    dropped_short: int = 0
    candidates: int = 0
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def n_observations(self) -> int:
        return 0 if self.obs_frame is None else int(self.obs_frame.shape[0])

    @property
    def track_lengths(self) -> np.ndarray:
        """(P,) observations per point."""
        return np.diff(self.track_start) if self.track_start is not None else np.zeros(len(self), dtype=np.int64)


def frame_quotas(n_frames: int, max_points: int) -> np.ndarray:
    """(N,) points each frame may give: ``max_points`` spread as evenly as integers allow."""
    q = np.full(n_frames, max_points // n_frames, dtype=np.int64)
    q[: max_points % n_frames] += 1
    return q


def project(points: np.ndarray, cam_to_world: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection: ((n,2) pixels, (n,) depth along the camera's z).

    :param points: (n,3) points, the frame of ``cam_to_world``.
    :param cam_to_world: (4,4) the camera's pose (OpenCV axes: x right, y down, z forward).
    :param K: (3,3) intrinsics, pixels (no skew).
    """
    T = np.asarray(cam_to_world, dtype=np.float64)
    R = T[:3, :3]
    X = np.asarray(points, dtype=np.float64) @ R            # = R^T p, then minus R^T c
    X -= T[:3, 3] @ R
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / z
    uv = X[:, :2] * inv[:, None]
    uv *= (K[0, 0], K[1, 1])
    uv += (K[0, 2], K[1, 2])
    return uv, z


_kernels = LazyKernels("vggt_align.export.tracks_numba", "the numpy path finds the tracks")


def _rot_apply(T: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, z) of (n,3) points in the camera of the (4,4) camera-to-world ``T``, summed in the
    compiled kernel's order: ``(r0j dx + r1j dy) + r2j dz``."""
    dx, dy, dz = P[:, 0] - T[0, 3], P[:, 1] - T[1, 3], P[:, 2] - T[2, 3]
    return tuple((T[0, j] * dx + T[1, j] * dy) + T[2, j] * dz for j in range(3))


def _find_tracks_numpy(P, Q, src, src_xy, c2w, K, maps, pc, tol, e2w, Ke, sizes):
    """The numpy path of :func:`find_tracks`, frame by frame (the same numbers)."""
    n, F = P.shape[0], maps.shape[0]
    H, W = maps.shape[1:3]
    seen = np.zeros((n, F), dtype=bool)
    xy_all = {}
    for g in range(F):
        x, y, z = _rot_apply(c2w[g], P)
        with np.errstate(invalid="ignore", divide="ignore"):
            i = np.flatnonzero((z > 0.0) & (src != g))
            col = np.rint((K[g, 0, 0] * (x[i] / z[i]) + K[g, 0, 2]) - pc[0])
            row = np.rint((K[g, 1, 1] * (y[i] / z[i]) + K[g, 1, 2]) - pc[1])
            inside = (col >= 0.0) & (col < W) & (row >= 0.0) & (row < H)
        i, zi = i[inside], z[i][inside]
        seen_pts = np.asarray(maps[g][row[inside].astype(np.int64), col[inside].astype(np.int64)], dtype=np.float64)
        zm = _rot_apply(c2w[g], seen_pts)[2]
        with np.errstate(invalid="ignore"):
            i = i[np.abs(zi - zm) <= tol * zi]
        qx, qy, qz = _rot_apply(e2w[g], Q[i])
        with np.errstate(invalid="ignore", divide="ignore"):
            u = Ke[g, 0, 0] * (qx / qz) + Ke[g, 0, 2]
            v = Ke[g, 1, 1] * (qy / qz) + Ke[g, 1, 2]
            ok = (qz > 0.0) & (u >= 0.0) & (u < sizes[g, 0]) & (v >= 0.0) & (v < sizes[g, 1])
        seen[i[ok], g] = True
        xy_all[g] = (i[ok], np.stack([u[ok], v[ok]], axis=1))
    seen[np.arange(n), src] = True
    pos = np.cumsum(seen.reshape(-1), dtype=np.int64).reshape(n, F) - 1
    xy = np.empty((int(seen.sum()), 2))
    xy[pos[np.arange(n), src]] = src_xy
    for g, (i, v) in xy_all.items():
        xy[pos[i, g]] = v
    return np.count_nonzero(seen, axis=1), np.nonzero(seen)[1].astype(np.int32), xy


def find_tracks(points: np.ndarray, points_run: np.ndarray, src: np.ndarray, src_xy: np.ndarray,
                cam_to_world: np.ndarray, K: np.ndarray, maps: np.ndarray, pixel_centre: tuple[float, float],
                tol: float, export_poses: np.ndarray, K_export: np.ndarray, sizes: np.ndarray):
    """Every point's observations in the frames of its chunk (module docstring).

    :param points: (n,3) float64 points, the chunk's frame; ``points_run`` the same in the run's frame.
    :param src: (n,) each point's own local frame; ``src_xy`` (n,2) its pixel's centre, original pixels.
    :param cam_to_world: (F,4,4) the chunk's cameras; ``K`` (F,3,3) their intrinsics (no skew),
        prediction pixels, pixel (0,0)'s centre at ``pixel_centre``; ``maps`` (F,H,W,3) the chunk's
        point maps; ``tol`` the relative depth tolerance.
    :param export_poses: (F,4,4) the exported cameras of the chunk's frames (run frame); ``K_export``
        (F,3,3) and ``sizes`` (F,2) their intrinsics and image sizes (original pixels).
    :return: ((n,) observations per point, (M,) int32 local frame of each, (M,2) xy), point by point,
        frames in order; the own frame always observes, at ``src_xy``.
    """
    f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    args = (f64(points), f64(points_run), np.ascontiguousarray(src, dtype=np.int64), f64(src_xy), f64(cam_to_world),
            f64(K), maps)
    rest = (f64(export_poses), f64(K_export), f64(sizes))
    kern = _kernels()
    if kern is None:
        return _find_tracks_numpy(*args, tuple(map(float, pixel_centre)), float(tol), *rest)
    from chunk_adapters.core.two_cores import halves, threads

    n = args[0].shape[0]
    parts = halves(lambda lo, hi: kern.find_tracks(*args, float(pixel_centre[0]), float(pixel_centre[1]), float(tol),
                                                   *rest, lo, hi), n, split=threads() > 1 and n > 4096)
    return tuple(np.concatenate([p[j] for p in parts]) for j in range(3))


def _select(chunk: ChunkPrediction, own: np.ndarray, quotas: np.ndarray, threshold, seed: int) -> np.ndarray:
    """Flat pixel indices (into chunk's (F*H*W)) of the selected pixels of the owned local frames."""
    F, H, W = chunk.conf.shape
    hw = H * W
    out = []
    for j in own:
        flat = confident_pixels(chunk.conf[j], threshold, chunk.world_points[j])
        q = int(quotas[chunk.frame_indices[j]])
        if flat.size > q:
            rng = np.random.default_rng([int(seed), int(chunk.frame_indices[j])])
            flat = flat[np.sort(rng.choice(flat.size, size=q, replace=False))]
        out.append(flat.astype(np.int64) + int(j) * hw)
    return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)


def chunk_points(chunk: ChunkPrediction, k: int, own: np.ndarray, transform, poses: np.ndarray,
                 K_host: np.ndarray, K_export: np.ndarray, sizes: np.ndarray, pixel_centre: tuple[float, float],
                 to_original, quotas: np.ndarray, config: PointConfig, conf_coef: float, rounding: str,
                 tracks: bool = True) -> ExportPoints:
    """Chunk ``k``'s exported points (and tracks) -- see the module docstring.

    :param chunk: the cached chunk (its own frame, chunk units).
    :param own: local indices (into the chunk's frames) of the frames chunk k owns.
    :param transform: the chunk's Sim(3) into the run's frame.
    :param poses: (N,4,4) exported camera-to-world poses, run frame.
    :param K_host: (F,3,3) the chunk's intrinsics, prediction pixels, host convention.
    :param K_export: (N,3,3) exported intrinsics, original pixels (COLMAP's convention).
    :param sizes: (N,2) exported image width, height.
    :param pixel_centre: pixel (0,0)'s centre in ``K_host``'s frame.
    :param to_original: ``to_original(frame, (n,2) COLMAP-convention prediction pixels) -> original``.
    :param quotas: (N,) the per-frame caps (:func:`frame_quotas`).
    """
    F, H, W = chunk.conf.shape
    threshold = confidence_threshold(chunk.conf, conf_coef)
    flat = _select(chunk, own, quotas, threshold, config.seed)
    n = flat.size
    hw = H * W
    src_local = (flat // hw).astype(np.int64)
    pix = flat % hw
    rows, cols = pix // W, pix % W
    pts_chunk = np.asarray(chunk.world_points.reshape(-1, 3)[flat], dtype=np.float64)
    conf = np.asarray(chunk.conf.reshape(-1)[flat], dtype=np.float32)
    rgb = host_colours(chunk.images, flat, F * hw, rounding)
    xyz = transform.apply(pts_chunk)
    frames = np.asarray(chunk.frame_indices, dtype=np.int64)
    src_frame = frames[src_local]
    empty = ExportPoints(xyz=xyz, rgb=rgb, conf=conf, chunk=np.full(n, k, dtype=np.int32),
                         frame=src_frame.astype(np.int32), error=np.zeros(n), candidates=n)
    if not tracks or n == 0:
        return empty
    # the source observation: the pixel's centre, mapped to the original image
    src_xy = np.empty((n, 2))
    for j in np.unique(src_local):
        sel = src_local == j
        src_xy[sel] = to_original(int(frames[j]), np.stack([cols[sel] + 0.5, rows[sel] + 0.5], axis=1))
    counts, g_local, xy = find_tracks(pts_chunk, xyz, src_local, src_xy, chunk.cam_to_world, K_host,
                                      chunk.world_points, pixel_centre, float(config.depth_tolerance),
                                      poses[frames], K_export[frames], sizes[frames])
    p = np.repeat(np.arange(n), counts)
    f = frames[g_local]
    # the source observation's reprojection error with the exported camera (the others are projections)
    err = np.zeros(n)
    for fr in np.unique(src_frame):
        sel = src_frame == fr
        proj, _ = project(xyz[sel], poses[fr], K_export[fr])
        err[sel] = np.linalg.norm(proj - src_xy[sel], axis=1)
    err = err / np.maximum(counts, 1)
    keep = counts >= int(config.min_track_length)
    remap = np.cumsum(keep) - 1
    ko = keep[p]
    p, f, xy = remap[p[ko]], f[ko], xy[ko]
    m = int(keep.sum())
    start = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(np.bincount(p, minlength=m), out=start[1:])
    return ExportPoints(xyz=xyz[keep], rgb=rgb[keep], conf=conf[keep], chunk=np.full(m, k, dtype=np.int32),
                        frame=src_frame[keep].astype(np.int32), error=err[keep], track_start=start,
                        obs_frame=f.astype(np.int32), obs_xy=xy, dropped_short=int(n - m), candidates=n)


def concatenate(parts: list[ExportPoints]) -> ExportPoints:
    """One :class:`ExportPoints` of several chunks' (tracks kept when every part has them)."""
    if not parts:
        z = np.zeros(0)
        return ExportPoints(xyz=np.zeros((0, 3)), rgb=np.zeros((0, 3), np.uint8), conf=z.astype(np.float32),
                            chunk=z.astype(np.int32), frame=z.astype(np.int32), error=z,
                            track_start=np.zeros(1, np.int64), obs_frame=z.astype(np.int32), obs_xy=np.zeros((0, 2)))
    cat = {name: np.concatenate([getattr(q, name) for q in parts]) for name in ("xyz", "rgb", "conf", "chunk", "frame",
                                                                              "error")}
    with_tracks = all(q.track_start is not None for q in parts)
    out = ExportPoints(**cat, dropped_short=sum(q.dropped_short for q in parts),
                       candidates=sum(q.candidates for q in parts))
    if with_tracks:
        lengths = np.concatenate([np.diff(q.track_start) for q in parts])
        out.track_start = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        out.obs_frame = np.concatenate([q.obs_frame for q in parts])
        out.obs_xy = np.concatenate([q.obs_xy for q in parts])
    return out
