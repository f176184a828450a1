"""A simulated VGGT: VGGT-Long-format chunk predictions rendered from a real trajectory.

No model weights can be downloaded here, so the loops, the tests, the demo and the
benchmarks run on this model.  Given ground-truth camera-to-world poses (KITTI camera
axes: x right, y down, z forward; metres), every frame is ray-cast against a simple
street scene expressed in that frame's camera coordinates:

* a ground plane ``camera_height`` (1.65 m) below the camera, containing the direction of
  motion (KITTI's camera is pitched about a degree against the road, so this is not the
  camera's y = h plane),
* building facades left and right, at lateral distances that vary slowly along the
  path (their sum is the street width, the second scene invariant), ``facade_height`` tall,
* sky above, at an inconsistent far depth with low confidence (as VGGT's sky is),
* on request, a near full-width obstacle (a truck crossing) that hides the ground.

A chunk's prediction is what VGGT would return for it: points and camera-to-world poses
in the chunk's own frame (first camera at the origin) and in *chunk units*: the true
geometry times an unknown per-chunk scale ``s_k``, times a scale bias that grows across
the chunk (frame j of F is scaled by ``1 + b_k (j/(F-1) - 1/2)``; this is what makes the
overlap scales drift by about ``b_k / 2`` per step; ``b_k ~ N(scale_bias_mean, scale_bias_std)``,
independent per chunk, plus an optional slow wave ``A sin(2 pi first_frame / period)``: the
default is a constant +4 % bias, zero-mean and slowly varying host errors are options), bent by a small yaw drift across the
chunk, with multiplicative depth noise, pose noise and a fraction of gross outliers.  On request
(``SimConfig.attitude_drift``, :mod:`chunk_adapters.sim.attitude_drift`; off by default) the
chunk also bends in pitch and roll, turns frame by frame as a random walk, and carries a
rotation error at its seam; those rotations turn each frame's pose and its point map together,
so the chunk's ground turns with them.  A loop chunk (two places) draws all of its errors
independently of every other chunk: the same model at another time.

Everything is seeded: the prediction of a chunk depends only on the configuration, the
seed and the chunk's frames, so the same chunk predicted twice is bit-identical.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import asdict, dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from chunk_adapters.core.chunking import chunk_windows
from chunk_adapters.io.pose_io import read_poses
from chunk_adapters.sim.attitude_drift import AttitudeDrift, attitude_errors
from chunk_adapters.sim.scene import OBSTACLE_HEIGHT, SKY, FrameScene, cast_rays

log = logging.getLogger(__name__)

__all__ = [
    "SimConfig",
    "SimulatedModel",
    "default_trajectory_path",
    "load_trajectory",
    "occlusion_windows",
    "frame_number",
    "road_model",
]

_FRAME_RE = re.compile(r"(\d+)(?!.*\d)")


def default_trajectory_path() -> Path:
    """The KITTI odometry sequence 07 ground truth shipped with the package (1,101 frames)."""
    return Path(str(resources.files("chunk_adapters.sim") / "data" / "kitti_07.txt"))


def load_trajectory(path: str | os.PathLike | None = None, max_frames: int | None = None,
                    stride: int = 1) -> np.ndarray:
    """Camera-to-world (N,4,4) poses in metres from a pose file (default: the shipped KITTI 07)."""
    T = read_poses(path or default_trajectory_path())
    T = T[:: max(1, int(stride))]
    return T[:max_frames] if max_frames else T


def frame_number(path: str | os.PathLike) -> int:
    """The frame number of an image path: the last run of digits of its name (``000123.png`` -> 123)."""
    m = _FRAME_RE.search(Path(str(path)).stem)
    if m is None:
        raise ValueError(f"cannot read a frame number from image path {path!r}")
    return int(m.group(1))


@dataclass(frozen=True)
class SimConfig:
    """Scene and error model of the simulated VGGT.  Lengths in metres, angles in degrees."""

    height: int = 56
    width: int = 182
    hfov_deg: float = 81.0                 # KITTI's colour cameras: fx ~ 718 px at 1241 px width
    camera_height: float = 1.65
    facade_distance: float = 7.0           # mean lateral distance of each facade from the camera
    facade_amplitude: float = 0.5          # slow variation of that distance along the path
    facade_period: float = 400.0           # metres of path per period of the variation
    facade_height: float = 10.0
    max_depth: float = 80.0
    # unknown per-chunk scale: base * exp(N(0, jitter)); VGGT normalises scenes to ~unit depth
    base_scale: float = 0.05
    scale_jitter: float = 0.1            # VGGT normalises every chunk to about unit depth
    # scale bias across each chunk, b_k ~ N(mean, std): the per-step overlap bias is ~b_k / 2
    scale_bias_mean: float = 0.04
    scale_bias_std: float = 0.01
    # a slowly varying part of that bias, added to b_k: amplitude * sin(2 pi first_frame / period);
    # with scale_bias_mean = 0 the host's error is zero-mean over a long sequence
    scale_bias_wave_amplitude: float = 0.0
    scale_bias_wave_period: float = 600.0  # frames (60 s at KITTI's 10 Hz)
    yaw_bend_std_deg: float = 0.2
    depth_noise: float = 0.01              # multiplicative, per pixel
    rot_noise_deg: float = 0.05            # per frame
    trans_noise: float = 0.01              # metres per frame
    outlier_ratio: float = 0.02
    sky_conf: float = 1.05
    occlusion_ratio: float = 0.0           # probability that a chunk-sized window is occluded
    occluded_frames: tuple = ()            # explicit ((start, end), ...) frame ranges with the obstacle
    seed: int = 0
    # pitch / roll bend inside each chunk and rotation error at each seam (degrees); None: off
    attitude_drift: AttitudeDrift | None = None

    def noiseless(self) -> "SimConfig":
        """The same scene with every error source off (only the per-chunk scale remains)."""
        return replace(self, scale_bias_mean=0.0, scale_bias_std=0.0, scale_bias_wave_amplitude=0.0,
                       yaw_bend_std_deg=0.0, depth_noise=0.0,
                       rot_noise_deg=0.0, trans_noise=0.0, outlier_ratio=0.0, attitude_drift=None)

    def validate(self) -> "SimConfig":
        """Check every field; return ``self``.

        Raises:
            ValueError: naming the field and the value (``SimConfig.<field> must be ..., got ...``).
        """
        def number(name: str) -> float:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
                raise ValueError(f"SimConfig.{name} must be a finite number, got {v!r}")
            return float(v)

        for name in ("height", "width", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ValueError(f"SimConfig.{name} must be an integer, got {v!r}")
        if self.height < 4 or self.width < 4:
            raise ValueError(f"SimConfig: image size {self.height}x{self.width} is too small (min 4x4)")
        if self.seed < 0:
            raise ValueError(f"SimConfig.seed must be an integer >= 0, got {self.seed}")
        for name in ("camera_height", "facade_distance", "facade_height", "max_depth", "base_scale",
                     "facade_period", "sky_conf", "scale_bias_wave_period"):
            if number(name) <= 0:
                raise ValueError(f"SimConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("facade_amplitude", "scale_jitter", "scale_bias_std", "scale_bias_wave_amplitude",
                     "yaw_bend_std_deg", "depth_noise",
                     "rot_noise_deg", "trans_noise"):
            if number(name) < 0:
                raise ValueError(f"SimConfig.{name} must be >= 0, got {getattr(self, name)}")
        number("scale_bias_mean")
        if not abs(self.scale_bias_mean) < 2.0:
            raise ValueError(f"SimConfig.scale_bias_mean must be in (-2, 2) (a chunk's scale stays positive), "
                             f"got {self.scale_bias_mean}")
        if not abs(self.scale_bias_mean) + self.scale_bias_wave_amplitude < 2.0:
            raise ValueError(f"SimConfig.scale_bias_wave_amplitude must keep |mean| + amplitude below 2, got "
                             f"{self.scale_bias_wave_amplitude}")
        if self.facade_amplitude >= self.facade_distance:
            raise ValueError(f"SimConfig.facade_amplitude must be less than facade_distance "
                             f"({self.facade_distance}), got {self.facade_amplitude}")
        if not 0.0 < number("hfov_deg") < 180.0:
            raise ValueError(f"SimConfig.hfov_deg must be in (0, 180), got {self.hfov_deg}")
        if not 0.0 <= number("outlier_ratio") < 1.0:
            raise ValueError(f"SimConfig.outlier_ratio must be in [0, 1), got {self.outlier_ratio}")
        if not 0.0 <= number("occlusion_ratio") <= 1.0:
            raise ValueError(f"SimConfig.occlusion_ratio must be in [0, 1], got {self.occlusion_ratio}")
        try:
            ranges = [(int(a), int(b)) for a, b in self.occluded_frames]
        except (TypeError, ValueError):
            raise ValueError(f"SimConfig.occluded_frames must be ((start, end), ...) frame ranges, got "
                             f"{self.occluded_frames!r}") from None
        for a, b in ranges:
            if not 0 <= a < b:
                raise ValueError(f"SimConfig.occluded_frames: range ({a}, {b}) must have 0 <= start < end")
        if self.attitude_drift is not None:
            if not isinstance(self.attitude_drift, AttitudeDrift):
                raise ValueError(f"SimConfig.attitude_drift must be None or an AttitudeDrift, got "
                                 f"{self.attitude_drift!r}")
            self.attitude_drift.validate()
        return self


def occlusion_windows(n_frames: int, chunk_size: int, overlap: int, ratio: float, seed: int = 0,
                      skip_first: bool = True) -> tuple[tuple[int, int], ...]:
    """Frame ranges that hide the ground in about ``ratio`` of the chunks.

    Each chosen chunk gets the obstacle over its whole range, so its ground invariant is
    unusable; neighbours see it in their overlap halves only.  The first chunk is kept
    clear by default (it anchors the metric scale).
    """
    wins = chunk_windows(n_frames, chunk_size, overlap)
    rng = np.random.default_rng([int(seed), 7919])
    candidates = list(range(1 if skip_first else 0, len(wins)))
    k = int(round(ratio * len(wins)))
    chosen = sorted(rng.choice(candidates, size=min(k, len(candidates)), replace=False).tolist()) if k else []
    return tuple(wins[i] for i in chosen)


def _horizontal_arc(T: np.ndarray) -> np.ndarray:
    """(N,) path length counting only motion across each camera's y axis (GPS/INS height
    drift while the car stands still adds nothing)."""
    c = T[:, :3, 3]
    step = np.diff(c, axis=0)
    up = T[1:, :3, 1]
    horiz = step - np.einsum("ni,ni->n", step, up)[:, None] * up
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(horiz, axis=1))])


def road_model(T: np.ndarray, camera_height: float, baseline: float = 8.0, smooth: float = 3.0):
    """Per-frame road plane: (down (N,3) unit normal in camera coordinates, pointing down;
    height (N,) camera-to-road distance in metres).

    The road contains the direction of motion (the chord between the points ``baseline/2``
    metres of horizontal path before and after the frame; KITTI's camera is pitched about a
    degree against it, so the road is not the camera's y = h plane) and passes
    ``camera_height`` below the camera centre smoothed over ``smooth`` metres of path.  While
    the car stands still the road stays put and the ground-truth height drift shows up as a
    varying camera height, as it would on a real recording.
    """
    c = T[:, :3, 3]
    n = len(c)
    arc = _horizontal_arc(T)
    ahead = np.clip(np.searchsorted(arc, arc + baseline / 2, side="left"), 0, n - 1)
    behind = np.clip(np.searchsorted(arc, arc - baseline / 2, side="right") - 1, 0, n - 1)
    fwd = c[ahead] - c[behind]
    norm = np.linalg.norm(fwd, axis=1)
    f_cam = np.einsum("nji,nj->ni", T[:, :3, :3], fwd)          # R^T v: world -> camera
    f_cam = np.where(norm[:, None] > 1e-6, f_cam / np.maximum(norm, 1e-12)[:, None], [0.0, 0.0, 1.0])
    ey = np.array([0.0, 1.0, 0.0])
    down = ey - (f_cam @ ey)[:, None] * f_cam
    down /= np.linalg.norm(down, axis=1, keepdims=True)
    # camera centres averaged over +-smooth/2 metres of horizontal path (prefix sums)
    lo = np.searchsorted(arc, arc - smooth / 2, side="left")
    hi = np.searchsorted(arc, arc + smooth / 2, side="right")
    csum = np.concatenate([np.zeros((1, 3)), np.cumsum(c, axis=0)])
    c_smooth = (csum[hi] - csum[lo]) / (hi - lo)[:, None]
    down_world = np.einsum("nij,nj->ni", T[:, :3, :3], down)
    height = camera_height + np.einsum("ni,ni->n", c_smooth - c, down_world)
    return down, height


def _arc_length(T: np.ndarray) -> np.ndarray:
    c = T[:, :3, 3]
    d = np.linalg.norm(np.diff(c, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(d)])


class SimulatedModel:
    """VGGT-Long-style model adapter: ``infer_chunk(image_paths) -> dict``.

    The dict has VGGT-Long's chunk-file keys: world_points (F,H,W,3) float32,
    world_points_conf (F,H,W), extrinsic (F,4,4) camera-to-chunk-frame, intrinsic (F,3,3),
    depth (F,H,W), depth_conf (F,H,W), images (F,3,H,W) in [0,1], mask None, plus
    ``sim_meta`` (the chunk's true scale, bias and bend) for evaluation.

    :param gt_cam_to_world: (N,4,4) true camera-to-world poses, metres.
    """

    def __init__(self, gt_cam_to_world: np.ndarray, config: SimConfig | None = None):
        T = np.asarray(gt_cam_to_world, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] < 2:
            raise ValueError(f"SimulatedModel: expected (N>=2,4,4) poses, got shape {T.shape}")
        if not np.all(np.isfinite(T)):
            raise ValueError("SimulatedModel: ground-truth poses contain NaN/inf")
        self.gt = T
        self.config = (config or SimConfig()).validate()
        self.model = None  # no torch module: TTA finds nothing to adapt
        self._arc = _arc_length(T)
        self._down, self._road_height = road_model(T, self.config.camera_height)
        c = self.config
        f = 0.5 * c.width / np.tan(np.radians(c.hfov_deg) / 2)
        self.K = np.array([[f, 0, c.width / 2.0], [0, f, c.height / 2.0], [0, 0, 1.0]])
        u, v = np.meshgrid(np.arange(c.width) + 0.5, np.arange(c.height) + 0.5)
        self._rays = np.stack([(u - self.K[0, 2]) / f, (v - self.K[1, 2]) / f, np.ones_like(u)], -1)

    @property
    def attitude_active(self) -> bool:
        """Whether the pitch / roll drift (``SimConfig.attitude_drift``) draws anything."""
        return self.config.attitude_drift is not None and self.config.attitude_drift.active

    @property
    def num_frames(self) -> int:
        return int(self.gt.shape[0])

    # ------------------------------------------------------------------ scene
    def _occluded(self, frame: int) -> bool:
        return any(a <= frame < b for a, b in self.config.occluded_frames)

    def frame_scene(self, frame: int) -> FrameScene:
        """The true surfaces of ``frame`` in its camera coordinates (metres), see :mod:`chunk_adapters.sim.scene`."""
        c = self.config
        phase = 2 * np.pi * self._arc[frame] / c.facade_period
        occluder = 3.0 + 2.0 * ((frame * 0.618) % 1.0) if self._occluded(frame) else None
        return FrameScene(down=self._down[frame], road_height=float(self._road_height[frame]),
                          right=c.facade_distance + c.facade_amplitude * np.sin(phase),
                          left=c.facade_distance + c.facade_amplitude * np.cos(0.7 * phase + 1.0),
                          facade_top_y=c.camera_height - c.facade_height, occluder_z=occluder,
                          occluder_top_y=c.camera_height - OBSTACLE_HEIGHT)

    def render_frame(self, frame: int):
        """True geometry of one frame in its camera coordinates.

        :return: (depth (H,W) metres along z, label (H,W) int8: 0 ground, 1 facade, 2 sky,
            3 obstacle)
        """
        depth, label = cast_rays(self.frame_scene(frame), self._rays)
        sky = ~np.isfinite(depth) | (depth > self.config.max_depth)
        depth = np.where(sky, self.config.max_depth, depth)
        label = np.where(sky, SKY, label).astype(np.int8)
        return depth, label

    # ---------------------------------------------------------------- chunks
    def chunk_rng(self, frames: Sequence[int]) -> np.random.Generator:
        """The chunk's generator: seeded by the seed, its first frame and its length; a chunk
        of non-consecutive frames (a loop chunk, two places) also by its last frame, so it
        never shares the draws of a sequential chunk."""
        key = [int(self.config.seed), int(frames[0]), int(len(frames))]
        if len(frames) > 1 and int(frames[-1]) - int(frames[0]) != len(frames) - 1:
            key += [int(frames[-1]), 104729]
        return np.random.default_rng(key)

    def chunk_truth(self, frames: Sequence[int]) -> dict:
        """The simulator's hidden per-chunk parameters (true scale at the chunk centre, bias, bend)."""
        c = self.config
        rng = self.chunk_rng(frames)
        s_k = c.base_scale * float(np.exp(rng.normal(0.0, c.scale_jitter)))
        b_k = float(rng.normal(c.scale_bias_mean, c.scale_bias_std)) if c.scale_bias_std > 0 else c.scale_bias_mean
        if c.scale_bias_wave_amplitude > 0:
            b_k += c.scale_bias_wave_amplitude * float(np.sin(2.0 * np.pi * int(frames[0]) / c.scale_bias_wave_period))
        bend = float(rng.normal(0.0, c.yaw_bend_std_deg)) if c.yaw_bend_std_deg > 0 else 0.0
        out = {"scale": s_k, "bias": b_k, "bend_deg": bend, "first_frame": int(frames[0]),
               "num_frames": int(len(frames)), "rng": rng}
        if self.attitude_active:
            # the attitude draws have their own generator: the chunk's main stream is unchanged
            out["attitude_rotations"], out["attitude"] = attitude_errors(c.attitude_drift, frames, c.seed)
        return out

    def predict_chunk(self, frames: Sequence[int]) -> dict:
        """VGGT-Long chunk dict for the given global frame numbers (consecutive)."""
        frames = [int(f) for f in frames]
        if not frames:
            raise ValueError("predict_chunk: empty chunk (no frames)")
        if min(frames) < 0 or max(frames) >= self.num_frames:
            raise ValueError(f"predict_chunk: frames {frames[0]}..{frames[-1]} outside 0..{self.num_frames - 1}")
        c = self.config
        truth = self.chunk_truth(frames)
        rng = truth.pop("rng")
        R_att = truth.pop("attitude_rotations", None)
        F, H, W = len(frames), c.height, c.width
        T0_inv = np.linalg.inv(self.gt[frames[0]])
        denom = max(F - 1, 1)
        pts = np.empty((F, H, W, 3), dtype=np.float32)
        conf = np.empty((F, H, W), dtype=np.float32)
        depth_out = np.empty((F, H, W), dtype=np.float32)
        images = np.empty((F, 3, H, W), dtype=np.float32)
        c2w = np.empty((F, 4, 4))
        for j, fr in enumerate(frames):
            depth, label = self.render_frame(fr)
            # ---- per-pixel errors of the prediction
            z = depth.copy()
            sky = label == 2
            z[sky] = rng.uniform(60.0, 250.0, size=int(sky.sum()))
            if c.depth_noise > 0:
                z = z * (1.0 + c.depth_noise * rng.standard_normal(z.shape))
            if c.outlier_ratio > 0:
                out = rng.random(z.shape) < c.outlier_ratio
                z = np.where(out, z * rng.uniform(0.5, 1.6, size=z.shape), z)
            P = self._rays * z[..., None]                      # camera coordinates, metres
            # ---- the frame's pose in the chunk frame, with pose noise
            T_rel = T0_inv @ self.gt[fr]
            if j > 0 and (c.rot_noise_deg > 0 or c.trans_noise > 0):
                dR = Rotation.from_rotvec(np.radians(c.rot_noise_deg) * rng.standard_normal(3)).as_matrix()
                T_rel = T_rel.copy()
                T_rel[:3, :3] = T_rel[:3, :3] @ dR
                T_rel[:3, 3] += c.trans_noise * rng.standard_normal(3)
            # ---- chunk-level distortions: scale with bias across the chunk, yaw bend
            u = j / denom - 0.5
            scale_j = truth["scale"] * (1.0 + truth["bias"] * u)
            R_bend = Rotation.from_rotvec([0.0, np.radians(truth["bend_deg"]) * u, 0.0]).as_matrix()
            if R_att is not None:      # pitch / roll drift: the frame's pose and points turn together
                R_bend = R_att[j] @ R_bend
            R_pred = R_bend @ T_rel[:3, :3]
            c_pred = scale_j * (R_bend @ T_rel[:3, 3])
            pts[j] = (scale_j * P) @ R_pred.T + c_pred
            c2w[j] = np.eye(4)
            c2w[j, :3, :3] = R_pred
            c2w[j, :3, 3] = c_pred
            depth_out[j] = scale_j * z
            # ---- confidence: high near, low far, sky lowest
            cf = 1.0 + 20.0 * np.exp(-depth / 25.0) * rng.uniform(0.7, 1.3, size=depth.shape)
            cf[sky] = c.sky_conf + 0.05 * rng.random(int(sky.sum()))
            conf[j] = cf
            images[j] = self._colour(fr, depth, label)
        return {
            "world_points": pts,
            "world_points_conf": conf,
            "extrinsic": c2w,
            "intrinsic": np.repeat(self.K[None], F, axis=0),
            "depth": depth_out,
            "depth_conf": conf.copy(),
            "images": images,
            "mask": None,
            "sim_meta": truth,
        }

    def _colour(self, frame: int, depth: np.ndarray, label: np.ndarray) -> np.ndarray:
        """(3,H,W) RGB in [0,1]: textured road, facades, sky, obstacle."""
        P = self._rays * depth[..., None]
        Xw = P @ self.gt[frame][:3, :3].T + self.gt[frame][:3, 3]
        checker = ((np.floor(Xw[..., 0] / 1.5) + np.floor(Xw[..., 2] / 1.5)) % 2).astype(np.float32)
        g = 0.35 + 0.1 * checker
        rgb = np.stack([g, g, g], 0)
        fac = label == 1
        rgb[:, fac] = np.array([0.6, 0.45, 0.35])[:, None] * (0.8 + 0.2 * checker[fac])
        rgb[:, label == 2] = np.array([0.55, 0.7, 0.9])[:, None]
        rgb[:, label == 3] = np.array([0.8, 0.8, 0.75])[:, None]
        return rgb.astype(np.float32)

    # -------------------------------------------------------------- adapters
    def infer_chunk(self, image_paths: Sequence[str | os.PathLike]) -> dict:
        """VGGT-Long's model-adapter call: frame numbers are read from the image names."""
        if len(image_paths) == 0:
            raise ValueError("infer_chunk: empty list of image paths")
        return self.predict_chunk([frame_number(p) for p in image_paths])

    def image_paths(self, root: str = "sim") -> list[str]:
        """Virtual image paths, one per frame (``sim/000123.png``); they need not exist."""
        return [f"{root}/{i:06d}.png" for i in range(self.num_frames)]

    def true_chunk_scales(self, windows: Iterable[tuple[int, int]]) -> list[float]:
        """True scale (chunk units per metre, at the chunk centre) of each chunk window."""
        return [self.chunk_truth(list(range(a, b)))["scale"] for a, b in windows]

    def describe(self) -> dict:
        """The configuration, JSON-ready; ``attitude_drift`` only when it is on (so a run
        without it records what it recorded before the option existed)."""
        d = {"num_frames": self.num_frames, **asdict(self.config)}
        if not self.attitude_active:
            d.pop("attitude_drift")
        else:
            d["attitude_drift"] = self.config.attitude_drift.to_dict()
        return d
