"""The float32 (numba-path) IRLS above EXACT_SUM_MAX: the host's element-by-element float32 sums
at any size, in blocks (numpy) or compiled (numba, optional), against the whole-array reference."""

from __future__ import annotations

import numpy as np
import pytest

from chunk_adapters.align import irls, irls_seq32
from chunk_adapters.align.irls import exact_median


def _problem(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    src = (rng.normal(size=(n, 3)) * [5, 1, 20] + [3, -1, 30]).astype(np.float32)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    dst = (0.7 * src @ q.T + [1, 2, 3] + rng.normal(scale=0.05, size=(n, 3))).astype(np.float32)
    dst[::50] += 3.0                                   # outliers: the Huber weights matter
    w = rng.uniform(0.5, 3, n).astype(np.float32)
    return src, dst, w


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


def test_compiled_gather_equals_the_numpy_correspondences():
    pytest.importorskip("numba")
    irls_seq32._KERNELS = None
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
        rows, w_rows = irls_seq32.gather_rows(p1, c1, p2, c2, 1.0, m)
        assert np.array_equal(np.stack(rows[:3], axis=1), pts1)
        assert np.array_equal(np.stack(rows[3:], axis=1), pts2)
        assert np.array_equal(w_rows, w)
        assert 0 < w.shape[0] < c1.size
