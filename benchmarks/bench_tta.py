"""Benchmark: what test-time adaptation costs per chunk, in time and in memory (docs/benchmarks.md).

Inference of a whole chunk against one ``TestTimeAdapter.adapt`` call, on the same model,
device and rendered frames; medians of alternating repeats, peak memory above the start.

    python benchmarks/bench_tta.py [--device cuda] [--repeats 9] [--out DIR]
    python benchmarks/bench_tta.py --quick --out /tmp/q      # seconds: 6 frames at 56 px, one repeat
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import logging
import os
import platform
import statistics
import sys
import time
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F
from cli_options import parse_run_args, write_json

from tta_plugin.adapter import TestTimeAdapter
from tta_plugin.checkpointing import use_checkpointing
from tta_plugin.config import TTAConfig
from tta_plugin.frames import target_size
from tta_plugin.testing.synthetic import render_sequence
from tta_plugin.testing.tiny_model import TinyVGGT

log = logging.getLogger("bench_tta")

MODEL_SIZES = {
    "tiny": dict(embed_dim=48, depth=4, num_heads=4),
    "small": dict(embed_dim=192, depth=8, num_heads=6),
    "base": dict(embed_dim=768, depth=12, num_heads=12),
    "large": dict(embed_dim=1024, depth=24, num_heads=16),
}
KITTI_HW = (376, 1241)   # aspect ratio of the frames (KITTI odometry)
#: --quick: the same cases on a 6-frame chunk at 56 px, adapted at 28 px, one repeat, no warm-up, one thread
QUICK = {"chunk_frames": 6, "infer_width": 56, "tta_width": 28, "repeats": 1, "warmup": 0, "threads": 1}


# ------------------------------------------------------------------------------ inputs
def make_frames(n: int, width: int, device: torch.device, seed: int = 0) -> torch.Tensor:
    """(n,3,H,W) frames of the rendered drive at ``width`` with KITTI's aspect ratio.

    Rendered at a small size and upsampled: content matters little for cost, and this
    keeps the benchmark's set-up fast.
    """
    (h, w), final_h = target_size(*KITTI_HW, width)
    small = render_sequence(n, hw=(max(14, final_h // 2), max(28, w // 2)), supersample=1, seed=seed)
    imgs = torch.from_numpy(small.images)
    return F.interpolate(imgs, size=(final_h, w), mode="bilinear", align_corners=False).clamp(0, 1).to(device)


# ------------------------------------------------------------------------------ timing
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], Any], device: torch.device) -> float:
    _sync(device)
    t0 = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - t0


# ------------------------------------------------------------------------------ memory
@contextlib.contextmanager
def _quiet_native_stderr():
    """Silence the profiler's native start/stop chatter on file descriptor 2."""
    try:
        saved = os.dup(2)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def cpu_peak_bytes(fn: Callable[[], Any]) -> int:
    """Peak CPU bytes allocated by torch during ``fn`` above the level at its start."""
    from torch.profiler import ProfilerActivity, profile

    with _quiet_native_stderr(), profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    try:  # exact per-allocation timeline (kineto memory events)
        raw = prof.profiler.kineto_results.events()
        mem = sorted((e.start_ns(), e.nbytes()) for e in raw if e.name() == "[memory]")
    except Exception:  # noqa: BLE001 - fall back to per-op net allocations
        mem = sorted((e.time_range.start, e.self_cpu_memory_usage) for e in prof.events()
                     if e.self_cpu_memory_usage)
    if not mem:
        return 0
    return int(max(0, max(itertools.accumulate(b for _, b in mem))))


def cuda_peak_bytes(fn: Callable[[], Any], device: torch.device) -> tuple[int, int]:
    """(peak above the start, absolute peak) of CUDA memory allocated during ``fn``."""
    _sync(device)
    torch.cuda.empty_cache()
    torch.cuda.reset_peak_memory_stats(device)
    base = torch.cuda.memory_allocated(device)
    fn()
    _sync(device)
    peak = torch.cuda.max_memory_allocated(device)
    return int(peak - base), int(peak)


