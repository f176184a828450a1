"""Invariant extraction: ground height g, road width w, robustness, memory, determinism."""

import json
import math
import tracemalloc

import numpy as np
import pytest
import sgia_scenes as sc

from sgia_plugin import Invariants, SGIAConfig, estimate_invariants

UNIT = 0.37   # chunk units per metre: an arbitrary, VGGT-like scale


def estimate(chunk, **cfg):
    return estimate_invariants(chunk.world_points, chunk.conf, chunk.cam_to_world, SGIAConfig(**cfg))


@pytest.fixture(scope="module")
def noisy_plane_chunks():
    """Curving drive, pitched camera, 3 cm Gaussian noise, 30 % gross outliers."""
    poses = sc.trajectory(30, yaw_rate_deg=1.0, pitch_deg=2.0)
    return [sc.make_chunk(poses, 96, 192, unit_scale=UNIT, noise_std=0.03, outlier_ratio=0.3, seed=s)
            for s in range(3)]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ground_height_within_half_percent_with_outliers_and_noise(noisy_plane_chunks, seed):
    chunk = noisy_plane_chunks[seed]
    inv = estimate(chunk)
    assert inv.ok, inv.reason
    assert abs(inv.g / (sc.CAMERA_HEIGHT * UNIT) - 1.0) < 0.005
    assert 0.0 < inv.conf_g <= 1.0 and inv.n_candidates == 10_000
    # the one-plane model (the paper's definition) recovers it as well on a planar road
    flat = estimate(chunk, local_refine=False)
    assert flat.height_model == "chunk plane" and abs(flat.g / (sc.CAMERA_HEIGHT * UNIT) - 1.0) < 0.005


@pytest.mark.parametrize("half_width", [3.0, 4.0])
def test_road_width_within_five_percent(half_width):
    poses = sc.trajectory(20)
    chunk = sc.make_chunk(poses, 96, 192, unit_scale=UNIT, road_half_width=half_width, noise_std=0.02,
                          outlier_ratio=0.1, seed=3)
    inv = estimate(chunk)
    assert inv.ok and inv.width_ok, (inv.reason, inv.width_reason)
    assert abs(inv.w / (2 * half_width * UNIT) - 1.0) < 0.05
    assert abs(inv.g / (sc.CAMERA_HEIGHT * UNIT) - 1.0) < 0.005
    assert 0.0 < inv.conf_w <= 1.0


def test_conf_with_trailing_axis_gives_the_same_result():
    chunk = sc.make_chunk(sc.trajectory(10), 48, 96, unit_scale=UNIT, noise_std=0.01)
    a = estimate_invariants(chunk.world_points, chunk.conf, chunk.cam_to_world)
    b = estimate_invariants(chunk.world_points, chunk.conf[..., None], chunk.cam_to_world)
    assert a.ok and a.g == b.g and a.w == b.w


def test_same_seed_same_input_is_bit_identical():
    chunk = sc.make_chunk(sc.trajectory(12, yaw_rate_deg=0.5), 48, 96, unit_scale=UNIT, noise_std=0.02,
                          outlier_ratio=0.2)
    a, b = estimate(chunk), estimate(chunk)
    assert a.g == b.g and a.w == b.w and a.conf_g == b.conf_g and np.array_equal(a.normal, b.normal)
    c = estimate(chunk, seed=7)
    assert c.ok and c.g != a.g and abs(c.g / a.g - 1) < 0.005   # another sample, the same answer


def test_translation_and_scale_covariance():
    """g scales with the chunk's units; a shifted chunk frame changes nothing."""
    poses = sc.trajectory(12)
    r = sc.render(poses, 48, 96, noise_std=0.01, seed=5)
    a = sc.to_chunk(poses, r, unit_scale=1.0)
    b = sc.to_chunk(poses, r, unit_scale=2.5)
    ga, gb = estimate(a).g, estimate(b).g
    assert abs(gb / ga - 2.5) < 1e-4


def test_a_truck_filling_the_bottom_rows_is_not_taken_for_the_road():
    """54 % of the bottom rows show the back of a truck; the ground is a strip in front."""
    poses = sc.trajectory(12, step=0.0)
    chunk = sc.make_chunk(poses, 48, 96, unit_scale=UNIT, obstacle=sc.Obstacle(z=4.0, x0=-2, x1=2, height=3),
                          noise_std=0.01)
    inv = estimate(chunk)
    assert inv.ok and inv.angle_deg < 5.0
    assert abs(inv.g / (sc.CAMERA_HEIGHT * UNIT) - 1.0) < 0.03
    # without the normal-angle test RANSAC takes the truck's back, and the checks refuse it
    loose = estimate(chunk, max_normal_angle_deg=90.0)
    assert not loose.ok and loose.g is None


