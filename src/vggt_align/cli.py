"""``vggt-align``: simulate, realign, eval, demo, batch, export and view."""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path
from typing import Any, Sequence

from chunk_adapters.core.chunking import DEFAULT_CHUNK_SIZE, DEFAULT_OVERLAP
from vggt_align import __version__
from vggt_align.realign_hosts import HOSTS

log = logging.getLogger("vggt_align")


def _int(text: str, rule: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {rule}, got {text!r}") from None


def _float(text: str, rule: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {rule}, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be {rule}, got {text!r}")
    return v


def _checked(parse, what: str, ok, rule: str):
    """An argparse type: ``parse(text, what)``, then ``ok(value)`` or 'must be <rule>, got <text>'."""
    def check(text: str):
        v = parse(text, what)
        if not ok(v):
            raise argparse.ArgumentTypeError(f"must be {rule}, got {text}")
        return v
    return check


_positive_int = _checked(_int, "a positive integer", lambda v: v > 0, "a positive integer")
_nonneg_int = _checked(_int, "an integer >= 0", lambda v: v >= 0, ">= 0")
_seed = _checked(_int, "an integer >= 0", lambda v: v >= 0, "an integer >= 0")
_unit_float = _checked(_float, "a number in [0, 1]", lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
_nonneg_float = _checked(_float, "a number >= 0", lambda v: v >= 0, "a number >= 0")
_positive_float = _checked(_float, "a positive number", lambda v: v > 0, "a positive number")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="vggt-align", description="Scale-drift correction (SGIA) and test-time "
                                 "adaptation (TTA) for chunk-based long-sequence reconstruction.")
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    ap.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="write simulated VGGT-Long chunk files from a KITTI trajectory",
                       description="Predict every chunk of a sequence with the simulated VGGT (per-chunk scale, "
                       "scale bias across chunks, noise, outliers, sky) and save VGGT-Long chunk files.")
    p.add_argument("--gt", type=Path, default=None, help="KITTI pose file (12 numbers per line); default: the "
                   "shipped KITTI sequence 07")
    p.add_argument("--out", type=Path, required=True, help="output folder for chunk_<i>.npy")
    p.add_argument("--chunk-size", type=_positive_int, default=DEFAULT_CHUNK_SIZE)
    p.add_argument("--overlap", type=_nonneg_int, default=DEFAULT_OVERLAP)
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--height", type=_positive_int, default=None, help="point-map height in pixels (default 56)")
    p.add_argument("--width", type=_positive_int, default=None, help="point-map width in pixels (default 182)")
    p.add_argument("--max-frames", type=_positive_int, default=None, help="use only the first N frames")
    p.add_argument("--occlusion-ratio", type=_unit_float, default=0.0,
                   help="fraction of chunks whose ground is hidden by a near obstacle")
    p.add_argument("--noiseless", action="store_true", help="turn every error source off except the chunk scale")
    p.add_argument("--pitch-bend", type=float, default=0.0, metavar="DEG",
                   help="pitch drift: mean pitch change across each chunk, degrees per chunk (default 0: off)")
    p.add_argument("--roll-bend", type=float, default=0.0, metavar="DEG",
                   help="roll drift: mean roll change across each chunk, degrees per chunk (default 0: off)")
    p.add_argument("--bend-std", type=_nonneg_float, default=0.0, metavar="DEG",
                   help="per-chunk spread (std) of the pitch and roll bends, degrees")
    p.add_argument("--seam-rotation-std", type=_nonneg_float, default=0.0, metavar="DEG",
                   help="pitch and roll error at each seam, standard deviation in degrees (default 0: off)")
    p.add_argument("--pitch-walk", type=_nonneg_float, default=0.0, metavar="DEG",
                   help="pitch drift as a random walk inside each chunk: the std of each frame's step, degrees "
                   "(default 0: off)")
    p.add_argument("--roll-walk", type=_nonneg_float, default=0.0, metavar="DEG",
                   help="the same for roll (default 0: off)")
    p.add_argument("--yaw-walk", type=_nonneg_float, default=0.0, metavar="DEG",
                   help="the same for yaw (default 0: off)")
    p.add_argument("--format", choices=("vggt", "pi3", "mapanything", "da3"), default="vggt",
                   help="the cache layout: VGGT-Long with VGGT (default), Pi3 or MapAnything (metric: scale 1 with "
                   "3 %% per-chunk error), or DA3-Streaming's pickled Prediction")
    p.add_argument("--no-gt-cloud", dest="gt_cloud", action="store_false",
                   help="do not write gt_cloud.ply (the simulated 64-beam LiDAR's view of the true surfaces)")
    p.add_argument("--lidar-stride", type=_positive_int, default=None,
                   help="scan every N-th frame for gt_cloud.ply (default 5)")

    p = sub.add_parser("realign", help="re-run a host's alignment on cached chunk files, no model needed",
                       description="Re-run VGGT-Long's (default), SwiftVGGT's or DA3-Streaming's alignment on cached "
                       "chunk files "
                       "(chunk_0.npy, ...; chunk size from chunk_0, overlap from the cached images), with or without "
                       "SGIA. Writes camera_poses.txt (the host's layout), poses_kitti.txt, intrinsic.txt, "
                       "diagnostics.json, seams.npz and the host's point clouds (VGGT-Long: pcd/{i}_pcd.ply, "
                       "pcd/combined_pcd.ply, camera_poses.ply; SwiftVGGT: points_3d.ply; --no-pcd: none) to --out; "
                       "never writes into CHUNK_DIR.")
    p.add_argument("chunk_dir", type=Path)
    p.add_argument("--overlap", type=_positive_int, default=None,
                   help="frames shared by neighbouring chunks; default: read from the cached images (a given value "
                   "must match them; it is used as given only where the images cannot tell)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--host", choices=HOSTS, default="vggt-long",
                   help="whose alignment rule to run: VGGT-Long's IRLS on point maps (default; any of its backbones' "
                   "caches: VGGT, Pi3, MapAnything), SwiftVGGT's masked Umeyama on depth (its model outputs formed "
                   "from the chunk files) or DA3-Streaming's (its pickled Prediction files)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--sgia", dest="sgia", action="store_true", help="anchor scale with SGIA")
    g.add_argument("--no-sgia", dest="sgia", action="store_false", help="host alignment only (default)")
    p.set_defaults(sgia=False)
    g = p.add_argument_group("VGGT-Long options (config['Model'])")
    s3 = g.add_mutually_exclusive_group()
    s3.add_argument("--using-sim3", dest="using_sim3", action="store_true", help="Sim(3) alignment (default)")
    s3.add_argument("--se3", dest="using_sim3", action="store_false", help="SE(3) alignment (using_sim3 False)")
    p.set_defaults(using_sim3=True)
    g.add_argument("--align-method", choices=("numba", "numpy", "sim3", "se3", "scale+se3"), default=None,
                   help="VGGT-Long: numba|numpy (the same mathematics; default numba); DA3-Streaming: "
                   "sim3|se3|scale+se3 (default sim3; scale+se3: a scale from the overlap depths, then a rigid fit)")
    g.add_argument("--irls-delta", type=_positive_float, default=None, help="Huber threshold, chunk units (0.1)")
    g.add_argument("--irls-iters", type=_positive_int, default=None, help="IRLS iterations (max_iters, 5)")
    g.add_argument("--loops", type=Path, default=None, metavar="FILE",
                   help="loop closure: frame pairs in VGGT-Long's loop_closures.txt format; the cached loop chunks "
                        "(loop_{a0}_{a1}_{b0}_{b1}.npy) come from --loop-dir")
    g.add_argument("--loop-dir", type=Path, default=None,
                   help="cached loop chunks (default: _tmp_results_loop beside the chunk folder, else inside it)")
    _add_forcing_flags(g, "loop-lock", "with --sgia and --loops: once SGIA has fixed the chunk scales, the loop pose "
                       "graph always holds them (SE(3)) instead of the host's Sim(3) graph (default: auto, held when "
                       "the loop edges agree with SGIA's scales)",
                       "with --sgia: always keep the host's Sim(3) loop pose graph")
    g = p.add_argument_group("DA3-Streaming options (config['Model']; also --align-method, --se3, --irls-*)")
    g.add_argument("--align-lib", choices=("numba", "numpy", "torch", "triton"), default=None,
                   help="DA3-Streaming's align_lib (default triton; torch and triton run numba's float32 rule here, "
                   "on the CPU)")
    g.add_argument("--scale-compute-method", choices=("auto", "ransac", "weighted"), default=None,
                   help="the depth scale of scale+se3 (default auto; ransac and auto need scikit-learn); --seed "
                   "seeds RANSAC's subsample")
    g = p.add_argument_group("SwiftVGGT options (its args)")
    g.add_argument("--depth-diff-threshold", type=_positive_float, default=None,
                   help="largest depth disagreement of an overlap pixel, chunk units (0.2)")
    g.add_argument("--conf-threshold", type=_nonneg_float, default=None,
                   help="depth confidence above this times the frame's mean (0.5)")
    p.add_argument("--alpha", type=_unit_float, default=None,
                   help="SGIA blend weight of the pairwise rule (needs --sgia-mode sequential; the global and online "
                   "solves weigh the scales themselves), 1 = invariant scale only")
    p.add_argument("--camera-height", type=_positive_float, default=None,
                   help="known camera height in metres (KITTI 1.65): output in metres")
    _add_forcing_flags(p, "attitude", "with --sgia (global mode): always take out the pitch each chunk turns by "
                       "inside itself (measured from its cameras' path over its own road); default: auto, only where "
                       "the run's evidence says the chunks turn", "with --sgia: never correct the attitude")
    p.add_argument("--sgia-mode", choices=("global", "sequential", "online"), default=None,
                   help="SGIA scale rule: one robust solve over all chunks (default), the paper's pairwise "
                   "ratio, or the fixed-lag streaming solve")
    p.add_argument("--seed", type=_seed, default=0)
    _add_pcd_options(p)

    p = sub.add_parser("eval", help="ATE / RPE / per-chunk scale ratio of an estimate against ground truth",
                       description="Evaluate an estimated trajectory (KITTI 12-number, VGGT-Long 16-number or TUM) "
                       "against ground truth: ATE RMSE after Sim(3) Umeyama alignment, RPE, per-chunk scale ratio.")
    p.add_argument("--gt", type=Path, required=True)
    p.add_argument("--est", type=Path, required=True)
    p.add_argument("--json", type=Path, default=None, help="write the metrics here")
    p.add_argument("--plot", type=Path, default=None, help="write trajectory.png and scale_ratios.png here")
    p.add_argument("--chunk-size", type=_positive_int, default=None,
                   help="for the per-chunk scale ratio; default: the run's, from realign's diagnostics.json beside "
                   f"--est, else {DEFAULT_CHUNK_SIZE} (a given value must match that file)")
    p.add_argument("--overlap", type=_nonneg_int, default=None,
                   help=f"frames shared by neighbouring chunks; default: the run's, as --chunk-size, else "
                   f"{DEFAULT_OVERLAP} (a given value must match that file)")
    p.add_argument("--se3", action="store_true", help="align with SE(3) instead of Sim(3) before the ATE")
    p.add_argument("--scale-method", choices=("path", "displacement"), default="path",
                   help="per-chunk scale ratio: path-length ratio (the paper's) or least-squares displacement fit")
    _add_dense_options(p)

    p = sub.add_parser("seams", help="seams.png: one seam's shared-frame points from above, run against run, and "
                       "the per-seam median distance", description="Draw seams.png from realign output folders "
                       "(camera_poses.txt, diagnostics.json, seams.npz), each mapped into the GT frame by its own "
                       "ATE Sim(3): one seam's points of chunk k and k+1 from above per run, and every run's per-seam "
                       "median distance along the sequence, in metres.")
    p.add_argument("runs", type=Path, nargs="+", help="realign output folders (e.g. the host's and SGIA's)")
    p.add_argument("--gt", type=Path, required=True, help="ground-truth pose file")
    p.add_argument("--labels", nargs="+", default=None, help="one label per run (default: the folder names)")
    p.add_argument("--seam", type=_nonneg_int, default=None, help="the seam drawn from above (default: the middle one)")
    p.add_argument("--out", default="seams.png",
                   help="the PNG (default seams.png); a folder (an existing one, or a path ending in /) gets "
                   "seams.png inside")

    p = sub.add_parser("demo", help="simulated drive on a real KITTI trajectory, with and without SGIA",
                       description="Simulate a drive on a real KITTI trajectory (default: shipped sequence 07, "
                       "1,101 frames), align it with IRLS only and with IRLS + SGIA, print the ATE table and "
                       "write the plots.")
    p.add_argument("--out", type=Path, default=Path("demo_out"))
    p.add_argument("--gt", type=Path, default=None)
    p.add_argument("--max-frames", type=_positive_int, default=None)
    p.add_argument("--chunk-size", type=_positive_int, default=DEFAULT_CHUNK_SIZE)
    p.add_argument("--overlap", type=_positive_int, default=DEFAULT_OVERLAP)
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--no-plots", action="store_true")

    p = sub.add_parser("batch", help="realign + eval of many sequences and methods, as tasks on Ray",
                       description="Run realign and eval for every sequence of MANIFEST (TOML or CSV: name, chunk "
                       "folder, ground-truth poses, options) and every requested method (host, sgia-global, "
                       "sgia-sequential, sgia-online) as tasks on Ray; one failing sequence does not stop the "
                       "others; finished tasks are skipped on a rerun. Writes results.csv, results.md and each "
                       "task's plots under --out. Needs the [batch] extra (ray). See docs/batch.md.")
    p.add_argument("manifest", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--address", default=None, help="an existing Ray cluster (default: a local Ray on this machine)")
    p.add_argument("--connect-timeout", type=_positive_float, default=None, metavar="S",
                   help="seconds --address has to accept a connection before the batch gives up (default 20)")
    p.add_argument("--num-cpus", type=_positive_int, default=None, help="CPUs of the local Ray (default: all)")
    p.add_argument("--cpus-per-task", type=_positive_float, default=1.0)
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--force", action="store_true", help="rerun tasks that finished before")
    _add_export_parsers(sub)
    return ap


def _add_export_parsers(sub) -> None:
    """The ``export`` and ``view`` subcommands."""
    p = sub.add_parser("export", help="a run to COLMAP (3DGS), nerfstudio or GLB",
                       description="Export a run folder (realign's output, or a host's output folder with its chunk "
                       "cache _tmp_results_unaligned/) to COLMAP (sparse/0/ as pycolmap writes it, plus images/; "
                       "points with multi-view tracks), nerfstudio (transforms.json, sparse_pc.ply, images/) or a GLB "
                       "scene (points, frustums per chunk, trajectory). Cameras are mapped to the original images by "
                       "the host's preprocessing rule. See docs/export.md.")
    p.add_argument("run", type=Path, help="realign's output folder or the host's output folder")
    p.add_argument("--to", choices=("colmap", "nerfstudio", "glb"), required=True)
    p.add_argument("--images", type=Path, default=None, help="the host's image folder (the originals, read in the "
                   "host's order); default: the cached images, written as PNGs at the prediction size")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: RUN/<format>)")
    p.add_argument("--chunks", type=Path, default=None, help="the chunk cache (default: the one realign's "
                   "diagnostics.json names, or RUN/_tmp_results_unaligned)")
    p.add_argument("--host", choices=HOSTS, default=None, help="whose cache, image order and preprocessing "
                   "(default: realign's record, else vggt-long)")
    p.add_argument("--preprocess", choices=("crop", "resize"), default=None,
                   help="the host's preprocessing: crop = VGGT's load_and_preprocess_images (width 518; VGGT-Long, "
                   "SwiftVGGT), resize = a plain resize (DA3-Streaming); default: the host's")
    p.add_argument("--text", action="store_true", help="COLMAP: text files instead of binary")
    p.add_argument("--max-points", type=_positive_int, default=1_000_000, help="most points exported (1,000,000)")
    p.add_argument("--depth-tolerance", type=_positive_float, default=0.05,
                   help="tracks: largest relative depth difference to a frame's point map (0.05)")
    p.add_argument("--frustum-every", type=_positive_int, default=1, help="glb: a frustum for every n-th frame")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--force", action="store_true", help="replace an existing --out")

    p = sub.add_parser("view", help="runs in a browser (viser): points, cameras, trajectories, seams",
                       description="Serve a web viewer of one or more run folders (the first one's points): a "
                       "confidence-percentile slider and a point budget, camera frustums per chunk with thumbnails "
                       "(click one to fly there), every run's trajectory, the ground truth, the seams by their "
                       "distance, and ATE / scale ratio of the selected chunk. See docs/export.md.")
    p.add_argument("runs", type=Path, nargs="+", help="run folders (e.g. the host's and SGIA's realign outputs)")
    p.add_argument("--gt", type=Path, default=None, help="ground-truth poses (KITTI, VGGT-Long or TUM)")
    p.add_argument("--labels", nargs="+", default=None)
    p.add_argument("--port", type=_checked(_int, "a port number", lambda v: 0 <= v < 65536, "in [0, 65535]"),
                   default=8080)
    p.add_argument("--bind", default="127.0.0.1", help="address to serve on (0.0.0.0: every interface)")
    p.add_argument("--budget", type=_positive_int, default=1_000_000, help="most points shown at once")
    p.add_argument("--pool", type=_positive_int, default=4_000_000, help="most points loaded (the sliders choose "
                   "among them)")
    p.add_argument("--seed", type=_seed, default=0)


def _add_pcd_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("point clouds (the host's files: VGGT-Long pcd/{i}_pcd.ply, pcd/combined_pcd.ply, "
                             "camera_poses.ply; SwiftVGGT points_3d.ply)")
    g.add_argument("--no-pcd", dest="pcd", action="store_false", help="write no point cloud")
    g.add_argument("--pcd-sample-ratio", type=_checked(_float, "a number in (0, 1]", lambda v: 0.0 < v <= 1.0,
                                                       "in (0, 1]"), default=None,
                   help="fraction of the confident points kept (VGGT-Long 0.015, SwiftVGGT 0.15); seeded by --seed")
    g.add_argument("--pcd-conf-coef", type=_nonneg_float, default=None,
                   help="keep points with confidence >= this times the mean confidence (0.75)")
    g.add_argument("--pcd-every-chunk", action="store_true",
                   help="VGGT-Long: chunk i to pcd/{i}_pcd.ply, every chunk once (VGGT-Long's own loop writes chunk "
                        "0 twice and the last chunk never; its layout is the default)")


def _add_dense_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("dense metrics (Accuracy / Completeness / Chamfer against a GT cloud, GT units)")
    g.add_argument("--cloud", type=Path, default=None, help="the estimated cloud (realign's pcd/combined_pcd.ply), in "
                   "the frame and units of --est; mapped into the GT frame by the ATE's Sim(3) (SE(3) with --se3)")
    g.add_argument("--gt-cloud", type=Path, default=None,
                   help="GT cloud: .ply, .pcd, .las/.laz, .npy, or a KITTI velodyne folder (scans accumulated with "
                        "the --gt poses and the calibration's Tr)")
    g.add_argument("--fscore-threshold", type=_positive_float, default=0.5, help="F-score distance (0.5 m)")
    g.add_argument("--max-range", type=_positive_float, default=None,
                   help="keep points within this distance of the nearest GT camera centre")
    g.add_argument("--crop-to-gt", action="store_true", help="drop estimated points outside the GT cloud's extent")
    g.add_argument("--voxel", type=_positive_float, default=None, help="voxel-downsample both clouds (cell size)")
    g.add_argument("--calib", type=Path, default=None, help="KITTI calib.txt for a velodyne folder (default: beside it)")
    g.add_argument("--velo-stride", type=_positive_int, default=1, help="use every N-th velodyne scan")
    g.add_argument("--no-frame-check", dest="frame_check", action="store_false",
                   help="measure even when most estimated points are far from the GT cloud")
    g.add_argument("--kd-engine", choices=("pykdtree", "ckdtree"), default="pykdtree")
    g.add_argument("--diagnostics", type=Path, default=None,
                   help="realign's diagnostics.json for the seams in metres (default: the one beside --est)")


def _eval_dense(args, res: dict) -> dict:
    """The dense metrics and the seams (in GT units) for ``vggt-align eval``."""
    import numpy as np

    from chunk_adapters.core.sim3 import Sim3
    from chunk_adapters.io.pose_io import read_poses
    from vggt_align.dense.evaluate import DenseEvalConfig, evaluate_cloud_files, seams_in_metres

    out: dict = {}
    S = Sim3(res["alignment"]["s"], np.asarray(res["alignment"]["R"]), np.asarray(res["alignment"]["t"]))
    diag = args.diagnostics or (Path(args.est).parent / "diagnostics.json")
    if diag.is_file():
        out.update(seams_in_metres(diag, S.s) or {})
    if (args.cloud is None) != (args.gt_cloud is None):
        raise ValueError("--cloud and --gt-cloud go together (the estimate's cloud and the GT cloud)")
    if args.cloud is not None:
        cfg = DenseEvalConfig(fscore_threshold=args.fscore_threshold, max_range=args.max_range,
                              crop_to_gt=args.crop_to_gt, voxel=args.voxel, frame_check=args.frame_check,
                              engine=args.kd_engine)
        out.update(evaluate_cloud_files(args.cloud, args.gt_cloud, read_poses(args.gt), S, cfg, calib=args.calib,
                                        stride=args.velo_stride))
    return out


def _setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def cmd_simulate(args) -> int:
    from chunk_adapters.sim.model import SimConfig, load_trajectory, occlusion_windows
    from chunk_adapters.sim.run import simulate_chunks

    if args.overlap >= args.chunk_size:
        raise ValueError(f"--overlap ({args.overlap}) must be less than --chunk-size ({args.chunk_size})")
    if args.overlap < 1:
        raise ValueError(f"--overlap {args.overlap}: chunks must share at least 1 frame to be aligned")
    cfg = SimConfig(seed=args.seed)
    kw = {}
    if args.height:
        kw["height"] = args.height
    if args.width:
        kw["width"] = args.width
    if args.occlusion_ratio:
        n = len(load_trajectory(args.gt, max_frames=args.max_frames))
        kw["occluded_frames"] = occlusion_windows(n, args.chunk_size, args.overlap, args.occlusion_ratio, args.seed)
    walks = (args.pitch_walk, args.roll_walk, args.yaw_walk)
    if args.pitch_bend or args.roll_bend or args.bend_std or args.seam_rotation_std or any(walks):
        from chunk_adapters.sim.attitude_drift import AttitudeDrift
        kw["attitude_drift"] = AttitudeDrift(pitch_bend_deg=args.pitch_bend, roll_bend_deg=args.roll_bend,
                                             bend_std_deg=args.bend_std, seam_pitch_std_deg=args.seam_rotation_std,
                                             seam_roll_std_deg=args.seam_rotation_std, walk_pitch_std_deg=walks[0],
                                             walk_roll_std_deg=walks[1], walk_yaw_std_deg=walks[2])
    from dataclasses import replace
    cfg = replace(cfg, **kw).validate()
    if args.noiseless:
        cfg = cfg.noiseless()
    lidar = None
    if args.gt_cloud:
        from chunk_adapters.sim.lidar import LidarConfig
        lidar = LidarConfig() if args.lidar_stride is None else LidarConfig(frame_stride=args.lidar_stride)
    info = simulate_chunks(args.out, args.gt, args.chunk_size, args.overlap, cfg, max_frames=args.max_frames,
                           fmt=args.format, lidar=lidar)
    print(f"wrote {len(info['windows'])} chunks ({info['n_frames']} frames, {args.format} layout) to {args.out}")
    if info.get("gt_cloud"):
        c = info["gt_cloud"]
        print(f"wrote {args.out / c['path']}: {c['n_points']} points from {c['n_scans']} LiDAR scans (metres, the "
              f"frame of {args.out / 'gt_poses_kitti.txt'})")
    return 0


def _loop_graph_text(graph: dict) -> str:
    """One line on the loop pose graph that ran (``Ledger.loop_graph``)."""
    n = graph.get("edges")
    edges = f"{n} edge{'' if n == 1 else 's'}"
    if graph["optimizer"] == "locked":
        return (f"pose graph with {'+'.join(graph['held'])} held ({graph.get('by')}: {graph.get('reason')}), "
                f"{edges}, loop residual {graph['loop_rotation_deg_before']:.3g} deg / "
                f"{graph['loop_translation_before']:.3g} -> {graph['loop_rotation_deg_after']:.3g} deg / "
                f"{graph['loop_translation_after']:.3g} chunk units")
    if graph["optimizer"] == "fallback":
        return f"the host's Sim(3) pose graph, {edges} (the scale-locked solve failed: {graph.get('reason')})"
    return f"the host's Sim(3) pose graph, {edges}"


def _add_forcing_flags(parser: Any, name: str, on_help: str, off_help: str) -> None:
    """``--NAME`` / ``--no-NAME`` (mutually exclusive) forcing an SGIA setting whose default is
    'auto': dest ``NAME`` with dashes as underscores, None when neither is given."""
    dest = name.replace("-", "_")
    group = parser.add_mutually_exclusive_group()
    group.add_argument(f"--{name}", dest=dest, action="store_true", default=None, help=on_help)
    group.add_argument(f"--no-{name}", dest=dest, action="store_false", help=off_help)


def _sgia_choices(diagnostics: Path) -> list[str]:
    """SGIA's attitude and loop-lock choices of a realign run, one line each, from its
    ``diagnostics.json`` (what was chosen and on what evidence)."""
    import json

    try:
        d = json.loads(Path(diagnostics).read_text())
    except (OSError, ValueError):
        return []
    out = []
    att = (d.get("sgia_global") or {}).get("attitude")
    if att:
        out.append(f"attitude: {att.get('chosen')} ({att.get('reason')})")
    lock = d.get("sgia_loop_lock")
    if lock:
        out.append(f"loop lock: {lock.get('chosen')} ({lock.get('reason')})")
    return out


def cmd_realign(args) -> int:
    from vggt_align.realign import realign
    from vggt_align.realign_hosts import HostOptions

    if args.sgia_mode and not args.sgia:
        raise ValueError("--sgia-mode needs --sgia")
    for name, why in (("loop_lock", "without SGIA the host's own loop optimiser always runs"),
                      ("attitude", "the attitude is anchored on SGIA's ground planes")):
        if getattr(args, name) is not None and not args.sgia:
            flag = "--" + ("" if getattr(args, name) else "no-") + name.replace("_", "-")
            raise ValueError(f"{flag} needs --sgia ({why})")
    sgia_options = {"mode": args.sgia_mode} if args.sgia_mode else {}
    if args.loop_lock is not None:
        sgia_options["loop_lock"] = bool(args.loop_lock)
    if args.attitude is not None:
        sgia_options["attitude"] = {"enabled": bool(args.attitude)}
    options = HostOptions(using_sim3=args.using_sim3, align_method=args.align_method, align_lib=args.align_lib,
                          scale_compute_method=args.scale_compute_method, irls_delta=args.irls_delta,
                          irls_max_iters=args.irls_iters, depth_diff_threshold=args.depth_diff_threshold,
                          conf_threshold=args.conf_threshold,
                          loops=None if args.loops is None else str(args.loops),
                          loop_dir=None if args.loop_dir is None else str(args.loop_dir))
    res = realign(args.chunk_dir, args.out, overlap=args.overlap, sgia=args.sgia, alpha=args.alpha,
                  camera_height=args.camera_height, seed=args.seed, host=args.host, host_options=options,
                  sgia_options=sgia_options or None, pcd=args.pcd,
                  pcd_sample_ratio=args.pcd_sample_ratio, pcd_conf_coef=args.pcd_conf_coef,
                  pcd_every_chunk=args.pcd_every_chunk)
    n_fb = res.n_sgia_fallbacks
    how = {"images": "read from the cached images", "given": "as given (the cached images cannot tell)",
           "single chunk": "single chunk"}.get(res.overlap_source, res.overlap_source)
    print(f"{res.host}: aligned {len(res.pairs)} pairs ({res.poses.shape[0]} frames, overlap {res.overlap}, {how}) "
          f"in {res.seconds:.2f} s{'; SGIA fell back on %d pairs' % n_fb if args.sgia else ''}; wrote {res.out_dir}")
    hooks = ", ".join(f"{h}: {res.stats.get('fallbacks', {}).get(h, 0)} of {n} calls"
                      for h, n in sorted(res.stats.get("calls", {}).items())) or "none called"
    host = ", ".join(f"pair {f['pair']} ({f['method']})" for f in res.host_fallbacks)
    print(f"fallbacks: hooks {res.n_hook_fallbacks} ({hooks}); host alignment {len(res.host_fallbacks)} of "
          f"{len(res.pairs)} pairs{': ' + host if host else ''}; details in {res.out_dir / 'diagnostics.json'}")
    graph = res.loop_graph
    if graph is not None and (graph.get("edges") or args.loops is not None):   # SwiftVGGT records an empty graph
        print(f"loop closure: {_loop_graph_text(graph)}")
    if args.sgia:
        for line in _sgia_choices(res.out_dir / "diagnostics.json"):
            print(line)
    pcd, seams = res.dense.get("pcd"), res.dense.get("seams") or {}
    if pcd:
        print(f"point cloud: {pcd['points']} points in {', '.join(pcd['files'][-2:])} ({pcd['unit']})")
    if seams.get("median") is not None:
        print(f"seams: median pixel distance between neighbouring chunks {seams['median']:.4g} {seams['unit']} "
              f"(per seam in diagnostics.json)")
    return 0


def _run_chunking(args) -> tuple[int, int, str]:
    """(chunk size, overlap, where from) for ``vggt-align eval``: realign's diagnostics.json
    (``--diagnostics`` or the one beside ``--est``) knows the run's; a given ``--chunk-size`` or
    ``--overlap`` that contradicts it is refused (the scale ratios would cut the wrong chunks)."""
    import json

    diag = args.diagnostics or (Path(args.est).parent / "diagnostics.json")
    run = None
    try:
        data = json.loads(diag.read_text())
        if isinstance(data, dict) and "hook_stats" in data and isinstance(data.get("chunk_size"), int) \
                and isinstance(data.get("overlap"), int):
            run = data
    except (OSError, ValueError):
        run = None
    if run is None:
        return (DEFAULT_CHUNK_SIZE if args.chunk_size is None else args.chunk_size,
                DEFAULT_OVERLAP if args.overlap is None else args.overlap, "")
    for flag, given, key in (("--chunk-size", args.chunk_size, "chunk_size"), ("--overlap", args.overlap, "overlap")):
        if given is not None and given != run[key]:
            raise ValueError(f"{flag} {given} does not match the run: {diag} says chunk size {run['chunk_size']}, "
                             f"overlap {run['overlap']}; leave {flag} out to use the run's")
    return run["chunk_size"], run["overlap"], str(diag)


def cmd_eval(args) -> int:
    from vggt_align import evaluation
    from vggt_align.dense.evaluate import format_dense

    for flag, path in (("--gt", Path(args.gt)), ("--est", Path(args.est))):
        if path.is_dir():
            inside = [n for n in ("poses_kitti.txt", "camera_poses.txt", "gt_poses_kitti.txt") if (path / n).is_file()]
            hint = f" (it holds {' and '.join(inside)}: {flag} {path / inside[0]})" if inside else ""
            raise ValueError(f"{flag} {path} is a folder, not a pose file{hint}")
    args.chunk_size, args.overlap, chunking = _run_chunking(args)
    if chunking:
        print(f"chunks: {args.chunk_size} frames, overlap {args.overlap} (the run's, from {chunking})")
    res = evaluation.evaluate_files(args.gt, args.est, chunk_size=args.chunk_size, overlap=args.overlap,
                                    with_scale=not args.se3, scale_ratio_method=args.scale_method)
    res.update(_eval_dense(args, res))
    print(evaluation.format_metrics(res))
    if format_dense(res):
        print(format_dense(res))
    if args.json:
        from chunk_adapters.io.atomic import atomic_write_json
        atomic_write_json(args.json, res)
    if args.plot:
        from chunk_adapters.io.pose_io import read_poses
        from vggt_align import plots
        gt, est = read_poses(args.gt), read_poses(args.est)
        for path in plots.write_evaluation_plots(gt, {"estimate": est}, args.plot,
                                                 chunk_ranges=evaluation.chunk_ranges(len(gt), args.chunk_size,
                                                                                      args.overlap),
                                                 title=str(args.est), scale_ratio_method=args.scale_method):
            print(f"plot: {path}")
    return 0


def cmd_seams(args) -> int:
    import numpy as np

    from chunk_adapters.io.pose_io import read_poses
    from vggt_align.dense.seam_plot import load_run_seams, plot_seams

    labels = args.labels or [r.name for r in args.runs]
    if len(labels) != len(args.runs):
        raise ValueError(f"--labels: {len(labels)} labels for {len(args.runs)} runs")
    gt = read_poses(args.gt)
    runs = {label: load_run_seams(r, gt) for label, r in zip(labels, args.runs)}
    out = Path(args.out)
    if args.out.endswith(("/", "\\")) or out.is_dir():
        out.mkdir(parents=True, exist_ok=True)
        out = out / "seams.png"
    path = plot_seams(runs, out, seam=args.seam)
    for label, r in runs.items():
        ok = [v for v in r.medians if v is not None]
        print(f"{label}: per-seam median distance {np.median(ok):.4f} m (worst {max(ok):.4f} m) over {len(ok)} seams"
              if ok else f"{label}: no seam measured")
    print(f"plot: {path}")
    return 0


def cmd_demo(args) -> int:
    from vggt_align.demo import format_table, run_demo

    res = run_demo(args.out, gt_path=args.gt, max_frames=args.max_frames, chunk_size=args.chunk_size,
                   overlap=args.overlap, seed=args.seed, plots=not args.no_plots)
    print(f"\nSimulated drive: {res['n_frames']} frames, {res['n_chunks']} chunks of {res['chunk_size']} "
          f"(overlap {res['overlap']}), seed {res['seed']}")
    print(format_table(res["rows"]))
    print(f"SGIA reduces ATE by {100 * res['ate_reduction']:.1f} %; total {res['total_seconds']:.1f} s")
    for name, path in res.get("plots", {}).items():
        print(f"{name} plot: {path}")
    if res.get("glb"):
        print(f"scene: {res['glb']} (points, camera frustums per chunk, trajectory)")
        print(f"look at it in a browser: {res['view_command']}")
    print(f"results: {Path(args.out) / 'demo_results.json'}")
    size = res["disk_bytes"]
    print(f"{args.out} holds {size['total'] / 1e6:.0f} MB ({size['chunks'] / 1e6:.0f} MB of it the simulated chunk "
          f"files in {Path(args.out) / 'chunks'}, which realign can read again); delete the folder when done")
    return 0


def cmd_batch(args) -> int:
    from vggt_align.batch import run_batch
    from vggt_align.batch.table import to_markdown

    from vggt_align.batch.runner import CONNECT_TIMEOUT

    res = run_batch(args.manifest, args.out, address=args.address, num_cpus=args.num_cpus,
                    cpus_per_task=args.cpus_per_task, plots=not args.no_plots, force=args.force,
                    connect_timeout=CONNECT_TIMEOUT if args.connect_timeout is None else args.connect_timeout)
    print(to_markdown(res))
    print(f"\n{len(res)} tasks: {len(res) - len(res.failed)} ok ({len(res.skipped)} finished before), "
          f"{len(res.failed)} failed; wrote {args.out / 'results.csv'} and {args.out / 'results.md'}")
    for r in res.failed:
        print(f"failed: {r['sequence']} / {r['method']}: {r.get('error')}", file=sys.stderr)
    return 1 if res.failed else 0


def cmd_export(args) -> int:
    from vggt_align.export import PointConfig, export_run

    res = export_run(args.run, args.to, out=args.out, images=args.images, chunks=args.chunks, host=args.host,
                     preprocess=args.preprocess, text=args.text, force=args.force,
                     config=PointConfig(max_points=args.max_points, depth_tolerance=args.depth_tolerance,
                                        seed=args.seed), frustum_every=args.frustum_every)
    i = res.info
    tracks = (f", mean track {i['mean_track_length']:.1f} frames, every image observes >= "
              f"{i['min_observations_per_image']} points" if "observations" in i else "")
    print(f"{i['format']}: {i['frames']} images ({i['cameras']} camera{'s' if i['cameras'] != 1 else ''}), "
          f"{i['points']} points{tracks}; unit: {i['unit']}; {i['seconds']:.1f} s; wrote {res.out_dir}")
    return 0


def cmd_view(args) -> int:
    from vggt_align.view.app import ViewerApp, serve
    from vggt_align.view.data import load_view_runs

    runs, gt = load_view_runs(args.runs, gt=args.gt, labels=args.labels, pool=args.pool, seed=args.seed)
    app = ViewerApp(runs, gt, host=args.bind, port=args.port, budget=args.budget)
    print(f"viewer: http://{args.bind}:{app.port} ({len(runs)} run{'s' if len(runs) != 1 else ''}, "
          f"{0 if runs[0].points is None else len(runs[0].points)} points); Ctrl-C stops it")
    serve(app)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging(args.verbose, args.quiet)
    handler = {"simulate": cmd_simulate, "realign": cmd_realign, "eval": cmd_eval, "seams": cmd_seams,
               "demo": cmd_demo, "batch": cmd_batch, "export": cmd_export, "view": cmd_view}[args.command]
    try:
        return handler(args)
    except (ValueError, OSError, RuntimeError) as exc:
        print(f"vggt-align {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vggt-align {args.command}: interrupted (outputs are written atomically: each file is either the "
              f"old or the new one)", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
