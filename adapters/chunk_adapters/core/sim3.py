"""Similarity transforms in 3D: ``x -> s R x + t``.

Conventions used everywhere in this distribution:

* A ``Sim3`` that *aligns chunk b into chunk a* maps points expressed in chunk b's
  coordinates to chunk a's coordinates.
* Camera poses are camera-to-world 4x4 matrices unless a name says ``w2c``.
  Applying a Sim(3) ``S`` to a camera-to-world pose ``T`` gives ``S @ T`` with the
  scale removed from the rotation block, so the result is again a rigid pose whose
  centre is ``S(centre)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

__all__ = ["Sim3", "umeyama", "accumulate", "is_rotation", "sim3_from_poses"]


def is_rotation(R: np.ndarray, atol: float = 1e-5) -> bool:
    """True when ``R`` (3,3) is orthonormal with determinant +1 within ``atol``."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(np.allclose(R.T @ R, np.eye(3), atol=atol) and abs(np.linalg.det(R) - 1.0) < atol)


@dataclass(frozen=True)
class Sim3:
    """A similarity transform ``x -> s R x + t``.

    Attributes:
        s: scale (> 0, unitless ratio between the two frames' units).
        R: (3,3) rotation matrix.
        t: (3,) translation, in the *target* frame's units.
    """

    s: float = 1.0
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        s = float(self.s)
        R = np.array(self.R, dtype=np.float64).reshape(3, 3)
        t = np.array(self.t, dtype=np.float64).reshape(3)
        if not np.isfinite(s) or s <= 0.0:
            raise ValueError(f"Sim3.s must be a finite positive scale, got {self.s!r}")
        if not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
            raise ValueError("Sim3.R and Sim3.t must be finite")
        object.__setattr__(self, "s", s)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    # ----------------------------------------------------------------- construction
    @classmethod
    def identity(cls) -> "Sim3":
        return cls()

    @classmethod
    def from_matrix(cls, M: np.ndarray) -> "Sim3":
        """From a 4x4 matrix ``[[sR, t], [0, 1]]``; the scale is the cube root of det(sR)."""
        M = np.asarray(M, dtype=np.float64)
        if M.shape != (4, 4):
            raise ValueError(f"Sim3.from_matrix expects a (4,4) matrix, got shape {M.shape}")
        A = M[:3, :3]
        det = np.linalg.det(A)
        if not np.isfinite(det) or det <= 0:
            raise ValueError(f"Sim3.from_matrix: the 3x3 block has determinant {det}, not a similarity")
        s = float(np.cbrt(det))
        return cls(s, A / s, M[:3, 3])

    @classmethod
    def from_tuple(cls, srt: Sequence) -> "Sim3":
        """From a host tuple ``(s, R, t)`` as VGGT-Long and SwiftVGGT keep them."""
        s, R, t = srt
        return cls(float(np.asarray(s).reshape(-1)[0]), R, t)

    def as_tuple(self) -> tuple[float, np.ndarray, np.ndarray]:
        """``(s, R, t)`` in the hosts' tuple layout (s a Python float)."""
        return self.s, self.R.copy(), self.t.copy()

    # ------------------------------------------------------------------- algebra
    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix ``[[sR, t], [0, 1]]``."""
        M = np.eye(4)
        M[:3, :3] = self.s * self.R
        M[:3, 3] = self.t
        return M

    def compose(self, other: "Sim3") -> "Sim3":
        """``self ∘ other``: apply ``other`` first, then ``self``."""
        return Sim3(self.s * other.s, self.R @ other.R, self.s * (self.R @ other.t) + self.t)

    __matmul__ = compose

    def inverse(self) -> "Sim3":
        Rt = self.R.T
        return Sim3(1.0 / self.s, Rt, -(Rt @ self.t) / self.s)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points of shape (..., 3); keeps the input dtype for float arrays."""
        P = np.asarray(points)
        if P.shape[-1] != 3:
            raise ValueError(f"Sim3.apply expects (..., 3) points, got shape {P.shape}")
        dtype = P.dtype if np.issubdtype(P.dtype, np.floating) else np.float64
        A = (self.s * self.R).astype(dtype)
        return (P @ A.T + self.t.astype(dtype)).astype(dtype, copy=False)

    def apply_to_poses(self, cam_to_world: np.ndarray) -> np.ndarray:
        """Map camera-to-world poses (..., 4, 4) through this transform.

        The camera centre c goes to ``s R c + t`` and the orientation to ``R R_c``;
        the result is rigid (no scale in the rotation block).
        """
        T = np.asarray(cam_to_world, dtype=np.float64)
        if T.shape[-2:] != (4, 4):
            raise ValueError(f"apply_to_poses expects (..., 4, 4) poses, got shape {T.shape}")
        out = np.array(T, copy=True)
        out[..., :3, :3] = self.R @ T[..., :3, :3]
        out[..., :3, 3] = T[..., :3, 3] @ (self.s * self.R).T + self.t
        return out

    def is_se3(self, atol: float = 1e-9) -> bool:
        """True when the scale is 1 within ``atol``."""
        return abs(self.s - 1.0) <= atol

    def allclose(self, other: "Sim3", atol: float = 1e-9) -> bool:
        return bool(
            abs(self.s - other.s) <= atol
            and np.allclose(self.R, other.R, atol=atol)
            and np.allclose(self.t, other.t, atol=atol)
        )

    def is_finite(self) -> bool:
        return bool(np.isfinite(self.s) and np.all(np.isfinite(self.R)) and np.all(np.isfinite(self.t)))

    def __repr__(self) -> str:
        return f"Sim3(s={self.s:.6g}, t={np.array2string(self.t, precision=4)})"


