"""The host's compiled (numba) IRLS path at any size: float32 sums added element by element.

VGGT-Long's ``_weighted_estimate_sim3_numba`` runs its ``np.sum`` calls inside ``@njit``, where a
vector sum is a loop ``acc += v[i]`` in float32 (not numpy's pairwise sum).  Its fit per IRLS
step is, in this order (w float32 weights, src/dst (N,3) float32):

1. ``total = sum(w)``;  ``wn = w / total``;
2. ``mu_src = sum(wn * src, axis=0)``, ``mu_dst`` likewise (per column, sequential);
3. ``var_src = sum(wn * ((xc*xc + yc*yc) + zc*zc))`` of the centred points, ``var_dst``
   likewise; ``s = sqrt(var_dst) / sqrt(var_src)``;
4. ``H = (wn * src_c)^T dst_c`` (a BLAS product in the host: no fixed order), scaled by ``s``.

Between fits, outside ``@njit``: residuals of ``s R x + t`` (``s`` a float64, the transform
rounded to float32), Huber weights ``float32(delta) / r`` where ``r > delta`` (compared in
float32), ``combined = w0 * huber``, ``combined /= sum(combined) + 1e-12`` and the Huber error
``sum(huber_loss(r) * w0)`` -- those two sums are numpy's (pairwise) over the whole array.

:class:`SequentialFloat32Engine` computes exactly these values (every sequential sum is the same
float32 chain, bit for bit, as ``chunk_adapters.align.irls._ExactFloat32Engine``'s ``np.cumsum``
over the whole array) in a few passes per IRLS step, block by block in the CPU cache:

* with numba importable (optional, never required): one compiled loop per pass, the six (or
  two) independent chains of a pass interleaved; ``H`` accumulated in float64; the step's two
  numpy sums computed in its residual pass as numpy's pairwise sum, bit for bit (checked
  against this numpy's ``np.sum`` once per process; ``np.sum`` of stored arrays where they
  differ);
* with numba and two CPUs, each step's residual pass as the two halves where numpy's pairwise
  sum cuts first, at once (:mod:`chunk_adapters.align.irls_split`: the same values);
  :meth:`SequentialFloat32Engine.step_error` gives a step's Huber error before its fit
  (:meth:`~SequentialFloat32Engine.step_fit`), which the host's loop may not need;
* without it: numpy, :data:`BLOCK` points at a time, each chain an ``np.add.accumulate`` of the
  block whose first element carries the previous blocks' float32 sum (the same chain);
  ``H`` from one BLAS product per block, accumulated in float64.

The only difference from the element-by-element reference is ``H`` (float64 accumulation in
place of one float32 BLAS product over all points; the host's own BLAS has an order of its
own): it moves the rotation by ~1e-7 rad.  Set ``VGGT_ALIGN_NO_NUMBA=1`` to use the numpy
path with numba installed.
"""

from __future__ import annotations

import logging

import numpy as np

from chunk_adapters.align import irls_split
from chunk_adapters.core.compiled import import_compiled

log = logging.getLogger(__name__)

__all__ = ["SequentialFloat32Engine", "BLOCK", "numba_available", "finish_fit"]

#: Points per block of the numpy path (the block's temporaries stay in the CPU cache).
BLOCK = 1 << 14

_KERNELS = None     # (fit, step, rows, pairwise plan, sums-in-pass ok) once compiled, False when numba is unusable


def _compile():
    """The numba kernels, or None (numba missing, disabled by ``VGGT_ALIGN_NO_NUMBA`` or failing)."""
    global _KERNELS
    if _KERNELS is None:
        _KERNELS = import_compiled(
            "chunk_adapters.align.irls_seq32_numba", "the numpy path is used",
            lambda k: (k.fit_sums, k.step_weights, k.rows_of, k.pairwise_plan, _sums_match_numpy(k))) or False
    return _KERNELS or None


