"""Export time against realign time on the same run, and the viewer's time to first render.

A simulated VGGT-Long run at VGGT's KITTI prediction size (``vggt-align simulate --gt 07.txt
--height 154 --width 518``: 1,101 frames, 37 chunks of 60 with 30 overlap, about 6 GB of chunk
files; the simulator's default error model, ``chunk_adapters.sim.model.SimConfig``) is realigned
with SGIA and the camera height (metres), then exported.  Rows, each repeated, all repeats in
one seeded shuffled order, each in its own process (cold Python, warm page cache):

* ``realign``: ``realign --sgia --camera-height 1.65`` with its default outputs (poses,
  diagnostics, seams, VGGT-Long's point clouds);
* ``export colmap``: ``export --to colmap`` (1,000,000 points with their tracks, binary model,
  the cached images written as PNGs);
* ``export nerfstudio``, ``export glb``: the same points, no tracks.

Then the viewer: the realigned run loaded with a 1,000,000-point pool and budget, served, and
opened in Debian's headless Chromium (SwiftShader WebGL, no GPU): seconds from the page request
to viser's first client, to the first non-blank canvas, and to the first frame the browser
renders on request (``client.get_render``, which the browser answers after it has drawn every
scene message before it, the point cloud included).

    python benchmarks/bench_export.py --work /work/scratch/bench_export   # simulates ~6 GB there (deleted after)
    python benchmarks/bench_export.py --cache CHUNK_DIR                   # an existing 154x518 simulation
    python benchmarks/bench_export.py --quick --out /tmp/q                # 40 small frames, seconds
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
from cli_options import parse_run_args, write_json, write_text  # noqa: E402
from measure import machine, md_table, median_iqr  # noqa: E402

KITTI_07 = HERE.parent.parent / "shared" / "data" / "kitti_odometry_gt" / "07.txt"


def _child(code: str, *args: str) -> dict:
    """Run ``code`` in a fresh interpreter; its last stdout line is a JSON dict."""
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"child failed ({proc.returncode}): {proc.stderr.strip().splitlines()[-3:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


REALIGN = """
import json, sys, time
from vggt_align.realign import realign
t = time.perf_counter()
r = realign(sys.argv[1], sys.argv[2], sgia=True, camera_height=1.65, progress_every=10**9)
print(json.dumps({"seconds": time.perf_counter() - t, "frames": int(r.poses.shape[0])}))
"""

EXPORT = """
import json, sys, time
from vggt_align.export import PointConfig, export_run
t = time.perf_counter()
r = export_run(sys.argv[1], sys.argv[2], out=sys.argv[3], force=True, config=PointConfig(max_points=int(sys.argv[4])))
i = r.info
print(json.dumps({"seconds": time.perf_counter() - t, "points": i["points"], "observations": i.get("observations"),
                  "mean_track_length": i.get("mean_track_length"), "bytes": sum((i.get("file_bytes") or {}).values())}))
