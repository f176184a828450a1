"""A deliberately straightforward implementation of SGIA's invariant extraction.

This is the speed benchmark's baseline, written the way the method reads on paper:
mask the whole bottom-rows block, take the exact confidence percentile over it, draw the
candidate budget, run RANSAC as a Python loop (one hypothesis at a time, each scored on
all candidates), refit by SVD, then loop over frames for the heights and the per-frame
width percentiles.  Same method and parameters as :mod:`sgia_plugin` (same tau, rho,
budget, threshold ratio, normal-angle test, refits, width percentiles), none of its
engineering.  It is not part of the package.
"""

from __future__ import annotations

import math

import numpy as np

from sgia_plugin.config import SGIAConfig


def reference_invariants(world_points: np.ndarray, conf: np.ndarray, cam_to_world: np.ndarray,
                         config: SGIAConfig | None = None, iterations: int = 500) -> dict:
    """g and w of one chunk (chunk units), or None entries on failure.

    Args:
        world_points: (F,H,W,3); conf: (F,H,W) or (F,H,W,1); cam_to_world: (F,4,4).
        config: thresholds shared with the package (defaults when None).
        iterations: RANSAC hypotheses (500, one Python iteration each).
    """
    cfg = config or SGIAConfig()
    rng = np.random.default_rng(cfg.seed)
    F, H, W, _ = world_points.shape
    conf = conf.reshape(F, H, W)
    rows = min(H, max(1, int(round(cfg.rho * H))))
    r0 = H - rows

    # 1. candidates: whole bottom block, exact percentile, random subset
    pts = world_points[:, r0:].reshape(-1, 3).astype(np.float64)
    c = conf[:, r0:].reshape(-1).astype(np.float64)
    frames = np.repeat(np.arange(F), rows * W)
    valid = np.isfinite(pts).all(axis=1) & np.isfinite(c) & (c > 0)
    if valid.sum() < cfg.min_candidates:
        return {"g": None, "w": None, "reason": "too few candidates"}
    thr_c = np.percentile(c[valid], cfg.tau)
    sel = np.flatnonzero(valid & (c >= thr_c))
    if len(sel) > cfg.candidate_budget:
        sel = rng.choice(sel, size=cfg.candidate_budget, replace=False)
    cand = pts[sel]
    cand_f = frames[sel]
    n = len(cand)

    # 2. cameras: centres and up axis
    centers = cam_to_world[:, :3, 3]
    down = np.array(cfg.camera_down, dtype=np.float64)
    down /= np.linalg.norm(down)
    ups = []
    for f in range(F):
        ups.append(-(cam_to_world[f, :3, :3] @ down))
    up = np.mean(ups, axis=0)
    up /= np.linalg.norm(up)
    rough = float(np.median(-((cand - centers[cand_f]) @ up)))
    if not rough > 0:
        rough = float(np.median(np.linalg.norm(cand - centers[cand_f], axis=1)))
    thr = cfg.ransac_threshold_ratio * rough
    cos_max = math.cos(math.radians(cfg.max_normal_angle_deg))

    # 3. RANSAC, one hypothesis per iteration, each scored on all candidates
    best_count, best = -1, None
    for _ in range(iterations):
        i, j, k = rng.choice(n, size=3, replace=False)
        normal = np.cross(cand[j] - cand[i], cand[k] - cand[i])
        norm = np.linalg.norm(normal)
        if norm < 1e-12:
            continue
        normal = normal / norm
        if abs(normal @ up) < cos_max:
            continue
        d = -normal @ cand[i]
        count = int(np.sum(np.abs(cand @ normal + d) <= thr))
        if count > best_count:
            best_count, best = count, (normal, d)
    if best is None:
        return {"g": None, "w": None, "reason": "no plane"}
    normal, d = best
    inliers = np.abs(cand @ normal + d) <= thr
    band = thr
    for k in range(cfg.refit_iterations):
        P = cand[inliers]
        mu = P.mean(axis=0)
        _, _, vt = np.linalg.svd(P - mu, full_matrices=False)
        normal = vt[2]
        d = -normal @ mu
        band = thr * cfg.refit_shrink ** (k + 1)
        inliers = np.abs(cand @ normal + d) <= band
    if (centers.mean(axis=0) @ normal + d) < 0:
        normal, d = -normal, -d
    support = int(np.sum(np.abs(cand @ normal + d) <= thr))
    if support < max(cfg.min_ground_points, cfg.min_inlier_ratio * n):
        return {"g": None, "w": None, "reason": "no plane"}

    # 4. camera heights, frame by frame: each frame's own ground plane (RANSAC on the
    # frame's candidates near the chunk plane's orientation, refits in a narrowing band,
    # normal averaged over the neighbouring frames), or the chunk plane
    cos_tilt = math.cos(math.radians(cfg.max_local_tilt_deg))
    frame_normals = [normal] * F
    frame_points = [cand[cand_f == f] for f in range(F)]
    frame_ok = [False] * F
    frame_d = [0.0] * F
    if cfg.local_refine:
        for f in range(F):
            pf = frame_points[f]
            if len(pf) < cfg.min_local_points:
                continue
            best_f, best_count = None, -1
            for _ in range(cfg.local_hypotheses):
                i, j, k = rng.integers(0, len(pf), size=3)
                nf = np.cross(pf[j] - pf[i], pf[k] - pf[i])
                if np.linalg.norm(nf) == 0:
                    continue
                nf = nf / np.linalg.norm(nf)
                if nf @ normal < 0:
                    nf = -nf
                if nf @ normal < cos_tilt:
                    continue
                count = int(np.sum(np.abs((pf - pf[i]) @ nf) <= thr))
                if count > best_count:
                    best_f, best_count = (nf, -nf @ pf[i]), count
            if best_f is not None and best_count >= cfg.min_local_points:
                frame_normals[f], frame_d[f] = best_f
                frame_ok[f] = True
        band = thr
        for k in range(cfg.refit_iterations):
            fitted = [None] * F
            for f in range(F):
                if not frame_ok[f]:
                    continue
                pf = frame_points[f]
                on = pf[np.abs(pf @ frame_normals[f] + frame_d[f]) <= band]
                if len(on) < cfg.min_local_points:
                    frame_ok[f] = False
                    continue
                mu = on.mean(axis=0)
                _, _, vt = np.linalg.svd(on - mu, full_matrices=False)
                nf = vt[2] if vt[2] @ normal >= 0 else -vt[2]
                if nf @ normal < cos_tilt:
                    frame_ok[f] = False
                    continue
                fitted[f] = (nf, mu, len(on))
            for f in range(F):
                if not frame_ok[f]:
                    continue
                acc = np.zeros(3)
                for g2 in range(max(0, f - cfg.local_window), min(F, f + cfg.local_window + 1)):
                    if frame_ok[g2] and fitted[g2] is not None:
                        acc += fitted[g2][2] * fitted[g2][0]
                nf = acc / np.linalg.norm(acc)
                frame_normals[f], frame_d[f] = nf, -nf @ fitted[f][1]
            band = thr * cfg.refit_shrink ** (k + 1)
    heights = []
    for f in range(F):
        if cfg.local_refine and not frame_ok[f]:
            continue
        h = centers[f] @ frame_normals[f] + (frame_d[f] if cfg.local_refine else d)
        if h > 0:
            heights.append(h)
    if not heights:
        return {"g": None, "w": None, "reason": "cameras below the plane"}
    g = float(np.median(heights))
    if cfg.local_refine:
        # ground membership for the width: each frame's points on its own plane
        inliers = np.zeros(n, bool)
        for f in range(F):
            if frame_ok[f]:
                mine = cand_f == f
                inliers[mine] = np.abs(cand[mine] @ frame_normals[f] + frame_d[f]) <= band / cfg.refit_shrink

    # 5. width, frame by frame: lateral axis perpendicular to the motion, percentiles
    q = cfg.width_percentile
    widths = []
    for f in range(F):
        if F >= 2:
            a, b = max(f - 1, 0), min(f + 1, F - 1)
            motion = (centers[b] - centers[a]) / (b - a)
        else:
            motion = cam_to_world[f, :3, 2]
        nf = frame_normals[f]
        motion = motion - (motion @ nf) * nf
        if np.linalg.norm(motion) <= 1e-6 * g:
            motion = cam_to_world[f, :3, 2] - (cam_to_world[f, :3, 2] @ nf) * nf
        motion /= np.linalg.norm(motion)
        lateral = np.cross(nf, motion)
        mine = inliers & (cand_f == f)
        if mine.sum() < cfg.min_width_points_per_frame:
            continue
        u = (cand[mine] - centers[f]) @ lateral
        lo, hi = np.percentile(u, [q, 100 - q])
        widths.append((hi - lo) / (1 - 2 * q / 100))
    w = float(np.median(widths)) if widths else None
    return {"g": g, "w": w, "reason": None, "n_candidates": n, "n_inliers": int(inliers.sum())}
