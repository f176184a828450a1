"""realign at real size: wall time and peak RSS against the floor of reading every chunk file once.

Rows, each run in a fresh child process (its peak RSS is the child's own ``ru_maxrss``; its
user and system CPU seconds and minor page faults are the child's ``getrusage`` too, over its
whole life: the interpreter's start included), all rows' repeats in one seeded shuffled order,
medians reported with each row's ratio to the read floor of the same run:

* **read floor**: ``np.load`` of every chunk file once, nothing else, each dict freed before
  the next file is read; **read floor, overlapped**: the same with each dict freed only once the
  next one is read (the faster of the two here, with fewer page faults; the second ratio
  column is to the faster one);
* **realign host**: ``vggt-align realign DIR --no-sgia`` (VGGT-Long's IRLS, numba path);
* **realign SGIA**: ``vggt-align realign DIR --sgia`` (the global solve);
* **realign host, one IRLS core**: the host row with ``VGGT_ALIGN_IRLS_THREADS=1`` (the
  float32 IRLS on the calling thread only: what the second core adds, side by side);
* **realign writing PLYs**: ``--no-sgia`` with the host's point clouds (``pcd/{i}_pcd.ply``,
  ``combined_pcd.ply``); only when the realign run can write them (``--no-pcd`` in its
  options; a ``--baseline`` checkout may lack it), else the row is skipped with the reason;
* with ``--baseline CHECKOUT``: the host and SGIA rows run by another checkout of the project
  (the code before a change, put first on ``PYTHONPATH``), in the same shuffled order;
* with ``--long DIR`` once each: the read floor and ``realign --no-sgia`` of a long cache
  (KITTI 00's length: 4,541 frames, 151 chunks, ~24 GB at 154x518);
* with ``--thread-cpu``: one host and one SGIA run, each thread's CPU seconds by name (read
  from ``/proc/self/task/TID/stat`` every 20 ms): where the work runs;
* with ``--fidelity N``: the first N chunks realigned by the element-by-element reference
  (``irls.EXACT_SUM_MAX`` raised: ``np.cumsum`` over the whole arrays and one BLAS product
  for ``H``, at every size) against the default (the same float32 chains block by block,
  ``align/irls_seq32.py``, compiled where numba is installed): the largest camera-position
  difference over the path length.

The chunk files are read once before timing (the page cache is then warm for every row
alike).  BLAS runs single-threaded (``OPENBLAS_NUM_THREADS=1`` unless set).

    vggt-align simulate --height 154 --width 518 --out /work/scratch/scale/k07
    python benchmarks/bench_realign_scale.py --cache /work/scratch/scale/k07 [--repeats 3] \\
        [--long /work/scratch/scale/k00] [--fidelity 8] [--json benchmarks/results/realign_scale.json]
    python benchmarks/bench_realign_scale.py --quick --out OUT      # a small simulated cache, < 1 min
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import random
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cli_options
import numpy as np

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

HERE = Path(__file__).resolve()
GiB = 1024 ** 3


# --------------------------------------------------------------------------- child side
class _ThreadCPU:
    """CPU seconds (user + system) of each Python thread of this process, by thread name: every
    20 ms each live thread's ``/proc/self/task/TID/stat`` is read, and a thread's last reading
    kept (a thread pool's threads are gone by the end of the run).  Linux only."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self._stop = threading.Event()
        self._tick = os.sysconf("SC_CLK_TCK")
        self._thread = threading.Thread(target=self._run, name="bench-thread-cpu", daemon=True)

    def _read(self) -> None:
        for t in threading.enumerate():
            if t is self._thread or t.native_id is None:
                continue
            try:
                fields = Path(f"/proc/self/task/{t.native_id}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            self.seconds[t.name] = (int(fields[11]) + int(fields[12])) / self._tick   # utime + stime

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            self._read()

    def __enter__(self) -> "_ThreadCPU":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self._read()


def _child(spec: dict) -> dict:
    """Run one measurement in this process; return seconds and peak RSS (bytes)."""
    t0 = time.perf_counter()
    sampler = _ThreadCPU() if spec.get("thread_cpu") else None
    if spec.get("env", {}).get("PYTHONPATH"):     # the checkout asked for is the one imported
        import vggt_align

        root = Path(spec["env"]["PYTHONPATH"].split(os.pathsep)[0]).resolve()
        if root not in Path(vggt_align.__file__).resolve().parents:
            raise SystemExit(f"child imported {vggt_align.__file__}, not the checkout under {root}")
    if spec["kind"] in ("read", "read-overlapped"):
        files = sorted(Path(spec["cache"]).glob("chunk_*.npy"), key=lambda p: int(p.stem.split("_")[1]))
        held = [None]
        for f in files:
            if spec["kind"] == "read":
                held[0] = None         # each dict freed before the next file is read
            held[0] = np.load(f, allow_pickle=True)   # read-overlapped: freed once the next one is read
        held.clear()
    else:
        import logging

        if spec["kind"] == "exact":
            import chunk_adapters.align.irls as irls

            irls.EXACT_SUM_MAX = 1 << 62
        from vggt_align.cli import main

        logging.disable(logging.INFO)
        with sampler or contextlib.nullcontext():
            rc = main(["realign", spec["cache"], "--out", spec["out"], *spec["args"]])
        if rc:
            raise SystemExit(f"realign exited {rc}")
    seconds = time.perf_counter() - t0
    use = resource.getrusage(resource.RUSAGE_SELF)
    out = {"seconds": seconds, "peak_rss_bytes": use.ru_maxrss * 1024, "user_seconds": use.ru_utime,
           "system_seconds": use.ru_stime, "minor_faults": use.ru_minflt}
    if sampler is not None:
        out["thread_cpu_seconds"] = dict(sorted(sampler.seconds.items(), key=lambda kv: -kv[1]))
    return out


def _run_child(spec: dict) -> dict:
    """``spec`` run by a fresh interpreter (its ``env`` entries set before it starts: ``PYTHONPATH``
    must be, to choose which checkout it imports)."""
    env = {**os.environ, **spec.get("env", {})}
    r = subprocess.run([sys.executable, str(HERE), "--child", json.dumps(spec)], capture_output=True, text=True,
                       env=env)
    if r.returncode != 0:
        raise RuntimeError(f"{spec['kind']} failed: {r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- parent side
def _numba_used() -> bool:
    """Whether realign's float32 IRLS runs the compiled kernels (numba installed, not disabled)."""
    r = subprocess.run([sys.executable, "-c", "from chunk_adapters.align.irls_seq32 import numba_available as f; "
                        "print(int(f()))"], capture_output=True, text=True)
    return r.stdout.strip() == "1"


def _pcd_supported() -> bool:
    r = subprocess.run([sys.executable, "-m", "vggt_align.cli", "realign", "--help"], capture_output=True, text=True)
    return "--no-pcd" in r.stdout


def _cache_facts(cache: Path) -> dict:
    files = list(cache.glob("chunk_*.npy"))
    from chunk_adapters.io.npy_index import ArrayRef, index_chunk_file

    idx = index_chunk_file(cache / "chunk_0.npy") or {}
    wp = idx.get("world_points")
    return {"path": str(cache), "files": len(files), "bytes": sum(f.stat().st_size for f in files),
            "point_map": list(wp.shape[1:3]) if isinstance(wp, ArrayRef) else None}


def _warm(cache: Path) -> None:
    for f in cache.glob("chunk_*.npy"):
        with open(f, "rb") as fh:
            while fh.read(1 << 24):
                pass


def _rows(pcd: bool) -> dict[str, dict]:
    no_pcd = ["--no-pcd"] if pcd else []
    rows = {"read floor": {"kind": "read"},
            "read floor, overlapped (each dict freed after the next is read)": {"kind": "read-overlapped"},
            "realign host (--no-sgia)": {"kind": "realign", "args": ["--no-sgia", *no_pcd]},
            "realign SGIA (--sgia, global)": {"kind": "realign", "args": ["--sgia", *no_pcd]},
            "realign host, one IRLS core (VGGT_ALIGN_IRLS_THREADS=1)": {
                "kind": "realign", "args": ["--no-sgia", *no_pcd], "env": {"VGGT_ALIGN_IRLS_THREADS": "1"}}}
    if pcd:
        rows["realign writing PLYs (--no-sgia, point clouds)"] = {"kind": "realign", "args": ["--no-sgia"]}
    return rows


def _stats(runs: list[dict], key: str) -> dict:
    v = [r[key] for r in runs]
    q = statistics.quantiles(v, n=4) if len(v) >= 2 else [v[0]] * 3
    return {"median": statistics.median(v), "q1": q[0], "q3": q[2], "min": min(v), "max": max(v), "n": len(v)}


def _subset(cache: Path, n_chunks: int, folder: Path) -> Path:
    """A folder of symbolic links to the first ``n_chunks`` chunk files of ``cache``."""
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n_chunks):
        link = folder / f"chunk_{i}.npy"
        if not link.exists():
            link.symlink_to((cache / f"chunk_{i}.npy").resolve())
    return folder


def _warm_kernels(cache: Path, work: Path, env: dict | None = None) -> dict:
    """realign (SGIA, so every kernel and solve runs) on the first 3 chunks, untimed: numba's
    on-disk cache of the compiled kernels is then filled, and no timed run pays a compilation."""
    t0 = time.perf_counter()
    _run_child({"kind": "realign", "cache": str(_subset(cache, 3, work / "warm_chunks")), "out": str(work / "warm"),
                "args": ["--sgia", "--no-pcd"], "env": dict(env or {})})
    return {"seconds": time.perf_counter() - t0}


def _baseline_rows(source: Path) -> dict[str, dict]:
    """The host and SGIA rows run by another checkout of this project (``source``: its root,
    holding ``src/`` and ``adapters/``), imported first through ``PYTHONPATH``: the code before
    a change, side by side with it in the same shuffled run."""
    env = {"PYTHONPATH": os.pathsep.join(str(source / d) for d in ("src", "adapters"))}
    name = _checkout_name(source)
    return {f"before ({name}): realign host (--no-sgia)": {"kind": "realign", "args": ["--no-sgia", "--no-pcd"],
                                                           "env": env},
            f"before ({name}): realign SGIA (--sgia, global)": {"kind": "realign", "args": ["--sgia", "--no-pcd"],
                                                                "env": env}}


def _checkout_name(source: Path) -> str:
    r = subprocess.run(["git", "-C", str(source), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return r.stdout.strip() or source.name


def measure(cache: Path, repeats: int, seed: int, work: Path, baseline: Path | None = None) -> dict:
    pcd = _pcd_supported()
    rows = _rows(pcd)
    if baseline is not None:
        rows.update(_baseline_rows(baseline))
    plan = [name for name in rows for _ in range(repeats)]
    random.Random(seed).shuffle(plan)
    runs: dict[str, list[dict]] = {name: [] for name in rows}
    warm = _warm_kernels(cache, work)
    if baseline is not None:                    # the other checkout's kernels compiled and cached too
        warm["baseline"] = _warm_kernels(cache, work / "baseline", env=rows[next(iter(_baseline_rows(baseline)))]["env"])
    _warm(cache)
    for k, name in enumerate(plan):
        spec = dict(rows[name], cache=str(cache), out=str(work / f"out_{k}"))
        res = _run_child(spec)
        runs[name].append(res)
        print(f"  [{k + 1}/{len(plan)}] {name}: {res['seconds']:.1f} s, {res['peak_rss_bytes'] / GiB:.2f} GiB",
              file=sys.stderr)
    out = {name: {"seconds": _stats(r, "seconds"), "peak_rss_bytes": _stats(r, "peak_rss_bytes"),
                  **{k: _stats(r, k) for k in ("user_seconds", "system_seconds", "minor_faults")}, "runs": r}
           for name, r in runs.items()}
    if not pcd:
        out["realign writing PLYs (--no-sgia, point clouds)"] = {
            "skipped": "this realign writes no point clouds (no --no-pcd option): it has no dense "
                       "reconstruction"}
    return {"order": plan, "warm_up": warm, "rows": out}


def measure_long(cache: Path, work: Path) -> dict:
    _warm(cache)
    read = _run_child({"kind": "read", "cache": str(cache)})
    overlapped = _run_child({"kind": "read-overlapped", "cache": str(cache)})
    args = ["--no-sgia"] + (["--no-pcd"] if _pcd_supported() else [])
    t0 = time.perf_counter()
    real = _run_child({"kind": "realign", "cache": str(cache), "out": str(work / "long"), "args": args})
    diag = json.loads((work / "long" / "diagnostics.json").read_text())
    return {"cache": _cache_facts(cache), "read floor": read, "read floor, overlapped": overlapped,
            "realign host (--no-sgia)": real, "ratio": real["seconds"] / read["seconds"],
            "ratio_to_faster_floor": real["seconds"] / min(read["seconds"], overlapped["seconds"]),
            "wall_with_start": time.perf_counter() - t0,
            "n_frames": diag["n_frames"], "n_chunks": diag["n_chunks"], "chunk_reads": sorted(set(diag["chunk_reads"]))}


def measure_threads(cache: Path, work: Path) -> dict:
    """One ``realign --no-sgia`` (and one ``--sgia``) with each thread's CPU seconds: where the
    work runs (the main thread, the read-ahead, the IRLS worker, the seams)."""
    no_pcd = ["--no-pcd"] if _pcd_supported() else []
    return {name: _run_child({"kind": "realign", "cache": str(cache), "out": str(work / f"threads_{k}"),
                              "args": [flag, *no_pcd], "thread_cpu": True})
            for k, (name, flag) in enumerate((("realign host (--no-sgia)", "--no-sgia"),
                                              ("realign SGIA (--sgia, global)", "--sgia")))}


def measure_fidelity(cache: Path, n_chunks: int, work: Path) -> dict:
    sub = _subset(cache, n_chunks, work / "fidelity_chunks")
    res = {}
    for kind in ("realign", "exact"):
        out = work / f"fidelity_{kind}"
        res[kind] = _run_child({"kind": kind, "cache": str(sub), "out": str(out), "args": ["--no-sgia"]})
        res[kind]["poses"] = str(out / "camera_poses.txt")
    P = np.loadtxt(res["realign"]["poses"])[:, [3, 7, 11]]
    Q = np.loadtxt(res["exact"]["poses"])[:, [3, 7, 11]]
    length = float(np.linalg.norm(np.diff(Q, axis=0), axis=1).sum())
    return {"chunks": n_chunks, "path_length": length,
            "max_position_difference_over_path_length": float(np.abs(P - Q).max() / length),
            "seconds_default": res["realign"]["seconds"], "seconds_exact_reference": res["exact"]["seconds"],
            "numba": _numba_used()}


def table(result: dict) -> str:
    rows = result["rows"]
    floor = rows["read floor"]["seconds"]["median"]
    fast = min(r["seconds"]["median"] for name, r in rows.items() if name.startswith("read floor"))
    lines = ["| run | wall [s] median [IQR] | ratio to the read floor | ratio to the faster read floor | "
             "peak RSS [GiB] | CPU user + system [s] | minor page faults [M] |", "|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        if "skipped" in r:
            lines.append(f"| {name} | skipped: {r['skipped']} | | | | | |")
            continue
        s = r["seconds"]
        cpu = (f"{r['user_seconds']['median']:.1f} + {r['system_seconds']['median']:.1f} | "
               f"{r['minor_faults']['median'] / 1e6:.2f}") if "minor_faults" in r else " | "
        lines.append(f"| {name} | {s['median']:.1f} [{s['q1']:.1f}-{s['q3']:.1f}] | {s['median'] / floor:.2f} | "
                     f"{s['median'] / fast:.2f} | {r['peak_rss_bytes']['median'] / GiB:.2f} | {cpu} |")
    long = result.get("long")
    if long:
        lines.append(f"| KITTI-00 length ({long['n_frames']} frames, {long['n_chunks']} chunks, "
                     f"{long['cache']['bytes'] / 1e9:.1f} GB): read floor | {long['read floor']['seconds']:.1f} | 1.00 | "
                     f"| {long['read floor']['peak_rss_bytes'] / GiB:.2f} | | |")
        lines.append(f"| KITTI-00 length: realign host (--no-sgia) | {long['realign host (--no-sgia)']['seconds']:.1f} | "
                     f"{long['ratio']:.2f} | {long.get('ratio_to_faster_floor', float('nan')):.2f} | "
                     f"{long['realign host (--no-sgia)']['peak_rss_bytes'] / GiB:.2f} | | |")
        if "read floor, overlapped" in long:
            lines.insert(-1, f"| KITTI-00 length: read floor, overlapped | {long['read floor, overlapped']['seconds']:.1f} "
                             f"| {long['read floor, overlapped']['seconds'] / long['read floor']['seconds']:.2f} | | "
                             f"{long['read floor, overlapped']['peak_rss_bytes'] / GiB:.2f} | | |")
    cache = result.get("cache") or {}
    if cache.get("files"):
        budget = 3 * cache["bytes"] / cache["files"] + 300e6
        lines.append(f"\nMemory budget (three chunk files plus 300 MB): {budget / GiB:.2f} GiB.")
    return "\n".join(lines)


def _quick_cache(work: Path) -> Path:
    from chunk_adapters.sim.model import SimConfig
    from chunk_adapters.sim.run import simulate_chunks

    cache = work / "quick_chunks"
    simulate_chunks(cache, max_frames=150, config=SimConfig(height=42, width=136, seed=0))
    return cache


#: What ``--quick`` changes (CI): a small simulated cache is made in a temporary folder; the
#: per-thread CPU runs too, so CI exercises it (without ``/proc`` its dicts stay empty).
QUICK = {"repeats": 2, "thread_cpu": True}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--cache", type=Path, default=None, help="chunk folder (vggt-align simulate --height 154 --width 518)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--long", type=Path, default=None, help="a long chunk folder (KITTI 00's length), run once")
    ap.add_argument("--fidelity", type=int, default=0, metavar="N", help="exact-sum comparison on the first N chunks")
    ap.add_argument("--thread-cpu", action="store_true",
                    help="also one host and one SGIA run with each thread's CPU seconds (Linux)")
    ap.add_argument("--baseline", type=Path, default=None, metavar="CHECKOUT",
                    help="another checkout of this project (e.g. git worktree add ../before COMMIT): its host and "
                         "SGIA rows in the same shuffled run")
    args, out = cli_options.parse_run_args(ap, argv, QUICK, quick_help="a small simulated cache, 2 repeats, the "
                                                                      "per-thread CPU (CI)")
    if args.child is not None:
        print(json.dumps(_child(json.loads(args.child))))
        return {}
    with tempfile.TemporaryDirectory(prefix="bench-realign-") as tmp:
        work = Path(tmp)
        if args.quick:
            cache, repeats = _quick_cache(work), args.repeats
        elif args.cache is None:
            ap.error("--cache is required (or --quick)")
        else:
            cache, repeats = args.cache, args.repeats
        t0 = time.perf_counter()
        result = {"command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
                  "created": time.strftime("%Y-%m-%d %H:%M:%S"), "quick": args.quick,
                  "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                              "loadavg_start": list(os.getloadavg())},
                  "cache": _cache_facts(cache), "repeats": repeats, "seed": args.seed, "numba": _numba_used()}
        if args.baseline is not None and not (args.baseline / "adapters" / "chunk_adapters").is_dir():
            ap.error(f"--baseline {args.baseline}: not a checkout of this project (no adapters/chunk_adapters)")
        result.update(measure(cache, repeats, args.seed, work, args.baseline))
        if args.long is not None:
            result["long"] = measure_long(args.long, work)
        if args.fidelity:
            result["fidelity"] = measure_fidelity(cache, args.fidelity, work)
        if args.thread_cpu:
            result["thread_cpu"] = measure_threads(cache, work)
        result["seconds"] = time.perf_counter() - t0
        result["machine"]["loadavg_end"] = list(os.getloadavg())
        result["markdown"] = table(result)
        json_path = cli_options.write_json(out, "realign_scale.json", result, indent=1)
    print(result["markdown"])
    if "fidelity" in result:
        f = result["fidelity"]
        print(f"\nfidelity, first {f['chunks']} chunks: element-by-element reference vs the default float32 path: "
              f"max camera-position difference {f['max_position_difference_over_path_length']:.2e} of the path length")
    for name, run in result.get("thread_cpu", {}).items():
        per = ", ".join(f"{t} {sec:.2f}" for t, sec in run["thread_cpu_seconds"].items())
        print(f"\n{name}: {run['seconds']:.1f} s wall; CPU seconds by thread: {per}")
    print(f"\nwritten {json_path}")
    return result


if __name__ == "__main__":
    main()