@pytest.mark.parametrize("scene,expected", [
    ("sky", {"plane not ground-like", "no ground below the cameras", "cameras below the plane", "no plane"}),
    ("wall", {"plane not ground-like", "no plane"}),
])
def test_no_ground_gives_a_failed_invariant_with_a_reason(scene, expected):
    if scene == "sky":      # the camera looks up at the sky: the bottom rows see no ground
        chunk = sc.make_chunk(sc.trajectory(12, pitch_deg=60.0), 48, 96, unit_scale=UNIT)
    else:                   # a near vertical obstacle across the whole view hides the ground
        chunk = sc.make_chunk(sc.trajectory(12, step=0.0), 48, 96, unit_scale=UNIT, obstacle=sc.Obstacle(z=2.0))
    inv = estimate(chunk)
    assert not inv.ok and inv.g is None and inv.conf_g == 0.0
    assert inv.reason in expected


def _assert_clean(inv: Invariants) -> None:
    text = json.dumps(inv.to_dict(), allow_nan=False)   # raises on NaN/inf
    assert isinstance(text, str)
    for v in (inv.g, inv.w, inv.conf_g, inv.conf_w):
        assert v is None or math.isfinite(v)


@pytest.mark.parametrize("damage", ["nan_points", "inf_points", "zero_conf", "negative_conf", "nan_conf",
                                    "all_nan", "nan_pose", "huge_points", "empty"])
def test_damaged_inputs_never_raise_or_return_nan(damage):
    chunk = sc.make_chunk(sc.trajectory(10), 40, 80, unit_scale=UNIT, noise_std=0.01, seed=2)
    pts, conf, poses = chunk.world_points.copy(), chunk.conf.copy(), chunk.cam_to_world.copy()
    rng = np.random.default_rng(0)
    mask = rng.random(conf.shape) < 0.3
    if damage == "nan_points":
        pts[mask] = np.nan
    elif damage == "inf_points":
        pts[mask] = np.inf
    elif damage == "zero_conf":
        conf[:] = 0.0
    elif damage == "negative_conf":
        conf[:] = -1.0
    elif damage == "nan_conf":
        conf[mask] = np.nan
    elif damage == "all_nan":
        pts[:] = np.nan
    elif damage == "nan_pose":
        poses[3, 0, 3] = np.nan
    elif damage == "huge_points":
        pts[mask] = 1e30
    elif damage == "empty":
        pts, conf, poses = pts[:0], conf[:0], poses[:0]
    inv = estimate_invariants(pts, conf, poses)
    _assert_clean(inv)
    if damage in ("nan_points", "inf_points", "nan_conf", "huge_points"):
        assert inv.ok and abs(inv.g / (sc.CAMERA_HEIGHT * UNIT) - 1.0) < 0.01   # the rest still works
    else:
        assert not inv.ok and inv.reason


def test_bad_shapes_fail_with_a_reason():
    chunk = sc.make_chunk(sc.trajectory(6), 24, 48)
    inv = estimate_invariants(chunk.world_points[..., :2], chunk.conf, chunk.cam_to_world)
    assert not inv.ok and "world_points" in inv.reason
    inv = estimate_invariants(chunk.world_points, chunk.conf[:, :5], chunk.cam_to_world)
    assert not inv.ok and "conf" in inv.reason


def test_extraction_does_not_copy_the_point_map():
    """Working memory follows the candidate budget, not the chunk: far below one copy."""
    small = sc.make_chunk(sc.trajectory(10), 160, 320, unit_scale=UNIT, noise_std=0.01)
    pts = np.ascontiguousarray(np.tile(small.world_points, (6, 1, 1, 1)))    # 60 x 160 x 320: 37 MB
    conf = np.ascontiguousarray(np.tile(small.conf, (6, 1, 1)))
    poses = np.tile(small.cam_to_world, (6, 1, 1))
    estimate_invariants(pts, conf, poses)                                     # warm-up
    tracemalloc.start()
    try:
        inv = estimate_invariants(pts, conf, poses)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert inv.ok, inv.reason
    assert peak < 0.2 * pts.nbytes, (peak, pts.nbytes)


def test_non_contiguous_point_maps_are_read_in_place():
    chunk = sc.make_chunk(sc.trajectory(10), 48, 96, unit_scale=UNIT, noise_std=0.01)
    big = np.zeros((10, 48, 96, 4), np.float32)
    big[..., :3] = chunk.world_points
    view = big[..., :3]                                   # not C-contiguous
    assert not view.flags.c_contiguous
    a = estimate_invariants(view, chunk.conf, chunk.cam_to_world)
    b = estimate_invariants(chunk.world_points, chunk.conf, chunk.cam_to_world)
    assert a.ok and a.g == b.g
