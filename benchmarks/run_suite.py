"""The benchmark suite: SGIA against the hosts' own alignment, on real KITTI trajectories.

Both in-tree loops align the same simulated chunks with the host's alignment alone and with
SGIA's variants, on KITTI sequences and robustness cases (docs/benchmarks.md)::

    python benchmarks/run_suite.py            # full suite, about 15 minutes on 2 cores (idle; several times that when the machine is shared)
    python benchmarks/run_suite.py --quick    # about 4 minutes: a subset, one seed
    python benchmarks/run_suite.py --tiny     # seconds, what CI runs: 200 frames of 07

Writes ``--out``/suite.json and suite.md (atomic) and two PNGs; a quick or tiny run never
writes into benchmarks/results/.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import logging
import os
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

# Single-threaded BLAS, set before numpy loads when run as a script (and so in its worker
# processes): on a 2-core machine shared with other work, OpenBLAS's worker threads spin
# against the other processes and make timings 2-4x slower and erratic.  An explicit
# setting in the environment wins; an importer (the tests) keeps its own.
if __name__ in ("__main__", "__mp_main__"):
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402
import suite_dense  # noqa: E402
from cli_options import output_dir  # noqa: E402
from suite_cases import CASES, build_case  # noqa: E402
from suite_report import aggregate, format_markdown  # noqa: E402
from suite_runners import LOOPS, METHODS, run_swiftvggt, run_vggt_long, swiftvggt_status  # noqa: E402
from suite_speed import SpeedPlan, run_speed, speed_table  # noqa: E402

from chunk_adapters.io.atomic import atomic_write_json, atomic_write_text  # noqa: E402
from chunk_adapters.io.pose_io import read_poses, write_poses  # noqa: E402
from chunk_adapters.sim.model import SimConfig, default_trajectory_path, load_trajectory  # noqa: E402
from chunk_adapters.sim.run import GT_CLOUD_FILE, simulate_chunks  # noqa: E402
from vggt_align.dense.clouds import read_cloud  # noqa: E402

log = logging.getLogger("benchmarks.suite")

DEFAULT_GT_DIR = ROOT.parent / "shared" / "data" / "kitti_odometry_gt"
DEFAULT_OUT = HERE / "results"
SUITE_VERSION = 1


@dataclass(frozen=True)
class Unit:
    """One simulated sequence (sequence, frames, case, seed) aligned by every loop and method."""

    sequence: str
    case: str
    seed: int
    max_frames: int | None = None
    loops: tuple = LOOPS
    methods: tuple = tuple(METHODS)
    swift_methods: tuple | None = None      # the SwiftVGGT loop's methods (None: ``methods``)
    plot: bool = False                      # write the trajectory and scale-ratio plots of this unit
    dense: bool = False                     # also the dense rows (LiDAR GT, VGGT-Long's point cloud)

    def methods_for(self, loop: str) -> tuple:
        return self.methods if loop != "swiftvggt" or self.swift_methods is None else self.swift_methods


@dataclass
class Plan:
    height: int
    width: int
    units: list = field(default_factory=list)
    chunk_size: int = 60
    overlap: int = 30
    plot_dir: str | None = None             # where the plotted unit's PNGs go (None: no plots)
    speed: SpeedPlan | None = None          # the timing runs (shuffled repeats); None: no speed table


def _units(seq: str, seeds, cases=("baseline",), max_frames=None, **kw) -> list[Unit]:
    return [Unit(seq, c, s, max_frames, **kw) for c in cases for s in seeds]


def _mark_plot(p: Plan) -> Plan:
    """Plot the first baseline unit of 07 (seed 0)."""
    for i, u in enumerate(p.units):
        if u.sequence == "07" and u.case == "baseline" and u.seed == 0:
            p.units[i] = replace(u, plot=True)
            break
    return p


def _mark_dense(p: Plan) -> Plan:
    """The dense rows: the seed-0 baseline unit of every sequence."""
    for i, u in enumerate(p.units):
        if u.case == "baseline" and u.seed == 0:
            p.units[i] = replace(u, dense=True)
    return p


def make_plan(mode: str) -> Plan:
    """The fixed plans.  Seeds 0, 1, 2 where a run is short enough to repeat; the long
    sequences 00 and 05 run one seed (their 90-150 chunks already average the per-chunk
    noise); the robustness cases run on the first 600 frames of 07 (19 chunks)."""
    robust = ("occluded", "slope", "stops", "zero_mean_bias", "varying_bias", "climb", "attitude_drift")
    if mode == "full":
        p = Plan(height=42, width=136)
        p.units += _units("00", [0])
        p.units += _units("03", [0, 1, 2])
        p.units += _units("04", [0, 1, 2])
        p.units += _units("05", [0])
        p.units += _units("07", [0, 1, 2])
        p.units += _units("07", [0, 1, 2], robust, max_frames=600)
        p.speed = SpeedPlan("07", frames=600, repeats=5)
        return _mark_dense(_mark_plot(p))
    if mode == "quick":
        p = Plan(height=42, width=136)
        p.units += _units("04", [0])
        p.units += _units("07", [0])
        p.units += _units("07", [0], robust, max_frames=400)
        p.speed = SpeedPlan("07", frames=300, repeats=3)
        return _mark_dense(_mark_plot(p))
    if mode == "tiny":
        p = Plan(height=28, width=91)
        p.units += _units("07", [0], max_frames=200, swift_methods=("host", "ground"))
        p.units += _units("07", [0], robust[:3], max_frames=200, loops=("vggt_long",), methods=("host", "ground"))
        p.units += _units("07", [0], ("attitude_drift",), max_frames=200, loops=("vggt_long",),
                          methods=("host", "global", "attitude"))
        p.speed = SpeedPlan("07", frames=120, repeats=2, loops=("vggt_long",), methods=("host", "ground"))
        return _mark_dense(_mark_plot(p))
    raise ValueError(f"unknown mode {mode!r}")


def run_unit(unit: Unit, plan: Plan, gt_path: Path, work: Path, swift_ok: bool) -> list[dict]:
    """Simulate one unit's chunks, align them with every loop and method; the run records."""
    base_gt = load_trajectory(gt_path, max_frames=unit.max_frames)
    cfg = SimConfig(height=plan.height, width=plan.width, seed=unit.seed)
    gt, cfg, case_info = build_case(unit.case, base_gt, cfg, plan.chunk_size, plan.overlap, unit.seed)
    d = work / f"{unit.sequence}_{unit.case}_{unit.seed}"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    try:
        gt_txt = write_poses(d / "gt.txt", gt, fmt="kitti")
        t = time.perf_counter()
        truth = simulate_chunks(d / "chunks", gt_txt, plan.chunk_size, plan.overlap, cfg,
                                lidar=suite_dense.LIDAR if unit.dense else None)
        sim_s = time.perf_counter() - t
        gt = read_poses(d / "chunks" / "gt_poses_kitti.txt")
        gt_cloud = read_cloud(d / "chunks" / GT_CLOUD_FILE) if unit.dense else None
        windows = [tuple(w) for w in truth["windows"]]
        records = []
        for loop in unit.loops:
            if loop == "swiftvggt" and not swift_ok:
                continue
            for method in unit.methods_for(loop):
                try:
                    if loop == "vggt_long":
                        dense = unit.dense and method in suite_dense.DENSE_METHODS
                        rec = run_vggt_long(d / "chunks", d / f"out_{method}", gt, windows, plan.overlap, method,
                                            unit.seed, pcd=dense,
                                            pcd_sample_ratio=suite_dense.PCD_SAMPLE_RATIO if dense else None)
                        if dense:
                            rec["dense"] = suite_dense.dense_record(d / f"out_{method}", gt, gt_cloud)
                    else:
                        rec = run_swiftvggt(d / "chunks", d / f"swift_{method}", truth, gt, windows, plan.overlap,
                                            method, unit.seed)
                except Exception as exc:  # noqa: BLE001 - a run that raises is a result (its error goes to the JSON)
                    rec = {"loop": loop, "method": method, "error": f"{type(exc).__name__}: {exc}",
                           "n_frames": int(len(gt)), "n_pairs": len(windows) - 1}
                    log.warning("  %s %s %-13s %-12s FAILED: %s", unit.sequence, unit.case, loop, method,
                                rec["error"])
                rec.update(sequence=unit.sequence, case=unit.case, seed=unit.seed, n_chunks=len(windows),
                           simulate_seconds=sim_s, case_info=case_info)
                records.append(rec)
                if "error" not in rec:
                    log.info("  %s %s %-13s %-12s ATE %7.3f m  sigma %.4f  %.1f s", unit.sequence, unit.case,
                             loop, method, rec["ate_rmse"], rec["scale_ratio_std"] or float("nan"), rec["seconds"])
        if unit.plot and plan.plot_dir is not None:
            write_plots(records, gt, windows, Path(plan.plot_dir), unit)
            if unit.dense:
                write_seam_plot(d, gt, Path(plan.plot_dir), unit)
        for rec in records:
            rec.pop("_poses", None)
        return records
    finally:
        shutil.rmtree(d, ignore_errors=True)


