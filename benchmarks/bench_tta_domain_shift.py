"""Benchmark: does TTA help the VGGT-architecture model under a domain shift? (docs/tta.md)

The measure is not the loss TTA minimises: depth AbsRel and per-chunk relative pose error
against the rendered truth, with and without TTA, under brightness, blur and texture shifts.
Writes ``tta_domain_shift.json``.

    python benchmarks/bench_tta_domain_shift.py --train        # train the shipped weights + evaluate (~6 min CPU)
    python benchmarks/bench_tta_domain_shift.py [--out DIR]    # evaluate the shipped weights
    python benchmarks/bench_tta_domain_shift.py --quick --out /tmp/q   # seconds: one seed, two shifts, one lr
"""

from __future__ import annotations

import argparse
import logging
import math
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from cli_options import parse_run_args, write_json

from tta_plugin.adapter import TestTimeAdapter
from tta_plugin.config import TTAConfig
from tta_plugin.decoding import decode_vggt_outputs
from tta_plugin.testing.synthetic import DrivingScene, brightness_contrast, render_sequence
from tta_plugin.testing.tiny_model import fit_to_scene
from tta_plugin.testing.vggt_arch import TRAINED_WEIGHTS, VGGTArch, count_parameters, load_trained_small, trained_config

log = logging.getLogger("bench_tta_domain_shift")

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ROOT / "src" / "tta_plugin" / "testing" / TRAINED_WEIGHTS
HW = (28, 56)
#: --quick: one seed, no shift and brightness, one learning rate, 14 frames (chunks 0 and 1)
QUICK = {"seeds": [1], "shifts": ["none", "brightness"], "lrs": [1e-3], "frames": 14}


def gaussian_blur(images: np.ndarray, sigma: float = 1.2) -> np.ndarray:
    """(N,3,H,W) blurred with a separable Gaussian (reflect padding)."""
    r = max(1, int(3 * sigma + 0.5))
    x = np.arange(-r, r + 1)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    k = torch.tensor(k / k.sum(), dtype=torch.float32)
    t = torch.from_numpy(images)
    C = t.shape[1]
    t = F.pad(t, (r, r, r, r), mode="reflect")
    t = F.conv2d(t, k.view(1, 1, 1, -1).expand(C, 1, 1, -1), groups=C)
    t = F.conv2d(t, k.view(1, 1, -1, 1).expand(C, 1, -1, 1), groups=C)
    return t.numpy().astype(np.float32)


def train(steps: int, seed: int = 0) -> dict[str, Any]:
    """Supervised fit on the clean drive; writes the float16 weights; returns a record."""
    seq = render_sequence(64, hw=HW, seed=0)
    torch.manual_seed(seed)
    model = VGGTArch(trained_config())
    with torch.no_grad():
        # start the FoV outputs at 1 rad: VGGT's FoV activation is a ReLU, and an output
        # that starts negative is 0 with a zero gradient, so the supervised fit could never
        # move it (the first fit learned fov_h = 0 for every frame)
        model.camera_head.pose_branch.fc2.bias[7:].fill_(1.0)
    t0 = time.perf_counter()
    losses = fit_to_scene(model, torch.from_numpy(seq.images), torch.from_numpy(seq.depth),
                          torch.from_numpy(seq.cam_from_world), torch.from_numpy(seq.intrinsics).float(),
                          clip_len=3, steps=steps, lr=2e-3, seed=seed)
    seconds = time.perf_counter() - t0
    WEIGHTS.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"config": model.config.to_dict(),
                "state_dict": {k: v.detach().half() for k, v in model.state_dict().items()},
                "note": f"VGGTArch trained_config, FoV bias 1 rad, {steps} supervised Adam steps (lr 2e-3, seed {seed}) on the clean "
                        "rendered drive (scene seed 0, 64 frames, 28x56), by benchmarks/bench_tta_domain_shift.py"},
               WEIGHTS)
    rec = {"steps": steps, "seconds": round(seconds, 1), "loss_first": losses[0],
           "loss_last_50_mean": float(np.mean(losses[-50:])), "parameters": count_parameters(model),
           "file_bytes": WEIGHTS.stat().st_size}
    log.info("trained %d steps in %.0f s: loss %.3f -> %.3f; %s (%d bytes)", steps, seconds, losses[0],
             rec["loss_last_50_mean"], WEIGHTS, rec["file_bytes"])
    return rec


def shifted(shift: str, seed: int, n: int) -> Any:
    start_z = 12.0 * seed
    if shift == "texture":
        return render_sequence(n, hw=HW, start_z=start_z, scene=DrivingScene(seed=100 + seed))
    seq = render_sequence(n, hw=HW, start_z=start_z, seed=0)
    if shift == "brightness":
        seq.images = brightness_contrast(seq.images)
    elif shift == "blur":
        seq.images = gaussian_blur(seq.images)
    elif shift != "none":
        raise ValueError(shift)
    return seq


def _rel(cw: np.ndarray) -> np.ndarray:
    """Consecutive relative poses (F-1,4,4) from world-to-camera (F,4,4): cam_{i+1} <- cam_i."""
    return np.stack([cw[i + 1] @ np.linalg.inv(cw[i]) for i in range(len(cw) - 1)])


