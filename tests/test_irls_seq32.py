"""The float32 (numba-path) IRLS above EXACT_SUM_MAX: the host's element-by-element float32 sums
at any size, in blocks (numpy) or compiled (numba, optional), against the whole-array reference."""

from __future__ import annotations

import numpy as np
import pytest
from irls_problems import similarity_problem as _problem

from chunk_adapters.align import irls, irls_seq32, irls_split
from chunk_adapters.align.irls import exact_median


@pytest.fixture(params=["numpy", "numba"])
def engine_mode(request, monkeypatch):
    """The engine's two back ends; the numba one only where numba is installed."""
    if request.param == "numba":
        pytest.importorskip("numba")
        monkeypatch.delenv("VGGT_ALIGN_NO_NUMBA", raising=False)
    else:
        monkeypatch.setenv("VGGT_ALIGN_NO_NUMBA", "1")
    monkeypatch.setattr(irls_seq32, "_KERNELS", None)
    yield request.param
    irls_seq32._KERNELS = None


def test_sequential_sums_equal_the_whole_array_reference_bit_for_bit(engine_mode):
    n = 3 * irls_seq32.BLOCK + 1234                    # several blocks and a partial one
    src, dst, w = _problem(n)
    ref = irls._ExactFloat32Engine(src, dst, w)        # np.cumsum over the whole array
    E = irls_seq32.SequentialFloat32Engine(src, dst, w)
    assert (E.kernels is not None) == (engine_mode == "numba")
    f_ref, f = ref.first_fit(True, "spread"), E.first_fit(True, "spread")
    assert f[0] == f_ref[0]                            # the scale: float32 chains only, bit for bit
    fit = f_ref
    for _ in range(3):
        new_ref, err_ref = ref.step(fit, 0.1, True, "spread")
        new, err = E.step(fit, 0.1, True, "spread")
        assert new[0] == new_ref[0]
        assert err == err_ref                          # the Huber error (numpy's sum of the whole array)
        # H is summed in float64 (the host's is one BLAS product): rotation within float32 rounding
        assert np.abs(new[1].astype(np.float64) - new_ref[1]).max() < 1e-6
        assert np.abs(new[2].astype(np.float64) - new_ref[2]).max() < 1e-4
        fit = new_ref


def test_robust_fit_above_the_exact_size_matches_the_reference(engine_mode, monkeypatch):
    src, dst, w = _problem(irls.EXACT_SUM_MAX + 5000, seed=1)
    got = irls.robust_weighted_estimate_sim3(src, dst, w, align_method="numba")
    monkeypatch.setattr(irls, "EXACT_SUM_MAX", 1 << 62)         # the element-by-element reference
    ref = irls.robust_weighted_estimate_sim3(src, dst, w, align_method="numba")
    # each step's scale is the reference's bit for bit given the same fit (test above); over the
    # iterations the float64 H moves the rotation by ~1e-7 and so the next residuals: a few ulps
    assert abs(got[0] - ref[0]) < 1e-6 * ref[0]
    assert np.abs(got[1] - ref[1]).max() < 1e-6
    assert np.abs(got[2] - ref[2]).max() < 1e-4
    assert abs(got[0] - 0.7) < 1e-3                              # and it is the right answer


def test_zero_weights_raise_the_hosts_error(engine_mode):
    src, dst, w = _problem(irls.EXACT_SUM_MAX + 10)
    with pytest.raises(ValueError, match="Total weight too small"):
        irls.robust_weighted_estimate_sim3(src, dst, np.zeros_like(w), align_method="numba")


@pytest.mark.parametrize("n", [(1 << 16), (1 << 16) + 1, 2_000_001])
def test_exact_median_is_numpys_median(n):
    rng = np.random.default_rng(n)
    cases = [(1 + np.exp(rng.normal(size=n))).astype(np.float32),
             rng.integers(1, 5, n).astype(np.float32),                 # ties at the middle
             np.sort(rng.uniform(1, 2, n)).astype(np.float32),         # sorted: a strided sample is biased
             rng.normal(size=n)]                                       # float64, negative and positive
    for a in cases:
        m, ref = exact_median(a), np.median(a)
        assert m.dtype == ref.dtype and m == ref
    a = cases[0].copy()
    a[7] = np.nan
    assert np.isnan(exact_median(a))