PLOT_FILES = {"trajectory": "suite_{seq}_trajectory.png", "scale_ratio": "suite_{seq}_scale_ratios.png",
              "seams": "suite_{seq}_seams.png"}


def write_seam_plot(unit_dir: Path, gt: np.ndarray, out: Path, unit: Unit) -> str | None:
    """seams.png of the unit's VGGT-Long runs: IRLS only against SGIA global."""
    from vggt_align.dense.seam_plot import load_run_seams, plot_seams

    runs = {label: unit_dir / f"out_{m}" for label, m in (("IRLS only", "host"), ("SGIA global", "global"))}
    if not all((r / "seams.npz").is_file() for r in runs.values()):
        return None
    out.mkdir(parents=True, exist_ok=True)
    return str(plot_seams({k: load_run_seams(v, gt) for k, v in runs.items()},
                          out / PLOT_FILES["seams"].format(seq=unit.sequence),
                          title=f"Seams, KITTI {unit.sequence}, simulated chunks (seed {unit.seed}), VGGT-Long-style loop"))


def write_plots(records: list[dict], gt: np.ndarray, windows: list, out: Path, unit: Unit) -> dict:
    """Bird's-eye trajectories and per-chunk scale ratios of the VGGT-Long-style loop's runs
    of one unit (IRLS only and each SGIA variant), as PNGs in ``out``."""
    from suite_runners import METHOD_LABELS

    from vggt_align import evaluation
    from vggt_align import plots as plotting

    runs = [r for r in records if r["loop"] == "vggt_long" and "_poses" in r]
    if not runs:
        return {}
    label = {"host": "IRLS only"}
    estimates = {label.get(r["method"], METHOD_LABELS[r["method"]]): r["_poses"] for r in runs}
    ratios = {k: evaluation.chunk_scale_ratios(gt, v, windows) for k, v in estimates.items()}
    out.mkdir(parents=True, exist_ok=True)
    title = f"KITTI {unit.sequence}, simulated chunks (seed {unit.seed}), VGGT-Long-style loop"
    return {
        "trajectory": str(plotting.plot_trajectories(gt, estimates, out / PLOT_FILES["trajectory"].format(
            seq=unit.sequence), title=title)),
        "scale_ratio": str(plotting.plot_scale_ratios(ratios, out / PLOT_FILES["scale_ratio"].format(
            seq=unit.sequence), title=f"Per-chunk scale ratio, KITTI {unit.sequence} (seed {unit.seed})")),
    }


