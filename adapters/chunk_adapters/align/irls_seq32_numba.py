"""Compiled kernels of :mod:`chunk_adapters.align.irls_seq32` (imported only when numba is installed).

No ``fastmath`` where it matters: every float32 operation of a sum the host adds element by
element rounds as written (no reassociation, no fused multiply-add), so each of those sums is
the host's float32 chain bit for bit.  Per block of :data:`BLOCK` points, the element-wise
parts (weights, products, squared norms, residuals) are loops without a reduction, which LLVM
vectorises; the chains then run over the block's values, all chains of a pass in one loop
(the CPU runs them side by side).  The six means' chains are the lanes of one float32
vector (:func:`_means_lanes`: per group of 8 points, vector divisions and products, an 8x8
transpose, then 8 vector additions in point order; each lane adds exactly its scalar chain's
values), probed against the scalar chains at import (:func:`_means_scalar` otherwise).  The
weights' division by the step's denominator runs block by block right before the total's
chain (one pass, not two); the spreads' pass asks for the next block's rows (``prefetch``)
while its two chains wait on their additions.  ``H`` (a BLAS product in the host, with an
order of its own) has an order of its own here too, fixed in the code (:func:`_cross`): per
entry 8 float32 lanes over a block's groups of 8 points (explicit vector operations, no
``fastmath``), the tail in lane 0, the lanes added as a tree, float64 across blocks.  With
``fastmath`` reassociation LLVM chose the order, and a kernel compiled in the running process
summed in another order than the same kernel loaded from numba's cache (poses ~1e-8 apart).

The two numpy sums of a step (``np.sum(C)`` of the combined weights, ``np.sum(L)`` of the
losses) are computed inside :func:`step_weights` as numpy 2.x does them (``+0.0`` plus its
pairwise sum over the whole array: leaves of at most 128 elements summed with 8 accumulators,
a halving split rounded down to a multiple of 8; :func:`pairwise_plan`), leaf by leaf over the
block just computed, so the losses are never stored; a leaf's 8 accumulators are the 8 lanes
of one float32 vector (:func:`_leaf_sum_simd`, the same additions in the same order; the
scalar :func:`_leaf_sum` where it cannot be compiled).  :func:`pairwise_sum` is the same sum of
a stored vector (the self-check of :mod:`~chunk_adapters.align.irls_seq32`).
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic

__all__ = ["fit_sums", "step_weights", "rows_of", "pairwise_plan", "pairwise_sum", "BLOCK",
           "PW_LEAF"]

#: Points per block (its float32 temporaries stay in the CPU cache).
BLOCK = 256

_F = dict(cache=True, error_model="numpy", nogil=True)


@intrinsic
def _prefetch_hint(typingctx, arr, idx):
    """``llvm.prefetch`` of ``arr[idx]``'s cache line (read, keep in all cache levels)."""
    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
        i8p = builder.bitcast(ptr, ir.IntType(8).as_pointer())
        name = "llvm.prefetch.p0" if getattr(i8p.type, "is_opaque", True) else "llvm.prefetch.p0i8"
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [i8p.type, i32, i32, i32])
        builder.call(cgutils.get_or_insert_function(builder.module, fnty, name), [i8p, i32(0), i32(3), i32(1)])
        return context.get_dummy_value()

    return types.void(arr, idx), codegen


@numba.njit(**_F)
def _prefetch_probe(a):  # pragma: no cover - compiled
    _prefetch_hint(a, 0)
    return a[0]


@numba.njit(**_F)
def _no_prefetch(arr, idx):  # pragma: no cover - compiled
    pass


def _pick_prefetch():
    """The compiled ``prefetch(array, i)``: a hint to load the cache line of ``array[i]``, which
    never waits for the memory and changes no value; a no-op where this numba / llvmlite cannot
    emit ``llvm.prefetch`` (the probe compiles once, then comes from numba's cache)."""
    try:
        _prefetch_probe(np.ones(1, dtype=np.float32))
        return _prefetch_hint
    except Exception:  # pragma: no cover - another numba / llvmlite: no hint, the same numbers
        return _no_prefetch