def test_compiled_gather_equals_the_numpy_correspondences(monkeypatch):
    pytest.importorskip("numba")
    monkeypatch.delenv("VGGT_ALIGN_NO_NUMBA", raising=False)    # the compiled kernel, whatever the caller's setting
    monkeypatch.setattr(irls_split, "_KERNELS", None)
    rng = np.random.default_rng(3)
    shape = (4, 40, 50)
    p1 = rng.normal(size=shape + (3,)).astype(np.float32)
    p2 = rng.normal(size=shape + (3,)).astype(np.float32)
    c1 = rng.uniform(0, 3, shape).astype(np.float32)
    c2 = rng.uniform(0, 3, shape).astype(np.float32)
    p1[0, 3, 4, 1] = np.nan
    p2[1, 5, 6, 2] = np.inf
    mask = rng.uniform(size=shape) > 0.2
    for m in (None, mask):
        pts1, pts2, w = irls.overlap_correspondences(p1, c1, p2, c2, 1.0, m)
        src, dst, w_rows = irls_split.gather_split(p1, c1, p2, c2, 1.0, m)
        assert np.array_equal(np.stack(dst, axis=1), pts1)
        assert np.array_equal(np.stack(src, axis=1), pts2)
        assert np.array_equal(w_rows, w)
        assert 0 < w.shape[0] < c1.size


# ---------------------------------------------------------------- numpy's pairwise sum, compiled
_SUM_SIZES = (list(range(0, 21)) + list(range(120, 137)) + [255, 256, 257, 1000, 1001, 1023, 1024, 1025, 4095,
              4096, 4097, 8191, 8192, 8193, 65535, 65537, 100_003, 1_000_003, 2_213_812])


def _sum_cases(n: int, rng):
    return [rng.uniform(0, 1, n).astype(np.float32),                 # weights
            (rng.normal(size=n) * 1e3).astype(np.float32),           # signed: cancellation
            np.exp(rng.normal(size=n) * 6).astype(np.float32),       # 1e-16 .. 1e16: every ulp shows
            -np.zeros(n, dtype=np.float32)]                          # -0.0 only: the sign of zero


def test_compiled_pairwise_sum_is_numpys_sum_bit_for_bit():
    """The step's in-pass sums (numpy's pairwise tree, leaf by leaf) equal ``np.sum`` at every
    size: below 8, one leaf, the halving split (multiples of 8), odd tails, millions."""
    K = pytest.importorskip("chunk_adapters.align.irls_seq32_numba")
    rng = np.random.default_rng(11)
    for n in _SUM_SIZES:
        lens, ops = K.pairwise_plan(n)
        assert lens.sum() == n and lens.max(initial=0) <= K.PW_LEAF
        assert (ops == 1).sum() == lens.size and (ops == 0).sum() == lens.size - 1
        if n > K.PW_LEAF:
            assert lens.min() >= 64 and (np.cumsum(lens)[:-1] % 8 == 0).all()   # leaves start at multiples of 8
        for a in _sum_cases(n, rng):
            got = np.float32(K.pairwise_sum(a, lens, ops))
            assert got.tobytes() == np.sum(a).tobytes(), (n, a[:3])
    assert irls_seq32._sums_match_numpy(K)                   # this numpy: the steps take the in-pass sums