def accumulate(relative: Iterable[Sim3]) -> list[Sim3]:
    """Chain relative transforms ``T_{k->k-1}`` into absolute ``T_{k->0}`` for k = 1..n.

    ``relative[i]`` maps chunk i+1 into chunk i (the hosts' ``sim3_list`` order); the
    result's entry i maps chunk i+1 into chunk 0.  Cumulative scale of chunk k is the
    product of the first k relative scales.
    """
    out: list[Sim3] = []
    acc = Sim3()
    for rel in relative:
        acc = acc.compose(rel)
        out.append(acc)
    return out



def accumulate_sim3_transforms(transforms: Iterable[Sequence]) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """Both hosts' ``accumulate_sim3_transforms`` on ``(s, R, t)`` tuples: :func:`accumulate`.

    Entry i of ``transforms`` maps chunk i+1 into chunk i; entry i of the result maps chunk
    i+1 into chunk 0 (``s = s_0...s_i``, ``R = R_0...R_i``, ``t = s_prev R_prev t_i + t_prev``).
    """
    return [T.as_tuple() for T in accumulate(Sim3.from_tuple(srt) for srt in transforms)]

def umeyama(
    src: np.ndarray,
    dst: np.ndarray,
    weights: np.ndarray | None = None,
    with_scale: bool = True,
) -> Sim3:
    """Weighted least-squares similarity (Umeyama 1991) mapping ``src`` onto ``dst``.

    Minimises ``sum_i w_i |dst_i - (s R src_i + t)|^2``.

    Args:
        src: (N,3) source points.
        dst: (N,3) target points (same units as the returned ``t``).
        weights: (N,) non-negative weights, or None for uniform.
        with_scale: False fixes s = 1 (an SE(3) fit).

    Raises:
        ValueError: on mismatched shapes, fewer than 3 points, or zero total weight.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"umeyama expects two (N,3) arrays of equal shape, got {src.shape} and {dst.shape}")
    if src.shape[0] < 3:
        raise ValueError(f"umeyama needs at least 3 correspondences, got {src.shape[0]}")
    w = np.ones(src.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape[0] != src.shape[0]:
        raise ValueError(f"umeyama: weights has {w.shape[0]} entries for {src.shape[0]} points")
    W = float(w.sum())
    if not np.isfinite(W) or W <= 1e-12:
        raise ValueError("umeyama: total weight is zero or not finite")
    return _umeyama_from_moments(*_weighted_moments(src, dst, w / W), with_scale=with_scale)


def _weighted_moments(src: np.ndarray, dst: np.ndarray, wn: np.ndarray):
    """First and second weighted moments with normalised weights ``wn`` (sum 1)."""
    mu_s = wn @ src
    mu_d = wn @ dst
    # Cross-covariance and source variance from raw moments: one pass, no centred copies.
    cov = (dst * wn[:, None]).T @ src - np.outer(mu_d, mu_s)
    var_s = float(wn @ np.einsum("ij,ij->i", src, src) - mu_s @ mu_s)
    return mu_s, mu_d, cov, var_s


def _umeyama_from_moments(mu_s, mu_d, cov, var_s, with_scale: bool = True) -> Sim3:
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    if with_scale:
        if var_s <= 1e-18:
            raise ValueError("umeyama: source points are degenerate (zero variance)")
        s = float((D * S).sum() / var_s)
        if s <= 0:
            raise ValueError(f"umeyama: non-positive scale {s}")
    else:
        s = 1.0
    t = mu_d - s * (R @ mu_s)
    return Sim3(s, R, t)


def sim3_from_poses(src_cam_to_world: np.ndarray, dst_cam_to_world: np.ndarray, with_scale: bool = True,
                min_motion: float = 1e-9) -> tuple[Sim3, str | None]:
    """The similarity that maps the poses ``src`` onto ``dst`` (the same cameras in two frames).

    For camera-to-world poses of the same frames predicted in two chunks (``src`` in chunk
    b's frame, ``dst`` in chunk a's), ``T`` with ``T.apply_to_poses(src) ~ dst``:
    ``R`` is the chordal mean of ``R_dst_i R_src_i^T`` (SVD projection onto SO(3)), ``s``
    the least-squares ratio of the camera-centre displacements about their means (with ``R``
    fixed) and ``t = mean(c_dst) - s R mean(c_src)``.  This needs no point map, so it is the
    fallback when a pair's point maps cannot be aligned (no usable pixel, a lost chunk file).

    :param with_scale: False fixes s = 1 (SE(3)).
    :param min_motion: below this mean squared centre displacement (relative to the
        centres' magnitude) the scale is unobservable and s = 1 is used.
    :return: ``(T, note)``; ``note`` says when the scale could not be measured, else None.
    :raises ValueError: on mismatched shapes, no poses, or non-finite input.
    """
    A = np.asarray(src_cam_to_world, dtype=np.float64)
    B = np.asarray(dst_cam_to_world, dtype=np.float64)
    if A.ndim != 3 or A.shape[1:] != (4, 4) or A.shape != B.shape:
        raise ValueError(f"sim3_from_poses expects two (N,4,4) pose arrays of equal shape, got {A.shape} and {B.shape}")
    if A.shape[0] == 0:
        raise ValueError("sim3_from_poses: no poses")
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise ValueError("sim3_from_poses: poses contain NaN/inf")
    Ra, Rb = A[:, :3, :3], B[:, :3, :3]
    M = np.einsum("nij,nkj->ik", Rb, Ra)                  # sum_i R_dst_i R_src_i^T
    U, _, Vt = np.linalg.svd(M)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    ca, cb = A[:, :3, 3], B[:, :3, 3]
    ma, mb = ca.mean(0), cb.mean(0)
    da, db = ca - ma, cb - mb
    note = None
    s = 1.0
    if with_scale:
        var = float(np.einsum("ij,ij->", da, da)) / A.shape[0]
        ref = max(float(np.einsum("ij,ij->", ca, ca)) / A.shape[0], float(np.einsum("ij,ij->", cb, cb)) / A.shape[0],
                  1e-300)
        if var > min_motion * ref and var > 0:
            s_ls = float(np.einsum("ij,ij->", db, da @ R.T)) / (var * A.shape[0])
            if np.isfinite(s_ls) and s_ls > 0:
                s = s_ls
            else:
                note = f"scale not measurable (least-squares scale {s_ls:.3g}); s = 1"
        else:
            note = "scale not measurable (the cameras hardly move); s = 1"
    t = mb - s * (R @ ma)
    return Sim3(s, R, t), note
