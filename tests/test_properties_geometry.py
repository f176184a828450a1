"""Property-based tests (hypothesis) of the geometry: Sim3 algebra, pose alignment,
Umeyama / Huber IRLS on random transforms, and the SGIA ground-plane fit on random planes.

Deterministic: every test runs a fixed number of derandomized examples (no example
database), stated in its docstring.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from chunk_adapters.align.irls import IRLSConfig, robust_sim3, weighted_align_point_maps
from chunk_adapters.core.sim3 import Sim3, accumulate, is_rotation, sim3_from_poses, umeyama

PROFILE = settings(derandomize=True, deadline=None, database=None, print_blob=True,
                   suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def cases(n: int) -> settings:
    """The deterministic profile with ``n`` examples."""
    return settings(PROFILE, max_examples=n)

# ----------------------------------------------------------------------------- strategies
unit = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quats = st.tuples(unit, unit, unit, unit).filter(lambda q: math.sqrt(sum(v * v for v in q)) > 0.2)
rotations = quats.map(lambda q: Rotation.from_quat(np.array(q) / np.linalg.norm(q)).as_matrix())
scales = st.floats(-3.0, 3.0).map(lambda e: float(10.0 ** e))              # 1e-3 .. 1e3
translations = st.tuples(*[st.floats(-100.0, 100.0)] * 3).map(np.array)
sim3s = st.builds(Sim3, scales, rotations, translations)
seeds = st.integers(0, 2 ** 31 - 1)


def angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle of the rotation between ``Ra`` and ``Rb`` (accurate near 0, unlike acos)."""
    return math.degrees(float(Rotation.from_matrix(Ra @ Rb.T).magnitude()))


def close(a: Sim3, b: Sim3, rtol: float = 1e-7) -> bool:
    """Equal up to round-off relative to the transforms' magnitudes."""
    mag = 1.0 + max(np.abs(a.t).max(), np.abs(b.t).max())
    return (abs(a.s - b.s) <= rtol * max(a.s, b.s) and np.allclose(a.R, b.R, atol=1e-8)
            and np.allclose(a.t, b.t, atol=rtol * mag * max(1.0, a.s, b.s)))