@pytest.mark.parametrize("n", [1, 7, 129, 5000, 3 * 4096 + 77])
def test_step_kernel_sums_are_np_sum_of_its_weights_and_losses(n):
    """``step_weights`` returns ``np.sum(C)`` and ``np.sum(L)`` of the arrays it computes (with
    ``L`` stored to check), and without storing ``L`` the same ``C`` and sums."""
    K = pytest.importorskip("chunk_adapters.align.irls_seq32_numba")
    src, dst, w = _problem(max(n, 200), seed=n)
    s, R, t = irls._Float32Fits(src, dst).fit(w, True, "spread")      # the fit: inliers and outliers
    src, dst, w = src[:n], dst[:n], w[:n]
    rows = [np.ascontiguousarray(r) for r in (*src.T, *dst.T)]
    lens, ops = K.pairwise_plan(n)
    C, L, sums = np.empty(n, np.float32), np.empty(n, np.float32), np.empty(2, np.float32)
    K.step_weights(*rows, w, s, R, t, 0.1, C, L, lens, ops, sums)
    assert sums[0].tobytes() == C.sum().tobytes() and sums[1].tobytes() == L.sum().tobytes()
    assert 0 < (C < w).sum() < n or n < 60                   # points beyond delta and within: both branches
    C2, sums2 = np.empty(n, np.float32), np.empty(2, np.float32)
    K.step_weights(*rows, w, s, R, t, 0.1, C2, np.empty(0, np.float32), lens, ops, sums2)
    assert C2.tobytes() == C.tobytes() and sums2.tobytes() == sums.tobytes()


def test_fit_sums_chains_are_the_sequential_float32_sums():
    """The fit's float32 sums (weights divided in place first) are the element-by-element chains
    of the whole arrays (``np.cumsum``), bit for bit; ``H`` within float32 rounding."""
    K = pytest.importorskip("chunk_adapters.align.irls_seq32_numba")
    K = (K.fit_sums,)
    n = 5 * 256 + 77
    src, dst, w = _problem(n, seed=4)
    rows = [np.ascontiguousarray(r) for r in (*src.T, *dst.T)]
    denom = np.float32(w.sum() + np.float32(1e-12))
    seq = lambda v: np.cumsum(v, dtype=np.float32)[-1]       # noqa: E731
    for divide in (False, True):
        ww, out = w.copy(), np.empty(9, np.float32)
        H = K[0](*rows, ww, denom, divide, out)
        wd = w / denom if divide else w
        assert ww.tobytes() == wd.tobytes()                   # the host's in-place ``combined /= ...``
        total = seq(wd)
        wn = wd / total
        mu = np.array([seq(wn * r) for r in rows], dtype=np.float32)
        c = [rows[j] - mu[j] for j in range(6)]
        var = [seq(wn * ((c[o] * c[o] + c[o + 1] * c[o + 1]) + c[o + 2] * c[o + 2])) for o in (0, 3)]
        assert out.tobytes() == np.array([total, *mu, *var], dtype=np.float32).tobytes()
        H_ref = (np.stack(c[:3]).astype(np.float64) * wn) @ np.stack(c[3:]).astype(np.float64).T
        assert np.abs(H - H_ref).max() < 1e-6 * np.abs(H_ref).max()


def test_steps_fall_back_to_np_sum_with_another_numpy(monkeypatch):
    """Where the compiled pairwise sum is not this numpy's (the self-check fails), the steps
    store the losses and take ``np.sum``: the same fits and errors."""
    pytest.importorskip("numba")
    monkeypatch.delenv("VGGT_ALIGN_NO_NUMBA", raising=False)
    monkeypatch.setattr(irls_seq32, "_KERNELS", None)
    src, dst, w = _problem(3 * 4096 + 5, seed=7)
    runs = []
    for match in (True, False):
        monkeypatch.setattr(irls_seq32, "_sums_match_numpy", lambda kernels, m=match: m)
        irls_seq32._KERNELS = None
        E = irls_seq32.SequentialFloat32Engine(src, dst, w)
        assert E._sums_in_pass is match and E._loss.shape[0] == (0 if match else w.shape[0])
        fit = E.first_fit(True, "spread")
        out = [fit]
        for _ in range(3):
            fit, err = E.step(fit, 0.1, True, "spread")
            out.append((fit, err))
        runs.append(out)
    irls_seq32._KERNELS = None
    assert repr(runs[0]) == repr(runs[1])
    assert all(np.array_equal(a[0][1], b[0][1]) and a[1] == b[1] for a, b in zip(runs[0][1:], runs[1][1:]))


def test_prefetch_hint_changes_no_value():
    """The spreads' pass's cache hint (``llvm.prefetch`` where it can be emitted, else a no-op)
    reads nothing into any value: the probe returns its array's first element."""
    K = pytest.importorskip("chunk_adapters.align.irls_seq32_numba")
    assert K.prefetch in (K._prefetch_hint, K._no_prefetch)
    a = np.array([2.5, -1.0], dtype=np.float32)
    assert K._prefetch_probe(a) == np.float32(2.5)
    assert np.array_equal(a, [2.5, -1.0])


