"""The global scale solve (sgia_plugin.solve.chain) on synthetic chains with known truth.

Conventions: chunk k has log-scale y_k (y_0 = 0); pair k maps chunk k+1 into chunk k, so
its true scale is exp(y_k - y_{k+1}); the host measures it with a per-step log bias b; the
invariant of chunk k is exp(y_k + c) times noise.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sgia_plugin.solve.banded import tridiagonal_inverse_bands
from sgia_plugin.solve.chain import solve_chain, solve_global_scales
from sgia_plugin.solve.online import FixedLagSolver, solve_fixed_lag
from sgia_plugin.solve.settings import GlobalSettings


def make_chain(n=120, seed=0, bias=0.02, sigma_host=0.005, sigma_inv=0.01, missing=0.1, c=math.log(0.08)):
    rng = np.random.default_rng(seed)
    y = np.concatenate([[0.0], np.cumsum(rng.normal(0.0, 0.1, n - 1))])
    host = np.exp(y[:-1] - y[1:] + bias + rng.normal(0.0, sigma_host, n - 1))
    g = np.exp(y + c + rng.normal(0.0, sigma_inv, n))
    g[1:][rng.random(n - 1) < missing] = np.nan
    return y, host, g


def centred_rms(err):
    err = np.asarray(err, dtype=np.float64)
    err = err[np.isfinite(err)]
    return float(np.sqrt(np.mean((err - err.mean()) ** 2)))


# --------------------------------------------------------------------------- linear algebra
def test_tridiagonal_inverse_bands_match_the_dense_inverse():
    rng = np.random.default_rng(3)
    for m in (1, 2, 5, 40):
        d = rng.uniform(2.0, 4.0, m)
        e = rng.uniform(-1.0, 1.0, m - 1)
        T = np.diag(d) + np.diag(e, 1) + np.diag(e, -1)
        Ti = np.linalg.inv(T)
        diag, off = tridiagonal_inverse_bands(d, e)
        np.testing.assert_allclose(diag, np.diag(Ti), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(off, np.diag(Ti, 1), rtol=1e-12, atol=1e-14)


def test_banded_solve_and_leverages_equal_dense_weighted_least_squares():
    y, host, g = make_chain(n=30, seed=1)
    sh, sg = 0.005, 0.01
    st = GlobalSettings(loss="l2", host_sigma0=sh, invariant_sigma0=sg, sigma_prior_obs=1e12)
    sol = solve_global_scales(host, g, None, st)
    n = len(g)
    obs = np.flatnonzero(np.isfinite(g))
    A = np.zeros((n - 1 + obs.size, n + 1))              # unknowns y_1..y_{n-1}, c, b
    for i in range(n - 1):
        if i >= 1:
            A[i, i - 1] = 1.0
        A[i, i] = -1.0
        A[i, n] = 1.0
    for r, k in enumerate(obs):
        if k >= 1:
            A[n - 1 + r, k - 1] = 1.0
        A[n - 1 + r, n - 1] = 1.0
    z = np.concatenate([np.log(host), np.log(g[obs])])
    w = np.concatenate([np.full(n - 1, sh ** -2), np.full(obs.size, sg ** -2)])
    N = A.T @ (A * w[:, None])
    N[n, n] += st.bias_prior ** -2
    x = np.linalg.solve(N, A.T @ (w * z))
    Ni = np.linalg.inv(N)
    lev = w * np.einsum("ij,jk,ik->i", A, Ni, A)
    np.testing.assert_allclose(sol.log_scales[1:], x[: n - 1], atol=1e-10)
    assert sol.bias == pytest.approx(x[n], abs=1e-10)
    assert sol.bias_se == pytest.approx(math.sqrt(Ni[n, n]), rel=1e-8)
    np.testing.assert_allclose(sol.invariant_leverage[obs, 0], lev[n - 1:], atol=1e-10)
    np.testing.assert_allclose(sol.log_scale_se[1:], np.sqrt(np.diag(Ni)[: n - 1]), rtol=1e-8)


# --------------------------------------------------------------------------- accuracy
def test_bias_recovered_within_its_standard_error_and_scales_beat_either_source():
    errs, ses = [], []
    for seed in range(16):
        y, host, g = make_chain(seed=seed)
        sol = solve_global_scales(host, g)
        assert sol.status == "global" and sol.converged
        errs.append(sol.bias - 0.02)
        ses.append(sol.bias_se)
        assert abs(sol.bias - 0.02) <= 2.5 * sol.bias_se, (seed, sol.bias, sol.bias_se)
        # either source alone: the host's chain, and the invariants' own ratios (the pairwise rule)
        y_host = np.concatenate([[0.0], -np.cumsum(np.log(host))])
        y_inv = np.log(g) - np.log(g[0])
        have = np.isfinite(g)
        e_global = centred_rms((sol.log_scales - y)[have])
        assert e_global < centred_rms((y_inv - y)[have])
        assert e_global < centred_rms((y_host - y)[have])
    errs, ses = np.array(errs), np.array(ses)
    # the standard error is calibrated: most errors within one, the spread matches it
    assert np.mean(np.abs(errs) <= ses) >= 0.5
    assert 0.5 < np.std(errs) / np.mean(ses) < 2.0


@pytest.mark.parametrize("sigma_host,sigma_inv", [(0.005, 0.01), (0.008, 0.004), (0.004, 0.02)])
def test_noise_levels_are_estimated_from_the_residuals(sigma_host, sigma_inv):
    """Same starting values (0.01 / 0.01) for three different truths: the estimates follow
    the data (within 1.6x; the chain separates the two sources only through the residuals'
    structure)."""
    y, host, g = make_chain(n=400, seed=5, sigma_host=sigma_host, sigma_inv=sigma_inv, missing=0.0)
    sol = solve_global_scales(host, g, None, GlobalSettings(iterations=200))
    assert sigma_host / 1.6 < sol.sigma_host < 1.6 * sigma_host
    assert sigma_inv / 1.6 < sol.sigma_invariant[0] < 1.6 * sigma_inv


def test_noiseless_chain_with_missing_invariants_is_recovered_exactly():
    """Chunks without an invariant are bridged by the host's bias-corrected scales."""
    y, host, g = make_chain(n=60, seed=2, sigma_host=0.0, sigma_inv=0.0, missing=0.0)
    g[20:32] = np.nan                                     # a long stretch without ground
    sol = solve_global_scales(host, g)
    np.testing.assert_allclose(sol.log_scales, y, atol=1e-5)      # the weak priors pull by ~1e-6
    assert sol.bias == pytest.approx(0.02, abs=1e-5)
    np.testing.assert_allclose(sol.pair_scales, np.exp(y[:-1] - y[1:]), rtol=1e-5)