"""


def simulate(work: Path, quick: bool) -> Path:
    chunks = work / "chunks"
    cmd = [sys.executable, "-m", "vggt_align.cli", "-q", "simulate", "--out", str(chunks), "--no-gt-cloud"]
    if quick:
        cmd += ["--max-frames", "40", "--chunk-size", "20", "--overlap", "10"]
    else:
        cmd += ["--gt", str(KITTI_07), "--height", "154", "--width", "518"]
    subprocess.run(cmd, check=True)
    return chunks


def timing_rows(chunks: Path, work: Path, repeats: int, max_points: int, seed: int) -> tuple[dict, Path]:
    run_dir = work / "run"
    rows = ["realign", "export colmap", "export nerfstudio", "export glb"]
    _child(REALIGN, str(chunks), str(run_dir))                   # the run the exports read, and a warm-up
    jobs = [r for r in rows for _ in range(repeats)]
    order = np.random.default_rng(seed).permutation(len(jobs))
    runs: dict = {r: [] for r in rows}
    for j in order:
        name = jobs[j]
        if name == "realign":
            tmp = work / "realign_again"
            runs[name].append(_child(REALIGN, str(chunks), str(tmp)))
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            fmt = name.split()[1]
            out = work / f"export_{fmt}"
            runs[name].append(_child(EXPORT, str(run_dir), fmt, str(out), str(max_points)))
            shutil.rmtree(out, ignore_errors=True)
    table = {}
    for name, rs in runs.items():
        med, iqr = median_iqr([r["seconds"] for r in rs])
        table[name] = {"median_s": med, "iqr_s": iqr, "runs": rs}
    base = table["realign"]["median_s"]
    for name in table:
        table[name]["ratio_to_realign"] = table[name]["median_s"] / base
    return table, run_dir


def viewer_first_render(run_dir: Path, points: int, timeout: float = 300.0) -> dict:
    """Seconds to load, serve and first render ``points`` points in headless Chromium."""
    chromium = Path("/usr/bin/chromium")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return {"skipped": "playwright is not installed"}
    if not chromium.is_file():
        return {"skipped": "Debian's chromium is not installed (apt-get install chromium)"}
    from vggt_align.view.app import ViewerApp
    from vggt_align.view.data import load_view_runs

    t0 = time.perf_counter()
    runs, gt = load_view_runs([run_dir], pool=points)
    load_s = time.perf_counter() - t0
    app = ViewerApp(runs, gt, port=0, budget=points)
    out = {"points": int(len(runs[0].points)), "load_s": load_s}
    args = ["--headless", "--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
            "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(chromium), args=args)
            page = browser.new_page(viewport={"width": 960, "height": 600})
            t = time.perf_counter()
            page.goto(f"http://127.0.0.1:{app.port}")
            page.wait_for_selector("canvas", timeout=timeout * 1000)
            while not app.server.get_clients() and time.perf_counter() - t < timeout:
                time.sleep(0.05)
            out["client_s"] = time.perf_counter() - t
            import io

            from PIL import Image

            while time.perf_counter() - t < timeout:
                png = page.screenshot(timeout=timeout * 1000)      # the page (an element's waits for it to be still)
                if np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.float64).var() > 100.0:
                    break
            out["first_canvas_s"] = time.perf_counter() - t
            client = next(iter(app.server.get_clients().values()))
            client.camera.get_render(height=300, width=480, timeout=timeout)
            out["render_s"] = time.perf_counter() - t
            browser.close()
    finally:
        app.stop()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, default=None, help="an existing simulated chunk folder (not deleted)")
    ap.add_argument("--work", type=Path, default=None, help="scratch folder for the simulation and outputs "
                    "(deleted after; default: a temp folder)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--max-points", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=0)
    args, out = parse_run_args(ap, argv, {"repeats": 1, "max_points": 20000})
    work = Path(tempfile.mkdtemp(prefix="bench_export-", dir=args.work))
    t_all = time.perf_counter()
    info = {"command": " ".join(["bench_export.py", *(argv if argv is not None else sys.argv[1:])]),
            "created": time.strftime("%Y-%m-%d %H:%M:%S"), "quick": bool(args.quick), "machine": machine(),
            "repeats": args.repeats, "max_points": args.max_points, "seed": args.seed}
    try:
        chunks = args.cache or simulate(work, args.quick)
        files = sorted(chunks.glob("chunk_*.npy"))
        info["cache"] = {"path": str(chunks), "files": len(files), "bytes": sum(p.stat().st_size for p in files)}
        table, run_dir = timing_rows(chunks, work, args.repeats, args.max_points, args.seed)
        info["rows"] = table
        write_json(out, "export.json", {**info, "viewer": {"skipped": "not run yet"}})   # the rows, should the viewer fail
        try:
            info["viewer"] = viewer_first_render(run_dir, args.max_points)
        except Exception as exc:  # noqa: BLE001 - a browser that fails loses the viewer row, not the table
            info["viewer"] = {"skipped": f"the browser failed: {type(exc).__name__}: {str(exc).splitlines()[0]}"}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    info["seconds"] = time.perf_counter() - t_all
    info["machine"]["loadavg_end"] = machine()["loadavg"]
    rows = [[name, f"{r['median_s']:.2f} [{r['iqr_s'][0]:.2f}-{r['iqr_s'][1]:.2f}]", f"{r['ratio_to_realign']:.2f}",
             str(r["runs"][0].get("points", "")), str(r["runs"][0].get("observations") or "")]
            for name, r in table.items()]
    lines = [f"Export against realign on {info['cache']['files']} chunk files ({info['cache']['bytes'] / 2**30:.2f} "
             f"GiB), median [IQR] of {args.repeats} shuffled runs each in its own process:", ""]
    lines += md_table(["row", "seconds", "x realign", "points", "observations"], rows)
    v = info["viewer"]
    lines += ["", ("viewer: " + v["skipped"]) if "skipped" in v else
              (f"viewer, {v['points']} points: load {v['load_s']:.1f} s; in headless Chromium (SwiftShader) first "
               f"client {v['client_s']:.1f} s, first non-blank canvas {v['first_canvas_s']:.1f} s, first requested "
               f"render {v['render_s']:.1f} s")]
    info["markdown"] = "\n".join(lines)
    print(info["markdown"])
    write_json(out, "export.json", info)
    write_text(out, "export.md", info["markdown"] + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
