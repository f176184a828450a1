"""The one data model of a chunk: :class:`ChunkPrediction` (its overlap with another chunk:
:mod:`chunk_adapters.core.overlap`).

Frames and units
----------------
Everything in a :class:`ChunkPrediction` is expressed in the chunk's own coordinate
frame (VGGT puts the chunk's first camera at the origin) and in *chunk units*: each chunk
has its own unknown scale.  ``cam_to_world`` maps camera coordinates to that chunk frame.

Array shapes: F frames, H x W pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from chunk_adapters.core.pixel_kernels import float32_signs

__all__ = [
    "ChunkValidationError",
    "ChunkPrediction",
    "all_finite",
    "distinct_view",
    "finite_ratio",
    "finite_points",
    "is_absent",
]


class ChunkValidationError(ValueError):
    """A chunk's arrays are malformed; the message names the field and the value."""


def distinct_view(a: np.ndarray) -> np.ndarray:
    """``a`` without its broadcast axes (stride 0: every index holds the same values), which
    have length 1 in the view; the same set of values, each stored entry once."""
    a = np.asarray(a)
    if a.ndim == 0 or all(st != 0 for st in a.strides):
        return a
    return a[tuple(slice(0, 1) if st == 0 else slice(None) for st in a.strides)]


def all_finite(a: np.ndarray) -> bool:
    """Whether every entry of ``a`` is finite (True for an empty or integer array).

    One pass: a NaN or an infinity makes the sum non-finite, so a finite sum proves every
    entry finite; only a non-finite sum (a NaN/inf, or an overflow) looks at each entry.
    A broadcast array is checked on its stored entries only (:func:`distinct_view`)."""
    a = distinct_view(a)
    if a.size == 0 or a.dtype.kind not in "fc":
        return True
    with np.errstate(all="ignore"):
        if np.isfinite(np.sum(a)):
            return True
    return bool(np.isfinite(a).all())


def finite_ratio(a: np.ndarray) -> float:
    """Fraction of finite entries of ``a`` (1.0 for an empty array)."""
    a = np.asarray(a)
    if all_finite(a):
        return 1.0
    return float(np.isfinite(a).mean())


def finite_points(points: np.ndarray) -> np.ndarray:
    """(...,) mask of finite (..., 3) points; the sum of the coordinates is finite exactly
    when all three are, and is much faster than ``isfinite(...).all(-1)`` on a last axis of 3."""
    p = np.asarray(points)
    with np.errstate(invalid="ignore", over="ignore"):  # inf + -inf, huge + huge: not finite, no warning
        return np.isfinite(p[..., 0] + p[..., 1] + p[..., 2])


def is_absent(value: Any) -> bool:
    """True for a chunk-dict entry that holds nothing: None, or the 0-d object array
    ``np.squeeze(None)`` that VGGT-Long stores as ``depth`` when its backbone (Pi3) has none."""
    if value is None:
        return True
    return isinstance(value, np.ndarray) and value.dtype == object and value.shape == () and value.item() is None


def _optional(data: Mapping[str, Any], key: str) -> np.ndarray | None:
    """``data[key]`` as an array, or None where the entry is missing or :func:`is_absent`."""
    value = data.get(key)
    return None if is_absent(value) else np.asarray(value)


def _as_float_array(name: str, value: Any) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype == object:
        raise ChunkValidationError(f"{name}: expected a numeric array, got dtype object")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ChunkValidationError(f"{name}: expected a float array, got dtype {arr.dtype}")
    return arr


def _check_shape(name: str, arr: np.ndarray, expected: Sequence[int | None]) -> None:
    shape_txt = "(" + ",".join("*" if e is None else str(e) for e in expected) + ")"
    if arr.ndim != len(expected) or any(e is not None and d != e for d, e in zip(arr.shape, expected)):
        raise ChunkValidationError(f"{name}: expected shape {shape_txt}, got {tuple(arr.shape)}")


