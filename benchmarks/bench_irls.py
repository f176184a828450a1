"""Overlap IRLS speed: the vectorised ``weighted_align_point_maps`` against a straightforward
numpy implementation of the same procedure in the style of VGGT-Long's numpy path
(per-frame masking and concatenation, centred copies and a fresh weighted fit per iteration).

Both run on the same 30-frame overlap at 294x518 (4.6 M correspondences), side by side,
several repeats; prints medians and the ratio and writes JSON.

    python benchmarks/bench_irls.py [--frames 30 --height 294 --width 518 --repeats 3 --json F]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from chunk_adapters.io.atomic import atomic_write_json
from chunk_adapters.align.irls import weighted_align_point_maps
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.loops.vggt_long import default_config


# --------------------------------------------------------------- straightforward reference
def _ref_weighted_sim3(src, tgt, w, with_scale=True):
    wn = w / w.sum()
    mu_s = np.sum(wn[:, None] * src, axis=0)
    mu_t = np.sum(wn[:, None] * tgt, axis=0)
    sc = src - mu_s
    tc = tgt - mu_t
    if with_scale:
        s = np.sqrt(np.sum(wn * np.sum(tc ** 2, axis=1))) / np.sqrt(np.sum(wn * np.sum(sc ** 2, axis=1)))
    else:
        s = 1.0
    H = ((s * sc) * np.sqrt(wn)[:, None]).T @ (tc * np.sqrt(wn)[:, None])
    U, _, Vt = np.linalg.svd(H)
    R = Vt.T @ U.T
    if np.linalg.det(R) < 0:
        Vt[2, :] *= -1
        R = Vt.T @ U.T
    return s, R, mu_t - s * R @ mu_s


def reference_align(p1, c1, p2, c2, thr, delta=0.1, max_iters=5, tol=1e-9):
    a, b, ws = [], [], []
    for i in range(min(len(p1), len(p2))):
        idx = np.where((c1[i] > thr) & (c2[i] > thr))
        a.append(p1[i][idx])
        b.append(p2[i][idx])
        ws.append(np.sqrt(c1[i][idx] * c2[i][idx]))
    tgt, src, w0 = np.concatenate(a), np.concatenate(b), np.concatenate(ws)
    s, R, t = _ref_weighted_sim3(src, tgt, w0)
    prev = np.inf
    for _ in range(max_iters):
        res = np.linalg.norm(tgt - (s * (src @ R.T) + t), axis=1)
        hw = np.ones_like(res)
        big = res > delta
        hw[big] = delta / res[big]
        cw = w0 * hw
        cw /= cw.sum() + 1e-12
        s2, R2, t2 = _ref_weighted_sim3(src, tgt, cw)
        err = np.sum(np.where(res <= delta, 0.5 * res ** 2, delta * (res - 0.5 * delta)) * w0)
        if abs(prev - err) < tol * prev:
            break
        s, R, t, prev = s2, R2, t2, err
    return s, R, t


def make_overlap(frames, h, w, seed=0):
    rng = np.random.default_rng(seed)
    true = Sim3(1.23, Rotation.from_rotvec([0.01, 0.2, -0.02]).as_matrix(), [0.3, 0.0, 1.5])
    pb = rng.normal(0, 1, size=(frames, h, w, 3)).astype(np.float32) * np.float32(3)
    pa = true.apply(pb) + rng.normal(0, 0.01, size=pb.shape).astype(np.float32)
    out = rng.random((frames, h, w)) < 0.1
    pa[out] += rng.normal(0, 2, size=(int(out.sum()), 3)).astype(np.float32)
    conf = rng.uniform(1, 10, size=(frames, h, w)).astype(np.float32)
    return pa, conf, pb, conf.copy(), true


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--height", type=int, default=294)
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "irls.json")
    args = ap.parse_args(argv)
    pa, c1, pb, c2, true = make_overlap(args.frames, args.height, args.width)
    thr = 0.1 * min(np.median(c1), np.median(c2))
    ours, ref = [], []
    for _ in range(args.repeats):  # interleaved, side by side
        t0 = time.perf_counter()
        s_o, R_o, _ = weighted_align_point_maps(pa, c1, pb, c2, thr, default_config())
        ours.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        s_r, R_r, _ = reference_align(pa, c1, pb, c2, thr)
        ref.append(time.perf_counter() - t0)
    res = {
        "correspondences": int(pa.shape[0] * pa.shape[1] * pa.shape[2]),
        "shape": [args.frames, args.height, args.width],
        "ours_s_median": statistics.median(ours), "reference_s_median": statistics.median(ref),
        "speedup": statistics.median(ref) / statistics.median(ours),
        "ours_scale_error": abs(s_o - true.s), "reference_scale_error": abs(s_r - true.s),
        "repeats": args.repeats,
    }
    print(f"IRLS on {args.frames}x{args.height}x{args.width} overlap ({res['correspondences']:,} correspondences)")
    print(f"  vectorised : {res['ours_s_median']:.3f} s   |s - s_true| = {res['ours_scale_error']:.2e}")
    print(f"  reference  : {res['reference_s_median']:.3f} s   |s - s_true| = {res['reference_scale_error']:.2e}")
    print(f"  speed-up   : {res['speedup']:.2f}x (median of {args.repeats})")
    atomic_write_json(args.json, res)
    print(f"  json       : {args.json}")
    return res


if __name__ == "__main__":
    main()