def test_bridged_chunks_follow_the_bias_corrected_host():
    y, host, g = make_chain(n=100, seed=4, sigma_host=0.002, sigma_inv=0.01, missing=0.0)
    g[40:55] = np.nan
    sol = solve_global_scales(host, g)
    gap = slice(40, 55)
    # relative to chunk 39 (the last one with an invariant), the bridge is the host's chain
    # corrected by the estimated bias, not the biased chain
    rel_true = y[gap] - y[39]
    rel_sol = sol.log_scales[gap] - sol.log_scales[39]
    rel_biased = -np.cumsum(np.log(host[39:54]))
    steps = np.arange(1, 16)
    np.testing.assert_allclose(rel_sol, rel_biased + sol.bias * steps, atol=0.02)
    assert np.max(np.abs(rel_sol - rel_true)) < 0.5 * np.max(np.abs(rel_biased - rel_true))


# --------------------------------------------------------------------------- robustness
@pytest.mark.parametrize("loss,max_weight", [("cauchy", 0.01), ("huber", 0.1)])
def test_outlier_invariant_is_downweighted_and_does_not_move_its_chunk(loss, max_weight):
    y, host, g = make_chain(n=80, seed=7, missing=0.0)
    st = GlobalSettings(loss=loss)
    clean = solve_global_scales(host, g, None, st)
    bad = g.copy()
    k = 40
    bad[k] *= 2.0                                          # one wrong ground plane
    sol = solve_global_scales(host, bad, None, st)
    assert sol.invariant_weights[k, 0] < max_weight
    others = np.delete(np.arange(80), k)
    assert np.median(sol.invariant_weights[others, 0]) > 0.8
    # its chunk stays within the noise of the clean solution
    assert abs(sol.log_scales[k] - y[k] - (clean.log_scales[k] - y[k])) < 2.0 * clean.log_scale_se[k]
    assert abs((sol.log_scales[k] - sol.log_scales[0]) - (y[k] - y[0])) < 4.0 * clean.log_scale_se[k] + 0.01
    summary = sol.summary()
    assert summary["n_downweighted"] >= 1


def test_confidence_weights_the_invariants():
    """A 2 % error on one invariant moves its chunk less when its confidence is low."""
    for seed in range(4):
        y, host, g = make_chain(n=80, seed=seed, missing=0.0, sigma_inv=0.01)
        noisy = g.copy()
        noisy[30] *= 1.02
        shift = []
        for c30 in (1.0, 0.05):
            conf = np.ones(80)
            conf[30] = c30
            clean = solve_global_scales(host, g, conf)
            moved = solve_global_scales(host, noisy, conf)
            shift.append(abs(moved.log_scales[30] - clean.log_scales[30]))
        assert shift[1] < 0.5 * shift[0], (seed, shift)


# --------------------------------------------------------------------------- degenerate inputs
def test_no_invariant_at_all_gives_exactly_the_host_chain():
    _, host, _ = make_chain(n=25, seed=9)
    for inv in ([None] * 25, [np.nan] * 25, np.zeros(25), -np.ones(25)):
        sol = solve_global_scales(host, inv)
        assert sol.status == "host chain (no invariant)"
        assert np.array_equal(sol.pair_scales, host)
        assert sol.bias == 0.0


