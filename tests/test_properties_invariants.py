"""Property-based tests (hypothesis) of SGIA's invariant extraction and hook on random scenes
with random corruption: never NaN, never raises, falls back with a reason.

Scenes: simulated VGGT chunks (10 frames, 16 x 52 px) at three places of KITTI 07, each put
in a random similarity frame (scale 1e-2 .. 1e2), then corrupted by up to 5 random
operations: NaN / inf / huge blocks, zero / negative / NaN confidences, outliers, empty
bottom rows, a non-finite or non-rigid pose, an all-NaN chunk, a single-frame or an empty
chunk.  Deterministic: derandomized, fixed example counts (in each docstring).
"""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import sgia_plugin as sgia  # noqa: E402
from chunk_adapters.core.guards import sim3_problem
from chunk_adapters.core.overlap import Overlap
from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.sim3 import Sim3

PROFILE = settings(derandomize=True, deadline=None, database=None, print_blob=True,
                   suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def cases(n: int) -> settings:
    return settings(PROFILE, max_examples=n)


F, OV, H, W = 10, 4, 16, 52
STARTS = (0, 60, 120)


@functools.lru_cache(maxsize=None)
def _model():
    from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory
    return SimulatedModel(load_trajectory(max_frames=150), SimConfig(height=H, width=W, seed=5))


@functools.lru_cache(maxsize=None)
def _chunk(start: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d = _model().predict_chunk(range(start, start + F))
    return d["world_points"], d["world_points_conf"], d["extrinsic"]


def chunk_arrays(start: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fresh, writable copies of a cached clean chunk (points float32, conf, poses)."""
    return tuple(np.array(a, copy=True) for a in _chunk(start))


# ----------------------------------------------------------------------------- strategies
frac = st.floats(0.0, 1.0)
blocks = st.tuples(frac, frac, frac, frac, frac, frac)
ops = st.one_of(
    st.tuples(st.sampled_from(["nan", "inf", "huge", "conf_zero", "conf_neg", "conf_nan"]), blocks),
    st.tuples(st.just("outliers"), st.tuples(st.floats(0.0, 0.5), st.floats(-3.0, 3.0))),
    st.tuples(st.just("empty_bottom"), st.tuples(st.floats(0.05, 0.7))),
    st.tuples(st.sampled_from(["pose_nan", "pose_scaled"]), st.tuples(frac, st.floats(0.5, 2.0))),
    st.tuples(st.sampled_from(["all_nan", "single_frame", "empty", "conf_all_zero"]), st.just(())),
)
corruptions = st.lists(ops, max_size=5)
frames = st.builds(
    lambda s, q, t: Sim3(10.0 ** s, Rotation.from_quat(q).as_matrix(), t),
    st.floats(-2.0, 2.0),
    st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: math.sqrt(sum(v * v for v in q)) > 0.2),
    st.tuples(*[st.floats(-100.0, 100.0)] * 3).map(np.array),
)


def _span(a: float, b: float, n: int) -> slice:
    lo, hi = sorted((a, b))
    i, j = int(lo * n), max(int(lo * n) + 1, int(math.ceil(hi * n)))
    return slice(min(i, n - 1), min(j, n))


def corrupt(pts, conf, poses, operations, seed):
    """Apply the operations in order; returns new (pts, conf, poses)."""
    rng = np.random.default_rng(seed)
    for kind, p in operations:
        n = pts.shape[0]
        if n == 0:
            break
        if kind in ("nan", "inf", "huge", "conf_zero", "conf_neg", "conf_nan"):
            sl = (_span(p[0], p[1], n), _span(p[2], p[3], pts.shape[1]), _span(p[4], p[5], pts.shape[2]))
            if kind == "nan":
                pts[sl] = np.nan
            elif kind == "inf":
                pts[sl] = np.inf * np.sign(rng.normal(size=pts[sl].shape))
            elif kind == "huge":
                pts[sl] = 1e30
            elif kind == "conf_zero":
                conf[sl] = 0.0
            elif kind == "conf_neg":
                conf[sl] = -rng.uniform(0.1, 10.0, size=conf[sl].shape)
            else:
                conf[sl] = np.nan
        elif kind == "outliers":
            m = rng.random(pts.shape[:3]) < p[0]
            pts[m] = pts[m] * np.float32(10.0 ** p[1]) + rng.normal(size=(int(m.sum()), 3)).astype(np.float32)
        elif kind == "empty_bottom":
            k = max(1, int(p[0] * pts.shape[1]))
            pts[:, -k:] = np.nan
        elif kind == "pose_nan":
            poses[min(int(p[0] * n), n - 1), :3, 3] = np.nan
        elif kind == "pose_scaled":
            poses[min(int(p[0] * n), n - 1), :3, :3] *= p[1]
        elif kind == "all_nan":
            pts[:] = np.nan
        elif kind == "single_frame":
            pts, conf, poses = pts[:1].copy(), conf[:1].copy(), poses[:1].copy()
        elif kind == "empty":
            pts, conf, poses = pts[:0].copy(), conf[:0].copy(), poses[:0].copy()
        elif kind == "conf_all_zero":
            conf[:] = 0.0
    return pts, conf, poses


def in_frame(T: Sim3, pts, poses):
    return T.apply(pts).astype(np.float32), T.apply_to_poses(poses)


def assert_clean_invariants(inv) -> None:
    for name in ("g", "w"):
        v = getattr(inv, name)
        assert v is None or (math.isfinite(v) and v > 0), (name, v)
    for name in ("conf_g", "conf_w", "inlier_ratio", "frame_ratio"):
        v = getattr(inv, name)
        assert math.isfinite(v) and 0.0 <= v <= 1.0, (name, v)
    if inv.g is None:
        assert isinstance(inv.reason, str) and inv.reason, inv
    else:
        assert inv.reason is None and inv.ok
    if inv.w is None and inv.ok:
        assert isinstance(inv.width_reason, str) and inv.width_reason
    json.dumps(inv.to_dict(), allow_nan=False)


# ----------------------------------------------------------------------------- extraction
@cases(200)
@given(st.sampled_from(STARTS), frames, corruptions, st.integers(0, 2 ** 16))
def test_invariant_extraction_never_raises_never_nan_falls_back_with_a_reason(start, T, operations, seed):
    """200 cases: any corrupted chunk in any similarity frame: estimate_invariants returns,
    g and w are None or finite positive, confidences in [0, 1], a failure has a reason, the
    record is strict JSON, and the caller's arrays are not modified."""
    pts, conf, poses = chunk_arrays(start)
    pts, poses = in_frame(T, pts, poses)
    pts, conf, poses = corrupt(pts, conf, poses, operations, seed)
    before = [a.copy() for a in (pts, conf, poses)]
    inv = sgia.estimate_invariants(pts, conf, poses, sgia.SGIAConfig(seed=seed))
    event(f"g: {inv.reason or 'ok'}")
    assert_clean_invariants(inv)
    for a, b in zip(before, (pts, conf, poses)):
        assert np.array_equal(a, b, equal_nan=True)


@cases(30)
@given(st.sampled_from(STARTS), frames)
def test_invariants_of_a_clean_chunk_scale_with_the_chunk(start, T):
    """30 cases: a clean chunk in a random similarity frame: g and w are found and are
    s times those of the chunk in its own frame (within 2 %): the invariants are
    equivariant, so their ratios between chunks are the relative scale."""
    pts, conf, poses = chunk_arrays(start)
    ref = sgia.estimate_invariants(pts, conf, poses, sgia.SGIAConfig())
    moved = sgia.estimate_invariants(*_moved(T, pts, poses, conf), sgia.SGIAConfig())
    assert ref.ok and moved.ok, (ref.reason, moved.reason)
    assert moved.g / (T.s * ref.g) == pytest.approx(1.0, abs=0.02)
    if ref.width_ok and moved.width_ok:
        assert moved.w / (T.s * ref.w) == pytest.approx(1.0, abs=0.02)


def _moved(T, pts, poses, conf):
    p, q = in_frame(T, pts, poses)
    return p, conf, q


@pytest.mark.parametrize("start", STARTS)
@pytest.mark.parametrize("kind", ["all_nan", "empty", "conf_all_zero", "pose_nan", "sky"])
def test_unusable_chunks_fall_back_with_a_specific_reason(start, kind):
    """15 cases (5 kinds x 3 scenes): a chunk without a usable ground (all NaN, empty, every
    confidence 0, every bottom-row point far above the cameras) falls back (g None) with a
    reason; one NaN camera pose is either tolerated or named in the reason."""
    pts, conf, poses = chunk_arrays(start)
    if kind == "sky":
        pts[:, :, :, 1] = -50.0
        ops_ = []
    else:
        ops_ = [(kind, (0.3, 0.5) if kind == "pose_nan" else ())]
    pts, conf, poses = corrupt(pts, conf, poses, ops_, 0)
    inv = sgia.estimate_invariants(pts, conf, poses, sgia.SGIAConfig())
    assert_clean_invariants(inv)
    if kind != "pose_nan":
        assert inv.g is None and inv.reason
    elif inv.g is None:
        assert "pose" in inv.reason or "camera" in inv.reason


# ----------------------------------------------------------------------------- the hook
@functools.lru_cache(maxsize=None)
def _pair(start: int):
    m = _model()
    a = m.predict_chunk(range(start, start + F))
    b = m.predict_chunk(range(start + F - OV, start + 2 * F - OV))
    return a, b


def prediction(pts, conf, poses, first) -> ChunkPrediction:
    return ChunkPrediction(world_points=pts, conf=conf, cam_to_world=poses,
                           frame_indices=np.arange(first, first + pts.shape[0]))


@cases(120)
@given(st.sampled_from(STARTS), corruptions, corruptions, frames, st.integers(0, 2 ** 16))
def test_sgia_hook_never_raises_and_answers_a_valid_sim3_or_falls_back_with_a_reason(start, ops_a, ops_b, T, seed):
    """120 cases: a pair whose two chunks are each corrupted at random, chunk b in a random
    frame: SGIAPlugin.post_irls_alignment never raises; it answers None (keep the host)
    with a 'fallback:<reason>' record, or a valid Sim3 (finite, s > 0, a rotation) with
    the host's rotation; every record is strict JSON (realign writes it with
    allow_nan=False)."""
    a, b = _pair(start)
    pa, ca, Pa = (np.array(x, copy=True) for x in (a["world_points"], a["world_points_conf"], a["extrinsic"]))
    pb, cb, Pb = (np.array(x, copy=True) for x in (b["world_points"], b["world_points_conf"], b["extrinsic"]))
    pb, Pb = in_frame(T, pb, Pb)
    pa, ca, Pa = corrupt(pa, ca, Pa, ops_a, seed)
    pb, cb, Pb = corrupt(pb, cb, Pb, ops_b, seed + 1)
    chunk_a, chunk_b = prediction(pa, ca, Pa, start), prediction(pb, cb, Pb, start + F - OV)
    ov = min(OV, pa.shape[0], pb.shape[0])
    overlap = Overlap(pa[pa.shape[0] - ov:], ca[ca.shape[0] - ov:], pb[:ov], cb[:ov], conf_threshold=0.1)
    host = T.inverse()                      # any valid host transform
    plugin = sgia.SGIAPlugin(mode="sequential", seed=seed)
    result = plugin.post_irls_alignment(pipeline=None, pair_index=0, alignment=host, chunk_a=chunk_a,
                                        chunk_b=chunk_b, overlap=overlap, record=None)
    rec = plugin.diagnostics[-1]
    event("answered" if result is not None else "fallback")
    json.dumps(rec, allow_nan=False)
    if result is None:
        assert str(rec["source"]).startswith("fallback") and rec.get("reason"), rec
        assert rec["s_final"] == rec["s_host"] == host.s
    else:
        assert sim3_problem(result) is None
        assert np.allclose(result.R, host.R, atol=1e-12)          # SGIA keeps the host's rotation
        assert not str(rec["source"]).startswith("fallback")
        assert rec["s_final"] == pytest.approx(result.s)


@cases(10)
@given(st.sampled_from(STARTS), st.integers(0, 2 ** 16))
def test_sgia_hook_replaces_the_scale_on_clean_pairs(start, seed):
    """10 cases: the same pairs uncorrupted: SGIA answers (no fallback) with a scale near the
    simulator's true relative scale (within 5 %)."""
    a, b = _pair(start)
    chunk_a = prediction(a["world_points"], a["world_points_conf"], a["extrinsic"], start)
    chunk_b = prediction(b["world_points"], b["world_points_conf"], b["extrinsic"], start + F - OV)
    overlap = Overlap(chunk_a.world_points[-OV:], chunk_a.conf[-OV:], chunk_b.world_points[:OV],
                      chunk_b.conf[:OV], conf_threshold=0.1)
    truth = a["sim_meta"]["scale"] / b["sim_meta"]["scale"]
    plugin = sgia.SGIAPlugin(mode="sequential", seed=seed, max_host_deviation=None)
    result = plugin.post_irls_alignment(pipeline=None, pair_index=0, alignment=Sim3(truth), chunk_a=chunk_a,
                                        chunk_b=chunk_b, overlap=overlap, record=None)
    assert result is not None, plugin.diagnostics[-1]
    assert result.s / truth == pytest.approx(1.0, abs=0.05)
