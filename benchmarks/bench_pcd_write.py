"""What writing the host's point clouds adds to realign, on 154x518 point maps.

Simulated VGGT-Long chunk files at VGGT's 518-pixel width (154x518, chunks of 60 with 30
overlap along KITTI 07; the simulator's default error model, ``chunk_adapters.sim.model.SimConfig``)
are realigned (host only) as rows, each repeated, all repeats in one seeded shuffled order,
each in its own process (cold Python, warm page cache):

* ``no pcd``: ``--no-pcd`` (poses, diagnostics, seams);
* ``pcd 0.015``: VGGT-Long's files at its default sample ratio;
* ``pcd 1.0``: every confident point (the largest files);
* the same three with the chunks kept out of memory (``max_cache_bytes=0``: each file is read
  twice by the alignment; the point clouds add no read).

Reported: median wall time of ``realign()``, the overhead against ``no pcd`` of the same memory
mode, and the reads per chunk file.

    python benchmarks/bench_pcd_write.py                    # 10 chunks (1.7 GB of files), several minutes
    python benchmarks/bench_pcd_write.py --quick --out /tmp/q   # 3 small chunks, seconds
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
from cli_options import parse_run_args, write_json, write_text  # noqa: E402
from measure import machine, md_table, median_iqr  # noqa: E402

ROWS = {"no pcd": {"pcd": False}, "pcd 0.015": {}, "pcd 1.0": {"pcd_sample_ratio": 1.0}}


def _one(chunks: str, out: str, kwargs: dict) -> dict:
    from vggt_align.realign import realign
    t = time.perf_counter()
    res = realign(chunks, out, progress_every=10 ** 9, **kwargs)
    seconds = time.perf_counter() - t
    pcd = res.dense.get("pcd") or {}
    return {"seconds": seconds, "reads": res.chunk_reads, "points": pcd.get("points", 0),
            "pcd_seconds": pcd.get("seconds")}


def run(chunk_dir: Path, work: Path, repeats: int, seed: int = 0) -> dict:
    rows = [(name, mem) for mem in ("in memory", "re-read") for name in ROWS]
    jobs = [r for r in rows for _ in range(repeats)]
    order = np.random.default_rng(seed).permutation(len(jobs))
    runs = []
    for k, j in enumerate(order):
        name, mem = jobs[j]
        kwargs = dict(ROWS[name])
        if mem == "re-read":
            kwargs["max_cache_bytes"] = 0
        out = work / f"out_{k}"
        code = f"import json, sys; sys.path.insert(0, {str(HERE)!r}); from bench_pcd_write import _one; " \
               f"print(json.dumps(_one({str(chunk_dir)!r}, {str(out)!r}, {kwargs!r})))"
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        rec = {"row": name, "memory": mem, **json.loads(res.stdout.strip().splitlines()[-1])}
        runs.append(rec)
        shutil.rmtree(out, ignore_errors=True)
        print(f"[{k + 1}/{len(jobs)}] {name}, {mem}: {rec['seconds']:.2f} s", file=sys.stderr)
    table = []
    for name, mem in rows:
        rs = [r for r in runs if r["row"] == name and r["memory"] == mem]
        med, iqr = median_iqr(r["seconds"] for r in rs)
        table.append({"row": name, "memory": mem, "median_s": med, "iqr_s": iqr,
                      "points": rs[0]["points"], "reads_per_file": int(max(rs[0]["reads"]))})
    for t in table:
        base = next(b for b in table if b["row"] == "no pcd" and b["memory"] == t["memory"])
        t["overhead_pct"] = 100.0 * (t["median_s"] / base["median_s"] - 1.0)
    return {"runs": runs, "table": table, "repeats": repeats}


def markdown(res: dict) -> str:
    s = res["sim"]
    lines = [f"PLY writing in realign (host only), {s['n_chunks']} chunks of {s['chunk_size']} frames ({s['overlap']} "
             f"overlap), {s['height']}x{s['width']} point maps, {s['gb']:.2f} GB of chunk files; {res['repeats']} "
             f"runs per row, shuffled, median [IQR]; {res['machine']['cpus']} cores, load {res['machine']['loadavg']}",
             ""]
    lines += md_table(["chunks", "row", "seconds", "overhead vs no pcd", "points written", "reads per file"],
                      [[t["memory"], t["row"], f"{t['median_s']:.2f} [{t['iqr_s'][0]:.2f}-{t['iqr_s'][1]:.2f}]",
                        f"{t['overhead_pct']:+.1f} %", f"{t['points']:,}", str(t["reads_per_file"])]
                       for t in res["table"]])
    return "\n".join(lines) + "\n"


#: What ``--quick`` changes (CI).
QUICK = {"repeats": 2}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    quick_help = "3 chunks of 20 frames at 77x259, 2 runs per row"
    ap.add_argument("--work", type=Path, default=None, help="scratch folder for the chunk files (default: a temp dir)")
    ap.add_argument("--repeats", type=int, default=None)
    args, out = parse_run_args(ap, argv, QUICK, quick_help)
    from dataclasses import replace

    from chunk_adapters.sim.model import SimConfig
    from chunk_adapters.sim.run import simulate_chunks

    if args.quick:
        sim = {"height": 77, "width": 259, "chunk_size": 20, "overlap": 10, "frames": 40}
    else:
        sim = {"height": 154, "width": 518, "chunk_size": 60, "overlap": 30, "frames": 330}
    import tempfile
    work = Path(args.work or tempfile.mkdtemp(prefix="bench_pcd_"))
    chunks = work / "chunks"
    try:
        cfg = replace(SimConfig(), height=sim["height"], width=sim["width"])
        info = simulate_chunks(chunks, None, sim["chunk_size"], sim["overlap"], cfg, max_frames=sim["frames"])
        sim.update(n_chunks=len(info["windows"]), gb=sum(p.stat().st_size for p in chunks.glob("chunk_*.npy")) / 1e9)
        res = run(chunks, work, args.repeats or (2 if args.quick else 3))
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    res.update(sim=sim, command="python benchmarks/bench_pcd_write.py" + (" --quick" if args.quick else ""),
               machine=machine())
    res["quick"] = bool(args.quick)
    text = markdown(res)
    print(text)
    write_json(out, "pcd_write.json", res)
    write_text(out, "pcd_write.md", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