def random_poses(seed: int, n: int, spread: float = 10.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = Rotation.random(n, random_state=rng.integers(2 ** 31)).as_matrix()
    P[:, :3, 3] = rng.normal(scale=spread, size=(n, 3))
    return P


# ----------------------------------------------------------------------------- Sim3 algebra
@cases(200)
@given(sim3s, sim3s, sim3s)
def test_compose_is_the_matrix_product_and_associative(a, b, c):
    """200 cases: (a o b).matrix() == a.matrix() @ b.matrix(); (a o b) o c == a o (b o c);
    the composite is a valid Sim3 (rotation block, positive scale)."""
    ab = a.compose(b)
    M = a.matrix() @ b.matrix()
    assert np.allclose(ab.matrix(), M, rtol=1e-9, atol=1e-9 * (1 + np.abs(M).max()))
    assert close(ab.compose(c), a.compose(b.compose(c)), rtol=1e-6)
    assert is_rotation(ab.R, atol=1e-9) and ab.s > 0


@cases(200)
@given(sim3s)
def test_inverse_round_trips(a):
    """200 cases: a o a^-1 = a^-1 o a = identity; (a^-1)^-1 = a."""
    assert close(a.compose(a.inverse()), Sim3(), rtol=1e-8)
    assert close(a.inverse().compose(a), Sim3(), rtol=1e-8)
    assert close(a.inverse().inverse(), a, rtol=1e-9)


@cases(200)
@given(sim3s, sim3s, seeds)
def test_apply_agrees_with_the_matrix_and_with_compose(a, b, seed):
    """200 cases: apply == homogeneous matrix product; a.apply(b.apply(x)) == (a o b).apply(x);
    a^-1.apply(a.apply(x)) == x; float32 input keeps its dtype."""
    x = np.random.default_rng(seed).normal(scale=50.0, size=(17, 3))
    xh = np.c_[x, np.ones(len(x))]
    y = a.apply(x)
    tol = 1e-9 * (1.0 + np.abs(y).max())
    assert np.allclose(y, (xh @ a.matrix().T)[:, :3], atol=tol)
    yy = a.compose(b).apply(x)
    assert np.allclose(a.apply(b.apply(x)), yy, atol=1e-8 * (1.0 + np.abs(yy).max()))
    assert np.allclose(a.inverse().apply(y), x, atol=1e-8 * (1.0 + np.abs(x).max()) * max(1.0, 1.0 / a.s))
    assert a.apply(x.astype(np.float32)).dtype == np.float32


@cases(200)
@given(sim3s)
def test_matrix_and_tuple_round_trips(a):
    """200 cases: Sim3.from_matrix(a.matrix()) == a (scale from the cube root of det);
    from_tuple(as_tuple()) is exact."""
    assert close(Sim3.from_matrix(a.matrix()), a, rtol=1e-9)
    b = Sim3.from_tuple(a.as_tuple())
    assert b.s == a.s and np.array_equal(b.R, a.R) and np.array_equal(b.t, a.t)


@cases(100)
@given(sim3s, sim3s, seeds, st.integers(1, 12))
def test_apply_to_poses_is_rigid_and_consistent(a, b, seed, n):
    """100 cases: a.apply_to_poses(P) is rigid (rotation blocks, last row [0,0,0,1]), moves
    each centre c to a.apply(c) and each orientation to R_a R_c; applying b then a equals
    applying a o b."""
    P = random_poses(seed, n)
    Q = a.apply_to_poses(P)
    assert all(is_rotation(R, atol=1e-9) for R in Q[:, :3, :3])
    assert np.array_equal(Q[:, 3], np.tile([0, 0, 0, 1.0], (n, 1)))
    c = a.apply(P[:, :3, 3])
    assert np.allclose(Q[:, :3, 3], c, atol=1e-9 * (1 + np.abs(c).max()))
    assert np.allclose(Q[:, :3, :3], a.R @ P[:, :3, :3], atol=1e-12)
    chained = a.apply_to_poses(b.apply_to_poses(P))
    direct = a.compose(b).apply_to_poses(P)
    assert np.allclose(chained, direct, atol=1e-8 * (1 + np.abs(direct).max()))


@cases(100)
@given(st.lists(sim3s, min_size=1, max_size=8))
def test_accumulate_chains_relative_transforms(rel):
    """100 cases: accumulate(rel)[k] == rel[0] o ... o rel[k]; cumulative scale = product."""
    acc = accumulate(rel)
    expect = Sim3()
    for k, r in enumerate(rel):
        expect = expect.compose(r)
        assert close(acc[k], expect, rtol=1e-9)
    assert math.isclose(acc[-1].s, math.prod(r.s for r in rel), rel_tol=1e-9)


# ----------------------------------------------------------------------------- pose alignment
@cases(150)
@given(sim3s, seeds, st.integers(2, 30))
def test_sim3_from_poses_recovers_random_transforms(T, seed, n):
    """150 cases: n in [2, 30] random camera poses and their images under a random Sim3:
    sim3_from_poses recovers it (the fallback of a pair without usable point maps)."""
    P = random_poses(seed, n)
    T_est, note = sim3_from_poses(P, T.apply_to_poses(P))
    assert note is None
    assert close(T_est, T, rtol=1e-6)
    T_se3, _ = sim3_from_poses(P, Sim3(1.0, T.R, T.t).apply_to_poses(P), with_scale=False)
    assert T_se3.s == 1.0 and close(T_se3, Sim3(1.0, T.R, T.t), rtol=1e-6)


@cases(50)
@given(sim3s, seeds, st.integers(1, 10))
def test_sim3_from_poses_of_standing_cameras_keeps_unit_scale_and_says_why(T, seed, n):
    """50 cases: cameras that do not move (one position) have no measurable scale: s = 1,
    the rotation is still recovered, and the note says so."""
    P = random_poses(seed, n)
    P[:, :3, 3] = P[0, :3, 3]
    T_est, note = sim3_from_poses(P, T.apply_to_poses(P))
    assert T_est.s == 1.0 and "scale not measurable" in note
    assert angle_deg(T_est.R, T.R) < 1e-6


# ----------------------------------------------------------------------------- Umeyama / IRLS
def cloud(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng([seed, 1])          # a stream of its own (not the noise's)
    return rng.normal(size=(n, 3)) * rng.uniform(1.0, 3.0, size=3)   # anisotropic, not flat


@cases(150)
@given(sim3s, seeds, st.integers(3, 200))
def test_umeyama_recovers_noise_free_transforms(T, seed, n):
    """150 cases: noise-free correspondences, n in [3, 200]: exact recovery."""
    src = cloud(seed, n)
    assert close(umeyama(src, T.apply(src)), T, rtol=1e-6)


@cases(60)
@given(sim3s, seeds, st.floats(0.0, 0.1), st.floats(1e-4, 2e-3))
def test_huber_irls_recovers_transforms_despite_outliers(T, seed, outlier_ratio, noise):
    """60 cases: 400 correspondences, Gaussian noise (1e-4 .. 2e-3 of the cloud's extent),
    0-10 % gross outliers (displaced by N(0, 0.5) extents), random confidence weights.
    The host's fit (scale = ratio of weighted spreads): the rotation within 2 deg, the
    translation within 3 % of the extent, the scale within 15 % (outliers widen the target's
    spread; 300 seeded cases reach 11.8 %); without outliers within 0.5 % / 0.2 deg.
    The ``scale_rule='umeyama'`` option: the scale within 2.5 % and never worse than the
    plain weighted least-squares fit on the same data (by more than 0.2 % / 0.1 deg).
    (Huber delta is in target units, so the target is expressed in units of its extent, as
    VGGT's normalised chunks are.  Huber bounds an outlier's influence but does not remove it.)"""
    rng = np.random.default_rng(seed)
    src = cloud(seed, 400)
    dst = T.apply(src)
    extent = float(np.ptp(dst, axis=0).max())
    dst = dst / extent                                         # target in ~unit extent
    truth = Sim3(T.s / extent, T.R, T.t / extent)
    dst = dst + rng.normal(scale=noise, size=dst.shape)
    bad = rng.random(len(dst)) < outlier_ratio
    dst[bad] += rng.normal(scale=0.5, size=(int(bad.sum()), 3))
    w = rng.uniform(1.0, 20.0, size=len(dst))
    ls = umeyama(src, dst, w)
    for rule in ("spread", "umeyama"):
        est = robust_sim3(src, dst, w, IRLSConfig(delta=0.1, max_iters=10, scale_rule=rule))
        err_s, err_r = abs(est.s / truth.s - 1.0), angle_deg(est.R, truth.R)
        if bad.any():
            assert err_r < 2.0 and err_s < (0.15 if rule == "spread" else 0.025)
            if rule == "umeyama":
                assert err_s <= abs(ls.s / truth.s - 1.0) + 2e-3 and err_r <= angle_deg(ls.R, truth.R) + 0.1
        else:
            assert err_s < 0.005 and err_r < 0.2
        assert np.linalg.norm(est.t - truth.t) < 0.03


@cases(40)
@given(sim3s, seeds, st.floats(0.0, 0.5), st.booleans())
def test_weighted_align_point_maps_recovers_transforms_from_point_maps(T, seed, nan_ratio, se3):
    """40 cases: VGGT-Long's call on (B,H,W,3) point maps of a random scene, with a random
    fraction (0-50 %) of NaN pixels and low-confidence pixels below the threshold, in Sim(3)
    and SE(3) mode: the transform maps chunk b onto chunk a (exactly, without noise)."""
    rng = np.random.default_rng(seed)
    if se3:
        T = Sim3(1.0, T.R, T.t)
    B, H, W = 3, 6, 8
    pts_b = cloud(seed, B * H * W).reshape(B, H, W, 3).astype(np.float64)
    pts_a = T.apply(pts_b)
    conf_a = rng.uniform(1.0, 10.0, size=(B, H, W))
    conf_b = rng.uniform(1.0, 10.0, size=(B, H, W))
    nan = rng.random((B, H, W)) < nan_ratio
    nan.flat[0] = False
    pts_b[nan] = np.nan
    low = rng.random((B, H, W)) < 0.2
    low.flat[0] = False
    conf_b[low] = 0.01
    cfg = {"Model": {"align_method": "se3" if se3 else "sim3", "align_lib": "numpy",
                     "IRLS": {"delta": 1e3, "max_iters": 5, "tol": "1e-12"}}}
    s, R, t = weighted_align_point_maps(pts_a, conf_a, pts_b, conf_b, conf_threshold=0.1, config=cfg)
    valid = int((~nan & ~low).sum())
    if valid >= 4:
        assert close(Sim3(s, R, t), T, rtol=1e-5)
    if se3:
        assert s == 1.0


# ----------------------------------------------------------------------------- SGIA plane fit
import sgia_plugin as sgia  # noqa: E402


@cases(80)
@given(seeds, st.floats(0.0, 25.0), st.floats(0.0, 360.0), st.floats(-2.0, 2.0), st.floats(0.0, 0.3),
       st.floats(0.0, 0.01), sim3s)
def test_fit_ground_plane_recovers_random_planes(seed, tilt_deg, azimuth_deg, log_h, outlier_ratio, noise, frame):
    """80 cases: a random plane (normal up to 25 deg from the cameras' up axis), 3000 points
    on it with noise up to 1 % of the camera height, 0-30 % outliers above it (walls,
    cars), 10 cameras 10^[-2, 2] above it, the whole scene in a random similarity frame:
    sgia_plugin.fit_ground_plane finds it (normal within 1 deg, offset within 2 % of the
    height, oriented toward the cameras)."""
    rng = np.random.default_rng(seed)
    h = 10.0 ** log_h
    tilt, az = math.radians(tilt_deg), math.radians(azimuth_deg)
    up = np.array([0.0, 1.0, 0.0])                     # local frame: the cameras' up is +y
    n_true = np.array([math.sin(tilt) * math.cos(az), math.cos(tilt), math.sin(tilt) * math.sin(az)])
    e1 = np.cross(n_true, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n_true, e1)
    uv = rng.uniform(-15 * h, 15 * h, size=(3000, 2))
    pts = uv[:, :1] * e1 + uv[:, 1:] * e2 + rng.normal(scale=noise * h, size=(3000, 1)) * n_true
    bad = rng.random(3000) < outlier_ratio
    pts[bad] += rng.uniform(0.2 * h, 3.0 * h, size=(int(bad.sum()), 1)) * up
    cams = np.c_[rng.uniform(-5 * h, 5 * h, 10), np.zeros(10), rng.uniform(-5 * h, 5 * h, 10)]
    cams = cams - (cams @ n_true)[:, None] * n_true + h * n_true       # h above the plane along its normal
    # the scene in a random frame: points, cameras and the up axis move together
    P, C, U = frame.apply(pts), frame.apply(cams), frame.R @ up
    fit = sgia.fit_ground_plane(P, U, C, threshold=0.05 * h * frame.s, config=sgia.SGIAConfig(),
                                rng=np.random.default_rng(seed))
    assert fit.ok, fit.reason
    n_world = frame.R @ n_true
    assert math.degrees(math.acos(min(1.0, abs(float(fit.normal @ n_world))))) < 1.0
    assert float(fit.normal @ n_world) > 0                               # toward the cameras
    heights = fit.signed_distance(C) / frame.s
    assert np.all(np.abs(heights - h) < 0.02 * h + 3 * noise * h)


@cases(40)
@given(seeds, st.integers(0, 400), st.floats(0.0, 1.0))
def test_fit_ground_plane_never_raises_on_degenerate_input(seed, n, kind):
    """40 cases: 0-400 points that are collinear, coincident, NaN-free but planeless (a
    random cloud) or a vertical wall: a PlaneFit always comes back; a failure has a reason
    and a zero normal, never NaN."""
    rng = np.random.default_rng(seed)
    if kind < 0.25:
        pts = np.outer(rng.normal(size=n), [1.0, 0.2, 0.3])                 # collinear
    elif kind < 0.5:
        pts = np.ones((n, 3))                                              # coincident
    elif kind < 0.75:
        pts = rng.normal(size=(n, 3)) * 10                                  # no plane
    else:
        pts = np.c_[np.zeros(n), rng.normal(size=(n, 2))]                   # a wall x = 0
    fit = sgia.fit_ground_plane(pts, np.array([0.0, 1.0, 0.0]), np.array([[0.0, 2.0, 0.0]]), threshold=0.05,
                                config=sgia.SGIAConfig(), rng=rng)
    assert np.all(np.isfinite(fit.normal)) and math.isfinite(fit.offset)
    if not fit.ok:
        assert isinstance(fit.reason, str) and fit.reason
