"""Differentiable decoding of a model's output into what the TTA losses need (:class:`DecodedOutputs`).

VGGT's ``pose_enc`` is decoded by the shared :mod:`chunk_adapters.core.pose_encoding`, with
TTA's gradient-safety rules around it (FoV clamp, quaternion norm bound); other output
formats plug in as ``adapter(outputs, image_hw) -> DecodedOutputs``.  Shapes, frames and the
pixel convention (centres at j + 0.5): docs/tta.md, "Decoding".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import torch

from chunk_adapters.core import pose_encoding

__all__ = [
    "FOV_MIN",
    "FOV_MAX",
    "QUAT_MIN_SQ_NORM",
    "DecodedOutputs",
    "OutputAdapter",
    "quat_to_mat",
    "mat_to_quat",
    "pose_encoding_to_extri_intri",
    "extri_intri_to_pose_encoding",
    "invert_rigid",
    "to_homogeneous",
    "decode_vggt_outputs",
    "matrix_output_adapter",
    "unproject_depth",
]


#: FoV range (radians) the decoder clamps to: 0.57 deg to 179.4 deg.  Outside it the
#: focal length is infinite or negative; inside it every value is finite.
FOV_MIN = 1e-2
FOV_MAX = math.pi - 1e-2


@dataclass
class DecodedOutputs:
    """A batch of per-frame predictions in the shapes the losses use.

    Attributes:
        depth: (B,S,H,W) z-depth in the camera frame.
        cam_from_world: (B,S,4,4) world-to-camera extrinsics (OpenCV axes).
        world_from_cam: (B,S,4,4) camera-to-world poses; translation = camera centre.
        intrinsics: (B,S,3,3) pinhole matrices in pixels of the H x W maps.
        depth_conf: optional (B,S,H,W) confidence of ``depth`` (larger is better).
        world_points: optional (B,S,H,W,3) points in the world frame.
        world_points_conf: optional (B,S,H,W) confidence of ``world_points``.
    """

    depth: torch.Tensor
    cam_from_world: torch.Tensor
    world_from_cam: torch.Tensor
    intrinsics: torch.Tensor
    depth_conf: torch.Tensor | None = None
    world_points: torch.Tensor | None = None
    world_points_conf: torch.Tensor | None = None

    @property
    def image_hw(self) -> tuple[int, int]:
        return int(self.depth.shape[-2]), int(self.depth.shape[-1])

    @property
    def camera_centers(self) -> torch.Tensor:
        """(B,S,3) camera centres in the world frame."""
        return self.world_from_cam[..., :3, 3]

    def float(self) -> "DecodedOutputs":
        """A copy with every tensor in float32 (losses are computed in float32)."""
        def f(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.float()
        return DecodedOutputs(f(self.depth), f(self.cam_from_world), f(self.world_from_cam),
                              f(self.intrinsics), f(self.depth_conf), f(self.world_points),
                              f(self.world_points_conf))

    def tensors(self) -> list[torch.Tensor]:
        return [t for t in (self.depth, self.cam_from_world, self.world_from_cam, self.intrinsics,
                            self.depth_conf, self.world_points, self.world_points_conf) if t is not None]


OutputAdapter = Callable[[Any, tuple[int, int]], DecodedOutputs]
"""``adapter(model_outputs, image_hw) -> DecodedOutputs``; image_hw = the input (H, W)."""


# ----------------------------------------------------------------------------- rotations
#: Lower bound of a quaternion's squared norm in :func:`quat_to_mat`: a zero quaternion
#: (an untrained camera head can output one) gives the identity, not NaN.
QUAT_MIN_SQ_NORM = 1e-12


def quat_to_mat(quat: torch.Tensor, eps: float = QUAT_MIN_SQ_NORM) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4), (x, y, z, w), scalar last, as VGGT;
    differentiable.  A quaternion need not be unit length; its squared norm is bounded below by ``eps``."""
    return pose_encoding.quat_to_mat(quat, min_sq_norm=eps)


def mat_to_quat(mat: torch.Tensor) -> torch.Tensor:
    """Quaternions (..., 4), (x, y, z, w) with w >= 0, from rotation matrices (..., 3, 3)."""
    return pose_encoding.mat_to_quat(mat)