def test_one_invariant_only_fixes_the_offset():
    _, host, g = make_chain(n=25, seed=9)
    one = np.full(25, np.nan)
    one[7] = g[7]
    sol = solve_global_scales(host, one)
    assert sol.status == "host chain (one invariant)"
    assert np.array_equal(sol.pair_scales, host)
    assert sol.offsets[0] == pytest.approx(math.log(g[7]) - sol.log_scales[7])


def test_two_chunks_and_tiny_chains():
    sol = solve_global_scales([0.9], [1.0, 1.2])
    assert np.all(np.isfinite(sol.pair_scales)) and sol.pair_scales.shape == (1,)
    sol = solve_global_scales([], [1.0])
    assert sol.pair_scales.shape == (0,)


def test_bad_inputs_raise_value_errors_not_nans():
    with pytest.raises(ValueError):
        solve_global_scales([1.0, np.nan], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError):
        solve_global_scales([1.0, -2.0], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError):
        solve_global_scales([1.0], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError):
        GlobalSettings(loss="tukey")
    # non-finite invariants / confidences are missing values, not errors
    _, host, g = make_chain(n=30, seed=10)
    g[3], g[4] = np.inf, -1.0
    conf = np.ones(30)
    conf[5], conf[6] = np.nan, -1.0
    sol = solve_global_scales(host, g, conf)
    assert np.all(np.isfinite(sol.pair_scales)) and np.all(sol.pair_scales > 0)
    assert np.isnan(sol.invariant_residuals[3:7, 0]).all()


def test_deterministic_bit_identical():
    _, host, g = make_chain(n=150, seed=11)
    a = solve_global_scales(host, g)
    b = solve_global_scales(host.copy(), g.copy())
    assert np.array_equal(a.log_scales, b.log_scales) and np.array_equal(a.pair_scales, b.pair_scales)
    assert a.bias == b.bias and a.iterations == b.iterations


def test_two_invariant_kinds_get_their_own_offsets():
    y, host, g = make_chain(n=80, seed=12, missing=0.0)
    rng = np.random.default_rng(0)
    w = np.exp(y + math.log(0.7) + rng.normal(0, 0.02, 80))
    sol = solve_global_scales(host, np.stack([g, w], axis=1), np.ones((80, 2)))
    assert sol.offsets[0] == pytest.approx(math.log(0.08), abs=0.01)
    assert sol.offsets[1] == pytest.approx(math.log(0.7), abs=0.02)
    assert sol.sigma_invariant[1] > sol.sigma_invariant[0]


def test_solve_time_for_150_chunks_is_milliseconds():
    import time
    _, host, g = make_chain(n=150, seed=13)
    solve_global_scales(host, g)
    t0 = time.perf_counter()
    for _ in range(5):
        solve_global_scales(host, g)
    ms = (time.perf_counter() - t0) / 5 * 1e3
    assert ms < 200.0, ms                                 # ~10 ms on a busy 2-core machine


# --------------------------------------------------------------------------- online (fixed lag)
def test_online_commits_every_chunk_once_and_beats_the_pairwise_rule():
    y, host, g = make_chain(n=90, seed=14)
    g[50] *= 1.5
    on = solve_fixed_lag(host, g, window=15, lag=0)
    assert np.all(np.isfinite(on.log_scales)) and on.log_scales[0] == 0.0
    assert len(on.solve_ms) == 89
    y_inv = np.log(g) - np.log(g[0])
    have = np.isfinite(g)
    assert centred_rms((on.log_scales - y)[have]) < centred_rms((y_inv - y)[have])


def test_online_with_full_window_and_lag_equals_the_global_solve():
    y, host, g = make_chain(n=40, seed=15)
    glob = solve_global_scales(host, g)
    on = solve_fixed_lag(host, g, window=41, lag=39)
    np.testing.assert_allclose(on.log_scales, glob.log_scales, atol=1e-5)


def test_online_lag_trades_latency_for_accuracy():
    errs = {0: [], 5: []}
    for seed in range(6):
        y, host, g = make_chain(n=80, seed=20 + seed)
        for lag in errs:
            on = solve_fixed_lag(host, g, window=20, lag=lag)
            errs[lag].append(centred_rms(on.log_scales - y))
    assert np.mean(errs[5]) < np.mean(errs[0])


def test_online_without_invariants_is_exactly_the_host_chain():
    _, host, _ = make_chain(n=30, seed=16)
    on = solve_fixed_lag(host, [None] * 30, window=8, lag=0)
    assert np.array_equal(on.pair_scales, host)


def test_fixed_lag_solver_validates_its_settings():
    with pytest.raises(ValueError):
        FixedLagSolver(np.array([0.0]), np.array([1.0]), window=3, lag=2)
    with pytest.raises(ValueError):
        FixedLagSolver(np.array([0.0]), np.array([1.0]), window=5, lag=-1)


def test_solve_chain_with_fixed_prefix_keeps_it():
    y, host, g = make_chain(n=30, seed=17)
    sol = solve_chain(np.log(host), np.log(g)[:, None], np.ones((30, 1)), GlobalSettings(), fixed=y[:5])
    np.testing.assert_array_equal(sol.log_scales[:5], y[:5])
