"""Benchmark: TTA's share of a chunk at real sizes, against the paper's "about 3 %" (docs/tta.md, Cost).

Inference of a 60-frame chunk at 518 x 154 against one ``TestTimeAdapter.adapt`` call (3 frames
at 336 x 98, 3 steps, the divergence guard's forward): measured on the VGGT-architecture test
model, a FLOP model and a per-component projection at VGGT-1B's size.  Writes ``tta_cost.json``.

    python benchmarks/bench_tta_cost.py [--device cuda] [--out DIR]   # ~4 min CPU
    python benchmarks/bench_tta_cost.py --quick --out /tmp/q          # seconds: 6 frames at 112 x 28
"""

from __future__ import annotations

import argparse
import logging
import platform
import statistics
import time
from typing import Any

import torch
from cli_options import parse_run_args, write_json

from tta_plugin.adapter import TestTimeAdapter
from tta_plugin.config import TTAConfig
from tta_plugin.testing.vggt_arch import VGGTArch, VGGTArchConfig, count_parameters, small_config, vggt_1b_config

log = logging.getLogger("bench_tta_cost")

PAPER_SHARE = 0.03           # the paper: TTA adds about 3 % to a chunk's time
INFER = dict(frames=60, hw=(154, 518))
TTA = dict(frames=3, hw=(98, 336), steps=3)
#: --quick: both workloads at toy geometry (6 frames at 112 x 28; 3 frames at 56 x 14), widths 16 and 32,
#: one repeat, one thread; the analytic VGGT-1B FLOPs stay at the real workloads
QUICK = {"infer": dict(frames=6, hw=(28, 112)), "tta": dict(frames=3, hw=(14, 56), steps=3),
         "widths": [16, 32], "repeats": 1, "threads": 1}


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
            autocast: bool = False, infer: dict = INFER, tta: dict = TTA) -> dict[str, Any]:
    """Seconds of the ``infer`` forward and of the ``tta`` adaptation on the test model ``cfg``
    (medians of ``repeats``), by component, and their projection to VGGT-1B's size."""
    torch.manual_seed(0)
    model = VGGTArch(cfg).to(device=device, dtype=dtype).eval()
    x_inf = _frames(infer["frames"], infer["hw"]).to(device=device, dtype=dtype)
    x_tta = _frames(tta["frames"] + 2, (tta["hw"][0], tta["hw"][1]), 1).to(device)
    ac = dict(device_type=device.type, dtype=torch.bfloat16, enabled=autocast)
    ad = TestTimeAdapter(model, TTAConfig(resolution=tta["hw"][1], n_frames=tta["frames"], steps=tta["steps"],
                                          mixed_precision=autocast, gradient_checkpointing=device.type == "cuda"))
    ad_lean = TestTimeAdapter(model, TTAConfig(resolution=tta["hw"][1], n_frames=tta["frames"], steps=tta["steps"],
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
        assert st.steps == tta["steps"] and st2.steps == tta["steps"] and st.image_hw == tta["hw"], st.to_dict()
        ad.reset(), ad_lean.reset()
    med = statistics.median
    comp_tta = component_seconds(model, x_tta[1:4], repeats, device, autocast)
    real = vggt_1b_config()
    proj_inf = project(cfg, real, comp_inf, infer["frames"], infer["hw"])
    proj_fwd3 = project(cfg, real, comp_tta, tta["frames"], tta["hw"])
    return {"width": cfg.embed_dim, "components_inference_s": comp_inf, "components_tta_forward_s": comp_tta,
            "projected_inference_s": proj_inf, "projected_tta_forward_s": proj_fwd3,
            "projected_tta_s": proj_fwd3 * med(t_tta) / med(t_fwd3),
            "projected_tta_without_guard_s": proj_fwd3 * med(t_lean) / med(t_fwd3), "params": count_parameters(model), "inference_s": med(t_inf),
            "tta_s": med(t_tta), "tta_without_guard_s": med(t_lean), "tta_forward_s": med(t_fwd3),
            "ratio": med(t_tta) / med(t_inf), "ratio_without_guard": med(t_lean) / med(t_inf),
            "tta_over_forward": med(t_tta) / med(t_fwd3), "repeats": repeats, "inference_repeats": 1,
            "flops_inference": forward_flops(cfg, infer["frames"], infer["hw"])["total"],
            "flops_tta_forward": forward_flops(cfg, tta["frames"], tta["hw"])["total"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--widths", type=int, nargs=2, default=[32, 64])
    ap.add_argument("--depth", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.set_defaults(infer=INFER, tta=TTA)
    args, out_dir = parse_run_args(ap, argv, QUICK, quick_help="seconds: the same measurements at toy geometry "
                                   "(6 frames at 112 x 28), widths 16 and 32")
    infer, tta = args.infer, args.tta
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
        m = measure(cfg, device, args.repeats, autocast=device.type == "cuda",   # VGGT-Long: bf16 autocast on GPU
                    infer=infer, tta=tta)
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
        "torch": torch.__version__, "threads": args.threads, "quick": bool(args.quick), "inference": infer, "tta": tta,
        "paper_share": PAPER_SHARE, "rows": rows, "flop_model": flop_rows,
        "vggt_1b_flops": {"inference": real_inf, "tta_forward": real_tta, "tta_forward_over_inference": flop_ratio},
        "note": "measured rows: the test model (2 AA pairs) at the real workload geometry; projected: measured "
                "seconds per FLOP of the aggregator and of the heads (no-grad forwards of each workload) times "
                "VGGT-1B's FLOPs of those components; TTA = projected 3-frame forward x the measured "
                "(adapt / 3-frame forward) ratio.",
    }
    print(f"workloads: inference {infer['frames']} frames at {infer['hw'][1]}x{infer['hw'][0]}; "
          f"TTA {tta['frames']} frames at {tta['hw'][1]}x{tta['hw'][0]}, {tta['steps']} steps + guard forward "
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
    print(f"wrote {write_json(out_dir, 'tta_cost.json', record, indent=1)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