# --------------------------------------------------------------------------- workloads
def inference_fn(model: torch.nn.Module, frames: torch.Tensor, device: torch.device) -> Callable[[], Any]:
    def run() -> Any:
        with torch.no_grad():
            if device.type == "cuda":
                dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
                with torch.autocast("cuda", dtype=dtype):
                    return model(frames[None])
            return model(frames[None])
    return run


def adapt_fn(adapter: TestTimeAdapter, frames: torch.Tensor) -> Callable[[], Any]:
    counter = itertools.count(1)

    def run() -> Any:
        st = adapter.adapt(frames, chunk_index=next(counter))
        if st.steps != adapter.config.steps:
            raise RuntimeError(f"adaptation did not take all steps: {st.skip_reason}")
        return st
    return run


def measure_case(name: str, model: torch.nn.Module, device: torch.device, chunk_frames: int, infer_width: int,
                 tta_width: int, repeats: int, warmup: int, config: TTAConfig) -> dict[str, Any]:
    """Time and memory of inference vs adaptation for one (chunk, widths) setting."""
    chunk = make_frames(chunk_frames, infer_width, device)
    tta_chunk = make_frames(chunk_frames, tta_width, device, seed=1)
    cfg = config.replace(resolution=tta_width)
    adapter = TestTimeAdapter(model, cfg)
    adapter_lean = TestTimeAdapter(model, cfg.replace(measure_after=False))
    infer = inference_fn(model, chunk, device)
    adapt = adapt_fn(adapter, tta_chunk)
    adapt_lean = adapt_fn(adapter_lean, tta_chunk)
    for _ in range(warmup):
        infer(), adapt(), adapt_lean()
    t_inf, t_tta, t_lean = [], [], []
    for _ in range(repeats):              # alternate, so drifts in machine load hit all three alike
        t_inf.append(timed(infer, device))
        t_tta.append(timed(adapt, device))
        t_lean.append(timed(adapt_lean, device))
    adapter.restore()
    adapter_lean.restore()

    if device.type == "cuda":
        inf_peak, inf_abs = cuda_peak_bytes(infer, device)
        tta_peak, tta_abs = cuda_peak_bytes(adapt, device)
    else:
        inf_peak, inf_abs = cpu_peak_bytes(infer), None
        tta_peak, tta_abs = cpu_peak_bytes(adapt), None
    adapter.restore()
    st = adapter.stats[-1]
    med_inf, med_tta, med_lean = (statistics.median(t) for t in (t_inf, t_tta, t_lean))
    res = {
        "case": name,
        "chunk_frames": chunk_frames,
        "infer_hw": list(chunk.shape[-2:]),
        "tta_frames": cfg.n_frames,
        "tta_hw": list(st.image_hw or ()),
        "steps": cfg.steps,
        "autocast": st.autocast is not None,
        "autocast_dtype": st.autocast,
        "checkpointing": use_checkpointing(cfg.gradient_checkpointing, device),
        "inference_s_median": med_inf,
        "adapt_s_median": med_tta,
        "adapt_no_after_forward_s_median": med_lean,
        "overhead_ratio": med_tta / med_inf,
        "overhead_ratio_no_after_forward": med_lean / med_inf,
        "inference_s_all": t_inf,
        "adapt_s_all": t_tta,
        "inference_peak_bytes": inf_peak,
        "adapt_peak_bytes": tta_peak,
        "adapt_vs_inference_memory": tta_peak / inf_peak if inf_peak else None,
        "memory_saving": 1.0 - tta_peak / inf_peak if inf_peak else None,
    }
    if inf_abs is not None:
        res.update(inference_peak_bytes_with_weights=inf_abs, adapt_peak_bytes_with_weights=tta_abs,
                   memory_saving_with_weights=1.0 - tta_abs / inf_abs)
    return res


# ------------------------------------------------------------------------------ report
def _mb(b: float | None) -> str:
    return "-" if b is None else f"{b / 2**20:9.1f}"


