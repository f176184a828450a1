"""Compiled kernels of :mod:`chunk_adapters.align.irls_seq32` (imported only when numba is installed).

No ``fastmath`` where it matters: every float32 operation of a sum the host adds element by
element rounds as written (no reassociation, no fused multiply-add), so each of those sums is
the host's float32 chain bit for bit.  Per block of :data:`BLOCK` points, the element-wise
parts (weights, products, squared norms, residuals) are loops without a reduction, which LLVM
vectorises; the chains then run over the block's products, all chains of a pass in one loop
(the CPU runs them side by side).  Only ``H`` (a BLAS product in the host, with an order of its
own) is summed with reassociation allowed (:func:`_cross`), in float32 within a block and
float64 across blocks.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["fit_sums", "step_weights", "rows_of", "gather_rows", "BLOCK"]

#: Points per block (its float32 temporaries stay in the CPU cache).
BLOCK = 256

_F = dict(cache=True, error_model="numpy", nogil=True)


@numba.njit(fastmath={"reassoc", "nsz"}, **_F)
def _cross(P, Q, k, H):  # pragma: no cover - compiled
    """``H[a, b] += sum_i P[a, i] Q[b, i]`` over the first ``k`` columns (any order)."""
    for a in range(3):
        for b in range(3):
            acc = np.float32(0.0)
            pa = P[a]
            qb = Q[b]
            for i in range(k):
                acc += pa[i] * qb[i]
            H[a, b] += np.float64(acc)


@numba.njit(**_F)
def fit_sums(sx, sy, sz, dx, dy, dz, w, denom, divide, out):  # pragma: no cover - compiled
    """(The points: six contiguous float32 rows, x, y, z of src then of dst.)  The float32 sums of one fit (see irls_seq32): ``out[:9] = [total, mu_s(3), mu_d(3), var_s,
    var_d]`` (float32 chains) and ``H = sum (wn x_c) y_c^T`` (float64, returned).  With
    ``divide``, ``w /= denom`` in place first (float32 division, as the host's ``combined /= ...``).
    One-dimensional views throughout (LLVM vectorises the element-wise loops over them)."""
    n = w.shape[0]
    blk = min(BLOCK, max(n, 1))
    e0 = np.empty(blk, dtype=np.float32)
    e1 = np.empty(blk, dtype=np.float32)
    e2 = np.empty(blk, dtype=np.float32)
    e3 = np.empty(blk, dtype=np.float32)
    e4 = np.empty(blk, dtype=np.float32)
    e5 = np.empty(blk, dtype=np.float32)
    P = np.empty((3, blk), dtype=np.float32)
    Q = np.empty((3, blk), dtype=np.float32)
    p0, p1, p2 = P[0], P[1], P[2]
    q0, q1, q2 = Q[0], Q[1], Q[2]
    total = np.float32(0.0)
    if divide:
        for i in range(n):
            w[i] = w[i] / denom
    for i in range(n):
        total += w[i]
    m0 = np.float32(0.0)
    m1 = np.float32(0.0)
    m2 = np.float32(0.0)
    m3 = np.float32(0.0)
    m4 = np.float32(0.0)
    m5 = np.float32(0.0)
    for a in range(0, n, blk):
        k = min(blk, n - a)
        wb = w[a:a + k]
        x, y, z = sx[a:a + k], sy[a:a + k], sz[a:a + k]
        u, v, q = dx[a:a + k], dy[a:a + k], dz[a:a + k]
        for i in range(k):
            wn = wb[i] / total
            e0[i] = wn * x[i]
            e1[i] = wn * y[i]
            e2[i] = wn * z[i]
            e3[i] = wn * u[i]
            e4[i] = wn * v[i]
            e5[i] = wn * q[i]
        for i in range(k):
            m0 += e0[i]
            m1 += e1[i]
            m2 += e2[i]
            m3 += e3[i]
            m4 += e4[i]
            m5 += e5[i]
    vs = np.float32(0.0)
    vd = np.float32(0.0)
    H = np.zeros((3, 3))
    for a in range(0, n, blk):
        k = min(blk, n - a)
        wb = w[a:a + k]
        x, y, z = sx[a:a + k], sy[a:a + k], sz[a:a + k]
        u, v, q = dx[a:a + k], dy[a:a + k], dz[a:a + k]
        for i in range(k):
            wn = wb[i] / total
            a0 = x[i] - m0
            a1 = y[i] - m1
            a2 = z[i] - m2
            b0 = u[i] - m3
            b1 = v[i] - m4
            b2 = q[i] - m5
            e0[i] = wn * ((a0 * a0 + a1 * a1) + a2 * a2)
            e1[i] = wn * ((b0 * b0 + b1 * b1) + b2 * b2)
            p0[i] = a0 * wn
            p1[i] = a1 * wn
            p2[i] = a2 * wn
            q0[i] = b0
            q1[i] = b1
            q2[i] = b2
        for i in range(k):
            vs += e0[i]
            vd += e1[i]
        _cross(P, Q, k, H)
    out[0] = total
    out[1] = m0
    out[2] = m1
    out[3] = m2
    out[4] = m3
    out[5] = m4
    out[6] = m5
    out[7] = vs
    out[8] = vd
    return H


@numba.njit(**_F)
def step_weights(sx, sy, sz, dx, dy, dz, w0, s, R, t, delta, C, L):  # pragma: no cover - compiled
    """Residuals of ``s R x + t`` (float32 rotation products, ``s`` float64, rounded to float32),
    ``C = w0 * huber`` (``float32(delta) / r`` where ``r > float32(delta)``, else 1) and
    ``L = float32(huber_loss(r)) * w0`` (the loss in float64 with ``delta`` as given)."""
    n = w0.shape[0]
    d32 = np.float32(delta)
    half = 0.5 * delta
    r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
    r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
    t0, t1, t2 = np.float64(t[0]), np.float64(t[1]), np.float64(t[2])
    for i in range(n):
        x = sx[i]
        y = sy[i]
        z = sz[i]
        d0 = dx[i] - np.float32(s * np.float64((r00 * x + r01 * y) + r02 * z) + t0)
        d1 = dy[i] - np.float32(s * np.float64((r10 * x + r11 * y) + r12 * z) + t1)
        d2 = dz[i] - np.float32(s * np.float64((r20 * x + r21 * y) + r22 * z) + t2)
        r = np.sqrt((d0 * d0 + d1 * d1) + d2 * d2)
        wi = w0[i]
        r64 = np.float64(r)
        big = r > d32
        h = d32 / r
        C[i] = wi * h if big else wi
        L[i] = np.float32(delta * (r64 - half)) * wi if big else np.float32(0.5 * r64 * r64) * wi


@numba.njit(**_F)
def rows_of(points, out):  # pragma: no cover - compiled
    """``out[k, i] = points[i, k]``: (N,3) points as (3,N) float32 rows."""
    for i in range(points.shape[0]):
        out[0, i] = points[i, 0]
        out[1, i] = points[i, 1]
        out[2, i] = points[i, 2]


@numba.njit(**_F)
def gather_rows(p1, c1, p2, c2, thr, mask, use_mask, out):  # pragma: no cover - compiled
    """The host's correspondences in one pass: pixel i (flat, the host's order) is kept when
    ``c1[i] > thr`` and ``c2[i] > thr`` (float32 comparisons), ``mask[i]`` (with ``use_mask``)
    and both points are finite (``isfinite((x + y) + z)`` in float32, as
    ``core.prediction.finite_points``).  Writes rows ``out[0:3]`` = point 1, ``out[3:6]`` =
    point 2, ``out[6]`` = ``sqrt(c1 * c2)`` (float32) for the kept pixels, in order; returns
    how many.  ``p1``, ``p2``: (n,3) float32; ``c1``, ``c2``: (n,) float32; ``out``: (7, n)."""
    k = 0
    for i in range(c1.shape[0]):
        a = c1[i]
        b = c2[i]
        if a > thr and b > thr and (mask[i] or not use_mask):
            x1 = p1[i, 0]
            y1 = p1[i, 1]
            z1 = p1[i, 2]
            x2 = p2[i, 0]
            y2 = p2[i, 1]
            z2 = p2[i, 2]
            if np.isfinite((x1 + y1) + z1) and np.isfinite((x2 + y2) + z2):
                out[0, k] = x1
                out[1, k] = y1
                out[2, k] = z1
                out[3, k] = x2
                out[4, k] = y2
                out[5, k] = z2
                out[6, k] = np.sqrt(a * b)
                k += 1
    return k
