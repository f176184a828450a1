"""Benchmark: TTA on the VGGT-architecture model through both in-tree loops and both host
mimics, in every precision, at a random seed and at the shipped trained weights (docs/tta.md).

Per run: the steps of each adapted chunk, the loss before, the changed parameters (all must
be normalisation parameters), a bit-exact restore, and the seconds.  Writes ``tta_hosts.json``.

    python benchmarks/bench_tta_hosts.py [--out DIR]          # ~1 min CPU, 24 runs
    python benchmarks/bench_tta_hosts.py --quick --out /tmp/q # seconds: trained weights, float32 and bfloat16
"""

from __future__ import annotations

import argparse
import logging
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from cli_options import parse_run_args, write_json

import tta_plugin
from chunk_adapters.reference_hosts.swiftvggt import SwiftVGGT
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory
from tta_plugin.params import NORM_TYPES
from tta_plugin.testing.chunk_model import TorchChunkModel
from tta_plugin.testing.synthetic import render_sequence, write_images
from tta_plugin.testing.torch_swift import TorchSwiftModel
from tta_plugin.testing.vggt_arch import VGGTArch, load_trained_small

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))                # the host mimics
import host_mimics as hm  # noqa: E402

log = logging.getLogger("bench_tta_hosts")
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
N, CHUNK, OVERLAP = 14, 6, 2
HOSTS = ("vggt_long", "swiftvggt", "mimic_vggt_long", "mimic_swiftvggt")
WEIGHTS = ("random", "trained")
#: --quick: every host, the trained weights, float32 and bfloat16 (8 runs)
QUICK = {"weights": ["trained"], "dtypes": ["float32", "bfloat16"]}


def make_model(weights: str, dtype: torch.dtype) -> torch.nn.Module:
    if weights == "trained":
        return load_trained_small(dtype)
    torch.manual_seed(11)
    return VGGTArch().to(dtype).eval()