def gt_file(sequence: str, gt_dir: Path) -> Path | None:
    """``gt_dir/NN.txt``; for 07 the package's shipped copy (the same file) when it is not
    there; None when missing."""
    p = Path(gt_dir) / f"{sequence}.txt"
    if p.is_file():
        return p
    if sequence == "07":
        return default_trajectory_path()
    return None


def _unit_frames(u: Unit, gt_dir: Path) -> int:
    """Rough cost of a unit (frames it aligns), to start the longest first."""
    try:
        with open(gt_file(u.sequence, gt_dir) or "") as f:
            n = sum(1 for line in f if line.strip())
    except OSError:
        return 0
    return min(n, u.max_frames or n) * sum(len(u.methods_for(loop)) for loop in u.loops)


def _import_everything() -> None:
    """Import every module the runs use now, so that one process uses one version of the
    code from the start (sgia_plugin is otherwise imported at the first SGIA run)."""
    import sgia_plugin  # noqa: F401
    from chunk_adapters.reference_hosts import vggt_long as vggt_long_loop
    from vggt_align import evaluation  # noqa: F401
    from vggt_align import realign

    swiftvggt_status()


def _worker_init(level: int) -> None:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("chunk_adapters").setLevel(level)
    logging.getLogger("sgia_plugin").setLevel(level)
    _import_everything()


def source_state() -> dict:
    """The git commit and the modified files of the checkout the suite ran from (provenance)."""
    import subprocess

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10,
                              check=True).stdout.rstrip("\n")

    try:
        head = git("rev-parse", "HEAD")
        dirty = [line[3:] for line in git("status", "--porcelain", "--untracked-files=no").splitlines()]
    except Exception as exc:  # noqa: BLE001 - not a git checkout, no git: say so
        return {"git_head": None, "note": f"{type(exc).__name__}: {exc}"}
    return {"git_head": head, "modified_files": dirty}