def chunk_errors(model: torch.nn.Module, seq: Any, sl: slice) -> dict[str, float]:
    x = torch.from_numpy(seq.images[sl])[None]
    with torch.no_grad():
        dec = decode_vggt_outputs(model(x), HW).float()
    d = dec.depth[0].numpy()
    gt = seq.depth[sl]
    ok = np.isfinite(d) & (d > 0)
    abs_rel = float(np.mean(np.abs(d[ok] - gt[ok]) / gt[ok])) if ok.any() else math.nan
    scaled = []
    for f in range(d.shape[0]):
        m = ok[f]
        if m.any():
            s = np.median(gt[f][m]) / np.median(d[f][m])
            scaled.append(np.mean(np.abs(s * d[f][m] - gt[f][m]) / gt[f][m]))
    pr = _rel(dec.cam_from_world[0].double().numpy())
    gr = _rel(seq.cam_from_world[sl])
    t_err = np.linalg.norm(pr[:, :3, 3] - gr[:, :3, 3], axis=1)
    dR = np.einsum("nij,nkj->nik", pr[:, :3, :3], gr[:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return {"abs_rel": abs_rel, "abs_rel_scaled": float(np.mean(scaled)) if scaled else math.nan,
            "rpe_t": float(np.mean(t_err)), "rpe_r_deg": float(np.mean(ang))}


def run_sequence(seq: Any, chunk: int, overlap: int, lr: float | None) -> dict[str, float]:
    """Errors averaged over chunks 1.. with TTA at ``lr`` ('previous' protocol) or without (None)."""
    model = load_trained_small()
    ad = TestTimeAdapter(model, TTAConfig(resolution=HW[1], lr=lr or 1e-4))
    step = chunk - overlap
    starts = list(range(0, len(seq) - chunk + 1, step))
    errs, steps, secs = [], 0, 0.0
    for k, s0 in enumerate(starts):
        if k > 0 and lr is not None:
            prev = starts[k - 1]
            st = ad.adapt(torch.from_numpy(seq.images[prev:prev + chunk]), chunk_index=k, source_chunk=k - 1)
            steps += st.steps
            secs += st.seconds
        if k > 0:
            errs.append(chunk_errors(model, seq, slice(s0, s0 + chunk)))
    out = {key: float(np.mean([e[key] for e in errs])) for key in errs[0]}
    out.update(steps=steps, chunks=len(starts), tta_seconds=round(secs, 2))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train", action="store_true", help="(re)train and write the shipped weights first")
    ap.add_argument("--train-steps", type=int, default=1500)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--shifts", nargs="+", default=["none", "brightness", "blur", "texture"])
    ap.add_argument("--lrs", type=float, nargs="+", default=[1e-4, 1e-3, 1e-2])
    ap.add_argument("--frames", type=int, default=38)
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1)
    args, out_dir = parse_run_args(ap, argv, QUICK, quick_help=f"seconds: {QUICK} (not with --train)")
    if args.quick and args.train:
        ap.error("--quick --train: training rewrites the shipped weights; train with a full run")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("tta_plugin").setLevel(logging.WARNING)
    torch.set_num_threads(args.threads)
    record: dict[str, Any] = {"platform": platform.platform(), "torch": torch.__version__, "quick": bool(args.quick),
                              "command": "python benchmarks/bench_tta_domain_shift.py" + (" --train" if args.train else "")}
    if args.train:
        record["training"] = train(args.train_steps)
    rows = []
    for shift in args.shifts:
        per_seed = {"off": [], **{lr: [] for lr in args.lrs}}
        for seed in args.seeds:
            seq = shifted(shift, seed, args.frames)
            per_seed["off"].append(run_sequence(seq, args.chunk, 2, None))
            for lr in args.lrs:
                per_seed[lr].append(run_sequence(seq, args.chunk, 2, lr))
        base = per_seed["off"]
        for key, runs in per_seed.items():
            row = {"shift": shift, "tta": "off" if key == "off" else f"lr {key:g}"}
            for m in ("abs_rel", "abs_rel_scaled", "rpe_t", "rpe_r_deg"):
                row[m] = statistics.median(r[m] for r in runs)
                row[m + "_ratio"] = statistics.median(r[m] / b[m] for r, b in zip(runs, base))
                row[m + "_per_seed"] = [r[m] for r in runs]
            row["better_seeds_abs_rel"] = sum(r["abs_rel"] < b["abs_rel"] for r, b in zip(runs, base))
            row["steps"] = sum(r["steps"] for r in runs)
            rows.append(row)
    record["rows"] = rows
    record["seeds"] = args.seeds
    record["protocol"] = {"frames": args.frames, "chunk": args.chunk, "overlap": 2, "tta_frames": 3, "tta_steps": 3,
                          "resolution": list(HW)}
    hdr = f"{'shift':<11}{'TTA':<10}{'AbsRel':>8}{'ratio':>7}{'AbsRel*':>9}{'ratio':>7}{'RPE t m':>9}{'ratio':>7}" \
          f"{'RPE r deg':>10}{'ratio':>7}{'better':>8}"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['shift']:<11}{r['tta']:<10}{r['abs_rel']:>8.3f}{r['abs_rel_ratio']:>7.3f}{r['abs_rel_scaled']:>9.3f}"
              f"{r['abs_rel_scaled_ratio']:>7.3f}{r['rpe_t']:>9.3f}{r['rpe_t_ratio']:>7.3f}{r['rpe_r_deg']:>10.3f}"
              f"{r['rpe_r_deg_ratio']:>7.3f}{r['better_seeds_abs_rel']:>5}/{len(args.seeds)}")
    print("medians over seeds; ratio = median over seeds of (with TTA / without); AbsRel* = median-scaled per frame;"
          " better = seeds whose AbsRel fell")
    print(f"wrote {write_json(out_dir, 'tta_domain_shift.json', record, indent=1)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
