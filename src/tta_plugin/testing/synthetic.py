"""A textured simulated driving scene with exact depth and poses (tests, benchmark, demo).

The scene is a street canyon in a world frame with OpenCV axes (x right, y down,
z forward): a textured ground plane ``camera_height`` (1.65 m, KITTI's camera) below the
cameras (y = +1.65), two textured facades at x = +-``half_width``, and a textured far
wall at z = ``far_z`` so that every ray hits something (no sky, depth is finite
everywhere).  Textures are smooth random gratings in metres, so images can be warped
between views and the photometric loss means something.

Cameras move forward along +z with a gentle sway and yaw.  Poses are returned as
world-to-camera extrinsics (``cam_from_world``, as VGGT's pose encoding) and depth is
z-depth in the camera frame.  Pixel centres are at (j + 0.5, i + 0.5) and the principal
point at (W/2, H/2), VGGT's convention.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

__all__ = ["DrivingScene", "RenderedSequence", "make_trajectory", "intrinsics_for", "render_sequence",
           "write_images", "brightness_contrast", "relative_to_first"]


def intrinsics_for(hw: tuple[int, int], fov_w_deg: float = 80.0) -> np.ndarray:
    """(3,3) pinhole with square pixels, horizontal FoV ``fov_w_deg``, centre (W/2, H/2)."""
    H, W = hw
    f = (W / 2.0) / math.tan(math.radians(fov_w_deg) / 2.0)
    return np.array([[f, 0.0, W / 2.0], [0.0, f, H / 2.0], [0.0, 0.0, 1.0]])


def _yaw(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def make_trajectory(n: int, step: float = 0.8, sway: float = 0.4, yaw_deg: float = 2.0,
                    start_z: float = 0.0, period: float = 24.0) -> np.ndarray:
    """World-to-camera extrinsics (n,4,4) of a car driving along +z.

    :param step: forward motion per frame in metres (KITTI: about 1 m at 10 Hz).
    :param sway: lateral amplitude (m) of a slow sinusoidal weave; ``yaw_deg`` its heading
        amplitude; ``period`` the weave period in frames.
    """
    poses = np.zeros((n, 4, 4))
    for i in range(n):
        phase = 2 * math.pi * i / period
        centre = np.array([sway * math.sin(phase), 0.0, start_z + step * i])
        R_wc = _yaw(math.radians(yaw_deg) * math.cos(phase))     # camera-to-world rotation
        R = R_wc.T
        poses[i, :3, :3] = R
        poses[i, :3, 3] = -R @ centre
        poses[i, 3, 3] = 1.0
    return poses


@dataclass
class _Grating:
    dirs: np.ndarray      # (K,2)
    freqs: np.ndarray     # (K,) cycles per metre
    phases: np.ndarray    # (K,3) per channel
    amps: np.ndarray      # (K,)
    base: np.ndarray      # (3,) base colour

    def __call__(self, a: np.ndarray, b: np.ndarray, footprint: np.ndarray | None = None) -> np.ndarray:
        """RGB (...,3) in [0,1] at plane coordinates (a, b) in metres.

        :param footprint: (...) pixel size on the surface in metres; each grating is
            attenuated by a Gaussian pre-filter of that width (analytic anti-aliasing), so
            distant texture blurs instead of aliasing.
        """
        arg = 2 * np.pi * self.freqs * (a[..., None] * self.dirs[:, 0] + b[..., None] * self.dirs[:, 1])  # (...,K)
        amps = np.broadcast_to(self.amps, arg.shape)
        if footprint is not None:
            sigma = 0.5 * footprint[..., None]
            amps = amps * np.exp(-0.5 * (2 * np.pi * self.freqs * sigma) ** 2)
        waves = np.sin(arg[..., None] + self.phases)                                                       # (...,K,3)
        pattern = (amps[..., None] * waves).sum(-2) / self.amps.sum() * 2.0                                # (...,3)
        luminance = pattern.mean(-1, keepdims=True)
        mix = 0.7 * luminance + 0.3 * pattern
        return np.clip(self.base * (0.6 + 0.55 * np.tanh(1.5 * mix)), 0.0, 1.0)


def _make_grating(rng: np.random.Generator, base: Sequence[float], k: int = 10,
                  min_wavelength: float = 0.8, max_wavelength: float = 5.0) -> _Grating:
    theta = rng.uniform(0, np.pi, k)
    wavelengths = np.exp(rng.uniform(np.log(min_wavelength), np.log(max_wavelength), k))
    return _Grating(dirs=np.stack((np.cos(theta), np.sin(theta)), -1), freqs=1.0 / wavelengths,
                    phases=rng.uniform(0, 2 * np.pi, (k, 3)), amps=rng.uniform(0.5, 1.0, k),
                    base=np.asarray(base, dtype=np.float64))


@dataclass
class RenderedSequence:
    """Rendered frames of the driving scene.

    Attributes:
        images: (N,3,H,W) float32 RGB in [0,1].
        depth: (N,H,W) float32 z-depth in metres, camera frame.
        cam_from_world: (N,4,4) float64 world-to-camera extrinsics (scene world frame).
        intrinsics: (N,3,3) float64 pixel intrinsics.
    """

    images: np.ndarray
    depth: np.ndarray
    cam_from_world: np.ndarray
    intrinsics: np.ndarray

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def image_hw(self) -> tuple[int, int]:
        return int(self.images.shape[-2]), int(self.images.shape[-1])

    def subset(self, index: Sequence[int] | slice) -> "RenderedSequence":
        idx = np.arange(len(self))[index]
        return RenderedSequence(self.images[idx], self.depth[idx], self.cam_from_world[idx], self.intrinsics[idx])


def relative_to_first(cam_from_world: np.ndarray) -> np.ndarray:
    """Re-express world-to-camera poses (N,4,4) in the first camera's frame (VGGT's world)."""
    return cam_from_world @ np.linalg.inv(cam_from_world[0])


@dataclass
class DrivingScene:
    """Street canyon: ground, two facades and a far wall, each with its own texture."""

    camera_height: float = 1.65
    half_width: float = 5.5
    far_z: float = 150.0
    seed: int = 0
    textures: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        self.textures = {
            "ground": _make_grating(rng, (0.55, 0.55, 0.58), min_wavelength=0.8),
            "left": _make_grating(rng, (0.75, 0.45, 0.35)),
            "right": _make_grating(rng, (0.45, 0.55, 0.75)),
            "far": _make_grating(rng, (0.6, 0.7, 0.85), min_wavelength=3.0, max_wavelength=15.0),
        }

    def trace(self, origin: np.ndarray, dirs: np.ndarray, pixel_angle: float | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """Ray parameters t (hit = origin + t dirs) and RGB colours (...,3) of the first hits.

        :param pixel_angle: angular size of a pixel (radians, ~1/focal); enables the
            texture pre-filter.
        """
        big = np.inf
        with np.errstate(divide="ignore", invalid="ignore"):
            t_ground = np.where(dirs[..., 1] > 1e-9, (self.camera_height - origin[1]) / dirs[..., 1], big)
            t_right = np.where(dirs[..., 0] > 1e-9, (self.half_width - origin[0]) / dirs[..., 0], big)
            t_left = np.where(dirs[..., 0] < -1e-9, (-self.half_width - origin[0]) / dirs[..., 0], big)
            t_far = np.where(dirs[..., 2] > 1e-9, (self.far_z - origin[2]) / dirs[..., 2], big)
        ts = np.stack((t_ground, t_left, t_right, t_far), -1)
        ts = np.where(ts > 0, ts, big)
        which = ts.argmin(-1)
        t = ts.min(-1)
        t = np.where(np.isfinite(t), t, self.far_z)
        p = origin + t[..., None] * dirs
        normals = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        footprint = None
        if pixel_angle is not None:
            dist = t * np.linalg.norm(dirs, axis=-1)
            cos_inc = np.abs((dirs * normals[which]).sum(-1)) / np.linalg.norm(dirs, axis=-1)
            footprint = dist * pixel_angle / np.maximum(cos_inc, 0.05)
        rgb = np.zeros(p.shape, dtype=np.float64)
        coords = {"ground": (p[..., 0], p[..., 2]), "left": (p[..., 2], p[..., 1]),
                  "right": (p[..., 2] + 37.0, p[..., 1]), "far": (p[..., 0], p[..., 1])}
        for k, name in enumerate(("ground", "left", "right", "far")):
            sel = which == k
            if sel.any():
                a, b = coords[name]
                rgb[sel] = self.textures[name](a[sel], b[sel], None if footprint is None else footprint[sel])
        return t, rgb

    def render(self, cam_from_world: np.ndarray, K: np.ndarray, hw: tuple[int, int], supersample: int = 4
               ) -> tuple[np.ndarray, np.ndarray]:
        """Render one view.

        :param cam_from_world: (4,4) world-to-camera.
        :param K: (3,3) intrinsics for an H x W image.
        :param supersample: s x s rays per pixel are box-averaged (anti-aliasing).
        :return: image (3,H,W) float32 in [0,1], z-depth (H,W) float32 at pixel centres.
        """
        H, W = hw
        R = cam_from_world[:3, :3]
        centre = -R.T @ cam_from_world[:3, 3]

        def rays(ss: int) -> np.ndarray:
            offs = (np.arange(ss) + 0.5) / ss
            v = (np.arange(H)[:, None] + offs[None, :]).reshape(-1)
            u = (np.arange(W)[:, None] + offs[None, :]).reshape(-1)
            vv, uu = np.meshgrid(v, u, indexing="ij")
            d_cam = np.stack(((uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)), -1)
            return d_cam @ R  # rows: R^T d_cam, camera-to-world rotation applied; z_cam of t*d_cam = t

        _, rgb = self.trace(centre, rays(supersample), pixel_angle=1.0 / K[0, 0])
        img = rgb.reshape(H, supersample, W, supersample, 3).mean((1, 3))
        t_centre, _ = self.trace(centre, rays(1))
        return img.transpose(2, 0, 1).astype(np.float32), t_centre.astype(np.float32)


def render_sequence(n_frames: int, hw: tuple[int, int] = (28, 56), fov_w_deg: float = 80.0,
                    step: float = 0.8, start_z: float = 0.0, scene: DrivingScene | None = None,
                    supersample: int = 4, seed: int = 0) -> RenderedSequence:
    """Render ``n_frames`` consecutive frames of the drive."""
    scene = scene or DrivingScene(seed=seed)
    K = intrinsics_for(hw, fov_w_deg)
    poses = make_trajectory(n_frames, step=step, start_z=start_z)
    imgs, depths = zip(*(scene.render(P, K, hw, supersample) for P in poses))
    return RenderedSequence(np.stack(imgs), np.stack(depths), poses, np.repeat(K[None], n_frames, 0))


def brightness_contrast(images: np.ndarray, contrast: float = 0.6, brightness: float = 0.25) -> np.ndarray:
    """A photometric domain shift: ``clip(contrast * (I - 0.5) + 0.5 + brightness, 0, 1)``."""
    return np.clip(contrast * (images - 0.5) + 0.5 + brightness, 0.0, 1.0).astype(images.dtype)


def write_images(images: np.ndarray, directory: str, prefix: str = "frame", ext: str = "png") -> list[str]:
    """Write (N,3,H,W) images in [0,1] as 8-bit files; returns the paths in order."""
    os.makedirs(directory, exist_ok=True)
    paths = []
    for i, img in enumerate(images):
        arr = (np.clip(img.transpose(1, 2, 0), 0, 1) * 255 + 0.5).astype(np.uint8)
        path = os.path.join(directory, f"{prefix}_{i:06d}.{ext}")
        try:
            from PIL import Image
            Image.fromarray(arr).save(path)
        except ImportError:  # pragma: no cover - PIL is normally present
            import skimage.io
            skimage.io.imsave(path, arr, check_contrast=False)
        paths.append(path)
    return paths