def _run_unit_job(args):
    unit, plan, gt_path, tmp, swift_ok = args
    return run_unit(unit, plan, Path(gt_path), Path(tmp), swift_ok)


def run_suite(mode: str = "full", out_dir: Path | None = DEFAULT_OUT, gt_dir: Path = DEFAULT_GT_DIR,
              sequences: list[str] | None = None, command: str | None = None, loops: list[str] | None = None,
              jobs: int = 1) -> dict:
    """Run a plan, write suite.json and suite.md to ``out_dir`` (None: write nothing).

    :param jobs: worker processes (each single-threaded); units (one simulated sequence and
        all its alignment runs) are spread over them, the longest first.
    """
    t0 = time.perf_counter()
    plan = make_plan(mode)
    plan.plot_dir = None if out_dir is None else str(out_dir)
    _import_everything()
    swift_ok, swift_reason = swiftvggt_status()
    if not swift_ok:
        log.warning("SwiftVGGT-style loop not available (%s): its rows are marked TODO", swift_reason)
    skipped: list[str] = []
    units = [u for u in plan.units if sequences is None or u.sequence in sequences]
    if loops is not None:
        units = [replace(u, loops=tuple(x for x in u.loops if x in loops)) for u in units]
    present, gt_files = [], {}
    for u in units:
        gt_path = gt_file(u.sequence, gt_dir)
        if gt_path is not None:
            present.append(u)
            gt_files[u.sequence] = gt_path
            msg = f"sequence {u.sequence}: not in {gt_dir}, used the copy shipped with the package"
            if gt_path.parent != Path(gt_dir) and msg not in skipped:
                log.warning(msg)
                skipped.append(msg)
            continue
        msg = f"sequence {u.sequence}: {Path(gt_dir) / (u.sequence + '.txt')} not found, skipped"
        if msg not in skipped:
            log.warning(msg)
            print(f"[suite] {msg}", file=sys.stderr)
            skipped.append(msg)
    order = sorted(range(len(present)), key=lambda i: -_unit_frames(present[i], gt_dir))
    load_start = os.getloadavg() if hasattr(os, "getloadavg") else None
    results: dict[int, list[dict]] = {}
    jobs = max(1, min(int(jobs), len(present) or 1))
    with tempfile.TemporaryDirectory(prefix="vggt_suite_") as tmp:
        tasks = {i: (present[i], plan, str(gt_files[present[i].sequence]), tmp, swift_ok)
                 for i in order}
        if jobs == 1:
            for n, i in enumerate(order):
                u = present[i]
                log.info("[%d/%d] sequence %s, case %s, seed %d%s (%.0f s so far)", n + 1, len(order), u.sequence,
                         u.case, u.seed, f", first {u.max_frames} frames" if u.max_frames else "",
                         time.perf_counter() - t0)
                results[i] = _run_unit_job(tasks[i])
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            level = logging.getLogger("chunk_adapters").getEffectiveLevel()
            with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                                     initargs=(level,)) as ex:
                futs = {ex.submit(_run_unit_job, tasks[i]): i for i in order}
                for n, f in enumerate(as_completed(futs)):
                    i = futs[f]
                    results[i] = f.result()
                    u = present[i]
                    log.info("[%d/%d done] sequence %s, case %s, seed %d (%.0f s so far)", n + 1, len(order),
                             u.sequence, u.case, u.seed, time.perf_counter() - t0)
        speed = None
        if plan.speed is not None and (sequences is None or plan.speed.sequence in sequences):
            sp = plan.speed if loops is None else replace(plan.speed, loops=tuple(x for x in plan.speed.loops
                                                                                  if x in loops))
            speed_gt = gt_file(sp.sequence, gt_dir)
            if speed_gt is not None:
                log.info("speed: %d timing runs, shuffled (%.0f s so far)",
                         len(sp.loops) * len(sp.methods) * sp.repeats, time.perf_counter() - t0)
                speed = run_speed(sp, speed_gt, plan.height, plan.width, plan.chunk_size, plan.overlap, Path(tmp),
                                  swift_ok)
    runs = [r for i in range(len(present)) for r in results[i]]
    result = {
        "suite_version": SUITE_VERSION,
        "mode": mode,
        "command": command or f"python benchmarks/run_suite.py{'' if mode == 'full' else ' --' + mode}",
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "source": source_state(),
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "numpy": np.__version__, "cpus": os.cpu_count(),
                    "loadavg_start": [round(x, 2) for x in load_start] if load_start else None,
                    "loadavg_end": [round(x, 2) for x in os.getloadavg()] if load_start else None},
        "settings": {"height": plan.height, "width": plan.width, "chunk_size": plan.chunk_size, "jobs": jobs,
                     "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
                     "overlap": plan.overlap, "gt_dir": str(gt_dir), "methods": {k: v for k, v in METHODS.items()},
                     "cases": list(CASES), "camera_height_m": 1.65},
        "swiftvggt": {"available": swift_ok, "reason": swift_reason},
        "plots": {k: v.format(seq=u.sequence) for u in present if u.plot and plan.plot_dir is not None
                  for k, v in PLOT_FILES.items() if (Path(plan.plot_dir) / v.format(seq=u.sequence)).is_file()},
        "skipped": skipped,
        "runs": runs,
        "speed_runs": speed,
        "summary": {"accuracy": aggregate(runs), "speed": speed_table(speed) if speed else [],
                    "dense": [{k: r[k] for k in ("sequence", "method", "n_frames")} | r["dense"] for r in runs
                              if r.get("dense")]},
    }
    result["seconds"] = time.perf_counter() - t0
    result["markdown"] = format_markdown(result)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "suite.json", result)
        atomic_write_text(out / "suite.md", result["markdown"])
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="about 4 minutes: sequences 04, 07, robustness on 400 "
                   "frames of 07, one seed")
    g.add_argument("--tiny", action="store_true", help="seconds, what CI runs: 200 frames of 07, one seed")
    ap.add_argument("--out", type=Path, default=None, help="folder for suite.json and suite.md (default: "
                    "benchmarks/results; --quick and --tiny: out/benchmarks-quick, never benchmarks/results)")
    ap.add_argument("--gt-dir", type=Path, default=DEFAULT_GT_DIR,
                    help="folder with KITTI odometry pose files NN.txt (default: ../shared/data/kitti_odometry_gt)")
    ap.add_argument("--sequences", nargs="+", help="only these sequences (e.g. 07 04)")
    ap.add_argument("--loops", nargs="+", choices=list(LOOPS), help="only these loops")
    ap.add_argument("--jobs", type=int, default=None,
                    help="worker processes, each single-threaded (default: 2 for the full and quick suites "
                    "on a machine with 2 or more cores, 1 for --tiny)")
    ap.add_argument("--update-readme", action="store_true",
                    help="copy the generated table into README.md between its results markers (the full suite "
                    "only: refused with --quick, --tiny, --sequences or --loops)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    if args.update_readme and (args.quick or args.tiny or args.sequences or args.loops):
        part = "--quick" if args.quick else "--tiny" if args.tiny else "--sequences" if args.sequences else "--loops"
        ap.error(f"--update-readme with {part}: the README's results are the full suite's (every sequence, loop "
                 f"and seed); a partial run would replace them")
    args.out = output_dir(ap, args, quick=args.quick or args.tiny, flag="--tiny" if args.tiny else "--quick")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    quiet = {} if args.verbose else {name: logging.getLogger(name) for name in ("chunk_adapters", "sgia_plugin")}
    saved = {name: (lg.level, lg.getEffectiveLevel()) for name, lg in quiet.items()}
    suite_log_level = log.level
    log.setLevel(logging.INFO)
    for lg in quiet.values():
        lg.setLevel(logging.ERROR)
    try:
        return _main(args)
    finally:  # leave the caller's logging as it was (main() is also called from the tests)
        for name, lg in quiet.items():
            lg.setLevel(saved[name][0])
        log.setLevel(suite_log_level)


def _main(args) -> int:
    mode = "quick" if args.quick else "tiny" if args.tiny else "full"
    cmd = "python benchmarks/run_suite.py" + ("" if mode == "full" else f" --{mode}")
    if args.sequences:
        cmd += " --sequences " + " ".join(args.sequences)
    if args.loops:
        cmd += " --loops " + " ".join(args.loops)
    jobs = args.jobs if args.jobs is not None else (1 if mode == "tiny" else min(2, os.cpu_count() or 1))
    res = run_suite(mode, args.out, args.gt_dir, args.sequences, command=cmd, loops=args.loops, jobs=jobs)
    print(res["markdown"])
    if args.update_readme:
        from readme_table import main as update_readme
        update_readme(["--table", str(args.out / "suite.md")])
    print(f"[suite] {len(res['runs'])} runs in {res['seconds']:.0f} s; wrote {args.out / 'suite.json'} and "
          f"{args.out / 'suite.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