prefetch = _pick_prefetch()

#: How far ahead (points) the spreads' pass asks for the rows: the next block.
PREFETCH_AHEAD = 256


#: Shuffle masks of an 8x8 float32 transpose (pairs, then pairs of pairs, then halves).
_LO, _HI = [0, 8, 1, 9, 4, 12, 5, 13], [2, 10, 3, 11, 6, 14, 7, 15]
_L2, _H2 = [0, 1, 8, 9, 4, 5, 12, 13], [2, 3, 10, 11, 6, 7, 14, 15]
_L4, _H4 = [0, 1, 2, 3, 8, 9, 10, 11], [4, 5, 6, 7, 12, 13, 14, 15]


def _mask(m):
    return ir.Constant(ir.VectorType(ir.IntType(32), 8), m)


def _load8(builder, data, off, v8):
    """Eight float32 from ``data + off`` (unaligned)."""
    return builder.load(builder.bitcast(builder.gep(data, [off]), v8.as_pointer()), align=4)



@intrinsic
def _means_lanes(typingctx, sx, sy, sz, dx, dy, dz, w, total, count, acc):
    """``acc[j] += float32(w[i] / total) * row_j[i]`` for ``i`` in ``[0, count)`` (``count`` a
    multiple of 8), in order: the six means' chains as lanes 0-5 of one float32 vector (lanes 6
    and 7 add zeros), so each point costs one vector addition.  Per group of 8 points: the
    weights' division and the products as vectors, an 8x8 transpose (three shuffle stages),
    then the group's 8 additions in point order: every lane's additions are its scalar chain's."""
    def codegen(context, builder, sig, args):
        f32 = ir.FloatType(); i64 = ir.IntType(64); i32 = ir.IntType(32)
        v8 = ir.VectorType(f32, 8)
        datas = [context.make_array(sig.args[j])(context, builder, args[j]).data for j in range(7)]
        accd = context.make_array(sig.args[9])(context, builder, args[9]).data
        accp = builder.bitcast(accd, v8.as_pointer())
        accv = cgutils.alloca_once(builder, v8)
        builder.store(builder.load(accp, align=4), accv)
        tot = args[7]
        splat = builder.insert_element(ir.Constant(v8, ir.Undefined), tot, i32(0))
        splat = builder.shuffle_vector(splat, ir.Constant(v8, ir.Undefined), _mask([0] * 8))
        zero = ir.Constant(v8, [0.0] * 8)
        groups = builder.sdiv(args[8], i64(8))
        with cgutils.for_range(builder, groups) as loop:
            off = builder.mul(loop.index, i64(8))
            wn = builder.fdiv(_load8(builder, datas[6], off, v8), splat)
            p = [builder.fmul(wn, _load8(builder, datas[j], off, v8)) for j in range(6)] + [zero, zero]
            a = []
            for j in range(0, 8, 2):
                a.append(builder.shuffle_vector(p[j], p[j + 1], _mask(_LO)))
                a.append(builder.shuffle_vector(p[j], p[j + 1], _mask(_HI)))
            # a = [a0(p0p1 lo), a1(p0p1 hi), a2(p2p3 lo), a3, a4, a5, a6, a7]
            b = [builder.shuffle_vector(a[0], a[2], _mask(_L2)), builder.shuffle_vector(a[0], a[2], _mask(_H2)),
                 builder.shuffle_vector(a[1], a[3], _mask(_L2)), builder.shuffle_vector(a[1], a[3], _mask(_H2)),
                 builder.shuffle_vector(a[4], a[6], _mask(_L2)), builder.shuffle_vector(a[4], a[6], _mask(_H2)),
                 builder.shuffle_vector(a[5], a[7], _mask(_L2)), builder.shuffle_vector(a[5], a[7], _mask(_H2))]
            t = [None] * 8
            for j in range(4):
                t[j] = builder.shuffle_vector(b[j], b[j + 4], _mask(_L4))
                t[j + 4] = builder.shuffle_vector(b[j], b[j + 4], _mask(_H4))
            s = builder.load(accv)
            for j in range(8):
                s = builder.fadd(s, t[j])
            builder.store(s, accv)
        builder.store(builder.load(accv), accp, align=4)
        return context.get_dummy_value()
    return types.void(sx, sy, sz, dx, dy, dz, w, total, count, acc), codegen


