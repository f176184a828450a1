"""VGGT's camera encoding ``absT_quaR_FoV``, for numpy arrays and torch tensors alike.

``pose_enc`` (..., 9) = translation T (3) of the world-to-camera extrinsic [R|T], the
rotation R as a quaternion (x, y, z, w) with the scalar last (4), the vertical and the
horizontal field of view in radians (2).  One arithmetic serves both backends: numpy input
is computed in float64 (torch is never imported for it); a torch tensor stays in its own
dtype and device and keeps its autograd graph.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["quat_to_mat", "mat_to_quat", "pose_encoding_to_extri_intri", "extri_intri_to_pose_encoding"]


class _Ops:
    """The few operations whose names differ between numpy and torch."""

    def __init__(self, torch_module: Any = None) -> None:
        self.torch = torch_module
        self.xp = torch_module if torch_module is not None else np

    def cat(self, parts: list, axis: int) -> Any:
        return self.torch.cat(parts, dim=axis) if self.torch is not None else np.concatenate(parts, axis=axis)

    def take_along(self, a: Any, index: Any, axis: int) -> Any:
        if self.torch is not None:
            return self.torch.take_along_dim(a, index, dim=axis)
        return np.take_along_axis(a, index, axis=axis)

    def clamp_min(self, a: Any, low: float) -> Any:
        return self.torch.clamp_min(a, low) if self.torch is not None else np.maximum(a, low)


def _is_tensor(x: Any) -> bool:
    return type(x).__module__.split(".", 1)[0] == "torch"


def _inputs(*arrays: Any) -> tuple[_Ops, list[Any]]:
    """The backend of the first argument and every argument in it: a torch tensor keeps its
    dtype (others become tensors on its device); anything else becomes a float64 array."""
    if _is_tensor(arrays[0]):
        import torch

        first = arrays[0]
        rest = [a if _is_tensor(a) else torch.as_tensor(np.asarray(a), device=first.device) for a in arrays[1:]]
        return _Ops(torch), [first, *rest]
    return _Ops(), [np.asarray(a, dtype=np.float64) for a in arrays]


def _check_shape(name: str, x: Any, trailing: tuple[tuple[int, ...], ...]) -> None:
    shape = tuple(x.shape)
    if not any(len(shape) >= len(t) and shape[len(shape) - len(t):] == t for t in trailing):
        want = " or ".join("(..., " + ", ".join(map(str, t)) + ")" for t in trailing)
        raise ValueError(f"{name}: expected shape {want}, got {shape}")


def _image_hw(image_hw: Any) -> tuple[float, float]:
    try:
        H, W = (float(v) for v in image_hw)
    except (TypeError, ValueError):
        raise ValueError(f"image_hw: expected (H, W) in pixels, got {image_hw!r}") from None
    if not (H > 0 and W > 0):
        raise ValueError(f"image_hw: H and W must be positive, got {image_hw!r}")
    return H, W


def quat_to_mat(quat: Any, min_sq_norm: float = 0.0) -> Any:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4), (x, y, z, w), scalar last.

    The formula divides by the squared norm, so any non-zero quaternion gives an exact
    rotation.  ``min_sq_norm`` > 0 bounds that divisor from below (a zero quaternion then
    gives the identity instead of NaN).
    """
    ops, (q,) = _inputs(quat)
    _check_shape("quaternion", q, ((4,),))
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    sq = (q * q).sum(-1)
    two_s = 2.0 / (ops.clamp_min(sq, min_sq_norm) if min_sq_norm > 0 else sq)
    m = ops.xp.stack([
        1 - two_s * (y * y + z * z), two_s * (x * y - z * w), two_s * (x * z + y * w),
        two_s * (x * y + z * w), 1 - two_s * (x * x + z * z), two_s * (y * z - x * w),
        two_s * (x * z - y * w), two_s * (y * z + x * w), 1 - two_s * (x * x + y * y),
    ], -1)
    return m.reshape(tuple(q.shape[:-1]) + (3, 3))


