"""Scene invariants of one chunk: camera height above the ground g and road width w.

Both are measured in the chunk's own units from one ground fit per chunk (the chunk
plane, refined per frame into local planes), so their ratios between two chunks are the
chunks' relative scale.

* g: median over frames of the positive distances of the camera centres to their own
  local ground plane (``local_refine``, default) or to the chunk plane.
* w: per frame, the lateral extent (between the ``p`` and ``100 - p`` percentiles,
  divided by ``1 - 2p/100``) of that frame's ground inliers along the in-ground axis
  perpendicular to the motion direction, measured from the camera; then the median over
  the frames that see enough ground.

Each comes with a confidence in [0, 1] built from the plane's inlier ratio, the fraction
of frames that contribute and the precision of the per-frame median.
:func:`estimate_invariants` never raises and never returns NaN: a failure is an
:class:`Invariants` with ``g = None`` and a ``reason``.

Shapes: world_points (F,H,W,3), conf (F,H,W) or (F,H,W,1), cam_to_world (F,4,4)
camera-to-chunk poses; everything in the chunk's frame and units.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from sgia_plugin.config import SGIAConfig
from sgia_plugin.geometry.candidates import Candidates, as_conf_map, select_candidates
from sgia_plugin.geometry.local import fit_local_planes
from sgia_plugin.geometry.order_stats import median, robust_spread
from sgia_plugin.geometry.plane import PlaneFit, fit_ground_plane
from sgia_plugin.geometry.tilt_profile import TiltProfile, pitch_profile

log = logging.getLogger(__name__)

__all__ = ["Invariants", "estimate_invariants", "camera_up_axis", "camera_heights", "road_width",
           "rough_ground_distance", "depth_below_cameras", "confidence", "relative_standard_error"]


@dataclass(frozen=True)
class Invariants:
    """Invariants of one chunk (chunk units) and how much to trust them.

    Attributes:
        g: camera height above the ground plane, or None when it failed.
        conf_g: confidence of g in [0, 1] (0 when failed).
        w: road (visible ground) width, or None when not estimated / failed.
        conf_w: confidence of w in [0, 1].
        reason: why g failed ('too few candidates', 'no plane', 'plane not ground-like',
            'cameras below the plane', ...), None when g is usable.
        width_reason: why w is missing, None when usable.
        inlier_ratio: chunk plane support (candidates in its RANSAC band) / candidates.
        height_spread: robust relative spread (1.4826 MAD / median) of the per-frame heights.
        frame_ratio: fraction of frames with a usable ground (and a positive height).
        width_spread: robust relative spread of the per-frame widths.
        width_frame_ratio: fraction of frames with a width of their own.
        n_candidates, n_inliers: candidate and inlier counts.
        normal: (3,) plane normal (chunk frame) or None; offset: plane offset.
        threshold: the chunk plane's RANSAC inlier band (chunk units).
        angle_deg: plane normal vs camera up axis.
        height_model: 'local planes' or 'chunk plane': which camera heights g is the
            median of (``SGIAConfig.local_refine``).
        ms: extraction time in milliseconds.
        tilt_profile: the chunk's internal pitch profile (:mod:`sgia_plugin.geometry.tilt_profile`:
            its cameras' path over its frames' own road planes), or None (attitude anchoring
            off, no local planes, a path too short to tell).
    """

    g: float | None = None
    conf_g: float = 0.0
    w: float | None = None
    conf_w: float = 0.0
    reason: str | None = None
    width_reason: str | None = None
    inlier_ratio: float = 0.0
    height_spread: float | None = None
    frame_ratio: float = 0.0
    width_spread: float | None = None
    width_frame_ratio: float = 0.0
    n_candidates: int = 0
    n_inliers: int = 0
    normal: np.ndarray | None = field(default=None, repr=False)
    offset: float | None = None
    threshold: float | None = None
    angle_deg: float | None = None
    height_model: str | None = None
    ms: float = 0.0
    tilt_profile: TiltProfile | None = field(default=None, repr=False)

    @property
    def ok(self) -> bool:
        """True when g is usable (finite, positive, confident enough)."""
        return self.reason is None and self.g is not None

    @property
    def width_ok(self) -> bool:
        return self.ok and self.width_reason is None and self.w is not None

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly view (None instead of NaN, lists instead of arrays)."""
        out: dict[str, Any] = {}
        for k in ("g", "conf_g", "w", "conf_w", "reason", "width_reason", "inlier_ratio", "height_spread",
                  "frame_ratio", "width_spread", "width_frame_ratio", "n_candidates", "n_inliers", "offset",
                  "threshold", "angle_deg", "height_model", "ms"):
            out[k] = _clean(getattr(self, k))
        out["normal"] = None if self.normal is None else [float(v) for v in self.normal]
        return out