@numba.njit(**_F)
def _means_scalar(sx, sy, sz, dx, dy, dz, w, total, count, acc):  # pragma: no cover - compiled
    """:func:`_means_lanes` as six scalar chains (the reference of the probe; the fallback)."""
    blk = BLOCK
    e0 = np.empty(blk, dtype=np.float32)
    m0, m1, m2, m3, m4, m5 = acc[0], acc[1], acc[2], acc[3], acc[4], acc[5]
    for a in range(0, count, blk):
        k = min(blk, count - a)
        wb = w[a:a + k]
        x, y, z = sx[a:a + k], sy[a:a + k], sz[a:a + k]
        u, v, q = dx[a:a + k], dy[a:a + k], dz[a:a + k]
        for i in range(k):                  # the block's normalised weights (vectorised division)
            e0[i] = wb[i] / total
        for i in range(k):                  # six chains side by side, the products alongside
            wn = e0[i]
            m0 += wn * x[i]
            m1 += wn * y[i]
            m2 += wn * z[i]
            m3 += wn * u[i]
            m4 += wn * v[i]
            m5 += wn * q[i]
    acc[0], acc[1], acc[2], acc[3], acc[4], acc[5] = m0, m1, m2, m3, m4, m5


@numba.njit(**_F)
def _means_vector(sx, sy, sz, dx, dy, dz, w, total, count, acc):  # pragma: no cover - compiled
    _means_lanes(sx, sy, sz, dx, dy, dz, w, total, count - count % 8, acc)
    _means_scalar(sx[count - count % 8:], sy[count - count % 8:], sz[count - count % 8:], dx[count - count % 8:],
                  dy[count - count % 8:], dz[count - count % 8:], w[count - count % 8:], total, count % 8, acc)


def _pick_means():
    """The means' chains the fit uses: the vector lanes where they compile and equal the six
    scalar chains bit for bit on a seeded problem (all tails 0-7), else the scalar chains."""
    try:
        rng = np.random.default_rng(6)
        rows = [(rng.normal(size=1000) * 10 + 30).astype(np.float32) for _ in range(6)]
        w = rng.uniform(0.1, 2, 1000).astype(np.float32)
        for count in (0, 7, 8, 9, 256, 257, 999, 1000):
            a, b = np.zeros(8, dtype=np.float32), np.zeros(8, dtype=np.float32)
            _means_vector(*rows, w, np.float32(700.0), count, a)
            _means_scalar(*rows, w, np.float32(700.0), count, b)
            if a[:6].tobytes() != b[:6].tobytes():
                return _means_scalar
        return _means_vector
    except Exception:  # pragma: no cover - another numba / llvmlite
        return _means_scalar


means_chains = _pick_means()