def mat_to_quat(rotation: Any) -> Any:
    """Unit quaternions (..., 4), (x, y, z, w) with w >= 0, from rotations (..., 3, 3).

    Shepperd's method: four candidate solutions, the best conditioned one per matrix.
    """
    ops, (R,) = _inputs(rotation)
    _check_shape("rotation", R, ((3, 3),))
    xp = ops.xp
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    q = xp.stack([
        xp.stack([1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0],
                  R[..., 2, 1] - R[..., 1, 2]], -1),
        xp.stack([R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1],
                  R[..., 0, 2] - R[..., 2, 0]], -1),
        xp.stack([R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22,
                  R[..., 1, 0] - R[..., 0, 1]], -1),
        xp.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1],
                  1 + m00 + m11 + m22], -1),
    ], -2)                                                                 # (..., 4 candidates, 4)
    best = xp.stack([m00 - m11 - m22, -m00 + m11 - m22, -m00 - m11 + m22, m00 + m11 + m22], -1).argmax(-1)
    out = ops.take_along(q, best[..., None, None], -2)[..., 0, :]
    out = out / xp.sqrt((out * out).sum(-1))[..., None]
    return xp.where(out[..., 3:] < 0, -out, out)


def pose_encoding_to_extri_intri(pose_encoding: Any, image_hw: Any, min_sq_norm: float = 0.0) -> tuple[Any, Any]:
    """Decode ``absT_quaR_FoV``: world-to-camera extrinsics (..., 3, 4) and intrinsics (..., 3, 3).

    :param pose_encoding: (..., 9) = T (3), quaternion xyzw (4), fov_h, fov_w (radians).
    :param image_hw: (H, W) in pixels of the maps the intrinsics refer to.
    :param min_sq_norm: passed to :func:`quat_to_mat`.
    :return: ``fy = (H/2) / tan(fov_h/2)``, ``fx = (W/2) / tan(fov_w/2)``, principal point
        (W/2, H/2).  The FoV is used as given (a FoV of 0 gives an infinite focal length).
    """
    ops, (enc,) = _inputs(pose_encoding)
    _check_shape("pose_encoding", enc, ((9,),))
    H, W = _image_hw(image_hw)
    xp = ops.xp
    R = quat_to_mat(enc[..., 3:7], min_sq_norm=min_sq_norm)
    fy = (H / 2.0) / xp.tan(enc[..., 7] / 2.0)
    fx = (W / 2.0) / xp.tan(enc[..., 8] / 2.0)
    zeros, ones = xp.zeros_like(fx), xp.ones_like(fx)
    K = xp.stack([fx, zeros, zeros + W / 2.0,
                  zeros, fy, zeros + H / 2.0,
                  zeros, zeros, ones], -1).reshape(tuple(fx.shape) + (3, 3))
    return ops.cat([R, enc[..., :3, None]], -1), K


def extri_intri_to_pose_encoding(extrinsics: Any, intrinsics: Any, image_hw: Any) -> Any:
    """Encode world-to-camera extrinsics and intrinsics as ``absT_quaR_FoV`` (..., 9).

    :param extrinsics: (..., 3, 4) or (..., 4, 4) world-to-camera ``[R | T]``.
    :param intrinsics: (..., 3, 3); only the focal lengths enter: ``fov = 2 atan(size / 2 / f)``.
    :param image_hw: (H, W) in pixels.
    """
    ops, (E, K) = _inputs(extrinsics, intrinsics)
    _check_shape("extrinsics", E, ((3, 4), (4, 4)))
    _check_shape("intrinsics", K, ((3, 3),))
    H, W = _image_hw(image_hw)
    xp = ops.xp
    fov_h = 2.0 * xp.arctan((H / 2.0) / K[..., 1, 1])
    fov_w = 2.0 * xp.arctan((W / 2.0) / K[..., 0, 0])
    return ops.cat([E[..., :3, 3], mat_to_quat(E[..., :3, :3]), fov_h[..., None], fov_w[..., None]], -1)