class Timed:
    """Wraps a callable, recording the seconds of each call."""

    def __init__(self, fn: Any) -> None:
        self.fn, self.seconds = fn, []

    def __call__(self, *a: Any, **k: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return self.fn(*a, **k)
        finally:
            self.seconds.append(time.perf_counter() - t0)


def run(host: str, weights: str, dtype: str, images: np.ndarray, work: Path) -> dict[str, Any]:
    model = make_model(weights, DTYPES[dtype])
    state = {k: v.clone() for k, v in model.state_dict().items()}
    params = {n: p.detach().clone() for n, p in model.named_parameters()}
    out = work / f"{host}_{weights}_{dtype}"
    if host == "vggt_long":
        paths = write_images(images, str(work / "frames"))
        chunk_model = TorchChunkModel(model, resolution=56, autocast=True)
        chunk_model.infer_chunk = Timed(chunk_model.infer_chunk)
        infer = chunk_model.infer_chunk
        p = VGGT_Long(None, out, default_config(CHUNK, OVERLAP), model=chunk_model, img_list=paths)
        plugin = tta_plugin.install(p)
    elif host == "swiftvggt":
        swift_model = TorchSwiftModel(model, images)
        swift_model.infer_temporal_chunk = Timed(swift_model.infer_temporal_chunk)
        infer = swift_model.infer_temporal_chunk
        p = SwiftVGGT({"output_path": str(out), "chunk_size": CHUNK, "overlap_size": OVERLAP}, model=swift_model,
                      image_paths=swift_model.image_paths(), dtype=DTYPES[dtype])
        plugin = tta_plugin.install(p, lr=1e-3)
    elif host == "mimic_vggt_long":
        img_dir = work / "mimic_frames"
        if not img_dir.is_dir():
            img_dir.mkdir()
            for i, src in enumerate(write_images(images, str(work / "mimic_tmp"))):
                Path(src).rename(img_dir / f"{i:06d}.png")
        sim = SimulatedModel(load_trajectory(max_frames=N), SimConfig(height=12, width=40))
        p = hm.VGGT_Long(str(img_dir), str(out), hm.vggt_long_config(sim, CHUNK, OVERLAP))
        infer = None
        plugin = tta_plugin.install(p, model=model, lr=1e-3)
    else:
        img_dir = hm.make_image_dir(work / "mimic_empty", N)
        sim = SimulatedModel(load_trajectory(max_frames=N), SimConfig(height=28, width=56))
        out.mkdir(parents=True, exist_ok=True)
        p = hm.SwiftVGGT(hm.swiftvggt_args(sim, img_dir, out, CHUNK, OVERLAP), "cpu", DTYPES[dtype])
        infer = None
        plugin = tta_plugin.install(p, model=model, lr=1e-3)
    p.run()
    stats = [s for s in plugin.stats if s.chunk >= 1]
    changed = [n for n, q in model.named_parameters() if not torch.equal(q.detach(), params[n])]
    norm_names = {f"{mn}.{pn}" for mn, m in model.named_modules() if isinstance(m, NORM_TYPES)
                  for pn, _ in m.named_parameters(recurse=False)}
    plugin.uninstall()
    restored = all(torch.equal(v, state[k]) and v.dtype == state[k].dtype for k, v in model.state_dict().items())
    row = {"host": host, "weights": weights, "dtype": dtype, "steps": [s.steps for s in stats],
           "loss_before": [s.loss_before for s in stats], "grad_repairs": sum(s.grad_repairs for s in stats),
           "changed": len(changed), "norm_params": len(norm_names), "all_changed_are_norm": set(changed) <= norm_names,
           "restored_bit_exact": restored, "tta_s": statistics.median(s.seconds for s in stats),
           "image_hw": list(stats[0].image_hw)}
    if infer is not None:
        row["infer_s"] = statistics.median(infer.seconds)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--hosts", nargs="+", default=list(HOSTS), choices=HOSTS)
    ap.add_argument("--weights", nargs="+", default=list(WEIGHTS), choices=WEIGHTS)
    ap.add_argument("--dtypes", nargs="+", default=list(DTYPES), choices=list(DTYPES))
    args, out_dir = parse_run_args(ap, argv, QUICK)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("tta_plugin").setLevel(logging.ERROR)
    torch.set_num_threads(args.threads)
    images = render_sequence(N, hw=(28, 56), seed=0).images
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for host in args.hosts:
            for weights in args.weights:
                for dtype in args.dtypes:
                    rows.append(run(host, weights, dtype, images, Path(tmp)))
    hdr = (f"{'host':<17}{'weights':<9}{'dtype':<10}{'steps':<8}{'loss before':<16}{'changed':>9}{'norm only':>10}"
           f"{'restored':>9}{'TTA s':>7}{'infer s':>8}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        loss = "/".join(f"{x:.3f}" for x in r["loss_before"])
        print(f"{r['host']:<17}{r['weights']:<9}{r['dtype']:<10}{'/'.join(map(str, r['steps'])):<8}{loss:<16}"
              f"{r['changed']:>4}/{r['norm_params']:<4}{str(r['all_changed_are_norm']):>10}"
              f"{str(r['restored_bit_exact']):>9}{r['tta_s']:>7.2f}"
              f"{r.get('infer_s', float('nan')):>8.2f}")
    print("steps / loss: adapted chunks 1 and 2; changed: parameters that moved / norm parameters; "
          "times: medians per chunk (CPU)")
    ok = all(r["steps"] == [3, 3] and r["all_changed_are_norm"] and r["changed"] > 0 and r["restored_bit_exact"]
             for r in rows)
    record = {"command": "python benchmarks/bench_tta_hosts.py", "platform": platform.platform(),
              "torch": torch.__version__, "threads": args.threads, "quick": bool(args.quick), "rows": rows,
              "all_ok": ok}
    path = write_json(out_dir, "tta_hosts.json", record, indent=1)
    print(f"all runs: 3 steps per adapted chunk, only norm parameters changed, restored bit-exactly: {ok}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
