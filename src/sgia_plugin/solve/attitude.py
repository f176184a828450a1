"""The attitude solve: every chunk's pitch and roll error from the ground normals and the host's seam rotations.

World frame: chunk 0's, through the host's chained rotations ``Rc_k = R_0 R_1 ... R_{k-1}``
(pair i maps chunk i+1 into chunk i).  Chunk k's ground normal ``n_k`` (its own frame, up,
``Invariants.normal``) seen in the world is ``u_k = Rc_k n_k``; its *tilt* ``tau_k`` is the
2-vector of its angles (radians) toward the axes ``e1, e2`` of the plane perpendicular to the
reference up ``z0`` (chunk 0's normal).  Unknowns, each a tilt 2-vector:

* ``theta_k``: chunk k's attitude error (``theta_0 = 0``: chunk 0 defines the world),
* ``p_k``: the road's grade and bank at chunk k, in the chunk's own axes (a rotation of the
  true up about the chunk's x axis, then its z axis), mapped into a world tilt by ``M_k``
  (the chained rotation's x and z axes); a steady climb is a constant ``p``, whatever the
  heading,
* ``gamma``: the tilt of the true up (gravity) against chunk 0's ground normal,
* ``beta``: a systematic pitch / roll change per seam, in each chunk's own axes, mapped
  into the world by ``M_i`` too.

Observations (robust, each group with its own re-estimated noise level, as in the global
scale solve :mod:`sgia_plugin.solve.chain`):

* ground: ``tau_k = theta_k + gamma + M_k p_k`` (confidence: the chunk's ground confidence),
* seam: ``theta_{i+1} - theta_i = M_i beta`` (the host's seam rotation is right up to its error).

Fixed priors: the grade varies slowly along the road (``p_{k+1} - p_k ~ N(0, grade_step)``),
stays within a few degrees of its mean over the sequence (``p_k - mean(p) ~ N(0, grade_limit)``;
a steady climb is free), the bias is small and gravity is
near chunk 0's normal.  An attitude error accumulates along the chain and turns with the
path; a grade stays bounded and belongs to the chunk where it is: that is what tells them apart.  The relative normal of two
neighbouring chunks in their own frames against the host's seam rotation is what separates
attitude error from grade: the solve is invariant to the host's rotations in the sense that
it only uses their tilt disagreement with the ground.  Linear least squares (dense; a few
hundred chunks), made robust by :func:`~sgia_plugin.solve.robust_irls.two_phase_irls`.

:func:`apply_attitude` turns the solved errors into corrected pair transforms: chunk k's world
rotation becomes ``C_k Rc_k`` (``C_k`` removes ``theta_k``), so pair i's rotation becomes
``Rc_i^T C_i^T C_{i+1} Rc_i R_i``, applied about the pair's pivot (the pivot's image is kept).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from chunk_adapters.core.sim3 import Sim3
from sgia_plugin.solve.attitude_settings import AttitudeSettings
from sgia_plugin.solve.robust_irls import ObservationGroup, two_phase_irls
from sgia_plugin.solve.settings import GlobalSettings

#: standard deviation of the prior on gravity's tilt against chunk 0's ground normal (degrees)
GRAVITY_PRIOR_DEG = 10.0

__all__ = ["AttitudeSolution", "solve_attitude", "apply_attitude", "tilt_basis", "rotate_about_pivot"]


@dataclass(frozen=True)
class AttitudeSolution:
    """The solved attitude (angles in degrees, tilts toward ``basis`` axes e1, e2; world = chunk 0's frame).

    Attributes:
        corrections: (n,3,3) world rotations ``C_k`` that remove chunk k's attitude error.
        errors_deg: (n,2) each chunk's attitude error ``theta_k``.
        grade_deg: (n,2) the road's grade and bank ``p_k`` (chunk axes x, z).
        bias_deg: (2,) the per-seam pitch and roll bias (chunk axes x, z).
        sigmas_deg: {'ground', 'seam'} final noise levels.
        ground_weights: (n,) robust weight of each chunk's normal, the smaller of its two
            components' (NaN: not used).
        seam_weights: (n-1,) robust weight of each seam.
        ground_residual_deg: (n,) norm of each chunk's ground residual (NaN: not used).
        basis: (3,3) rows z0, e1, e2 (world).
        iterations, converged: of the robust fit.
        n_normals: chunks whose ground normal was used.
    """

    corrections: np.ndarray
    errors_deg: np.ndarray
    grade_deg: np.ndarray
    bias_deg: np.ndarray
    sigmas_deg: dict
    ground_weights: np.ndarray
    seam_weights: np.ndarray
    ground_residual_deg: np.ndarray
    basis: np.ndarray
    iterations: int
    converged: bool
    n_normals: int
    notes: list = field(default_factory=list)

    def max_correction_deg(self) -> float:
        """The largest correction angle over the chunks."""
        from scipy.spatial.transform import Rotation  # on first use (sgia_plugin.solve.preload)

        ang = np.linalg.norm(Rotation.from_matrix(self.corrections).as_rotvec(), axis=1)
        return float(np.degrees(ang.max())) if ang.size else 0.0

    def summary(self) -> dict:
        """JSON-ready numbers of the solve."""
        def fl(a):
            return [None if not math.isfinite(float(v)) else float(v) for v in np.asarray(a).reshape(-1)]

        return {"n_chunks": int(self.errors_deg.shape[0]), "n_normals": self.n_normals,
                "bias_deg": fl(self.bias_deg), "sigma_ground_deg": float(self.sigmas_deg["ground"]),
                "sigma_seam_deg": float(self.sigmas_deg["seam"]), "iterations": self.iterations,
                "converged": bool(self.converged), "max_correction_deg": self.max_correction_deg(),
                "final_error_deg": fl(self.errors_deg[-1]), "notes": list(self.notes)}

    def chunk_records(self) -> list[dict]:
        """Per chunk: its solved error, the grade, the ground weight and residual (degrees)."""
        out = []
        for k in range(self.errors_deg.shape[0]):
            w, r = float(self.ground_weights[k]), float(self.ground_residual_deg[k])
            out.append({"chunk": k, "attitude_error_deg": [float(v) for v in self.errors_deg[k]],
                        "grade_bank_deg": [float(v) for v in self.grade_deg[k]],
                        "normal_weight": w if math.isfinite(w) else None,
                        "normal_residual_deg": r if math.isfinite(r) else None})
        return out


def tilt_basis(z0: np.ndarray) -> np.ndarray:
    """(3,3) rows ``z0, e1, e2``: ``z0`` normalised, ``e1`` the world axis least aligned with
    it made perpendicular, ``e2 = z0 x e1``."""
    z = np.asarray(z0, dtype=np.float64) / np.linalg.norm(z0)
    axis = np.eye(3)[int(np.argmin(np.abs(z)))]
    e1 = axis - (axis @ z) * z
    e1 /= np.linalg.norm(e1)
    return np.stack([z, e1, np.cross(z, e1)])


def _tilt(u: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(2,) angles (radians) of unit vector ``u`` toward e1 and e2, seen from z0."""
    zc = float(u @ basis[0])
    return np.array([math.atan2(float(u @ basis[1]), zc), math.atan2(float(u @ basis[2]), zc)])


def _tilt_rotation(tilt: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(3,3) the rotation about an axis perpendicular to z0 that tilts z0 by ``tilt`` (radians)."""
    d = tilt[0] * basis[1] + tilt[1] * basis[2]
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.cross(basis[0], d)).as_matrix()


class _Problem:
    """The linear model of the module docstring, for :func:`two_phase_irls`."""

    def __init__(self, A: np.ndarray, y: np.ndarray, prior: np.ndarray, groups: list[ObservationGroup]):
        self.A, self.y, self.prior, self.groups = A, y, prior, groups

    def solve(self, weights: np.ndarray):
        A = self.A
        M = A.T @ (weights[:, None] * A) + self.prior
        from scipy.linalg import cho_factor, cho_solve

        c = cho_factor(M, lower=False, check_finite=True)
        x = cho_solve(c, A.T @ (weights * self.y))
        res = self.y - A @ x
        return _Fit(x=x, residuals=res, _A=A, _w=weights, _c=c)


@dataclass
class _Fit:
    x: np.ndarray
    residuals: np.ndarray
    _A: np.ndarray
    _w: np.ndarray
    _c: tuple

    def leverages(self) -> np.ndarray:
        from scipy.linalg import cho_solve

        MiAt = cho_solve(self._c, self._A.T)
        return self._w * np.einsum("ij,ji->i", self._A, MiAt)


def solve_attitude(pair_rotations: Sequence[np.ndarray], normals: Sequence[np.ndarray | None],
                   conf: Sequence[float], settings: AttitudeSettings) -> AttitudeSolution:
    """Solve every chunk's pitch and roll error (see the module docstring).

    Args:
        pair_rotations: (n-1) rotations R_i of the pair transforms (chunk i+1 -> chunk i).
        normals: n ground normals (3,), each in its chunk's frame, pointing up; None where a
            chunk has no usable ground.
        conf: n confidences in (0, 1] of those normals.
        settings: the :class:`AttitudeSettings`.

    Raises:
        ValueError: wrong lengths, fewer than two usable normals, non-finite input.
        numpy.linalg.LinAlgError: a singular system (should not happen: the priors regularise it).
    """
    R = [np.asarray(r, dtype=np.float64).reshape(3, 3) for r in pair_rotations]
    n = len(R) + 1
    if len(normals) != n or len(conf) != n:
        raise ValueError(f"solve_attitude: {len(R)} pairs need {n} normals and confidences, got "
                         f"{len(normals)} and {len(conf)}")
    if not all(np.all(np.isfinite(r)) for r in R):
        raise ValueError("solve_attitude: non-finite pair rotation")
    Rc = [np.eye(3)]
    for r in R:
        Rc.append(Rc[-1] @ r)
    have = [k for k in range(n) if normals[k] is not None and np.all(np.isfinite(normals[k]))
            and float(np.linalg.norm(normals[k])) > 0.5]
    if len(have) < 2:
        raise ValueError(f"solve_attitude: {len(have)} chunk(s) with a usable ground normal (need 2)")
    u = {k: Rc[k] @ (np.asarray(normals[k], dtype=np.float64) / np.linalg.norm(normals[k])) for k in have}
    z0 = u[0] if 0 in u else np.mean([u[k] for k in have], axis=0)
    basis = tilt_basis(z0)
    tau = {k: _tilt(u[k], basis) for k in have}

    def axes_tilt(Rk: np.ndarray) -> np.ndarray:
        """(2,2) world tilt (columns) of a unit rotation about chunk axes x and z, chained by ``Rk``."""
        Mk = np.zeros((2, 2))
        for col, axis in enumerate((np.array([1.0, 0, 0]), np.array([0, 0, 1.0]))):
            d = np.cross(Rk @ axis, basis[0])
            Mk[:, col] = [d @ basis[1], d @ basis[2]]
        return Mk

    M = [axes_tilt(r) for r in Rc]
    n_theta, n_p = 2 * (n - 1), 2 * n
    o_gamma = n_theta + n_p
    o_beta = o_gamma + 2
    nb = 2 if settings.estimate_bias else 0
    nx = o_beta + nb

    def th(k: int, c: int) -> int | None:
        return None if k == 0 else 2 * (k - 1) + c

    def pp(k: int, c: int) -> int:
        return n_theta + 2 * k + c

    rows, y = [], []
    for k in have:                                       # ground: tau_k = theta_k + gamma + M_k p_k
        for c in range(2):
            a = np.zeros(nx)
            if th(k, c) is not None:
                a[th(k, c)] = 1.0
            a[o_gamma + c] = 1.0
            a[pp(k, 0)], a[pp(k, 1)] = M[k][c]
            rows.append(a)
            y.append(tau[k][c])
    n_ground = len(rows)
    for i in range(n - 1):                               # seam: theta_{i+1} - theta_i = M_i beta
        for c in range(2):
            a = np.zeros(nx)
            a[th(i + 1, c)] = 1.0
            if th(i, c) is not None:
                a[th(i, c)] = -1.0
            if nb:
                a[o_beta:] = -M[i][c]
            rows.append(a)
            y.append(0.0)
    A, y = np.array(rows), np.array(y)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(y))):
        raise ValueError("solve_attitude: non-finite normals")
    prior = np.zeros((nx, nx))
    w_step = 1.0 / math.radians(settings.grade_step_deg) ** 2
    for k in range(n - 1):                               # the grade varies slowly along the road
        for c in range(2):
            i, j = pp(k, c), pp(k + 1, c)
            prior[i, i] += w_step
            prior[j, j] += w_step
            prior[i, j] -= w_step
            prior[j, i] -= w_step
    if settings.grade_limit_deg is not None:             # and stays within a few degrees of its mean
        w_lim = 1.0 / math.radians(settings.grade_limit_deg) ** 2
        centre = np.eye(n) - 1.0 / n                     # (p - mean p): a steady climb costs nothing
        for c in range(2):
            idx = np.array([pp(k, c) for k in range(n)])
            prior[np.ix_(idx, idx)] += w_lim * centre
    for c in range(2):                                   # gravity is near chunk 0's normal
        prior[o_gamma + c, o_gamma + c] += 1.0 / math.radians(GRAVITY_PRIOR_DEG) ** 2
    if nb:
        for c in range(2):
            prior[o_beta + c, o_beta + c] += 1.0 / math.radians(settings.bias_prior_deg) ** 2
    cg = np.repeat(np.clip([float(conf[k]) for k in have], 1e-3, 1.0), 2)
    # the ground's noise level starts at the grade step's: a wrong plane then shows as a large
    # residual in the first fit (not absorbed into a one-chunk grade spike) and is down-weighted
    start = math.radians(max(settings.normal_sigma0_deg, settings.grade_step_deg))
    groups = [ObservationGroup(index=np.arange(n_ground), conf=cg, sigma0=math.radians(settings.normal_sigma0_deg),
                               start=start),
              ObservationGroup(index=np.arange(n_ground, len(y)), conf=np.ones(len(y) - n_ground),
                               sigma0=math.radians(settings.seam_sigma0_deg))]
    irls = two_phase_irls(_Problem(A, y, prior, groups),
                          GlobalSettings(loss=settings.loss, iterations=settings.iterations, min_sigma=1e-6,
                                         sigma_prior_obs=settings.sigma_prior_obs, tol=settings.tol))
    x = irls.fit.x
    if not np.all(np.isfinite(x)):
        raise FloatingPointError("solve_attitude: non-finite solution")
    theta = np.zeros((n, 2))
    theta[1:] = x[:n_theta].reshape(n - 1, 2)
    grade = x[n_theta:n_theta + n_p].reshape(n, 2)
    bias = x[o_beta:] if nb else np.zeros(2)
    gw, gr = np.full(n, np.nan), np.full(n, np.nan)
    res = irls.fit.residuals
    for idx, k in enumerate(have):
        gw[k] = float(np.min(irls.weights[2 * idx:2 * idx + 2]))
        gr[k] = math.degrees(float(np.hypot(res[2 * idx], res[2 * idx + 1])))
    sw = irls.weights[n_ground:].reshape(n - 1, 2).mean(axis=1) if n > 1 else np.zeros(0)
    corrections = np.stack([_tilt_rotation(-theta[k], basis) for k in range(n)])
    return AttitudeSolution(corrections=corrections, errors_deg=np.degrees(theta), grade_deg=np.degrees(grade),
                            bias_deg=np.degrees(bias),
                            sigmas_deg={"ground": math.degrees(irls.sigmas[0]), "seam": math.degrees(irls.sigmas[1])},
                            ground_weights=gw, seam_weights=sw, ground_residual_deg=gr, basis=basis,
                            iterations=irls.iterations, converged=irls.converged, n_normals=len(have))


def rotate_about_pivot(T: Sim3, R_new: np.ndarray, pivot_b: np.ndarray) -> Sim3:
    """``T`` with rotation ``R_new``, translation moved so the pivot (chunk b's frame, chunk b
    units) keeps its image: ``s R_new p + t' = s R p + t``."""
    p = np.asarray(pivot_b, dtype=np.float64).reshape(3)
    t = T.t + T.s * (T.R @ p - R_new @ p)
    return Sim3(T.s, R_new, t)


def apply_attitude(pairs: Sequence[Sim3], corrections: np.ndarray, pivots: Sequence[np.ndarray]) -> list[Sim3]:
    """The pair transforms with the solved attitude: pair i's rotation becomes
    ``Rc_i^T C_i^T C_{i+1} Rc_i R_i`` (``Rc_i`` the chained rotation of chunk i), applied about
    ``pivots[i]`` (a point of chunk i+1, its units)."""
    if len(pivots) != len(pairs) or corrections.shape[0] != len(pairs) + 1:
        raise ValueError(f"apply_attitude: {len(pairs)} pairs, {len(pivots)} pivots, "
                         f"{corrections.shape[0]} corrections")
    out, Rc = [], np.eye(3)
    for i, T in enumerate(pairs):
        D = Rc.T @ corrections[i].T @ corrections[i + 1] @ Rc
        # re-orthonormalise (products of many rotations drift by rounding)
        U, _, Vt = np.linalg.svd(D @ T.R)
        R_new = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        out.append(rotate_about_pivot(T, R_new, pivots[i]))
        Rc = Rc @ T.R
    return out
