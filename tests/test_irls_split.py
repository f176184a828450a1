"""The two-core float32 IRLS engine (align/irls_split.py): every fit and Huber error equal the
single-core engine's (irls_seq32) bit for bit, on one thread or two, and the split gather
equals the host's correspondences."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from chunk_adapters.align import irls, irls_seq32, irls_split  # noqa: E402


def _problem(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    src = (rng.normal(size=(n, 3)) * [5, 1, 20] + [3, -1, 30]).astype(np.float32)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    dst = (0.7 * src @ q.T + [1, 2, 3] + rng.normal(scale=0.05, size=(n, 3))).astype(np.float32)
    dst[::50] += 3.0                                   # outliers: the Huber weights matter
    w = rng.uniform(0.5, 3, n).astype(np.float32)
    return src, dst, w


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


@pytest.mark.parametrize("threads", ["1", "2"])
@pytest.mark.parametrize("using_sim3,scale_rule", [(True, "spread"), (False, "spread"), (True, "umeyama")])
def test_every_fit_and_error_equal_the_single_core_engine_bit_for_bit(monkeypatch, threads, using_sim3, scale_rule):
    monkeypatch.setenv("VGGT_ALIGN_IRLS_THREADS", threads)
    n = 40 * irls_split._kernels().BLOCK + 77                # many blocks, a partial one, an odd half
    src, dst, w = _problem(n)
    ref = irls_seq32.SequentialFloat32Engine(src, dst, w)
    assert ref.kernels is not None
    E = irls_split.SplitFloat32Engine(_rows(src), _rows(dst), w, workspace=irls_split.Workspace())
    f_ref, f = ref.first_fit(using_sim3, scale_rule), E.first_fit(using_sim3, scale_rule)
    for a, b in zip(f_ref, f):
        assert np.array_equal(a, b)
    fit = f_ref
    for _ in range(4):
        new_ref, err_ref = ref.step(fit, 0.1, using_sim3, scale_rule)
        new, err = E.step(fit, 0.1, using_sim3, scale_rule)
        assert err == err_ref                                  # numpy's sum of the whole loss array
        for a, b in zip(new_ref, new):
            assert np.array_equal(a, b)                        # s, R, t: the same float32 values
        fit = new_ref
    assert abs(float(fit[0]) - (0.7 if using_sim3 else 1.0)) < 2e-3      # and it is the right answer


def test_one_and_two_threads_give_the_same_alignment(monkeypatch):
    src, dst, w = _problem(irls.EXACT_SUM_MAX * 3 + 5, seed=2)
    got = {}
    for threads in ("1", "2"):
        monkeypatch.setenv("VGGT_ALIGN_IRLS_THREADS", threads)
        E = irls_split.SplitFloat32Engine(_rows(src), _rows(dst), w)
        got[threads] = irls._irls(E, 0.1, 5, 1e-9, True, "spread")
    assert got["1"][0] == got["2"][0]
    assert np.array_equal(got["1"][1], got["2"][1]) and np.array_equal(got["1"][2], got["2"][2])


def test_a_bad_thread_count_is_named(monkeypatch):
    monkeypatch.setenv("VGGT_ALIGN_IRLS_THREADS", "two")
    with pytest.raises(ValueError, match="VGGT_ALIGN_IRLS_THREADS must be an integer, got 'two'"):
        irls_split.threads()


def test_zero_weights_raise_the_hosts_error():
    src, dst, w = _problem(5000)
    E = irls_split.SplitFloat32Engine(_rows(src), _rows(dst), np.zeros_like(w))
    with pytest.raises(ValueError, match="Total weight too small"):
        E.first_fit(True, "spread")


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
    c, l_ = ws.weights(300)
    assert c.shape == l_.shape == (300,) and c.flags.c_contiguous and not np.shares_memory(c, l_)
    assert irls_split.workspace() is irls_split.workspace()


def test_alignment_of_point_maps_is_the_single_core_one(monkeypatch):
    """weighted_align_point_maps above EXACT_SUM_MAX: the two-core engine and the former one
    give the same (s, R, t), to the bit."""
    p1, c1, p2, c2, _ = _maps(5, shape=(8, 120, 100))
    cfg = {"Model": {"IRLS": {"delta": 0.1, "max_iters": 5, "tol": 1e-9}, "align_method": "numba"}}
    s2, R2, t2 = irls.weighted_align_point_maps(p1, c1, p2, c2, conf_threshold=0.5, config=cfg)
    monkeypatch.setattr(irls_split, "available", lambda: False)
    s1, R1, t1 = irls.weighted_align_point_maps(p1, c1, p2, c2, conf_threshold=0.5, config=cfg)
    assert s1 == s2 and np.array_equal(R1, R2) and np.array_equal(t1, t2)
    assert abs(s2 - 1 / 1.3) < 1e-3


def test_the_loop_skips_the_fit_it_would_discard_and_returns_the_same(monkeypatch):
    """The host stops on an unchanged Huber error whatever the new fit: asking the engine for
    the error first (step_error) and the fit only when the loop goes on gives the same result."""
    src, dst, w = _problem(irls.EXACT_SUM_MAX * 2 + 11, seed=4)

    class Eager:                        # the engine seen through the one-call protocol only
        def __init__(self, inner):
            self.inner = inner

        def first_fit(self, *a):
            return self.inner.first_fit(*a)

        def step(self, *a):
            return self.inner.step(*a)

        raw = staticmethod(irls_split.SplitFloat32Engine.raw)

    fits = {"lazy": 0, "eager": 0}
    results = {}
    for mode in ("lazy", "eager"):
        E = irls_split.SplitFloat32Engine(_rows(src), _rows(dst), w)
        real = E._fit

        def counting(*a, _mode=mode, _real=real):
            fits[_mode] += 1
            return _real(*a)

        monkeypatch.setattr(E, "_fit", counting)
        results[mode] = irls._irls(E if mode == "lazy" else Eager(E), 0.1, 30, 1e-7, True, "spread")
    assert results["lazy"][0] == results["eager"][0]
    assert np.array_equal(results["lazy"][1], results["eager"][1])
    assert np.array_equal(results["lazy"][2], results["eager"][2])
    assert fits["lazy"] == fits["eager"] - 1          # it stopped on the error: one fit fewer