def to_homogeneous(extri: torch.Tensor) -> torch.Tensor:
    """(..., 3, 4) [R|t] -> (..., 4, 4) with last row [0, 0, 0, 1]."""
    bottom = torch.zeros(extri.shape[:-2] + (1, 4), dtype=extri.dtype, device=extri.device)
    bottom[..., 0, 3] = 1
    return torch.cat((extri, bottom), dim=-2)


def invert_rigid(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms (..., 4, 4) using R^T (differentiable, exact for rotations)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    return to_homogeneous(torch.cat((Rt, -Rt @ t), dim=-1))


# ---------------------------------------------------------------------- pose encoding
def pose_encoding_to_extri_intri(pose_enc: torch.Tensor, image_hw: tuple[int, int]
                                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Decode VGGT's 'absT_quaR_FoV' encoding differentiably, FoV clamped first.

    :param pose_enc: (..., 9) = T (3), quaternion xyzw (4), fov_h, fov_w (radians).
    :param image_hw: (H, W) of the maps the intrinsics refer to.
    :return: world-to-camera extrinsics (..., 3, 4) and intrinsics (..., 3, 3) with
        fy = (H/2) / tan(fov_h/2), fx = (W/2) / tan(fov_w/2), principal point (W/2, H/2)
        (:func:`chunk_adapters.core.pose_encoding.pose_encoding_to_extri_intri`); each FoV
        is first clamped to [:data:`FOV_MIN`, :data:`FOV_MAX`] (a NaN stays NaN).
    """
    # VGGT's FoV activation is a ReLU: a FoV of exactly 0 (common in an untrained or
    # drifting model) gives an infinite focal length, and tan's infinite derivative there
    # turns every zero upstream gradient into NaN.  Clamping *before* tan keeps the focal
    # length finite and gives a zero (finite) gradient outside the range.
    safe = torch.cat((pose_enc[..., :7], pose_enc[..., 7:9].clamp(FOV_MIN, FOV_MAX)), dim=-1)
    return pose_encoding.pose_encoding_to_extri_intri(safe, image_hw, min_sq_norm=QUAT_MIN_SQ_NORM)


def extri_intri_to_pose_encoding(extri: torch.Tensor, intri: torch.Tensor, image_hw: tuple[int, int]
                                 ) -> torch.Tensor:
    """Inverse of :func:`pose_encoding_to_extri_intri` (for targets and tests).

    :param extri: (..., 3, 4) or (..., 4, 4) world-to-camera.
    :param intri: (..., 3, 3).
    :return: (..., 9).
    """
    return pose_encoding.extri_intri_to_pose_encoding(extri, intri, image_hw)


# --------------------------------------------------------------------------- adapters
def _with_batch(t: torch.Tensor | None, ndim: int) -> torch.Tensor | None:
    """Add the batch axis to an unbatched tensor of ``ndim - 1`` dims."""
    if t is None:
        return None
    return t[None] if t.dim() == ndim - 1 else t


def decode_vggt_outputs(outputs: Mapping[str, Any], image_hw: tuple[int, int] | None = None) -> DecodedOutputs:
    """Decode VGGT's output dict (see the module docstring for shapes).

    :param outputs: must hold ``pose_enc`` and ``depth``; ``depth_conf``, ``world_points``
        and ``world_points_conf`` are used when present.  Unbatched tensors (no B axis,
        as VGGT-Long saves them after squeezing) are accepted too.
    :param image_hw: (H, W) of the input images, part of the output-adapter signature.
        The intrinsics are always built for the depth map's own size (VGGT predicts depth
        at input resolution, so the two agree).
    """
    if "pose_enc" not in outputs or "depth" not in outputs:
        missing = [k for k in ("pose_enc", "depth") if k not in outputs]
        raise KeyError(f"VGGT outputs lack {missing}; keys present: {sorted(outputs)}; "
                       "pass an output_adapter for other models")
    pose_enc = _with_batch(outputs["pose_enc"], 3)
    depth = outputs["depth"]
    if depth.dim() in (4, 5) and depth.shape[-1] == 1:
        depth = depth[..., 0]
    depth = _with_batch(depth, 4)
    # Intrinsics refer to the maps the losses warp; the FoV encoding is resolution-free,
    # so the depth map's own size is the right one even if image_hw differs.
    hw = (int(depth.shape[-2]), int(depth.shape[-1]))
    extri, K = pose_encoding_to_extri_intri(pose_enc, hw)
    cam_from_world = to_homogeneous(extri)
    world_from_cam = invert_rigid(cam_from_world)
    wp = _with_batch(outputs.get("world_points"), 5)
    return DecodedOutputs(
        depth=depth,
        cam_from_world=cam_from_world,
        world_from_cam=world_from_cam,
        intrinsics=K,
        depth_conf=_with_batch(outputs.get("depth_conf"), 4),
        world_points=wp,
        world_points_conf=_with_batch(outputs.get("world_points_conf"), 4),
    )


def matrix_output_adapter(extrinsic_key: str = "extrinsic", intrinsic_key: str = "intrinsic",
                          depth_key: str = "depth", camera_to_world: bool = False,
                          points_key: str | None = "world_points", points_conf_key: str | None = "world_points_conf",
                          depth_conf_key: str | None = "depth_conf") -> OutputAdapter:
    """An output adapter for models that return pose matrices instead of ``pose_enc``.

    :param extrinsic_key: key of (B,S,3,4) or (B,S,4,4) poses.
    :param camera_to_world: True when those poses map camera to world (VGGT-Long's saved
        'extrinsic'), False for world-to-camera.
    :return: ``adapter(outputs, image_hw) -> DecodedOutputs``.
    """
    def adapter(outputs: Mapping[str, Any], image_hw: tuple[int, int] | None = None) -> DecodedOutputs:
        E = outputs[extrinsic_key]
        E = E if E.shape[-2] == 4 else to_homogeneous(E)
        E = _with_batch(E, 4)
        depth = outputs[depth_key]
        if depth.dim() in (4, 5) and depth.shape[-1] == 1:
            depth = depth[..., 0]
        depth = _with_batch(depth, 4)
        cw = invert_rigid(E) if camera_to_world else E
        wc = E if camera_to_world else invert_rigid(E)

        def get(key: str | None, ndim: int) -> torch.Tensor | None:
            return None if key is None or key not in outputs else _with_batch(outputs[key], ndim)

        return DecodedOutputs(depth=depth, cam_from_world=cw, world_from_cam=wc,
                              intrinsics=_with_batch(outputs[intrinsic_key], 4),
                              depth_conf=get(depth_conf_key, 4), world_points=get(points_key, 5),
                              world_points_conf=get(points_conf_key, 4))

    return adapter


def pixel_rays(K: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """Camera-frame rays K^-1 [u, v, 1] through pixel centres (u = j + 0.5, v = i + 0.5).

    :param K: (..., 3, 3).
    :return: (..., H, W, 3) with z = 1.
    """
    H, W = image_hw
    v, u = torch.meshgrid(torch.arange(H, dtype=K.dtype, device=K.device) + 0.5,
                          torch.arange(W, dtype=K.dtype, device=K.device) + 0.5, indexing="ij")
    fx, fy = K[..., 0, 0, None, None], K[..., 1, 1, None, None]
    cx, cy = K[..., 0, 2, None, None], K[..., 1, 2, None, None]
    x = (u - cx) / fx
    y = (v - cy) / fy
    return torch.stack((x, y, torch.ones_like(x)), dim=-1)


def unproject_depth(depth: torch.Tensor, K: torch.Tensor, world_from_cam: torch.Tensor | None = None
                    ) -> torch.Tensor:
    """3-D points from z-depth.

    :param depth: (..., H, W).
    :param K: (..., 3, 3).
    :param world_from_cam: optional (..., 4, 4) camera-to-world; when given the points are
        returned in the world frame, else in the camera frame.
    :return: (..., H, W, 3).
    """
    pts = pixel_rays(K, depth.shape[-2:]) * depth[..., None]
    if world_from_cam is None:
        return pts
    R = world_from_cam[..., None, None, :3, :3]
    t = world_from_cam[..., None, None, :3, 3]
    return (R @ pts[..., None])[..., 0] + t