def _clean(v: Any) -> Any:
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(float(v)) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def camera_up_axis(cam_to_world: np.ndarray, camera_down: tuple[float, float, float]) -> np.ndarray | None:
    """(3,) unit mean up axis of the cameras in the chunk frame, or None when undefined.

    Args:
        cam_to_world: (F,4,4) camera-to-chunk poses.
        camera_down: the down axis in camera coordinates ((0,1,0) for OpenCV cameras).
    """
    down_cam = np.asarray(camera_down, dtype=np.float64)
    down_cam = down_cam / np.linalg.norm(down_cam)
    downs = cam_to_world[:, :3, :3] @ down_cam               # (F,3)
    up = -downs.mean(axis=0)
    norm = float(np.linalg.norm(up))
    if not math.isfinite(norm) or norm < 1e-6:
        return None
    return up / norm


def depth_below_cameras(cand: Candidates, centers: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(n,) how far each candidate lies below its own camera along the cameras' up axis."""
    x = cand.points
    return (centers @ up)[cand.frames] - (x[:, 0] * up[0] + x[:, 1] * up[1] + x[:, 2] * up[2])


def rough_ground_distance(cand: Candidates, centers: np.ndarray, up: np.ndarray,
                          depths: np.ndarray | None = None) -> float:
    """Rough camera-to-ground distance (chunk units) before any plane is known.

    The median, over candidates, of how far below their own camera (along the cameras'
    up axis) they lie.  Not positive when most candidates are above the cameras (sky,
    a ceiling, a wrong ``camera_down``): there is no ground to fit.
    """
    below = median(depth_below_cameras(cand, centers, up) if depths is None else depths)
    return below if math.isfinite(below) else float("nan")


def relative_standard_error(spread: float, n: int) -> float:
    """Relative standard error of a median of ``n`` values with robust relative spread ``spread``.

    ``sqrt(pi / 2) * spread / sqrt(n)`` (the median's efficiency for Gaussian scatter).
    """
    return float(1.2533 * spread / math.sqrt(max(n, 1)))


def confidence(inlier_ratio: float, frame_ratio: float, rel_se: float, config: SGIAConfig) -> float:
    """Confidence in [0, 1] of an invariant.

    ``min(1, inlier_ratio / full_inlier_ratio) * frame_ratio / (1 + (rel_se / precision_scale)^2)``:
    plane support, coverage of the chunk's frames, and the precision of the per-frame median.
    """
    q_in = min(1.0, inlier_ratio / config.full_inlier_ratio)
    q_prec = 1.0 / (1.0 + (rel_se / config.precision_scale) ** 2)
    value = q_in * frame_ratio * q_prec
    return float(min(1.0, max(0.0, value))) if math.isfinite(value) else 0.0


def camera_heights(plane: PlaneFit, centers: np.ndarray) -> np.ndarray:
    """(F,) signed heights of the camera centres above the plane (chunk units)."""
    return centers @ plane.normal + plane.offset


def _per_frame_extent(u: np.ndarray, frames: np.ndarray, num_frames: int, q: float,
                      min_points: int) -> np.ndarray:
    """Per-frame (percentile 100q .. 100(1-q)) extent of ``u``; NaN for frames with too few values.

    Vectorised over frames: one sort of ``u`` shifted by a per-frame offset larger than
    its range (so the frames' blocks never mix), then linear-interpolated order
    statistics (numpy's default 'linear' percentile).
    """
    out = np.full(num_frames, np.nan)
    if u.size == 0:
        return out
    span = float(np.max(np.abs(u)))
    shift = 4.0 * span if span > 0 else 1.0
    key = np.sort(u + frames * shift)
    counts = np.bincount(frames, minlength=num_frames)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    good = counts >= max(min_points, 2)
    if not good.any():
        return out
    cnt = counts[good].astype(np.float64)
    st = starts[good]

    def quantile(p: float) -> np.ndarray:
        pos = p * (cnt - 1.0)
        lo = np.floor(pos).astype(np.int64)
        hi = np.minimum(lo + 1, (cnt - 1).astype(np.int64))
        frac = pos - lo
        return key[st + lo] * (1.0 - frac) + key[st + hi] * frac

    out[good] = quantile(1.0 - q) - quantile(q)     # the shifts cancel within a frame
    return out


def road_width(cand: Candidates, ground: np.ndarray, normals: np.ndarray, cam_to_world: np.ndarray,
               inlier_ratio: float, config: SGIAConfig
               ) -> tuple[float | None, float, float | None, float, str | None]:
    """Road width from the ground inliers.

    Args:
        cand: the chunk's candidates.
        ground: (n,) bool, candidates on the ground (local or chunk plane inliers).
        normals: (F,3) ground normal per frame (chunk frame).
        cam_to_world: (F,4,4) poses.
        inlier_ratio: the chunk plane's support ratio (enters the confidence).

    Returns:
        (w, conf_w, width_spread, width_frame_ratio, reason) with w in chunk units or None.
    """
    F = cand.num_frames
    centers = cam_to_world[:, :3, 3]
    # motion direction per frame (central differences), projected into the frame's ground
    motion = np.gradient(centers, axis=0) if F >= 2 else np.zeros((F, 3))
    motion = motion - np.einsum("fi,fi->f", motion, normals)[:, None] * normals
    fwd = cam_to_world[:, :3, 2]                          # camera z axis, for standing frames
    fwd = fwd - np.einsum("fi,fi->f", fwd, normals)[:, None] * normals
    mnorm = np.linalg.norm(motion, axis=1)
    step_floor = 1e-3 * max(float(np.median(mnorm)) if F else 0.0, 1e-300)
    direction = np.where((mnorm > step_floor)[:, None] & (mnorm[:, None] > 0), motion, fwd)
    dnorm = np.linalg.norm(direction, axis=1)
    ok_dir = dnorm > 1e-12
    direction = direction / np.where(ok_dir, dnorm, 1.0)[:, None]
    lateral = np.cross(normals, direction)                # in the ground, perpendicular to motion
    sel = ground & ok_dir[cand.frames]
    if not sel.any():
        return None, 0.0, None, 0.0, "no ground inliers"
    # lateral coordinate from the frame's own camera: x . l_f - c_f . l_f, column by column
    # (candidates come sorted by frame: per-frame values expand by np.repeat, no gathers)
    x, frames = cand.points, cand.frames
    if frames.size > 1 and np.any(frames[1:] < frames[:-1]):
        def expand(v):
            return v[frames]
    else:
        counts = np.bincount(frames, minlength=F)

        def expand(v):
            return np.repeat(v, counts)
    u = x[:, 0] * expand(lateral[:, 0]) + x[:, 1] * expand(lateral[:, 1]) + x[:, 2] * expand(lateral[:, 2])
    u -= expand(np.einsum("ij,ij->i", centers, lateral))
    u, fr = u[sel], frames[sel]
    q = config.width_percentile / 100.0
    ext = _per_frame_extent(u, fr, F, q, config.min_width_points_per_frame) / (1.0 - 2.0 * q)
    valid = np.isfinite(ext) & (ext > 0)
    frame_ratio = float(valid.sum() / F) if F else 0.0
    if not valid.any():
        return None, 0.0, None, 0.0, "too few ground points per frame"
    widths = ext[valid]
    w = median(widths)
    if not (math.isfinite(w) and w > 0):
        return None, 0.0, None, frame_ratio, "degenerate width"
    spread = robust_spread(widths, w)
    if frame_ratio < config.min_frame_ratio:
        return w, 0.0, spread, frame_ratio, "width seen in too few frames"
    if spread > config.max_width_spread:
        return w, 0.0, spread, frame_ratio, "inconsistent widths"
    rse = relative_standard_error(spread, int(valid.sum()))
    conf = confidence(inlier_ratio, frame_ratio, rse, config)
    if conf < config.min_confidence:
        return w, conf, spread, frame_ratio, "low width confidence"
    return w, conf, spread, frame_ratio, None


def _estimate(world_points: np.ndarray, conf: np.ndarray, cam_to_world: np.ndarray,
              config: SGIAConfig) -> Invariants:
    pts_map = np.asarray(world_points)
    if pts_map.ndim != 4 or pts_map.shape[-1] != 3:
        return Invariants(reason=f"bad world_points shape {pts_map.shape}")
    F, H, W = (int(v) for v in pts_map.shape[:3])
    try:
        as_conf_map(conf, (F, H, W))
    except ValueError as exc:
        return Invariants(reason=f"bad conf shape ({exc})")
    poses = np.asarray(cam_to_world, dtype=np.float64)
    if poses.shape != (F, 4, 4):
        return Invariants(reason=f"bad cam_to_world shape {poses.shape}")
    if F == 0:
        return Invariants(reason="empty chunk")
    if not np.all(np.isfinite(poses)):
        return Invariants(reason="non-finite camera poses")
    up = camera_up_axis(poses, config.camera_down)
    if up is None:
        return Invariants(reason="camera up axis undefined")
    centers = poses[:, :3, 3]

    rng = np.random.default_rng(config.seed)
    cand = select_candidates(pts_map, conf, config, rng)
    n_c = len(cand)
    if n_c < max(config.min_candidates, 3):
        return Invariants(reason="too few candidates", n_candidates=n_c)

    depths = depth_below_cameras(cand, centers, up)
    rough = rough_ground_distance(cand, centers, up, depths)
    if not math.isfinite(rough):
        return Invariants(reason="too few candidates", n_candidates=n_c)
    if rough <= 0:
        return Invariants(reason="no ground below the cameras", n_candidates=n_c)
    thr = config.ransac_threshold_ratio * rough
    # with local planes the chunk plane only seeds them (orientation, sampling band, the
    # ground checks): one refit is enough; alone it gets the full coarse-to-fine refits
    refits = min(config.refit_iterations, 1) if config.local_refine else config.refit_iterations
    plane = fit_ground_plane(cand.points, up, centers, thr, config, rng, refit_iterations=refits)
    base = dict(n_candidates=n_c, n_inliers=plane.n_inliers, inlier_ratio=plane.inlier_ratio,
                threshold=float(thr), angle_deg=_finite_or_none(plane.angle_deg))
    if not plane.ok:
        return Invariants(reason=plane.reason, **base)
    base.update(normal=plane.normal.copy(), offset=float(plane.offset))

    # the chunk plane must be a ground: the cameras above it, and its inliers about g
    # below their own cameras (a tilted plane through sky or facade points can pass the
    # angle test but not this)
    plane_heights = camera_heights(plane, centers)
    above = plane_heights > 0
    if above.sum() < config.min_frame_ratio * F:
        return Invariants(reason="cameras below the plane", **base)
    g_plane = median(plane_heights[above])
    if not (math.isfinite(g_plane) and g_plane > 1e-6 * rough):
        return Invariants(reason="degenerate camera height", **base)
    below_in = median(depths[plane.inliers])
    if not (math.isfinite(below_in) and abs(below_in / g_plane - 1.0) <= config.max_height_mismatch):
        return Invariants(reason="plane not ground-like", **base)

    # camera heights above each frame's own local plane (default), or above the chunk plane
    if config.local_refine:
        local = fit_local_planes(cand, plane, centers, thr, rough, config, rng)
        heights, ground, normals, model = local.heights, local.inliers, local.normals, "local planes"
        sees = local.valid & (local.counts >= config.min_points_per_frame)
    else:
        heights, ground, normals, model = plane_heights, plane.inliers, np.tile(plane.normal, (F, 1)), "chunk plane"
        per_frame = np.bincount(cand.frames[plane.inliers], minlength=F)
        sees = above & (per_frame >= config.min_points_per_frame)
    frame_ratio = float(sees.sum() / F)
    base.update(frame_ratio=frame_ratio, height_model=model)
    if frame_ratio < config.min_frame_ratio:
        return Invariants(reason="ground seen in too few frames", **base)
    h = heights[sees]
    g = median(h)
    if not (math.isfinite(g) and g > 1e-6 * rough):
        return Invariants(reason="degenerate camera height", **base)
    spread = robust_spread(h, g)
    base.update(height_spread=spread)
    if spread > config.max_height_spread:
        return Invariants(reason="inconsistent camera heights", **base)
    conf_g = confidence(plane.inlier_ratio, frame_ratio, relative_standard_error(spread, int(sees.sum())), config)
    if conf_g < config.min_confidence:
        return Invariants(reason="low ground confidence", conf_g=conf_g, **base)

    if config.use_width:
        w, conf_w, w_spread, w_ratio, w_reason = road_width(cand, ground, normals, poses, plane.inlier_ratio,
                                                            config)
    else:
        w, conf_w, w_spread, w_ratio, w_reason = None, 0.0, None, 0.0, "width disabled"
    profile = _tilt_profile(normals, sees, poses, g, config) if config.local_refine else None
    return Invariants(g=g, conf_g=conf_g, w=w, conf_w=conf_w, width_reason=w_reason, width_spread=w_spread,
                      width_frame_ratio=w_ratio, tilt_profile=profile, **base)


def _tilt_profile(normals: np.ndarray, sees: np.ndarray, poses: np.ndarray, g: float,
                  config: SGIAConfig) -> TiltProfile | None:
    """The chunk's pitch profile for the attitude anchoring (None when that is off)."""
    a = config.attitude
    if not a.measures or config.mode != "global":
        return None
    return pitch_profile(normals, sees, poses[:, :3, 3], poses[:, :3, 0], g, a.profile_neighbours,
                         a.profile_reach, a.profile_knot_frames, a.min_path_heights, a.profile_prior_deg)


def estimate_invariants(world_points: np.ndarray, conf: np.ndarray, cam_to_world: np.ndarray,
                        config: SGIAConfig | None = None) -> Invariants:
    """Estimate g and w of one chunk from one ground-plane fit.

    Args:
        world_points: (F,H,W,3) points in the chunk frame (not copied; NaN/inf allowed).
        conf: (F,H,W) or (F,H,W,1) confidences; zero/negative/NaN pixels are ignored.
        cam_to_world: (F,4,4) camera-to-chunk poses (OpenCV camera axes by default,
            see ``SGIAConfig.camera_down``).
        config: an :class:`SGIAConfig`; defaults when None.

    Returns:
        :class:`Invariants` (chunk units).  Never raises, never holds NaN: on failure
        ``g`` is None and ``reason`` says why.
    """
    cfg = config or SGIAConfig()
    t0 = time.perf_counter()
    try:
        with np.errstate(all="ignore"):
            inv = _estimate(world_points, conf, cam_to_world, cfg)
    except Exception as exc:  # noqa: BLE001 - never raise into the host
        log.warning("SGIA invariant extraction failed (%s: %s)", type(exc).__name__, exc)
        inv = Invariants(reason=f"error: {type(exc).__name__}: {exc}")
    ms = (time.perf_counter() - t0) * 1e3
    return _with_ms(inv, ms)


def _with_ms(inv: Invariants, ms: float) -> Invariants:
    inv = replace(inv, ms=float(ms))
    # final guard: no NaN/inf escapes
    if inv.g is not None and not (math.isfinite(inv.g) and inv.g > 0):
        inv = replace(inv, g=None, conf_g=0.0, reason=inv.reason or "non-finite ground height")
    if inv.w is not None and not (math.isfinite(inv.w) and inv.w > 0):
        inv = replace(inv, w=None, conf_w=0.0, width_reason=inv.width_reason or "non-finite width")
    return inv