@intrinsic
def _cross_lanes(typingctx, p0, p1, p2, q0, q1, q2, count, acc):
    """``acc[8 (3a + b) + l] += p_a[i] * q_b[i]`` for ``i = 8 g + l`` in ``[0, count)`` (``count``
    a multiple of 8): the nine entries' lanes as nine float32 vectors, one vector product and
    one vector addition per entry and group of 8 points, groups in order.  Strict IEEE
    operations (no reassociation, no fused multiply-add): any compilation gives the same bits."""
    def codegen(context, builder, sig, args):
        i64 = ir.IntType(64)
        v8 = ir.VectorType(ir.FloatType(), 8)
        datas = [context.make_array(sig.args[j])(context, builder, args[j]).data for j in range(6)]
        accd = builder.bitcast(context.make_array(sig.args[7])(context, builder, args[7]).data, v8.as_pointer())
        slots = []
        for j in range(9):
            slot = cgutils.alloca_once(builder, v8)
            builder.store(builder.load(builder.gep(accd, [i64(j)]), align=4), slot)
            slots.append(slot)
        with cgutils.for_range(builder, builder.sdiv(args[6], i64(8))) as loop:
            off = builder.mul(loop.index, i64(8))
            v = [_load8(builder, d, off, v8) for d in datas]
            for a in range(3):
                for b in range(3):
                    slot = slots[3 * a + b]
                    builder.store(builder.fadd(builder.load(slot), builder.fmul(v[a], v[3 + b])), slot)
        for j in range(9):
            builder.store(builder.load(slots[j]), builder.gep(accd, [i64(j)]), align=4)
        return context.get_dummy_value()
    return types.void(p0, p1, p2, q0, q1, q2, count, acc), codegen


