"""Benchmark: TTA's share of a chunk at real sizes, against the paper's "about 3 %".

The workloads (KITTI's 1241 x 376 frames):

- inference: one no-grad forward of a 60-frame chunk at 518 x 154 (VGGT's 518 px crop:
  37 x 11 patches, 412 tokens per frame, 24 720 tokens in the global attention);
- adaptation: one ``TestTimeAdapter.adapt`` call at the paper's protocol: 3 frames at
  336 x 98 (24 x 7 patches), 3 Adam steps (forward + backward), plus the divergence
  guard's no-grad forward (``revert_on_divergence``, default on; ``measure_after`` is off by
  default and adds nothing).

Three numbers per workload:

1. *measured* on this CPU with the VGGT-architecture test model at two widths (``--widths``,
   2 alternating-attention pairs): both workloads at their real geometry, directly (the
   60-frame inference takes about 25 s at width 64 on 2 cores, so 64 is the largest width
   whose run stays within a few minutes here; it is timed once, TTA ``--repeats`` times);
2. *analytic* forward FLOPs of the architecture (exact counts of its matmuls, attention
   products and convolutions) for the test model and for VGGT-1B (:func:`vggt_1b_config`);
3. *FLOP model* at VGGT-1B's size: TTA / inference = k x (FLOPs of one 3-frame forward at
   336 px) / (FLOPs of the 60-frame forward at 518 px), with k the forward-equivalents of
   one adapt call: measured on the larger test width (adapt seconds / 3-frame forward
   seconds), and the bound k = 2 x steps + 1 for frozen weights (a backward pass then
   computes activation gradients only, about one forward; plus the guard forward);
4. *projected* seconds at VGGT-1B's size, per component: the measured seconds per FLOP of
   the aggregator (patch ViT, frame/global blocks, camera head) and of the dense heads,
   each timed on its own in a no-grad forward of that workload, times that component's
   FLOPs at VGGT-1B's size; the adaptation is the projected 3-frame forward times the
   measured ratio (adapt call / one 3-frame forward) of the test model, which carries the
   backward passes, the guard forward, the losses and the optimiser along (the losses do
   not grow with width, so this over-projects TTA a little).  At the test widths the
   dense heads hold 85 % of the FLOPs; at VGGT-1B's size the aggregator dominates, hence
   the per-component projection.  The small problems of the 3-frame TTA forward run at a
   much lower FLOP rate on this CPU than the 60-frame inference, so this row is a
   pessimistic bound for TTA; the FLOP model assumes the same rate for both.

Usage::

    python benchmarks/bench_tta_cost.py                  # ~2 min CPU
    python benchmarks/bench_tta_cost.py --device cuda    # also measure on CUDA (needs a GPU)

Writes ``benchmarks/results/tta_cost.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from tta_plugin.adapter import TestTimeAdapter
from tta_plugin.config import TTAConfig
from tta_plugin.testing.vggt_arch import VGGTArch, VGGTArchConfig, count_parameters, small_config, vggt_1b_config

log = logging.getLogger("bench_tta_cost")
ROOT = Path(__file__).resolve().parents[1]

PAPER_SHARE = 0.03           # the paper: TTA adds about 3 % to a chunk's time
INFER = dict(frames=60, hw=(154, 518))
TTA = dict(frames=3, hw=(98, 336), steps=3)


# ------------------------------------------------------------------------ analytic FLOPs
def _block(C: float, N: float, mlp: float = 4.0) -> float:
    """Forward FLOPs of one transformer block on one sequence of N tokens of width C."""
    return 2 * N * C * C * (4 + 2 * mlp) + 4 * N * N * C


def forward_flops(cfg: VGGTArchConfig, frames: int, hw: tuple[int, int]) -> dict[str, float]:
    """Forward FLOPs (2 per multiply-add) of :class:`VGGTArch` by component."""
    H, W = hw
    h, w = H // 14, W // 14
    C, S, D = cfg.embed_dim, frames, 2 * cfg.embed_dim
    P = 1 + cfg.num_register_tokens + h * w
    out = {"patch_vit": S * (2 * h * w * 3 * 196 * C + cfg.patch_depth * _block(C, P, cfg.mlp_ratio)),
           "frame_attn": cfg.depth * S * _block(C, P, cfg.mlp_ratio),
           "global_attn": cfg.depth * _block(C, S * P, cfg.mlp_ratio)}
    cam = cfg.camera_iters * (cfg.camera_trunk_depth * _block(D, S, cfg.mlp_ratio)
                              + 2 * S * (9 * D + D * 3 * D + D * D // 2 + D // 2 * 9))
    out["camera_head"] = cam
    F_, oc = cfg.dpt_features, cfg.dpt_out_channels
    px = [16 * h * w, 4 * h * w, h * w, max(1, (h // 2 + h % 2) * (w // 2 + w % 2))]
    dpt = sum(2 * h * w * D * c for c in oc)                                # 1x1 projections
    dpt += 2 * h * w * oc[0] * oc[0] * 16 + 2 * h * w * oc[1] * oc[1] * 4 + 2 * px[3] * oc[3] * oc[3] * 9
    dpt += sum(2 * p * c * F_ * 9 for p, c in zip(px, oc))                  # layer_rn
    levels = [px[3], px[2], px[1], px[0]]                                   # refine 4 -> 1
    ups = [px[2], px[1], px[0], 4 * px[0]]
    for i, (p_in, p_up) in enumerate(zip(levels, ups)):
        n_rcu = 1 if i == 0 else 2
        dpt += n_rcu * 2 * 2 * p_in * F_ * F_ * 9 + 2 * p_up * F_ * F_
    dpt += 2 * ups[-1] * F_ * (F_ // 2) * 9                                 # output_conv1
    dpt += 2 * H * W * ((F_ // 2) * 32 * 9 + 32 * 4)                        # output_conv2
    out["dense_heads"] = 2 * S * dpt
    out["total"] = sum(out.values())
    return out


# ------------------------------------------------------------------------ measurement
def _frames(n: int, hw: tuple[int, int], seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(n, 3, hw[0] // 7, hw[1] // 7, generator=g)
    return torch.nn.functional.interpolate(base, size=hw, mode="bilinear", align_corners=False)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def component_seconds(model: VGGTArch, x: torch.Tensor, repeats: int, device: torch.device,
                      autocast: bool = False, warmup: bool = True) -> dict[str, float]:
    """Median seconds of the aggregator and of the three heads, each timed on its own
    (over ``repeats`` rounds, after one dropped warm-up round when ``warmup``)."""
    agg, heads = [], []
    hw = tuple(x.shape[-2:])
    x = x.to(next(model.parameters()).dtype)
    drop = 1 if warmup else 0
    for r in range(repeats + drop):
        with torch.no_grad(), torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=autocast):
            _sync(device)
            t0 = time.perf_counter()
            tokens, start = model.aggregator(x[None])
            _sync(device)
            t1 = time.perf_counter()
            with torch.autocast(device_type=device.type, enabled=False):
                model.camera_head(tokens[-1][:, :, 0].float())
                model.depth_head(tokens, start, hw)
                model.point_head(tokens, start, hw)
            _sync(device)
            t2 = time.perf_counter()
        del tokens
        if r >= drop:
            agg.append(t1 - t0), heads.append(t2 - t1)
    return {"aggregator": statistics.median(agg), "heads": statistics.median(heads)}


def project(cfg: VGGTArchConfig, real: VGGTArchConfig, secs: dict[str, float], frames: int, hw: tuple[int, int]
            ) -> float:
    """Seconds of a no-grad forward of ``real`` from the per-FLOP costs of ``cfg``'s components."""
    f_test, f_real = forward_flops(cfg, frames, hw), forward_flops(real, frames, hw)
    agg = ("patch_vit", "frame_attn", "global_attn")
    a_test, a_real = sum(f_test[k] for k in agg), sum(f_real[k] for k in agg)
    h_test = f_test["dense_heads"] + f_test["camera_head"]
    h_real = f_real["dense_heads"] + f_real["camera_head"]
    return secs["aggregator"] / a_test * a_real + secs["heads"] / h_test * h_real