@dataclass
class ChunkPrediction:
    """One chunk's model output in the chunk's own frame.

    Attributes:
        world_points: (F,H,W,3) float32 points, chunk frame, chunk units.
        conf: (F,H,W) float32 confidence of ``world_points`` (VGGT: >= 1, larger is better).
        cam_to_world: (F,4,4) float64 camera-to-chunk-frame poses.
        frame_indices: (F,) int64 global frame numbers of the chunk's frames.
        intrinsics: optional (F,3,3) pinhole matrices in pixels of the H x W maps.
        depth: optional (F,H,W) depth along the camera z axis, chunk units.
        depth_conf: optional (F,H,W) confidence of ``depth``.
        images: optional (F,3,H,W) RGB in [0,1].
        mask: optional (F,H,W) bool, True where a pixel is usable.
    """

    world_points: np.ndarray
    conf: np.ndarray
    cam_to_world: np.ndarray
    frame_indices: np.ndarray
    intrinsics: np.ndarray | None = None
    depth: np.ndarray | None = None
    depth_conf: np.ndarray | None = None
    images: np.ndarray | None = None
    mask: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.world_points.shape[0])

    @property
    def image_shape(self) -> tuple[int, int]:
        return int(self.world_points.shape[1]), int(self.world_points.shape[2])

    @property
    def camera_centers(self) -> np.ndarray:
        """(F,3) camera centres in the chunk frame."""
        return self.cam_to_world[:, :3, 3]

    # ------------------------------------------------------------------ validation
    def _structure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Shape and dtype checks; the (points, conf (F,H,W), poses) arrays."""
        pts = _as_float_array("world_points", self.world_points)
        if pts.ndim != 4 or pts.shape[-1] != 3:
            raise ChunkValidationError(f"world_points: expected shape (F,H,W,3), got {tuple(pts.shape)}")
        F, H, W, _ = pts.shape
        if F == 0:
            raise ChunkValidationError("world_points: the chunk is empty (0 frames)")
        if H == 0 or W == 0:
            raise ChunkValidationError(f"world_points: empty image size {H}x{W}")
        conf = _as_float_array("conf", self.conf)
        if conf.ndim == 4 and conf.shape[-1] == 1:
            conf = conf[..., 0]
        _check_shape("conf", conf, (F, H, W))
        poses = _as_float_array("cam_to_world", self.cam_to_world)
        _check_shape("cam_to_world", poses, (F, 4, 4))
        idx = np.asarray(self.frame_indices)
        if idx.shape != (F,):
            raise ChunkValidationError(f"frame_indices: expected shape ({F},), got {tuple(idx.shape)}")
        for name, arr, shape in (
            ("intrinsics", self.intrinsics, (F, 3, 3)),
            ("depth", self.depth, (F, H, W)),
            ("depth_conf", self.depth_conf, (F, H, W)),
            ("images", self.images, (F, 3, H, W)),
            ("mask", self.mask, (F, H, W)),
        ):
            if arr is not None:
                a = np.asarray(arr)
                if name == "depth" and a.ndim == 4 and a.shape[-1] == 1:
                    a = a[..., 0]
                _check_shape(name, a, shape)
        return pts, conf, poses

    def validate_structure(self) -> "ChunkPrediction":
        """Shapes and dtypes only (NaN/inf, confidences and poses are not looked at); ``self``.

        Raises:
            ChunkValidationError: naming the field, the expected and the actual shape/dtype.
        """
        self._structure()
        return self

    @staticmethod
    def _values_plainly_valid(pts: np.ndarray, conf: np.ndarray, require_usable: bool) -> bool:
        """The usual chunk in one compiled pass per array
        (:func:`~chunk_adapters.core.pixel_kernels.float32_signs`): every point and confidence
        finite, no confidence negative and (``require_usable``) one positive.  False when that
        is not so or cannot be told that way: :meth:`_check_values` then checks (and names
        what is wrong)."""
        p, c = float32_signs(pts), float32_signs(conf)
        if p is None or c is None:
            return False
        return p[0] and c[0] and c[1] and (c[2] or not require_usable or conf.size == 0)

    @staticmethod
    def _check_values(pts: np.ndarray, conf: np.ndarray, max_nonfinite_ratio: float, require_usable: bool) -> None:
        """The value checks of :meth:`validate` on points and confidences, with numpy."""
        if require_usable:
            bad = 1.0 - finite_ratio(pts)
            if bad > max_nonfinite_ratio:
                raise ChunkValidationError(
                    f"world_points: {bad:.1%} of values are NaN/inf (limit {max_nonfinite_ratio:.0%})"
                )
            bad_c = 1.0 - finite_ratio(conf)
            if bad_c > max_nonfinite_ratio:
                raise ChunkValidationError(
                    f"conf: {bad_c:.1%} of values are NaN/inf (limit {max_nonfinite_ratio:.0%})")
        conf_finite = all_finite(conf)       # the usual case: min and max answer both checks below
        if not (conf_finite and (conf.size == 0 or distinct_view(conf).min() >= 0)):
            with np.errstate(invalid="ignore"):
                neg = conf < 0
            n_neg = int(np.count_nonzero(neg))
            if n_neg:
                raise ChunkValidationError(
                    f"conf: {n_neg} of {conf.size} values are negative (min {float(np.min(conf[neg])):.6g}); "
                    f"confidences must be >= 0 (VGGT's are >= 1)"
                )
        if require_usable:
            finite_c = distinct_view(conf) if conf_finite else conf[np.isfinite(conf)]
            if finite_c.size and not finite_c.max() > 0:
                raise ChunkValidationError(
                    f"conf: no pixel has a positive confidence (all {finite_c.size} finite values are 0)")

    def validate(self, max_nonfinite_ratio: float = 0.5, check_rigid: bool = True,
                 require_usable: bool = True) -> "ChunkPrediction":
        """Check shapes, dtypes, finiteness, confidences and pose rigidity; return ``self``.

        :param max_nonfinite_ratio: largest tolerated fraction of NaN/inf values in
            ``world_points`` and in ``conf``.
        :param check_rigid: camera rotations must be orthonormal with det +1 (1e-3) and
            the last row [0, 0, 0, 1].
        :param require_usable: False accepts a chunk without a usable pixel (any NaN/inf
            ratio, every confidence 0): its pairs then fall back.  Camera poses must still
            be finite and confidences non-negative.

        Raises:
            ChunkValidationError: naming the field, the expected and the actual value.
        """
        pts, conf, poses = self._structure()
        if not self._values_plainly_valid(pts, conf, require_usable):
            self._check_values(pts, conf, max_nonfinite_ratio, require_usable)
        finite_pose = np.isfinite(poses).all(axis=(1, 2))
        if not finite_pose.all():
            first = int(np.argmin(finite_pose))
            raise ChunkValidationError(
                f"cam_to_world[{first}]: contains NaN/inf ({int((~finite_pose).sum())} of {len(poses)} poses)")
        if check_rigid:
            Rs = poses[:, :3, :3].astype(np.float64)
            dets = np.linalg.det(Rs)
            orth = np.abs(np.einsum("fji,fjk->fik", Rs, Rs) - np.eye(3)).max(axis=(1, 2))
            worst = int(np.argmax(np.abs(dets - 1.0) + orth))
            if abs(dets[worst] - 1.0) > 1e-3 or orth[worst] > 1e-3:
                raise ChunkValidationError(
                    f"cam_to_world[{worst}]: rotation block is not rigid (det={dets[worst]:.6f}, "
                    f"max |R^T R - I|={orth[worst]:.2e})"
                )
            last = np.abs(poses[:, 3, :] - np.array([0, 0, 0, 1.0])).max(axis=1)
            if last.max() > 1e-6:
                k = int(np.argmax(last))
                raise ChunkValidationError(
                    f"cam_to_world[{k}]: last row is {poses[k, 3, :].tolist()}, expected [0, 0, 0, 1]")
        return self

    # --------------------------------------------------------------- conversions
    @classmethod
    def from_vggt_long(cls, data: Mapping[str, Any], frame_indices: Sequence[int] | None = None,
                       validate: bool = True) -> "ChunkPrediction":
        """From a VGGT-Long chunk dict (``chunk_{i}.npy``), whatever its backbone.

        VGGT-Long keeps ``extrinsic`` as camera-to-world (F,4,4).  Entries a backbone does not
        give are None or, for ``depth``, VGGT-Long's ``np.squeeze(None)`` (a 0-d object
        array): both are read as absent (Pi3: ``intrinsic``, ``depth``, ``depth_conf``;
        MapAnything: ``depth_conf``).  MapAnything's (F,H,W,1) ``mask`` loses its last axis.  A (F,3,4) ``extrinsic``
        is read as VGGT's raw world-to-camera output and inverted.  A mapping whose
        ``validated`` attribute is True (a chunk realign's scan has checked already) is not
        validated again: it raises its recorded ``unusable`` reason, if any.
        """
        for key in ("world_points", "world_points_conf", "extrinsic"):
            if key not in data:
                raise ChunkValidationError(f"chunk dict: missing key '{key}' (have {sorted(data)})")
        pts = np.asarray(data["world_points"])
        conf = np.asarray(data["world_points_conf"])
        if conf.ndim == 4 and conf.shape[-1] == 1:
            conf = conf[..., 0]
        ext = np.asarray(data["extrinsic"], dtype=np.float64)
        if ext.ndim == 3 and ext.shape[1:] == (3, 4):
            w2c = np.concatenate([ext, np.broadcast_to([[[0, 0, 0, 1.0]]], (ext.shape[0], 1, 4))], axis=1)
            ext = np.linalg.inv(w2c)
        F = pts.shape[0] if pts.ndim >= 1 else 0
        idx = np.arange(F) if frame_indices is None else np.asarray(frame_indices, dtype=np.int64)
        depth = _optional(data, "depth")
        if depth is not None and depth.ndim == 4 and depth.shape[-1] == 1:
            depth = depth[..., 0]
        mask = _optional(data, "mask")
        if mask is not None and mask.ndim == 4 and mask.shape[-1] == 1:
            mask = mask[..., 0]             # MapAnything's (F,H,W,1) validity mask
        chunk = cls(
            world_points=pts,
            conf=conf,
            cam_to_world=ext,
            frame_indices=idx,
            intrinsics=_optional(data, "intrinsic"),
            depth=depth,
            depth_conf=_optional(data, "depth_conf"),
            images=_optional(data, "images"),
            mask=mask,
        )
        if validate and getattr(data, "validated", False):
            if getattr(data, "unusable", None):
                raise ChunkValidationError(data.unusable)
            return chunk
        return chunk.validate() if validate else chunk

    def to_vggt_long(self) -> dict:
        """The VGGT-Long chunk dict (camera-to-world ``extrinsic``)."""
        return {
            "world_points": self.world_points.astype(np.float32, copy=False),
            "world_points_conf": self.conf.astype(np.float32, copy=False),
            "extrinsic": self.cam_to_world.astype(np.float64, copy=False),
            "intrinsic": self.intrinsics,
            "depth": self.depth,
            "depth_conf": self.depth_conf,
            "images": self.images,
            "mask": self.mask,
        }