@numba.njit(**_F)
def _cross(P, Q, k, H):  # pragma: no cover - compiled
    """``H[a, b] += sum_i P[a, i] Q[b, i]`` over the first ``k`` columns, in the fixed order of
    :func:`_cross_lanes` (the tail's products added to lane 0, then per entry the lanes as
    ``((l0 + l1) + (l2 + l3)) + ((l4 + l5) + (l6 + l7))`` in float32, widened to float64)."""
    acc = np.zeros(72, dtype=np.float32)
    p0, p1, p2 = P[0], P[1], P[2]
    q0, q1, q2 = Q[0], Q[1], Q[2]
    k8 = k - k % 8
    _cross_lanes(p0, p1, p2, q0, q1, q2, k8, acc)
    for i in range(k8, k):
        x = (p0[i], p1[i], p2[i])
        y = (q0[i], q1[i], q2[i])
        for a in range(3):
            for b in range(3):
                acc[8 * (3 * a + b)] += x[a] * y[b]
    for j in range(9):
        r = acc[8 * j:8 * j + 8]
        H[j // 3, j % 3] += np.float64(((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7])))


@numba.njit(**_F)
def fit_sums(sx, sy, sz, dx, dy, dz, w, denom, divide, out):  # pragma: no cover - compiled
    """The float32 sums of one fit (see irls_seq32) of the points (six contiguous float32 rows,
    x, y, z of src then of dst): ``out[:9] = [total, mu_s(3), mu_d(3), var_s, var_d]`` (float32
    chains) and ``H = sum (wn x_c) y_c^T`` (float64, returned).  With ``divide``, ``w /= denom``
    in place first (float32 division, as the host's ``combined /= ...``).  One-dimensional
    views throughout (LLVM vectorises the element-wise loops over them)."""
    n = w.shape[0]
    blk = min(BLOCK, max(n, 1))
    e0 = np.empty(blk, dtype=np.float32)
    e1 = np.empty(blk, dtype=np.float32)
    P = np.empty((3, blk), dtype=np.float32)
    Q = np.empty((3, blk), dtype=np.float32)
    p0, p1, p2 = P[0], P[1], P[2]
    q0, q1, q2 = Q[0], Q[1], Q[2]
    total = np.float32(0.0)
    if divide:                              # w /= denom block by block, the chain right behind it
        for a in range(0, n, blk):
            wb = w[a:a + min(blk, n - a)]
            for i in range(wb.shape[0]):
                wb[i] = wb[i] / denom
            for i in range(wb.shape[0]):
                total += wb[i]
    else:
        for i in range(n):
            total += w[i]
    acc = np.zeros(8, dtype=np.float32)       # the six means' float32 chains
    means_chains(sx, sy, sz, dx, dy, dz, w, total, n, acc)
    m0, m1, m2, m3, m4, m5 = acc[0], acc[1], acc[2], acc[3], acc[4], acc[5]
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
        nxt = a + PREFETCH_AHEAD             # while the two chains wait on their adds: the next block's rows
        for c in range(0, k, 16):           # (16 floats: one 64-byte line of each row)
            j = min(nxt + c, n - 1)
            prefetch(sx, j)
            prefetch(sy, j)
            prefetch(sz, j)
            prefetch(dx, j)
            prefetch(dy, j)
            prefetch(dz, j)
            prefetch(w, j)
            for i in range(c, min(c + 16, k)):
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


#: numpy's pairwise-sum leaf (``PW_BLOCKSIZE`` in ``numpy/_core/src/umath/loops_utils.h.src``).
PW_LEAF = 128


@numba.njit(**_F)
def pairwise_plan(n):  # pragma: no cover - compiled
    """numpy's pairwise-sum tree over ``n`` elements, in its evaluation order: ``(lens, ops)``,
    the leaves' lengths (consecutive, from element 0) and a postfix program over them (1: the
    next leaf's sum, 0: add the last two values).  numpy's recursion: ``n <= 128`` is a leaf,
    else the first ``n2 = n // 2 - (n // 2) % 8`` elements, then the rest."""
    cap = n // 64 + 2                       # leaves of a split range hold >= 64 elements
    lens = np.empty(cap, dtype=np.int64)
    ops = np.empty(2 * cap, dtype=np.int8)
    stack_n = np.empty(256, dtype=np.int64)
    stack_done = np.zeros(256, dtype=np.bool_)
    stack_n[0] = n
    sp = 1
    nl = 0
    no = 0
    while sp > 0:
        sp -= 1
        m = stack_n[sp]
        if stack_done[sp]:                  # both halves summed: their sum
            ops[no] = 0
            no += 1
        elif m <= PW_LEAF:
            lens[nl] = m
            nl += 1
            ops[no] = 1
            no += 1
        else:
            m2 = m // 2
            m2 -= m2 % 8
            stack_n[sp] = m
            stack_done[sp] = True
            stack_n[sp + 1] = m - m2
            stack_done[sp + 1] = False
            stack_n[sp + 2] = m2
            stack_done[sp + 2] = False
            sp += 3
    return lens[:nl].copy(), ops[:no].copy()


_U = np.uint64


@numba.njit(**_F)
def _leaf_sum(v, start, length):  # pragma: no cover - compiled
    """numpy's pairwise-sum leaf over ``v[start:start + length]`` (``length <= 128``), in
    float32: under 8 elements a chain from -0.0; else 8 accumulators over the multiples of 8,
    combined as ``((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))``, then the rest one by one.
    (Unsigned indices: no negative-index wraparound code in the loop.)"""
    p = _U(start)
    k = _U(length)
    if k < _U(8):
        res = np.float32(-0.0)
        for i in range(k):
            res += v[p + _U(i)]
        return res
    r0 = v[p]
    r1 = v[p + _U(1)]
    r2 = v[p + _U(2)]
    r3 = v[p + _U(3)]
    r4 = v[p + _U(4)]
    r5 = v[p + _U(5)]
    r6 = v[p + _U(6)]
    r7 = v[p + _U(7)]
    end = p + k
    m = end - k % _U(8)
    i = p + _U(8)
    while i < m:
        r0 += v[i]
        r1 += v[i + _U(1)]
        r2 += v[i + _U(2)]
        r3 += v[i + _U(3)]
        r4 += v[i + _U(4)]
        r5 += v[i + _U(5)]
        r6 += v[i + _U(6)]
        r7 += v[i + _U(7)]
        i += _U(8)
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < end:
        res += v[i]
        i += _U(1)
    return res


@intrinsic
def _leaf_sum_simd(typingctx, arr, start, length):
    """:func:`_leaf_sum` with numpy's 8 accumulators as the 8 lanes of one float32 vector (the
    same additions in the same order: lane j adds elements j, j + 8, ... of the leaf)."""
    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        f32 = ir.FloatType()
        i64 = ir.IntType(64)
        v8 = ir.VectorType(f32, 8)
        base = builder.gep(ary.data, [args[1]])
        n = args[2]
        res = cgutils.alloca_once(builder, f32)
        builder.store(ir.Constant(f32, -0.0), res)
        with builder.if_else(builder.icmp_signed("<", n, i64(8))) as (short, full):
            with short:                     # under 8 elements: a chain from -0.0
                with cgutils.for_range(builder, n) as loop:
                    builder.store(builder.fadd(builder.load(res), builder.load(builder.gep(base, [loop.index]))), res)
            with full:
                acc = cgutils.alloca_once(builder, v8)
                builder.store(builder.load(builder.bitcast(base, v8.as_pointer()), align=4), acc)
                m = builder.sub(n, builder.srem(n, i64(8)))
                with cgutils.for_range_slice(builder, i64(1), builder.sdiv(m, i64(8)), i64(1)) as (row, _):
                    vp = builder.bitcast(builder.gep(base, [builder.mul(row, i64(8))]), v8.as_pointer())
                    builder.store(builder.fadd(builder.load(acc), builder.load(vp, align=4)), acc)
                a = builder.load(acc)
                r = [builder.extract_element(a, i64(j)) for j in range(8)]
                left = builder.fadd(builder.fadd(r[0], r[1]), builder.fadd(r[2], r[3]))
                right = builder.fadd(builder.fadd(r[4], r[5]), builder.fadd(r[6], r[7]))
                builder.store(builder.fadd(left, right), res)
                with cgutils.for_range_slice(builder, m, n, i64(1)) as (i, _):
                    builder.store(builder.fadd(builder.load(res), builder.load(builder.gep(base, [i]))), res)
        return builder.load(res)

    return types.float32(arr, start, length), codegen


@numba.njit(**_F)
def _leaf_probe(a, start, length):  # pragma: no cover - compiled
    return _leaf_sum_simd(a, start, length), _leaf_sum(a, start, length)


def _pick_leaf():
    """The leaf sum the kernels use: the vector one where it compiles and equals the scalar one
    bit for bit on a few seeded leaves (every length up to 128), else the scalar one."""
    try:
        rng = np.random.default_rng(5)
        a = np.exp(rng.normal(size=300) * 6).astype(np.float32)
        for k in range(PW_LEAF + 1):
            v, ref = _leaf_probe(a, 3, k)
            if np.float32(v).tobytes() != np.float32(ref).tobytes():
                return _leaf_sum
        return _leaf_sum_simd
    except Exception:  # pragma: no cover - another numba / llvmlite
        return _leaf_sum


leaf_sum = _pick_leaf()


@numba.njit(**_F)
def pairwise_sum(a, lens, ops):  # pragma: no cover - compiled
    """``np.sum(a)`` of a contiguous float32 vector as numpy 2.x computes it (``+0.0`` plus the
    pairwise sum of the whole array, one tree: :func:`pairwise_plan` of ``a.shape[0]``)."""
    stack = np.empty(64, dtype=np.float32)
    sp = 0
    li = 0
    pos = 0
    for o in range(ops.shape[0]):
        if ops[o] == 1:
            k = lens[li]
            li += 1
            stack[sp] = leaf_sum(a, pos, k)
            sp += 1
            pos += k
        else:
            sp -= 1
            stack[sp - 1] = stack[sp - 1] + stack[sp]
    return np.float32(0.0) + stack[0]


#: Points per block of :func:`step_weights` (its loss temporary stays in the CPU cache).
STEP_BLOCK = 4096


@numba.njit(**_F)
def _residual_weights(sx, sy, sz, dx, dy, dz, w0, s, R, t, delta, C, lb, a, b):  # pragma: no cover - compiled
    """:func:`step_weights`'s element-wise part over points ``a:b``: ``C[a:b]`` and the loss in
    ``lb[:b - a]`` (one loop without a reduction: LLVM vectorises it)."""
    d32 = np.float32(delta)
    half = 0.5 * delta
    r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
    r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
    t0, t1, t2 = np.float64(t[0]), np.float64(t[1]), np.float64(t[2])
    x_, y_, z_ = sx[a:b], sy[a:b], sz[a:b]
    u_, v_, q_ = dx[a:b], dy[a:b], dz[a:b]
    wb = w0[a:b]
    cb = C[a:b]
    for i in range(b - a):
        x = x_[i]
        y = y_[i]
        z = z_[i]
        d0 = u_[i] - np.float32(s * np.float64((r00 * x + r01 * y) + r02 * z) + t0)
        d1 = v_[i] - np.float32(s * np.float64((r10 * x + r11 * y) + r12 * z) + t1)
        d2 = q_[i] - np.float32(s * np.float64((r20 * x + r21 * y) + r22 * z) + t2)
        r = np.sqrt((d0 * d0 + d1 * d1) + d2 * d2)
        wi = wb[i]
        r64 = np.float64(r)
        big = r > d32
        h = d32 / r
        cb[i] = wi * h if big else wi
        lb[i] = np.float32(delta * (r64 - half)) * wi if big else np.float32(0.5 * r64 * r64) * wi


@numba.njit(**_F)
def step_weights(sx, sy, sz, dx, dy, dz, w0, s, R, t, delta, C, L, lens, ops, sums):  # pragma: no cover - compiled
    """Residuals of ``s R x + t`` (float32 rotation products, ``s`` float64, rounded to float32),
    ``C = w0 * huber`` (``float32(delta) / r`` where ``r > float32(delta)``, else 1) and the
    loss ``L = float32(huber_loss(r)) * w0`` (in float64 with ``delta`` as given), and in the
    same pass ``sums = [np.sum(C), np.sum(L)]`` bit for bit: numpy's pairwise tree (``lens``,
    ``ops``: :func:`pairwise_plan` of N) leaf by leaf over the block just computed (each block
    of :data:`STEP_BLOCK` points starts at the first leaf it must hold).  ``L`` is stored only
    where the array ``L`` given has N elements (pass an empty one otherwise)."""
    n = w0.shape[0]
    lb = np.empty(STEP_BLOCK, dtype=np.float32)
    stack_c = np.empty(64, dtype=np.float32)
    stack_l = np.empty(64, dtype=np.float32)
    store_l = L.shape[0] == n
    sp = 0
    li = 0
    pos = 0
    b0 = 0
    b1 = 0
    for o in range(ops.shape[0]):
        if ops[o] == 0:
            sp -= 1
            stack_c[sp - 1] = stack_c[sp - 1] + stack_c[sp]
            stack_l[sp - 1] = stack_l[sp - 1] + stack_l[sp]
            continue
        k = lens[li]
        li += 1
        if pos + k > b1:                    # the next block, from this leaf on (k <= 128 < STEP_BLOCK)
            b0 = pos
            b1 = min(pos + STEP_BLOCK, n)
            _residual_weights(sx, sy, sz, dx, dy, dz, w0, s, R, t, delta, C, lb, b0, b1)
            if store_l:
                L[b0:b1] = lb[:b1 - b0]
        stack_c[sp] = leaf_sum(C, pos, k)
        stack_l[sp] = leaf_sum(lb, pos - b0, k)
        sp += 1
        pos += k
    sums[0] = np.float32(0.0) + stack_c[0]
    sums[1] = np.float32(0.0) + stack_l[0]


@numba.njit(**_F)
def rows_of(points, out):  # pragma: no cover - compiled
    """``out[k, i] = points[i, k]``: (N,3) points as (3,N) float32 rows."""
    for i in range(points.shape[0]):
        out[0, i] = points[i, 0]
        out[1, i] = points[i, 1]
        out[2, i] = points[i, 2]