def measure(cfg: VGGTArchConfig, device: torch.device, repeats: int, dtype: torch.dtype = torch.float32,
            autocast: bool = False) -> dict[str, Any]:
    torch.manual_seed(0)
    model = VGGTArch(cfg).to(device=device, dtype=dtype).eval()
    x_inf = _frames(INFER["frames"], INFER["hw"]).to(device=device, dtype=dtype)
    x_tta = _frames(TTA["frames"] + 2, (TTA["hw"][0], TTA["hw"][1]), 1).to(device)
    ac = dict(device_type=device.type, dtype=torch.bfloat16, enabled=autocast)
    ad = TestTimeAdapter(model, TTAConfig(resolution=TTA["hw"][1], n_frames=TTA["frames"], steps=TTA["steps"],
                                          mixed_precision=autocast, gradient_checkpointing=device.type == "cuda"))
    ad_lean = TestTimeAdapter(model, TTAConfig(resolution=TTA["hw"][1], n_frames=TTA["frames"], steps=TTA["steps"],
                                               mixed_precision=autocast, revert_on_divergence=False,
                                               gradient_checkpointing=device.type == "cuda"))
    # inference: the 60-frame forward, timed by component (aggregator, then the heads); it
    # takes tens of seconds on this CPU, so it runs once (after a 3-frame warm-up)
    component_seconds(model, x_tta[1:4], 1, device, autocast, warmup=False)
    comp_inf = component_seconds(model, x_inf, 1, device, autocast, warmup=False)
    t_inf = [comp_inf["aggregator"] + comp_inf["heads"]]
    t_tta, t_lean, t_fwd3 = [], [], []
    for r in range(repeats + 1):                       # the first round warms up and is dropped
        _sync(device)
        t1 = time.perf_counter()
        st = ad.adapt(x_tta, chunk_index=1)
        _sync(device)
        t2 = time.perf_counter()
        st2 = ad_lean.adapt(x_tta, chunk_index=1)
        _sync(device)
        t3 = time.perf_counter()
        with torch.no_grad(), torch.autocast(**ac):
            model(x_tta[1:4][None].to(dtype))
        _sync(device)
        t4 = time.perf_counter()
        if r:
            t_tta.append(t2 - t1), t_lean.append(t3 - t2), t_fwd3.append(t4 - t3)
        assert st.steps == TTA["steps"] and st2.steps == TTA["steps"] and st.image_hw == TTA["hw"], st.to_dict()
        ad.reset(), ad_lean.reset()
    med = statistics.median
    comp_tta = component_seconds(model, x_tta[1:4], repeats, device, autocast)
    real = vggt_1b_config()
    proj_inf = project(cfg, real, comp_inf, INFER["frames"], INFER["hw"])
    proj_fwd3 = project(cfg, real, comp_tta, TTA["frames"], TTA["hw"])
    return {"width": cfg.embed_dim, "components_inference_s": comp_inf, "components_tta_forward_s": comp_tta,
            "projected_inference_s": proj_inf, "projected_tta_forward_s": proj_fwd3,
            "projected_tta_s": proj_fwd3 * med(t_tta) / med(t_fwd3),
            "projected_tta_without_guard_s": proj_fwd3 * med(t_lean) / med(t_fwd3), "params": count_parameters(model), "inference_s": med(t_inf),
            "tta_s": med(t_tta), "tta_without_guard_s": med(t_lean), "tta_forward_s": med(t_fwd3),
            "ratio": med(t_tta) / med(t_inf), "ratio_without_guard": med(t_lean) / med(t_inf),
            "tta_over_forward": med(t_tta) / med(t_fwd3), "repeats": repeats, "inference_repeats": 1,
            "flops_inference": forward_flops(cfg, INFER["frames"], INFER["hw"])["total"],
            "flops_tta_forward": forward_flops(cfg, TTA["frames"], TTA["hw"])["total"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--widths", type=int, nargs=2, default=[32, 64])
    ap.add_argument("--depth", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "tta_cost.json"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("tta_plugin").setLevel(logging.WARNING)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    big = vggt_1b_config()
    real_inf = forward_flops(big, INFER["frames"], INFER["hw"])
    real_tta = forward_flops(big, TTA["frames"], TTA["hw"])
    rows = []
    for width in args.widths:
        cfg = small_config(width, args.depth, max(2, width // 32))
        m = measure(cfg, device, args.repeats, autocast=device.type == "cuda")   # VGGT-Long: bf16 autocast on GPU
        m["projected_ratio"] = m["projected_tta_s"] / m["projected_inference_s"]
        m["projected_share"] = m["projected_tta_s"] / (m["projected_tta_s"] + m["projected_inference_s"])
        m["projected_share_without_guard"] = m["projected_tta_without_guard_s"] / (
            m["projected_tta_without_guard_s"] + m["projected_inference_s"])
        rows.append(m)
        log.info("width %d: measured inference %.2f s, TTA %.2f s (ratio %.3f)", width, m["inference_s"], m["tta_s"],
                 m["ratio"])
    flop_ratio = real_tta["total"] / real_inf["total"]
    # FLOP model: a TTA call costs k forward-equivalents of a 3-frame forward; k measured on
    # the larger test width (it includes the losses, optimiser and frame preparation), and
    # the bound for frozen weights (backward ~ 1 forward: activation gradients only)
    k_meas = rows[-1]["tta_over_forward"]
    k_bound = 2 * TTA["steps"] + 1
    flop_rows = {"measured_multiplier": k_meas, "bound_multiplier": k_bound,
                 "ratio_measured_multiplier": k_meas * flop_ratio, "ratio_bound": k_bound * flop_ratio}
    record: dict[str, Any] = {
        "command": "python benchmarks/bench_tta_cost.py", "device": str(device), "platform": platform.platform(),
        "torch": torch.__version__, "threads": args.threads, "inference": INFER, "tta": TTA,
        "paper_share": PAPER_SHARE, "rows": rows, "flop_model": flop_rows,
        "vggt_1b_flops": {"inference": real_inf, "tta_forward": real_tta, "tta_forward_over_inference": flop_ratio},
        "note": "measured rows: the test model (2 AA pairs) at the real workload geometry; projected: measured "
                "seconds per FLOP of the aggregator and of the heads (no-grad forwards of each workload) times "
                "VGGT-1B's FLOPs of those components; TTA = projected 3-frame forward x the measured "
                "(adapt / 3-frame forward) ratio.",
    }
    print(f"workloads: inference {INFER['frames']} frames at {INFER['hw'][1]}x{INFER['hw'][0]}; "
          f"TTA {TTA['frames']} frames at {TTA['hw'][1]}x{TTA['hw'][0]}, {TTA['steps']} steps + guard forward "
          f"({device}, {args.threads} threads, medians of {args.repeats})")
    hdr = f"{'model':<22}{'infer s':>10}{'TTA s':>9}{'TTA/infer':>11}{'share':>8}{'no guard':>10}{'paper':>7}"
    print(hdr)
    print("-" * len(hdr))
    for m in rows:
        print(f"{'test, width ' + str(m['width']) + ' meas.':<22}{m['inference_s']:>10.2f}{m['tta_s']:>9.2f}"
              f"{m['ratio']:>11.3f}{m['tta_s'] / (m['tta_s'] + m['inference_s']):>8.1%}"
              f"{m['tta_without_guard_s'] / (m['tta_without_guard_s'] + m['inference_s']):>10.1%}{PAPER_SHARE:>7.0%}")
    for m in rows:
        print(f"{'VGGT-1B from w ' + str(m['width']):<22}{m['projected_inference_s']:>10.1f}"
              f"{m['projected_tta_s']:>9.1f}{m['projected_ratio']:>11.3f}{m['projected_share']:>8.1%}"
              f"{m['projected_share_without_guard']:>10.1%}{PAPER_SHARE:>7.0%}")
    for name, k in (("VGGT-1B FLOPs x " + f"{k_meas:.1f}", k_meas), (f"VGGT-1B FLOPs x {k_bound}", k_bound)):
        r = k * flop_ratio
        print(f"{name:<22}{'':>10}{'':>9}{r:>11.3f}{r / (1 + r):>8.1%}{'':>10}{PAPER_SHARE:>7.0%}")
    print(f"VGGT-1B forward FLOPs: inference {real_inf['total']:.3g} (global attention "
          f"{real_inf['global_attn'] / real_inf['total']:.0%}), TTA forward {real_tta['total']:.3g}: "
          f"{flop_ratio:.4f} of inference per forward")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(record, indent=1))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
