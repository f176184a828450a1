"""The one-pass pixel selections (core/pixel_kernels.py) give the numpy expressions' answers:
the median bracket, the seams' confident pixels, the overlap centroid; and the cheaper chunk
checks (all_finite, sampled confidence scale, overlap medians taken ahead) decide as before."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from chunk_adapters.align import irls
from chunk_adapters.core import pixel_kernels as pk
from chunk_adapters.core.overlap import Overlap
from chunk_adapters.core.prediction import all_finite, finite_ratio
from vggt_align.dense.host_rules import confident_mask


@pytest.fixture
def kernels(monkeypatch):
    pytest.importorskip("numba")
    monkeypatch.delenv("VGGT_ALIGN_NO_NUMBA", raising=False)
    monkeypatch.setattr(pk, "_MODULE", None)
    assert pk.kernels_enabled()
    yield
    pk._MODULE = None


def _pair(seed=0, shape=(5, 30, 40)):
    rng = np.random.default_rng(seed)
    pa = rng.normal(size=shape + (3,)).astype(np.float32) * 4
    pb = (pa * 0.9 + rng.normal(scale=0.02, size=pa.shape)).astype(np.float32)
    ca = (1 + rng.exponential(size=shape)).astype(np.float32)
    cb = (1 + rng.exponential(size=shape)).astype(np.float32)
    pa[0, 1, 2, 0] = np.nan
    pb[1, 2, 3, 2] = np.inf
    ca[2, 3, 4] = np.nan
    cb[3, 4, 5] = 0.0
    return pa, ca, pb, cb


def test_count_and_gather_is_the_numpy_bracket(kernels):
    rng = np.random.default_rng(1)
    for v in (rng.normal(size=100_001).astype(np.float32), rng.normal(size=5000), np.full(10, np.nan)):
        lo, hi = -0.2, 0.5
        below, inside = pk.count_and_gather(v, lo, hi)
        assert below == int(np.count_nonzero(v < lo))
        assert inside.dtype == v.dtype and np.array_equal(inside, v[(v >= lo) & (v <= hi)])
    assert pk.count_and_gather(np.arange(10), 1, 3) is None          # not a float array: numpy's path


def test_seam_pixel_count_and_ranks_are_the_numpy_selection(kernels):
    """count_pair_pixels is the size of the numpy selection and pair_pixels_at its entries at
    the given ranks (any subset, the first and the last included); a rank past the end is named."""
    pa, ca, pb, cb = _pair()
    ta, tb = np.float32(1.6), np.float32(1.3)
    keep = confident_mask(ca, ta) & confident_mask(cb, tb)
    pts_ok = np.isfinite(pa.sum(-1)) & np.isfinite(pb.sum(-1))
    expect = np.flatnonzero((keep & pts_ok).reshape(-1))
    n = pk.count_pair_pixels(ca, cb, ta, tb, pa, pb)
    assert n == expect.size and 0 < n < ca.size
    ranks = np.sort(np.random.default_rng(1).choice(n, size=n // 3, replace=False))
    ranks[0], ranks[-1] = 0, n - 1
    got = pk.pair_pixels_at(ca, cb, ta, tb, pa, pb, ranks)
    assert got.dtype == np.int64 and np.array_equal(got, expect[ranks])
    assert np.array_equal(pk.pair_pixels_at(ca, cb, ta, tb, pa, pb, np.arange(n)), expect)
    assert pk.pair_pixels_at(ca, cb, ta, tb, pa, pb, np.zeros(0, dtype=np.int64)).size == 0
    with pytest.raises(ValueError, match="1 of 2 ranks are past the selected pixels"):
        pk.pair_pixels_at(ca, cb, ta, tb, pa, pb, np.array([0, n]))
    assert pk.count_pair_pixels(ca.astype(np.float64), cb, ta, tb, pa, pb) is None


def test_confident_chunk_pixels_is_the_numpy_selection(kernels, monkeypatch):
    from vggt_align.dense.host_rules import confident_pixels

    pa, ca, _, _ = _pair(6)
    t = np.float32(1.7)
    expect = np.flatnonzero((confident_mask(ca, t) & np.isfinite(pa.sum(-1))).reshape(-1))
    got = pk.confident_chunk_pixels(ca, t, pa)
    assert np.array_equal(got, expect) and 0 < got.size < ca.size
    assert np.array_equal(confident_pixels(ca, t, pa), expect)
    monkeypatch.setattr(pk, "_MODULE", False)
    assert np.array_equal(confident_pixels(ca, t, pa), expect)          # numpy's path: the same pixels


@pytest.mark.parametrize("side", ["a", "b"])
@pytest.mark.parametrize("with_mask", [False, True])
def test_centroid_with_and_without_the_kernel_agree(kernels, monkeypatch, side, with_mask):
    pa, ca, pb, cb = _pair(2)
    mask = np.random.default_rng(3).uniform(size=ca.shape) > 0.3 if with_mask else None
    ov = Overlap(pa, ca, pb, cb, conf_threshold=1.4, mask=mask)
    fast = ov.centroid(side)
    monkeypatch.setattr(pk, "_MODULE", False)                       # numpy's path
    slow = ov.centroid(side)
    assert np.abs(fast - slow).max() <= 1e-12 * (1 + np.abs(slow).max())
    assert np.abs(slow).max() > 0.01


def test_centroid_without_a_valid_pixel_is_the_mean_of_finite_points(kernels):
    pa, ca, pb, cb = _pair(4)
    ov = Overlap(pa, ca, pb, cb, conf_threshold=1e9)
    pts = pb.reshape(-1, 3).astype(np.float64)
    assert np.allclose(ov.centroid("b"), pts[np.isfinite(pts).all(1)].mean(0))


def test_numba_can_be_switched_off(monkeypatch):
    monkeypatch.setenv("VGGT_ALIGN_NO_NUMBA", "1")
    monkeypatch.setattr(pk, "_MODULE", None)
    assert not pk.kernels_enabled()
    pa, ca, pb, cb = _pair()
    assert pk.count_pair_pixels(ca, cb, 1.0, 1.0, pa, pb) is None
    assert pk.pair_pixels_at(ca, cb, 1.0, 1.0, pa, pb, np.arange(3)) is None
    assert pk.weighted_point_sums(pa, pb, ca, cb, 1.0, None, "b") is None
    monkeypatch.setattr(pk, "_MODULE", None)


def test_all_finite_and_the_finite_ratio():
    a = np.ones((100, 7), np.float32)
    assert all_finite(a) and finite_ratio(a) == 1.0
    big = np.full(1000, 3e38, np.float32)                           # finite, but its sum overflows
    assert all_finite(big) and finite_ratio(big) == 1.0
    a[3, 2] = np.nan
    a[5, 1] = -np.inf
    assert not all_finite(a) and finite_ratio(a) == pytest.approx(698 / 700)
    assert all_finite(np.zeros(0)) and all_finite(np.arange(5))


def test_overlap_medians_taken_ahead_are_the_ones_the_rule_uses(monkeypatch):
    rng = np.random.default_rng(5)
    conf = (1 + rng.exponential(size=(40, 30, 60))).astype(np.float32)   # > 65,536 values per overlap
    conf.flags.writeable = False
    irls._MEDIANS.clear()
    irls.prime_overlap_medians(conf, 12)
    calls = []
    real = irls.exact_median
    monkeypatch.setattr(irls, "exact_median", lambda a: calls.append(a.shape) or real(a))
    thr = irls.conf_threshold_rule(conf[conf.shape[0] - 12:], conf[:12])   # the views a host's loop cuts
    assert calls == []                                                   # both medians came from the cache
    assert thr == float(min(np.median(conf[-12:]), np.median(conf[:12])) * 0.1)
    irls.prime_overlap_medians(conf, 0)                                  # nothing to take: no error
    irls.prime_overlap_medians(conf, 41)


def test_a_failing_warm_up_is_logged_and_the_run_goes_on(tmp_path, caplog):
    from chunk_adapters.io import chunk_run
    from vggt_align.cli import main
    from vggt_align.realign import realign

    d = tmp_path / "chunks"
    assert main(["-q", "simulate", "--out", str(d), "--max-frames", "90", "--chunk-size", "30", "--overlap", "10",
                 "--height", "16", "--width", "52"]) == 0
    seen = []
    real = chunk_run.ChunkRun.warm_with

    def failing_warm(self, fn):
        if fn is None:
            return real(self, None)

        def warm(i, dct):
            seen.append(i)
            raise RuntimeError("boom")
        return real(self, warm)

    ref = realign(d, tmp_path / "ref", max_cache_bytes=1)
    chunk_run.ChunkRun.warm_with = failing_warm
    try:
        with caplog.at_level(logging.WARNING):
            got = realign(d, tmp_path / "out", max_cache_bytes=1)
    finally:
        chunk_run.ChunkRun.warm_with = real
    assert seen and "warming chunk" in caplog.text and "boom" in caplog.text
    assert np.array_equal(got.poses, ref.poses)


def test_a_broadcast_array_is_checked_on_its_stored_values():
    from chunk_adapters.core.prediction import distinct_view

    row = np.array([1.0, 2.0, np.nan], np.float32)
    wide = np.broadcast_to(row, (1000, 3))
    view = distinct_view(wide)
    assert view.shape == (1, 3) and np.shares_memory(view, row)
    assert not all_finite(wide) and all_finite(np.broadcast_to(np.zeros((), np.float32), (50, 60)))
    plain = np.arange(6.0).reshape(2, 3)
    assert distinct_view(plain) is plain


def test_image_overlap_inference_confirms_on_every_value():
    from chunk_adapters.io.chunk_run import _image_overlaps

    rng = np.random.default_rng(7)
    frames = rng.random((50, 3, 8, 40)).astype(np.float32)
    prev, cur = frames[:30], frames[20:50].copy()
    assert _image_overlaps(prev, cur) == {10}
    cur[0, 1, 5, 3] += 0.5          # a value the sparse sample does not see: the candidate is refused
    assert _image_overlaps(prev, cur) == set()


@pytest.mark.parametrize("values", [[1.0, -0.0, 0.0], [0.0, -0.0], [1.0, np.nan], [1.0, -np.inf], [np.inf],
                                    [1.0, -1e-30], [-0.0, 2.0], [], [3.0] * 1000 + [-2.0]])
def test_float32_signs_are_numpys_tests(kernels, values):
    """(all finite, none negative, some positive) from the bits, as numpy's comparisons say
    (the last two only of a finite array); -0.0 is neither negative nor positive."""
    v = np.array(values, dtype=np.float32)
    finite = bool(np.isfinite(v).all())
    want = (finite, finite and bool((v >= 0).all()), finite and bool((v > 0).any()))
    assert pk.float32_signs(v) == want
    assert pk.float32_signs(v.astype(np.float64)) is None                # another dtype: numpy's checks
    if v.size >= 3:
        assert pk.float32_signs(v[::2]) is None                           # not contiguous: numpy's checks


def test_centroid_halves_on_two_cores_are_one_pass_within_rounding(kernels, monkeypatch):
    """At real size the centroid sums the two halves of the frames at once; their sum is the
    single pass's within float64 rounding, and the same with one thread or two."""
    import chunk_adapters.core.overlap as overlap_mod

    pa, ca, pb, cb = _pair(5, shape=(6, 120, 200))
    ov = Overlap(pa, ca, pb, cb, conf_threshold=1.4)
    got = {}
    for threads in ("1", "2"):
        monkeypatch.setenv("VGGT_ALIGN_IRLS_THREADS", threads)
        got[threads] = ov.centroid("b")
    assert got["1"].tobytes() == got["2"].tobytes()
    monkeypatch.setattr(overlap_mod, "SPLIT_PIXELS", 1 << 40)          # one pass
    whole = ov.centroid("b")
    assert np.abs(got["2"] - whole).max() <= 1e-13 * (1 + np.abs(whole).max())
    assert got["2"].tobytes() != np.zeros(3).tobytes()
