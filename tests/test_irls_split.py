"""Two cores for the float32 IRLS (align/irls_split.py): the step's halves on two threads give
every fit and Huber error of one thread bit for bit, the split gather equals the host's
correspondences, and the loop skips only the fit the host would discard."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from irls_problems import similarity_problem as _problem  # noqa: E402

from chunk_adapters.align import irls, irls_seq32, irls_split  # noqa: E402


def _rows(a: np.ndarray):
    return tuple(np.ascontiguousarray(a[:, j]) for j in range(3))


@pytest.fixture(autouse=True)
def _numba_on(monkeypatch):
    monkeypatch.delenv("VGGT_ALIGN_NO_NUMBA", raising=False)
    monkeypatch.setattr(irls_seq32, "_KERNELS", None)
    monkeypatch.setattr(irls_split, "_KERNELS", None)
    yield
    irls_seq32._KERNELS = None
    irls_split._KERNELS = None


def _engine(src, dst, w, workspace=None):
    return irls_seq32.SequentialFloat32Engine(None, None, w, rows=_rows(src) + _rows(dst), workspace=workspace)


@pytest.mark.parametrize("using_sim3,scale_rule", [(True, "spread"), (False, "spread"), (True, "umeyama")])
def test_two_threads_give_every_fit_and_error_of_one_bit_for_bit(monkeypatch, using_sim3, scale_rule):
    n = 40 * irls_seq32.BLOCK + 77                # many blocks, a partial one, an odd half
    src, dst, w = _problem(n)
    runs = {}
    for threads in ("1", "2"):
        monkeypatch.setenv("VGGT_ALIGN_IRLS_THREADS", threads)
        E = _engine(src, dst, w, workspace=irls_split.Workspace())
        assert E.kernels is not None and E._halves is not None
        fit = E.first_fit(using_sim3, scale_rule)
        seq = [fit]
        for _ in range(4):
            fit, err = E.step(fit, 0.1, using_sim3, scale_rule)
            seq.append((fit, err))
        runs[threads] = seq
    ref = irls._ExactFloat32Engine(src, dst, w)        # the element-by-element reference
    if scale_rule == "spread":                         # (umeyama's scale comes from H's SVD: not bit-matched)
        assert runs["1"][0][0] == ref.first_fit(using_sim3, scale_rule)[0]
    for one, two in zip(runs["1"], runs["2"]):
        one_fit, two_fit = (one, two) if len(one) == 3 else (one[0], two[0])
        for a, b in zip(one_fit, two_fit):
            assert np.array_equal(a, b)                # s, R, t: the same float32 values
        if len(one) == 2:
            assert one[1] == two[1]                    # numpy's sum of the whole loss array
    final = runs["2"][-1][0]
    assert abs(float(final[0]) - (0.7 if using_sim3 else 1.0)) < 2e-3      # and it is the right answer


def test_the_halves_sum_to_numpys_sum(monkeypatch):
    monkeypatch.setenv("VGGT_ALIGN_IRLS_THREADS", "2")
    for n in (129, 1000, 4097, 100_003):
        src, dst, w = _problem(n, seed=n)
        E = _engine(src, dst, w)
        fit = E.first_fit(True, "spread")
        err = E.step_error(fit, 0.1)
        E1 = irls._ExactFloat32Engine(src, dst, w)            # stores C and L whole: np.sum of both
        _, err_ref = E1.step(fit, 0.1, True, "spread")
        assert err == err_ref
        assert E._denom == np.float32(np.sum(E._combined)) + np.float32(1e-12)
    assert irls_split.pairwise_cut(128) == 0 and irls_split.pairwise_cut(1000) == 496


def test_a_bad_thread_count_is_named(monkeypatch):
    monkeypatch.setenv("VGGT_ALIGN_IRLS_THREADS", "two")
    with pytest.raises(ValueError, match="VGGT_ALIGN_IRLS_THREADS must be an integer, got 'two'"):
        irls_split.threads()


def test_zero_weights_raise_the_hosts_error():
    src, dst, w = _problem(5000)
    with pytest.raises(ValueError, match="Total weight too small"):
        _engine(src, dst, np.zeros_like(w)).first_fit(True, "spread")


def _maps(seed: int, shape=(6, 40, 50)):
    rng = np.random.default_rng(seed)
    p1 = rng.normal(size=shape + (3,)).astype(np.float32)
    p2 = (p1 * 1.3 + 0.2 + rng.normal(scale=0.01, size=p1.shape)).astype(np.float32)
    c1 = rng.uniform(0, 3, shape).astype(np.float32)
    c2 = rng.uniform(0, 3, shape).astype(np.float32)
    p1[0, 3, 4, 1] = np.nan
    p2[1, 5, 6, 2] = np.inf
    p2[5, 39, 49, 0] = -np.inf                        # the last pixel of the second half
    mask = rng.uniform(size=shape) > 0.2
    return p1, c1, p2, c2, mask


@pytest.mark.parametrize("threads", ["1", "2"])
def test_split_gather_equals_the_hosts_correspondences(monkeypatch, threads):
    monkeypatch.setenv("VGGT_ALIGN_IRLS_THREADS", threads)
    p1, c1, p2, c2, mask = _maps(3)
    ws = irls_split.Workspace()
    for m in (None, mask):
        pts1, pts2, w = irls.overlap_correspondences(p1, c1, p2, c2, 1.0, m)
        for out in (None, ws.rows(c1.size)):
            src, dst, w_split = irls_split.gather_split(p1, c1, p2, c2, 1.0, m, out=out)
            assert np.array_equal(np.stack(src, axis=1), pts2)         # the fit's source: chunk b
            assert np.array_equal(np.stack(dst, axis=1), pts1)
            assert np.array_equal(w_split, w)
            assert 0 < w.shape[0] < c1.size
    with pytest.raises(ValueError, match=r"out must be a \(7, >= 12000\) float32 array"):
        irls_split.gather_split(p1, c1, p2, c2, 1.0, None, out=np.empty((7, 10), np.float32))


def test_workspace_buffers_are_reused_and_grow():
    ws = irls_split.Workspace()
    a = ws.rows(1000)
    assert a.shape == (7, 1000) and ws.rows(500) is a
    assert ws.rows(2000).shape == (7, 2000)
    c = ws.weights(300)
    assert c.shape == (300,) and c.flags.c_contiguous and not np.shares_memory(c, ws.rows(10))
    assert np.shares_memory(ws.weights(200), c) and ws.weights(400).shape == (400,)
    assert irls_split.workspace() is irls_split.workspace()
    first = irls_split.workspace()
    irls_split.release_workspace()
    assert irls_split.workspace() is not first


def test_alignment_of_point_maps_on_one_or_two_cores_is_the_same(monkeypatch):
    """weighted_align_point_maps above EXACT_SUM_MAX: the split gather and step, or one thread
    and the former gather, give the same (s, R, t), to the bit."""
    p1, c1, p2, c2, _ = _maps(5, shape=(8, 120, 100))
    cfg = {"Model": {"IRLS": {"delta": 0.1, "max_iters": 5, "tol": 1e-9}, "align_method": "numba"}}
    s2, R2, t2 = irls.weighted_align_point_maps(p1, c1, p2, c2, conf_threshold=0.5, config=cfg)
    monkeypatch.setattr(irls_split, "available", lambda: False)
    monkeypatch.setenv("VGGT_ALIGN_IRLS_THREADS", "1")
    s1, R1, t1 = irls.weighted_align_point_maps(p1, c1, p2, c2, conf_threshold=0.5, config=cfg)
    assert s1 == s2 and np.array_equal(R1, R2) and np.array_equal(t1, t2)
    assert abs(s2 - 1 / 1.3) < 1e-3


def test_the_loop_skips_the_fit_it_would_discard_and_returns_the_same(monkeypatch):
    """The host stops on an unchanged Huber error whatever the new fit: asking the engine for
    the error first (step_error) and the fit only when the loop goes on gives the same result."""
    src, dst, w = _problem(irls.EXACT_SUM_MAX * 2 + 11, seed=5)   # a problem whose loop stops on its error

    class Eager:                        # the engine seen through the one-call protocol only
        def __init__(self, inner):
            self.inner = inner

        def first_fit(self, *a):
            return self.inner.first_fit(*a)

        def step(self, *a):
            return self.inner.step(*a)

        raw = staticmethod(irls_seq32.SequentialFloat32Engine.raw)

    fits = {"lazy": 0, "eager": 0}
    results = {}
    for mode in ("lazy", "eager"):
        E = _engine(src, dst, w)
        real = E._fit

        def counting(*a, _mode=mode, _real=real):
            fits[_mode] += 1
            return _real(*a)

        monkeypatch.setattr(E, "_fit", counting)
        results[mode] = irls._irls(E if mode == "lazy" else Eager(E), 0.1, 30, 1e-7, True, "spread")
    assert results["lazy"][0] == results["eager"][0]
    assert np.array_equal(results["lazy"][1], results["eager"][1])
    assert np.array_equal(results["lazy"][2], results["eager"][2])
    assert fits["eager"] < 31                          # the loop stopped on the error, before its 30 steps
    assert fits["lazy"] == fits["eager"] - 1          # ... and then asked for one fit fewer


def test_halves_run_the_two_ranges_in_order_or_one_range(monkeypatch):
    from chunk_adapters.core.two_cores import halves

    for threads in ("1", "2"):
        monkeypatch.setenv("VGGT_ALIGN_IRLS_THREADS", threads)
        assert halves(lambda a, b: (a, b), 7) == [(0, 3), (3, 7)]
    assert halves(lambda a, b: (a, b), 7, split=False) == [(0, 7)]
    assert halves(lambda a, b: (a, b), 1) == [(0, 1)]