def print_table(results: list[dict[str, Any]], meta: dict[str, Any]) -> None:
    print(f"TTA cost per chunk  (device {meta['device']}, model {meta['model_size']} "
          f"{meta['model_params'] / 1e6:.2f} M params, {meta['threads']} threads, {meta['repeats']} repeats)")
    head = (f"{'case':<28}{'chunk':>12}{'tta':>12}{'infer s':>10}{'adapt s':>10}{'ratio':>8}{'ratio*':>8}"
            f"{'inf MB':>10}{'adapt MB':>10}{'saving':>8}")
    print(head)
    print("-" * len(head))
    for r in results:
        chunk = f"{r['chunk_frames']}x{r['infer_hw'][0]}x{r['infer_hw'][1]}"
        tta = f"{r['tta_frames']}x{r['tta_hw'][0]}x{r['tta_hw'][1]}"
        saving = "-" if r["memory_saving"] is None else f"{100 * r['memory_saving']:6.1f}%"
        print(f"{r['case']:<28}{chunk:>12}{tta:>12}{r['inference_s_median']:>10.4f}{r['adapt_s_median']:>10.4f}"
              f"{r['overhead_ratio']:>8.2f}{r['overhead_ratio_no_after_forward']:>8.2f}"
              f"{_mb(r['inference_peak_bytes'])}{_mb(r['adapt_peak_bytes'])}{saving:>8}")
        if "memory_saving_with_weights" in r:
            print(f"{'  incl. weights':<28}{'':>12}{'':>12}{'':>10}{'':>10}{'':>8}{'':>8}"
                  f"{_mb(r['inference_peak_bytes_with_weights'])}{_mb(r['adapt_peak_bytes_with_weights'])}"
                  f"{100 * r['memory_saving_with_weights']:7.1f}%")
    print("ratio = adapt / inference time (medians); ratio* = without the extra forward that records "
          "loss_after; MB = peak above the state before the call (weights excluded)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--model-size", default=None, choices=sorted(MODEL_SIZES),
                    help="default: tiny on CPU, base on CUDA")
    ap.add_argument("--chunk-frames", type=int, default=60, help="frames per chunk (VGGT-Long's default: 60)")
    ap.add_argument("--infer-width", type=int, default=None, help="default: 224 on CPU, 518 on CUDA")
    ap.add_argument("--tta-width", type=int, default=None, help="default: 154 on CPU, 336 on CUDA")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    ap.add_argument("--seed", type=int, default=0)
    args, out_dir = parse_run_args(ap, argv, QUICK)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    if args.device == "cuda" and not torch.cuda.is_available():
        log.error("--device cuda: no CUDA device is available")
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    cuda = args.device == "cuda"
    device = torch.device(args.device)
    size = args.model_size or ("base" if cuda else "tiny")
    chunk_frames = args.chunk_frames
    infer_w = args.infer_width or (518 if cuda else 224)
    tta_w = args.tta_width or (336 if cuda else 154)

    torch.manual_seed(args.seed)
    model = TinyVGGT(**MODEL_SIZES[size]).to(device).eval()
    config = TTAConfig(steps=3, n_frames=3, lr=1e-4)
    cases = [("tta@%d vs infer@%d" % (tta_w, infer_w), chunk_frames, infer_w, tta_w)]
    if tta_w != infer_w:
        cases.append(("tta@%d vs infer@%d" % (infer_w, infer_w), chunk_frames, infer_w, infer_w))
    results = [measure_case(name, model, device, n, iw, tw, args.repeats, args.warmup, config)
               for name, n, iw, tw in cases]
    meta = {
        "device": torch.cuda.get_device_name(device) if cuda else f"cpu ({platform.processor() or platform.machine()})",
        "torch": torch.__version__,
        "python": sys.version.split()[0],
        "threads": torch.get_num_threads(),
        "model_size": size,
        "model_params": sum(p.numel() for p in model.parameters()),
        "norm_params": sum(p.numel() for p in TestTimeAdapter(model, config).norm.params),
        "repeats": args.repeats,
        "quick": bool(args.quick),
        "config": config.to_dict(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    print_table(results, meta)
    path = write_json(out_dir, "tta.json", {"meta": meta, "results": results}, default=_json_default)
    print(f"wrote {path}")
    return 0


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(type(o).__name__)


if __name__ == "__main__":
    raise SystemExit(main())