def test_leaf_sums_are_numpys_at_every_length_and_offset():
    """numpy's pairwise leaf (at most 128 elements), scalar and as one 8-lane vector, equals
    ``np.sum`` of the slice at every length and at unaligned starts."""
    K = pytest.importorskip("chunk_adapters.align.irls_seq32_numba")
    rng = np.random.default_rng(12)
    a = np.exp(rng.normal(size=400) * 6).astype(np.float32)
    a[::7] *= -1
    for start in range(9):
        for k in range(K.PW_LEAF + 1):
            ref = np.sum(a[start:start + k])
            simd, scalar = K._leaf_probe(a, start, k)
            assert np.float32(np.float32(0.0) + simd).tobytes() == ref.tobytes(), (start, k)
            assert np.float32(np.float32(0.0) + scalar).tobytes() == ref.tobytes(), (start, k)
    assert K.leaf_sum in (K._leaf_sum_simd, K._leaf_sum)


@pytest.mark.parametrize("n", [0, 1, 7, 8, 15, 256, 1001, 70_003])
def test_vector_lane_means_are_the_six_scalar_chains(n):
    """The means' six chains as lanes of one float32 vector equal the six scalar chains (and so
    ``np.cumsum`` of the products) bit for bit, tails of every length included."""
    K = pytest.importorskip("chunk_adapters.align.irls_seq32_numba")
    assert K.means_chains in (K._means_vector, K._means_scalar)
    src, dst, w = _problem(max(n, 1), seed=n + 3)
    rows = [np.ascontiguousarray(r[:n]) for r in (*src.T, *dst.T)]
    w = w[:n].copy()
    total = np.float32(700.5)
    a, b = np.zeros(8, dtype=np.float32), np.zeros(8, dtype=np.float32)
    K._means_vector(*rows, w, total, n, a)
    K._means_scalar(*rows, w, total, n, b)
    assert a[:6].tobytes() == b[:6].tobytes()
    wn = w / total
    ref = [np.cumsum(wn * r, dtype=np.float32)[-1] if n else np.float32(0.0) for r in rows]
    assert a[:6].tobytes() == np.array(ref, dtype=np.float32).tobytes()


def _cross_in_its_order(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """``P Q^T`` summed in the order ``_cross`` documents: per entry 8 float32 lanes over the
    groups of 8 columns, the tail added to lane 0, the lanes as a tree, widened to float64."""
    k = P.shape[1]
    k8 = k - k % 8
    H = np.zeros((3, 3))
    for a in range(3):
        for b in range(3):
            lanes = np.zeros(8, dtype=np.float32)
            for g in range(0, k8, 8):
                lanes = lanes + P[a, g:g + 8] * Q[b, g:g + 8]
            for i in range(k8, k):
                lanes[0] = np.float32(lanes[0] + np.float32(P[a, i] * Q[b, i]))
            r = lanes
            H[a, b] = np.float64(((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7])))
    return H


@pytest.mark.parametrize("k", [0, 1, 7, 8, 13, 256])
def test_cross_products_have_the_order_written_in_the_code(k):
    """``H``'s block sums are the documented lanes and tree bit for bit (no reassociation left
    to the compiler: a kernel compiled in the process and one loaded from numba's cache give
    the same ``H``), and within float32 rounding of the float64 product."""
    K = pytest.importorskip("chunk_adapters.align.irls_seq32_numba")
    rng = np.random.default_rng(k + 11)
    P = rng.normal(size=(3, 256)).astype(np.float32)
    Q = rng.normal(size=(3, 256)).astype(np.float32)
    H = np.zeros((3, 3))
    K._cross(P, Q, k, H)
    ref = _cross_in_its_order(P[:, :k], Q[:, :k])
    assert H.tobytes() == ref.tobytes()
    exact = P[:, :k].astype(np.float64) @ Q[:, :k].astype(np.float64).T
    assert np.abs(H - exact).max() <= 1e-5 * max(1.0, np.abs(exact).max())
