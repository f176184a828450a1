"""A chunk's internal pitch profile: how its frames turn against each other, from its cameras' path over its own road.

A camera bolted to a car keeps its attitude to the road under the car, and the car drives on
that road: in every frame the camera's motion runs in the plane of the frame's local road
(``geometry.local``: each frame's own plane, fitted to the road just ahead of it).  The
road's slope may change along the drive; this relation does not, so it holds on hills,
crests and ramps alike (a chunk-wide plane averages the slope changes, a level-world
assumption takes them for drift).

A chunk model that turns its frames in pitch against each other (frame j's pose and points
rotated by ``phi_j`` about the chunk's reference camera, the chunk origin) breaks it: frame
j's road, seen from camera j' a few metres further on, is off by
``(phi_j' - phi_j) . (c_j' x m_j)`` (the turn times its lever arm, the camera's distance from
the origin).  Pitch is the turn about the reference camera's x axis.  :func:`pitch_profile` fits ``phi`` (piecewise linear over the chunk's frames,
``phi`` at frame 0 = 0) to every such pair ``m_j . (c_j' - c_j)`` of frames within
``profile_reach`` camera heights of path and ``profile_neighbours`` frames of each other
(Huber-weighted least squares, a prior on the change of the turn from one knot interval to
the next), with the covariance of the fit.  A constant tilt of every frame's road against its own motion (a camera mount, or a
model whose points sit a little off its poses, such as a half-pixel shift of the rays) is a
second unknown of the fit: it grows with the step, not with the lever.  It is a property of
the camera and the model, the same in every chunk, so the attitude solve pools it over the
run's chunks (:func:`pooled_offset`) and reads each chunk's turn at the pooled value.  Only pitch is measured: a roll about the chunk's forward axis moves cameras on
that axis by nothing, so it has no lever on a straight road.

:meth:`TiltProfile.change` gives the mean pitch of the chunk's last frames minus its first
frames (the frames it shares with the next and the previous chunk): what the host's overlap
fits chain into the trajectory at this chunk, with its standard error.

Frames and units: chunk frame (its first camera's axes), chunk units for lengths, radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["TiltProfile", "pitch_profile", "pooled_offset"]

HUBER_K = 1.345
ROBUST_ITERATIONS = 4
#: fewest road-to-camera pairs for a profile
MIN_PAIRS = 12
#: standard deviation of the prior on the constant road-against-path tilt (degrees; weak)
OFFSET_PRIOR_DEG = 10.0
#: standard deviation of the weak prior on the pitch change between neighbouring knots (degrees)
RATE_PRIOR_DEG = 2.0


@dataclass(frozen=True)
class TiltProfile:
    """A chunk's pitch profile (see the module docstring), kept as the normal equations of its
    fit so the offset can be pooled over a run's chunks before the turns are read.

    Attributes:
        knots: (K,) frame indices (0 .. F-1) of the profile's knots, ``knots[0] == 0``.
        info: (K,K) information matrix of the unknowns ``[pitch of knots 1..K-1, offset]``
            (radians; the prior included).
        vec: (K,) the matching right-hand side (``info @ x = vec`` at the chunk's own fit).
        axis: (3,) the pitch axis, chunk frame (the reference camera's x axis: the chunk's
            first frame, whose camera the chunk's frame is).
        n_frames: F.
        n_pairs: road-to-camera pairs in the fit.
        sigma: robust scale of their residuals, chunk units.
    """

    knots: np.ndarray
    info: np.ndarray
    vec: np.ndarray
    axis: np.ndarray
    n_frames: int
    n_pairs: int
    sigma: float

    def offset(self) -> tuple[float, float]:
        """``(a, var)``: the chunk's own estimate of the road-against-path tilt (radians) and
        its variance."""
        cov = np.linalg.inv(self.info)
        x = cov @ self.vec
        return float(x[-1]), float(cov[-1, -1])

    def pitch(self, offset: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(pitch (K,), cov (K,K))`` of the knots against frame 0 (radians): at the chunk's
        own offset (None), or given the run's ``offset`` (then only the knots are free)."""
        K = self.knots.size
        full = np.zeros(K)
        cov = np.zeros((K, K))
        if offset is None:
            c = np.linalg.inv(self.info)
            full[1:] = (c @ self.vec)[:K - 1]
            cov[1:, 1:] = c[:K - 1, :K - 1]
        else:
            N = self.info[:K - 1, :K - 1]
            c = np.linalg.inv(N)
            full[1:] = c @ (self.vec[:K - 1] - self.info[:K - 1, K - 1] * float(offset))
            cov[1:, 1:] = c
        return full, cov

    def _ends(self, lead: int, trail: int) -> np.ndarray:
        """(K,) weights of (mean of the last ``trail`` frames) - (mean of the first ``lead``)."""
        F = self.n_frames
        lead = int(min(max(lead, 1), F))
        trail = int(min(max(trail, 1), F))
        return (_interpolation(self.knots, np.arange(F - trail, F, dtype=np.float64)).mean(axis=0)
                - _interpolation(self.knots, np.arange(lead, dtype=np.float64)).mean(axis=0))

    def change(self, lead: int, trail: int, offset: float | None = None) -> tuple[float, float]:
        """``(value, se)``, radians: the mean pitch of the last ``trail`` frames minus that of
        the first ``lead`` frames (each clipped to 1 .. F), at the chunk's own offset or the
        given one (then ``se`` leaves out the offset's own uncertainty: see
        :meth:`offset_sensitivity`)."""
        w = self._ends(lead, trail)
        pitch, cov = self.pitch(offset)
        return float(w @ pitch), math.sqrt(max(float(w @ cov @ w), 0.0))

    def offset_sensitivity(self, lead: int, trail: int) -> float:
        """d change / d offset at a given offset (radians per radian): how an error of the
        pooled offset moves this chunk's measured turn."""
        K = self.knots.size
        w = self._ends(lead, trail)
        g = -np.linalg.solve(self.info[:K - 1, :K - 1], self.info[:K - 1, K - 1])
        return float(w[1:] @ g)


def _interpolation(knots: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """(n, K) weights of frames (any real index) on the knots, linear between them."""
    K = knots.size
    pos = np.clip(frames, knots[0], knots[-1])
    i = np.clip(np.searchsorted(knots, pos, side="right") - 1, 0, K - 2) if K > 1 else np.zeros(pos.size, int)
    W = np.zeros((pos.size, K))
    if K == 1:
        W[:, 0] = 1.0
        return W
    t = (pos - knots[i]) / (knots[i + 1] - knots[i])
    rows = np.arange(pos.size)
    W[rows, i] = 1.0 - t
    W[rows, i + 1] = t
    return W


def pitch_profile(normals: np.ndarray, valid: np.ndarray, centers: np.ndarray, cam_x: np.ndarray, g: float,
                  neighbours: int, reach: float, knot_frames: int, min_path: float, prior_deg: float
                  ) -> TiltProfile | None:
    """Fit a chunk's pitch profile from its cameras' path over its frames' own road planes.

    Args:
        normals: (F,3) unit normals of each frame's local road plane, chunk frame, pointing up.
        valid: (F,) bool, frames with a usable local plane.
        centers: (F,3) camera centres, chunk frame and units.
        cam_x: (F,3) the cameras' x axes, chunk frame (the first one, the reference camera's,
            is the pitch axis).
        g: the chunk's camera height (chunk units): the unit of ``reach`` and ``min_path``.
        neighbours: a frame's road is compared with the cameras up to this many frames away.
        reach: ... and at most this many camera heights of path away (the road a frame sees
            near the car).
        knot_frames: frames between the profile's knots.
        min_path: the chunk's path must be at least this many camera heights long (a car
            standing still gives no lever).
        prior_deg: standard deviation of the change of the turn between neighbouring knot
            intervals (second differences: a steady turn costs nothing; a turn that fades as
            1 / distance, which is what a constant road-against-path tilt looks like, does).

    Returns:
        The :class:`TiltProfile`, or None when the chunk cannot tell (a short path, too few
        pairs, non-finite input).
    """
    m = np.asarray(normals, dtype=np.float64)
    c = np.asarray(centers, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool) & np.all(np.isfinite(m), axis=1)
    F = int(c.shape[0])
    if F < 3 or not (math.isfinite(g) and g > 0) or not np.all(np.isfinite(c)):
        return None
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    if arc[-1] < min_path * g:
        return None
    axis = np.asarray(cam_x, dtype=np.float64)[0]
    norm = float(np.linalg.norm(axis))
    if not (math.isfinite(norm) and norm > 1e-6):
        return None
    axis = axis / norm
    # pairs (j, j'): frame j's road, camera j' within `neighbours` frames and `reach` heights of path
    j = np.repeat(np.arange(F), 2 * neighbours)
    off = np.tile(np.concatenate([np.arange(-neighbours, 0), np.arange(1, neighbours + 1)]), F)
    jp = j + off
    keep = (jp >= 0) & (jp < F)
    j, jp = j[keep], jp[keep]
    keep = ok[j] & (np.abs(arc[jp] - arc[j]) <= reach * g)
    j, jp = j[keep], jp[keep]
    if j.size < MIN_PAIRS:
        return None
    step = c[jp] - c[j]
    r = np.einsum("ni,ni->n", m[j], step)                        # camera j' off frame j's road
    lever = np.cross(c[jp], m[j]) @ axis                         # d r / d (phi_j' - phi_j)
    # a constant tilt of every frame's road against its own camera path (a mount or a model
    # offset between points and poses): d r / d a, the step across the frame's own x axis
    tilt = np.einsum("ni,ni->n", np.cross(np.asarray(cam_x, dtype=np.float64)[j], m[j]), step)
    knots = np.unique(np.concatenate([np.arange(0, F, max(int(knot_frames), 1)), [F - 1]]))
    K = knots.size
    A = (_interpolation(knots, jp.astype(np.float64)) - _interpolation(knots, j.astype(np.float64)))
    A = np.concatenate([(A * lever[:, None])[:, 1:], tilt[:, None]], axis=1)   # gauge: pitch 0 at frame 0
    # priors: the knot-to-knot change of the turn rate (second differences, ``prior_deg``) and,
    # weakly, the change itself (``RATE_PRIOR_DEG``); a steady turn costs nothing
    D1 = np.eye(K - 1) - np.eye(K - 1, k=-1)                      # knot-to-knot changes (knot 0 = 0)
    D2 = (D1[1:] - D1[:-1]) if K > 2 else np.zeros((0, K - 1))   # changes of the change
    P = np.zeros((K, K))
    P[:K - 1, :K - 1] = (D2.T @ D2) / math.radians(prior_deg) ** 2 + (D1.T @ D1) / math.radians(RATE_PRIOR_DEG) ** 2
    P[K - 1, K - 1] = 1.0 / math.radians(OFFSET_PRIOR_DEG) ** 2
    w = np.ones(r.size)
    x = np.zeros(K)
    sigma = float("nan")
    for _ in range(ROBUST_ITERATIONS):
        res = r - A @ x
        sigma = 1.4826 * float(np.median(np.abs(res)))
        if not (math.isfinite(sigma) and sigma > 0):
            sigma = float(np.sqrt(np.mean(res ** 2))) or 1e-12 * g
        u = np.abs(res) / (HUBER_K * sigma)
        w = np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-300))
        N = (A * (w / sigma ** 2)[:, None]).T @ A + P
        x = np.linalg.solve(N, A.T @ (w * r) / sigma ** 2)
    vec = A.T @ (w * r) / sigma ** 2
    if not (np.all(np.isfinite(N)) and np.all(np.isfinite(vec)) and np.all(np.isfinite(x))):
        return None
    return TiltProfile(knots=knots, info=N, vec=vec, axis=axis, n_frames=F, n_pairs=int(r.size),
                       sigma=float(sigma))


def pooled_offset(profiles: list[TiltProfile], outlier_z: float = 4.0) -> tuple[float, float] | None:
    """``(a, var)``: the run's road-against-path tilt (radians), the inverse-variance weighted
    mean of the chunks' own estimates, chunks further than ``outlier_z`` robust spreads from
    their median left out; ``var`` the larger of the weighted mean's variance and the chunks'
    robust spread squared over their number (the chunks scatter more than their fits say);
    None without a profile."""
    est = [p.offset() for p in profiles]
    a = np.array([e[0] for e in est])
    v = np.array([e[1] for e in est])
    ok = np.isfinite(a) & np.isfinite(v) & (v > 0)
    if not ok.any():
        return None
    a, v = a[ok], v[ok]
    med = float(np.median(a))
    spread = 1.4826 * float(np.median(np.abs(a - med)))
    keep = np.abs(a - med) <= outlier_z * np.sqrt(spread ** 2 + v)
    a, v = a[keep], v[keep]
    w = 1.0 / v
    return float(np.sum(w * a) / np.sum(w)), float(max(1.0 / np.sum(w), spread ** 2 / a.size))