def _sums_match_numpy(kernels) -> bool:
    """Whether the compiled pairwise sum (``irls_seq32_numba.pairwise_sum``, numpy 2.x's
    algorithm) equals this numpy's ``np.sum`` of float32 vectors, on a few seeded arrays whose
    sizes exercise every branch of numpy's recursion.  Where it does not (another numpy), the
    steps take ``np.sum`` of stored arrays instead (the same numbers, two more passes)."""
    rng = np.random.default_rng(20261222)
    for n in (0, 1, 7, 8, 9, 127, 128, 129, 1000, 8193, 65537, 300_007):
        a = np.exp(rng.normal(size=n) * 4).astype(np.float32)
        lens, ops = kernels.pairwise_plan(n)
        if np.float32(kernels.pairwise_sum(a, lens, ops)).tobytes() != np.sum(a).tobytes():
            log.warning("numpy %s sums float32 vectors in another order than the compiled pairwise sum; "
                        "the IRLS steps use np.sum (same results, slower)", np.__version__)
            return False
    return True


def numba_available() -> bool:
    """Whether the compiled kernels are used (numba importable and not disabled)."""
    return _compile() is not None


def finish_fit(total, mu_s, mu_d, var_s, var_d, H, using_sim3: bool, scale_rule: str):
    """The host's fit from its float32 sums (``H = sum wn x_c y_c^T`` before the scale): the
    scale, the rotation from the SVD with the reflection fix, ``t = mu_d - s R mu_s``.

    :return: ``(s, R, t)`` as (np.float32, (3,3) float32, (3,) float32).
    :raises ValueError: total weight under 1e-6, or a non-finite / non-positive scale.
    """
    if not total >= 1e-6:
        raise ValueError("Total weight too small for meaningful estimation")
    s = np.float32(1.0)
    if using_sim3 and scale_rule == "spread":
        s = np.sqrt(var_d) / np.sqrt(var_s)
    H = np.array(H, dtype=np.float32)
    if scale_rule == "spread":
        H *= s                                          # the host's H carries the scale
    U, D, Vt = np.linalg.svd(H)
    R = Vt.T @ U.T
    sign = np.ones(3, dtype=np.float32)
    if np.linalg.det(R) < 0:
        Vt[2, :] *= -1
        sign[2] = -1.0
        R = Vt.T @ U.T
    if using_sim3 and scale_rule == "umeyama":
        s = np.float32((D * sign).sum() / var_s) if var_s > 0 else np.float32(np.inf)
    if not np.isfinite(s) or s <= 0:
        raise ValueError(f"non-finite or non-positive scale {float(s)!r} (degenerate points)")
    t = mu_d - s * (R @ mu_s)
    return s, R.astype(np.float32), t.astype(np.float32)


