"""Compiled kernels of :mod:`chunk_adapters.align.irls_split` (imported only with numba installed).

Every kernel releases the GIL (``nogil``): the engine runs two of them at once, one per CPU
core, on two halves of the correspondences or on two independent float32 chains.  No
``fastmath`` where a value must round as the host's: each float32 chain adds element by
element in order (the host's compiled ``np.sum``), each per-point value is the host's float32
expression as written.  Only the block sums of the cross-covariance ``H`` (a BLAS product in
the host, with an order of its own) are added in any order (:func:`_cross`).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["BLOCK", "step_range", "gather_range", "move_columns", "total_chain", "mean_chains", "spread_and_cross"]

_F = dict(cache=True, nogil=True, error_model="numpy")


@numba.njit(**_F)
def step_range(sx, sy, sz, dx, dy, dz, w0, s, R, t, delta, C, L, lo, hi):  # pragma: no cover - compiled
    """One IRLS step's per-point work on ``[lo, hi)``: residuals of ``s R x + t`` (float32
    rotation products, ``s`` float64, rounded to float32), ``C = w0 * huber``
    (``float32(delta) / r`` where ``r > float32(delta)``, else 1) and
    ``L = float32(huber_loss(r)) * w0`` (the loss in float64 with ``delta`` as given)."""
    d32 = np.float32(delta)
    half = 0.5 * delta
    r00 = R[0, 0]
    r01 = R[0, 1]
    r02 = R[0, 2]
    r10 = R[1, 0]
    r11 = R[1, 1]
    r12 = R[1, 2]
    r20 = R[2, 0]
    r21 = R[2, 1]
    r22 = R[2, 2]
    t0 = np.float64(t[0])
    t1 = np.float64(t[1])
    t2 = np.float64(t[2])
    # sliced first: an index from 0 is known non-negative, so LLVM vectorises the loop
    ax, ay, az, bx, by, bz = sx[lo:hi], sy[lo:hi], sz[lo:hi], dx[lo:hi], dy[lo:hi], dz[lo:hi]
    w, c, ls = w0[lo:hi], C[lo:hi], L[lo:hi]
    for i in range(w.shape[0]):
        x = ax[i]
        y = ay[i]
        z = az[i]
        d0 = bx[i] - np.float32(s * np.float64((r00 * x + r01 * y) + r02 * z) + t0)
        d1 = by[i] - np.float32(s * np.float64((r10 * x + r11 * y) + r12 * z) + t1)
        d2 = bz[i] - np.float32(s * np.float64((r20 * x + r21 * y) + r22 * z) + t2)
        r = np.sqrt((d0 * d0 + d1 * d1) + d2 * d2)
        wi = w[i]
        r64 = np.float64(r)
        big = r > d32
        h = d32 / r
        c[i] = wi * h if big else wi
        ls[i] = np.float32(delta * (r64 - half)) * wi if big else np.float32(0.5 * r64 * r64) * wi


@numba.njit(**_F)
def gather_range(p1, c1, p2, c2, thr, mask, use_mask, lo, hi, out, k0):  # pragma: no cover - compiled
    """The host's correspondences among pixels ``[lo, hi)`` (flat, the host's order): pixel i
    is kept when ``c1[i] > thr`` and ``c2[i] > thr`` (float32), ``mask[i]`` (with ``use_mask``)
    and both points are finite (``isfinite((x + y) + z)`` in float32).  Kept pixels go to
    ``out[:, k0:]`` in order: rows 0-2 point 2 (chunk b, the fit's source), 3-5 point 1 (chunk
    a), 6 the weight ``sqrt(c1 * c2)`` (float32).  Returns how many were kept."""
    q1, q2, e1, e2 = p1[lo:hi], p2[lo:hi], c1[lo:hi], c2[lo:hi]
    m = mask[lo:hi] if use_mask else mask
    o0, o1, o2, o3, o4, o5, o6 = out[0, k0:], out[1, k0:], out[2, k0:], out[3, k0:], out[4, k0:], out[5, k0:], out[6, k0:]
    k = 0
    for i in range(e1.shape[0]):
        a = e1[i]
        b = e2[i]
        x1 = q1[i, 0]
        y1 = q1[i, 1]
        z1 = q1[i, 2]
        x2 = q2[i, 0]
        y2 = q2[i, 1]
        z2 = q2[i, 2]
        keep = (a > thr) & (b > thr) & (m[i] if use_mask else True)
        keep &= np.isfinite((x1 + y1) + z1) & np.isfinite((x2 + y2) + z2)
        o0[k] = x2                  # branch-free: written always, kept by advancing k
        o1[k] = y2
        o2[k] = z2
        o3[k] = x1
        o4[k] = y1
        o5[k] = z1
        o6[k] = np.sqrt(a * b)
        k += keep
    return k


@numba.njit(**_F)
def move_columns(out, r0, r1, src, dst, k):  # pragma: no cover - compiled
    """``out[r0:r1, dst:dst + k] = out[r0:r1, src:src + k]`` for ``dst <= src`` (overlapping: front to back)."""
    for r in range(r0, r1):
        row = out[r]
        for j in range(k):
            row[dst + j] = row[src + j]


@numba.njit(**_F)
def total_chain(w, denom, divide):  # pragma: no cover - compiled
    """``sum(w)`` in float32, element by element; with ``divide``, ``w /= denom`` first, in
    place (the host's ``combined /= ...``), in the same loop."""
    total = np.float32(0.0)
    if divide:
        for i in range(w.shape[0]):
            v = w[i] / denom
            w[i] = v
            total += v
    else:
        for i in range(w.shape[0]):
            total += w[i]
    return total


@numba.njit(**_F)
def mean_chains(w, total, x, y, z, out):  # pragma: no cover - compiled
    """``out = [sum (w/total) x, ... y, ... z]``: three float32 chains, element by element
    (``w/total`` and each product rounded to float32, as the host's ``wn * points``)."""
    m0 = np.float32(0.0)
    m1 = np.float32(0.0)
    m2 = np.float32(0.0)
    for i in range(w.shape[0]):
        wn = w[i] / total
        m0 += wn * x[i]
        m1 += wn * y[i]
        m2 += wn * z[i]
    out[0] = m0
    out[1] = m1
    out[2] = m2


#: Points per block of :func:`spread_and_cross` (its float32 temporaries stay in the L1 cache).
BLOCK = 256


@numba.njit(fastmath={"reassoc", "nsz"}, **_F)
def _cross(P, Q, k, H):  # pragma: no cover - compiled
    """``H[3a + b] = sum_i P[a, i] Q[b, i]`` over the first ``k`` columns (float32, any order)."""
    for a in range(3):
        for b in range(3):
            acc = np.float32(0.0)
            pa = P[a]
            qb = Q[b]
            for i in range(k):
                acc += pa[i] * qb[i]
            H[3 * a + b] = np.float64(acc)


@numba.njit(**_F)
def spread_and_cross(w, total, sx, sy, sz, ms0, ms1, ms2, dx, dy, dz, md0, md1, md2, of_src, lo, hi,
                     H):  # pragma: no cover - compiled
    """The weighted spread of one side, ``sum (w/total) * ((xc*xc + yc*yc) + zc*zc)`` of its
    points centred on its means (float32, element by element over every point: the source's
    with ``of_src``, else the target's), and for each block of :data:`BLOCK` points in
    ``[lo, hi)`` (``lo`` and ``hi`` multiples of it, or ``hi = n``) its float32 sum
    ``sum (wn x_c) y_c^T`` (source centred times target centred) in ``H[block]`` ((n_blocks, 9)
    float64).  Returns the spread."""
    n = w.shape[0]
    e = np.empty(BLOCK, dtype=np.float32)
    P = np.empty((3, BLOCK), dtype=np.float32)
    Q = np.empty((3, BLOCK), dtype=np.float32)
    p0, p1, p2 = P[0], P[1], P[2]
    q0, q1, q2 = Q[0], Q[1], Q[2]
    if of_src:
        ux, uy, uz, m0, m1, m2 = sx, sy, sz, ms0, ms1, ms2
    else:
        ux, uy, uz, m0, m1, m2 = dx, dy, dz, md0, md1, md2
    v = np.float32(0.0)
    for a in range(0, n, BLOCK):
        k = min(BLOCK, n - a)
        wb = w[a:a + k]          # sliced blocks: indices from 0, so the element-wise loops vectorise
        x, y, z = ux[a:a + k], uy[a:a + k], uz[a:a + k]
        for j in range(k):
            c0 = x[j] - m0
            c1 = y[j] - m1
            c2 = z[j] - m2
            e[j] = (wb[j] / total) * ((c0 * c0 + c1 * c1) + c2 * c2)
        for j in range(k):
            v += e[j]
        if lo <= a < hi:
            b0 = a
            m = k
            wc = w[b0:b0 + m]
            x, y, z = sx[b0:b0 + m], sy[b0:b0 + m], sz[b0:b0 + m]
            u, vv, q = dx[b0:b0 + m], dy[b0:b0 + m], dz[b0:b0 + m]
            for j in range(m):
                wn = wc[j] / total
                p0[j] = (x[j] - ms0) * wn
                p1[j] = (y[j] - ms1) * wn
                p2[j] = (z[j] - ms2) * wn
                q0[j] = u[j] - md0
                q1[j] = vv[j] - md1
                q2[j] = q[j] - md2
            _cross(P, Q, m, H[a // BLOCK])
    return v