class SequentialFloat32Engine:
    """The IRLS steps of the host's float32 path (see the module docstring), any N.

    :param src: (N,3) chunk b's points.  :param dst: (N,3) chunk a's points.
    :param w0: (N,) float32 prior weights.
    """

    def __init__(self, src: np.ndarray | None, dst: np.ndarray | None, w0: np.ndarray, block: int = BLOCK,
                 rows: tuple | None = None, workspace: "irls_split.Workspace | None" = None):
        self.kernels = _compile()
        if rows is not None:            # six contiguous float32 rows (:func:`~chunk_adapters.align.irls_split.gather_split`), kernels only
            self.src, self.dst = rows[:3], rows[3:]
        else:
            self.src = self._rows(src)  # (3,N): every per-point loop runs over contiguous rows
            self.dst = self._rows(dst)
        self.w0 = np.ascontiguousarray(np.asarray(w0, dtype=np.float32).reshape(-1))
        self.block = int(block)
        n = self.w0.shape[0]
        self._combined = np.empty(n, dtype=np.float32) if workspace is None else workspace.weights(n)
        self._loss = np.empty(0 if self.kernels is not None and self.kernels[4] else n, dtype=np.float32)
        b = min(self.block, max(n, 1))
        self._t = [np.empty(b, dtype=np.float32) for _ in range(4)]
        # the compiled step sums C and L in its own pass as np.sum does (numpy's pairwise tree,
        # leaf by leaf) where that is this numpy's order; L is then never stored
        self._plan = self.kernels[3](n) if self.kernels is not None else None
        self._sums_in_pass = self.kernels is not None and self.kernels[4]
        self._step_sums = np.empty(2, dtype=np.float32)
        # two cores for the step: the halves where numpy's pairwise sum of C (and L) cuts first,
        # each with its own tree, so the two sums add up to np.sum of the whole (irls_split)
        self._halves = None
        cut = irls_split.pairwise_cut(n)
        if self._sums_in_pass and cut:
            self._halves = tuple(
                (tuple(r[a:b] for r in self.src) + tuple(r[a:b] for r in self.dst), self.w0[a:b],
                 self._combined[a:b], self.kernels[3](b - a), np.empty(2, dtype=np.float32))
                for a, b in ((0, cut), (cut, n)))
        self._denom = None

    def _rows(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float32)
        if self.kernels is None or p.ndim != 2 or p.shape[1] != 3:
            return np.ascontiguousarray(p.T)
        out = np.empty((3, p.shape[0]), dtype=np.float32)
        self.kernels[2](np.ascontiguousarray(p), out)
        return out

    # ------------------------------------------------------------------ the sums of one fit
    def _sums(self, w: np.ndarray, denom):
        """The host's float32 sums of a fit on weights ``w / denom`` (``denom`` None: ``w``).

        With ``denom`` given ``w`` is divided in place (as the host's ``combined /= ...``).
        :return: (total, mu_s (3,), mu_d (3,), var_s, var_d, H (3,3) float64).
        """
        if self.kernels is not None:
            out = np.empty(9, dtype=np.float32)
            H = self.kernels[0](*self.src, *self.dst, w, np.float32(0 if denom is None else denom),
                                denom is not None, out)
            return out[0], out[1:4].copy(), out[4:7].copy(), out[7], out[8], H
        return self._sums_numpy(w, denom)

    def _chain(self, v: np.ndarray, carry):
        """``carry + v[0] + v[1] + ...`` in float32, element by element (``v`` is overwritten)."""
        if carry is not None:
            v[0] = carry + v[0]
        np.add.accumulate(v, out=v)
        return v[-1]

    def _sums_numpy(self, w: np.ndarray, denom):
        n = w.shape[0]
        blocks = [(a, min(a + self.block, n)) for a in range(0, n, self.block)]
        tmp = self._t[0]
        total = None
        for a, b in blocks:
            wb = w[a:b]
            if denom is not None:
                np.divide(wb, denom, out=wb)
            v = tmp[:b - a]
            v[:] = wb
            total = self._chain(v, total)
        mu = [None] * 6
        wn = self._t[1]
        rows = (*self.src, *self.dst)
        for a, b in blocks:
            k = b - a
            np.divide(w[a:b], total, out=wn[:k])
            v = tmp[:k]
            for j in range(6):
                np.multiply(wn[:k], rows[j][a:b], out=v)
                mu[j] = self._chain(v, mu[j])
        mu_s = np.array(mu[:3], dtype=np.float32)
        mu_d = np.array(mu[3:], dtype=np.float32)
        var = [None, None]
        H = np.zeros((3, 3))
        sc = np.empty((3, min(self.block, n)), dtype=np.float32)
        tc = np.empty_like(sc)
        acc = self._t[2]
        for a, b in blocks:
            k = b - a
            np.divide(w[a:b], total, out=wn[:k])
            np.subtract(self.src[:, a:b], mu_s[:, None], out=sc[:, :k])
            np.subtract(self.dst[:, a:b], mu_d[:, None], out=tc[:, :k])
            for j, c in enumerate((sc, tc)):
                v = tmp[:k]
                np.multiply(c[0, :k], c[0, :k], out=v)
                np.multiply(c[1, :k], c[1, :k], out=acc[:k])
                v += acc[:k]
                np.multiply(c[2, :k], c[2, :k], out=acc[:k])
                v += acc[:k]
                v *= wn[:k]
                var[j] = self._chain(v, var[j])
            sc[:, :k] *= wn[:k]
            H += sc[:, :k] @ tc[:, :k].T
        return total, mu_s, mu_d, var[0], var[1], H

    def _fit(self, w: np.ndarray, denom, using_sim3: bool, scale_rule: str):
        total, mu_s, mu_d, var_s, var_d, H = self._sums(w, denom)
        return finish_fit(np.float32(total), mu_s, mu_d, np.float32(var_s), np.float32(var_d), H, using_sim3,
                          scale_rule)

    # ------------------------------------------------------------------ the engine protocol
    def first_fit(self, using_sim3: bool, scale_rule: str):
        return self._fit(self.w0, None, using_sim3, scale_rule)

    def step(self, fit, delta: float, using_sim3: bool, scale_rule: str):
        """(the next fit, the Huber error of ``fit``), as the host's loop computes them."""
        error = self.step_error(fit, delta)
        return self.step_fit(using_sim3, scale_rule), error

    def step_error(self, fit, delta: float) -> float:
        """The first half of :meth:`step`: the residuals of ``fit``, the Huber weights of the
        next fit (kept for :meth:`step_fit`) and the Huber error of ``fit`` (returned).  The
        host's loop may stop on that error alone; it then never needs the next fit."""
        s, R, t = fit
        R = np.ascontiguousarray(R, dtype=np.float32)
        t = np.ascontiguousarray(t, dtype=np.float32)
        C, L = self._combined, self._loss
        if self._halves is not None and irls_split.threads() > 1:
            k = self.kernels[1]
            (ra, wa, ca, pa, sa), (rb, wb, cb, pb, sb) = self._halves
            irls_split.both(lambda: k(*ra, wa, float(s), R, t, float(delta), ca, L, *pa, sa),
                            lambda: k(*rb, wb, float(s), R, t, float(delta), cb, L, *pb, sb))
            c_sum, l_sum = sa[0] + sb[0], sa[1] + sb[1]   # the two subtrees of numpy's sum, added
        elif self.kernels is not None:
            sums = self._step_sums
            self.kernels[1](*self.src, *self.dst, self.w0, float(s), R, t, float(delta), C, L, *self._plan, sums)
            if self._sums_in_pass:                   # np.sum(C), np.sum(L), computed in the same pass
                c_sum, l_sum = sums[0], sums[1]
            else:
                c_sum, l_sum = C.sum(), L.sum()
        else:
            self._step_numpy(float(s), R, t, float(delta), C, L)
            c_sum, l_sum = C.sum(), L.sum()
        self._denom = c_sum + np.float32(1e-12)      # numpy's sum of the whole array, as the host's
        return float(l_sum)

    def step_fit(self, using_sim3: bool, scale_rule: str):
        """The second half of :meth:`step`: the fit on the weights of the last :meth:`step_error`."""
        if self._denom is None:
            raise RuntimeError("step_fit needs a step_error first")
        denom, self._denom = self._denom, None
        return self._fit(self._combined, denom, using_sim3, scale_rule)

    def _step_numpy(self, s: float, R: np.ndarray, t: np.ndarray, delta: float, C: np.ndarray, L: np.ndarray):
        n = self.w0.shape[0]
        r2, rk, d, r64 = self._t[0], self._t[1], self._t[2], None
        x, y, z = self.src
        for a in range(0, n, self.block):
            b = min(a + self.block, n)
            k = b - a
            acc = r2[:k]
            for j in range(3):
                q = rk[:k]
                np.multiply(R[j, 0], x[a:b], out=q)
                q += R[j, 1] * y[a:b]
                q += R[j, 2] * z[a:b]
                moved = (s * q.astype(np.float64) + t[j]).astype(np.float32)
                np.subtract(self.dst[j, a:b], moved, out=d[:k])
                d[:k] *= d[:k]
                if j == 0:
                    acc[:] = d[:k]
                else:
                    acc += d[:k]
            r = np.sqrt(acc)
            big = r > delta
            huber = np.ones_like(r)
            np.divide(delta, r, out=huber, where=big, casting="unsafe")
            np.multiply(self.w0[a:b], huber, out=C[a:b])
            r64 = r.astype(np.float64)
            loss = np.where(big, delta * (r64 - 0.5 * delta), 0.5 * r64 * r64).astype(np.float32)
            np.multiply(loss, self.w0[a:b], out=L[a:b])

    @staticmethod
    def raw(fit):
        s, R, t = fit
        return float(s), np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
