"""Run the unmodified VGGT-Long (a checkout of DengKaiCQ/VGGT-Long) on simulated chunk predictions.

The host's own ``VGGT_Long.run()`` runs end to end: its chunking, its cache files, its IRLS
(``weighted_align_point_maps``), its loop closure (``Sim3LoopOptimizer``, pypose), its
``camera_poses.txt`` and its PLYs. Only what needs model weights or a compiled extension is
replaced, and nothing of the host's source is edited or copied:

* ``p.model`` (the host's model adapter) by :class:`SimulatedBackbone`, whose ``infer_chunk`` returns
  the simulator's prediction of the frames named by the image paths
  (:class:`chunk_adapters.sim.formats.FormatModel`, VGGT's layout by default);
* ``LoopModels.LoopModel`` (SALAD/DINOv2 loop detection, needs weights) by a module whose
  ``LoopDetector`` reports the simulator's loop pairs and writes them to ``loop_closures.txt`` in
  the host's own layout;
* ``LoopModelDBoW.retrieval.retrieval_dbow`` and ``cv2`` by empty stand-ins where they do not import
  (only the DBoW path, which is off, uses them);
* ``torch.cuda.get_device_capability`` answers ``(8, 0)`` on a machine without CUDA (the host's
  ``__init__`` reads it to pick bfloat16).

The host needs ``pypose``, ``einops``, ``pyyaml`` and ``numba`` beside this project
(``pip install pypose einops pyyaml numba``). Point ``--vggt-long`` (or ``VGGT_LONG_CHECKOUT``) at a
checkout (e.g. ``git archive`` of commit 6b9f61f into a scratch folder).

    python benchmarks/real_hosts/vggt_long.py --vggt-long /path/to/VGGT-Long --gt 07 --frames 600 --out /tmp/rv
    python benchmarks/real_hosts/vggt_long.py ... --sgia '{"camera_height": 1.65}' --loop

It prints the ATE of the host's ``camera_poses.txt`` and writes ``run.json`` (ATE, the plugins'
ledger, the loop graph, the uninstall identity check) next to the host's outputs. As a module,
:func:`run_vggt_long` does the same and returns a :class:`RealRun`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:  # benchmarks/ (kitti_data, cli_options)
    sys.path.insert(0, str(HERE.parent))

log = logging.getLogger("real_hosts.vggt_long")

#: the commit of DengKaiCQ/VGGT-Long the harness was written against
VGGT_LONG_COMMIT = "6b9f61f42f068d54d24d21c1d7bf17ee76887a09"
#: the host's config keys the harness sets (everything else is the checkout's base_config.yaml)
HARNESS_CONFIG = {
    "Model": {"useDBoW": False, "delete_temp_files": False, "reference_frame_mid": False, "calib": False},
}


class HarnessError(RuntimeError):
    """The checkout or its dependencies are missing or not what the harness expects."""


# ------------------------------------------------------------------ the host's module, with stand-ins
_LOOP_PAIRS: list[tuple[int, int]] = []


class _LoopDetector:
    """Stand-in for ``LoopModels.LoopModel.LoopDetector``: the simulator's loop pairs, written to
    ``loop_closures.txt`` in the real detector's layout (``i, j, similarity`` lines)."""

    def __init__(self, image_dir: str, output: str = "loop_closures.txt", config: Any = None):
        self.image_dir = image_dir
        self.output = output
        self.loop_closures = [(int(i), int(j), 1.0) for i, j in _LOOP_PAIRS]

    def run(self):
        with open(self.output, "w") as f:
            f.write("# Loop Detection Results (index1, index2, similarity)\n\n# Loop pairs:\n")
            for i, j, sim in self.loop_closures:
                f.write(f"{i}, {j}, {sim:.4f}\n")
        return self.loop_closures

    def get_loop_list(self) -> list[tuple[int, int]]:
        return [(i, j) for i, j, _ in self.loop_closures]


def _stub(name: str, **attrs: Any) -> types.ModuleType:
    mod = types.ModuleType(name)
    mod.__dict__.update(attrs)
    return mod


def _install_stand_ins() -> None:
    import torch

    sys.modules["LoopModels.LoopModel"] = _stub("LoopModels.LoopModel", LoopDetector=_LoopDetector)
    try:
        import cv2  # noqa: F401  (only the DBoW path uses it)
    except ImportError:
        sys.modules["cv2"] = _stub("cv2")
    try:
        import LoopModelDBoW.retrieval.retrieval_dbow  # noqa: F401
    except Exception:
        sys.modules["LoopModelDBoW.retrieval.retrieval_dbow"] = _stub(
            "LoopModelDBoW.retrieval.retrieval_dbow", RetrievalDBOW=object)
    if not torch.cuda.is_available():
        torch.cuda.get_device_capability = lambda *a, **k: (8, 0)


_HOST: dict[str, types.ModuleType] = {}


def load_host(checkout: str | os.PathLike) -> types.ModuleType:
    """Import the checkout's ``vggt_long`` module (once per process), with the stand-ins above."""
    checkout = Path(checkout).resolve()
    if not (checkout / "vggt_long.py").is_file() or not (checkout / "loop_utils" / "sim3utils.py").is_file():
        raise HarnessError(f"{checkout}: not a VGGT-Long checkout (no vggt_long.py / loop_utils/sim3utils.py)")
    key = str(checkout)
    if key in _HOST:
        return _HOST[key]
    if _HOST:
        raise HarnessError(f"a VGGT-Long checkout is already loaded in this process ({next(iter(_HOST))})")
    missing = [m for m in ("pypose", "einops", "yaml", "numba") if _missing(m)]
    if missing:
        raise HarnessError(f"the real VGGT-Long needs {', '.join(missing)}: pip install pypose einops pyyaml numba")
    sys.path.insert(0, key)
    _install_stand_ins()
    with contextlib.redirect_stdout(sys.stderr):
        import vggt_long  # the host's own module
    _HOST[key] = vggt_long
    return vggt_long


def _missing(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is None


def host_config(checkout: str | os.PathLike, overrides: Mapping[str, Any] | None = None) -> dict:
    """The checkout's ``configs/base_config.yaml`` read by its own ``load_config``, with
    :data:`HARNESS_CONFIG` and ``overrides`` merged in (nested dicts merge key by key)."""
    load_host(checkout)
    from loop_utils.config_utils import load_config

    config = load_config(str(Path(checkout) / "configs" / "base_config.yaml"))
    for extra in (HARNESS_CONFIG, overrides or {}):
        _merge(config, extra)
    return config


def _merge(into: dict, extra: Mapping[str, Any]) -> None:
    for k, v in extra.items():
        if isinstance(v, Mapping) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = v


class SimulatedBackbone:
    """The host's model adapter (``load()``, ``infer_chunk(image_paths) -> dict``) serving the
    simulator's predictions in a backbone's layout (``vggt``, ``pi3`` or ``mapanything``).

    :param sim: a :class:`~chunk_adapters.sim.model.SimulatedModel` or
        :class:`~chunk_adapters.sim.loop_model.LoopSimulatedModel` (frames are read from the file names).
    :param fmt: the backbone's layout (:mod:`chunk_adapters.sim.formats`).
    """

    def __init__(self, sim: Any, fmt: str = "vggt"):
        from chunk_adapters.sim.formats import FormatModel

        self._format = FormatModel(sim, fmt)
        self.model = None  # no torch module: the host's TTA seam has nothing to adapt
        self.k = None
        self.calls: list[tuple[int, int]] = []

    def load(self) -> None:
        pass

    def infer_chunk(self, image_paths: Sequence[str]) -> dict:
        out = self._format.infer_chunk(image_paths)
        self.calls.append((len(image_paths), len(self.calls)))
        return out


# ------------------------------------------------------------------ one run
@dataclass
class RealRun:
    """What one run of the real VGGT-Long left.

    :param out_dir: the host's ``save_dir`` (``camera_poses.txt``, ``pcd/``, ``_tmp_results_*``).
    :param poses: (N,4,4) camera-to-world, chunk 0's frame, chunk units: the host's ``camera_poses.txt``.
    :param ledger: the plugins' ledger statistics (``Ledger.stats_dict()``; ``None`` without a plugin).
    :param pairs: ``PairRecord.to_dict()`` of every sequential pair (empty without a plugin).
    :param loops: the same for every loop edge.
    :param loop_graph: the ledger's ``loop_graph`` record (which optimiser ran), if any.
    :param restored: True when uninstalling left the pipeline's attributes and the host module's
        globals exactly as they were before install (``None`` without a plugin).
    """

    out_dir: Path
    poses: np.ndarray
    ledger: dict | None = None
    pairs: list[dict] = field(default_factory=list)
    loops: list[dict] = field(default_factory=list)
    loop_graph: dict | None = None
    restored: bool | None = None

    @property
    def camera_poses_path(self) -> Path:
        return self.out_dir / "camera_poses.txt"

    @property
    def combined_ply(self) -> Path:
        return self.out_dir / "pcd" / "combined_pcd.ply"


def _snapshot(pipeline: Any, module: types.ModuleType) -> dict[str, dict[str, Any]]:
    """The callables a plugin could patch: the host object's and its loop optimiser's instance
    attributes, and the host module's globals."""
    objects = {"pipeline": pipeline, "loop_optimizer": getattr(pipeline, "loop_optimizer", None),
               "module": module}
    return {name: {k: v for k, v in vars(obj).items() if callable(v) and not k.startswith("__")}
            for name, obj in objects.items() if obj is not None}


def _same(before: dict[str, dict[str, Any]], after: dict[str, dict[str, Any]]) -> bool:
    """Every patchable callable is the object it was before install, and none was added
    (the host itself deletes ``model`` and ``loop_detector`` during ``run()``)."""
    for name, was in before.items():
        now = after.get(name, {})
        if set(now) - set(was):
            return False
        if any(now[k] is not v for k, v in was.items() if k in now):
            return False
    return True


def run_vggt_long(checkout: str | os.PathLike, sim: Any, out_dir: str | os.PathLike, *,
                  config: Mapping[str, Any] | None = None, loop: bool = False,
                  install: Callable[[Any], Any] | None = None, fmt: str = "vggt",
                  merge_plys: bool = True) -> RealRun:
    """Run the checkout's unmodified ``VGGT_Long.run()`` on ``sim``'s predictions.

    :param checkout: the VGGT-Long checkout.
    :param sim: the simulated model; with ``loop`` a
        :class:`~chunk_adapters.sim.loop_model.LoopSimulatedModel` whose ``loop_pairs()`` the stand-in
        loop detector reports.
    :param out_dir: the host's ``save_dir`` (created; must not hold an earlier run).
    :param config: host config overrides (``{"Model": {"chunk_size": 60, "overlap": 30}}``).
    :param loop: ``Model.loop_enable``.
    :param install: called with the host object after it is built and before ``run()``; returns the
        plugin (anything with ``uninstall()``), which is uninstalled after the run.
    :param fmt: the backbone layout the stand-in returns.
    :param merge_plys: merge ``pcd/*_pcd.ply`` into ``pcd/combined_pcd.ply`` as the host's ``__main__`` does.
    :returns: the host's poses and, with a plugin, its ledger.
    """
    host = load_host(checkout)
    out_dir = Path(out_dir).resolve()
    if (out_dir / "camera_poses.txt").exists():
        raise HarnessError(f"{out_dir}: holds an earlier run")
    images = out_dir / "images"
    images.mkdir(parents=True, exist_ok=True)
    for i in range(sim.num_frames):
        (images / f"{i:06d}.png").touch()  # the host globs *.png; nothing reads their content
    overrides = {"Model": {"loop_enable": bool(loop)}}
    _merge(overrides, config or {})
    cfg = host_config(checkout, overrides)
    global _LOOP_PAIRS
    _LOOP_PAIRS = [tuple(p) for p in sim.loop_pairs()] if loop else []
    with contextlib.redirect_stdout(sys.stderr):
        if cfg["Model"]["align_method"] == "numba":
            host.warmup_numba()
        p = host.VGGT_Long(str(images), str(out_dir), cfg)
        p.model = SimulatedBackbone(sim, fmt)
        before = _snapshot(p, host)
        plugin = install(p) if install is not None else None
        ledger = None
        try:
            p.run()
            if plugin is not None:
                from chunk_adapters import get_attachment

                ledger = get_attachment(p).ledger
        finally:
            if plugin is not None:
                plugin.uninstall()
        restored = _same(before, _snapshot(p, host)) if plugin is not None else None
        if merge_plys:
            host.merge_ply_files(str(out_dir / "pcd"), str(out_dir / "pcd" / "combined_pcd.ply"))
    from chunk_adapters.io.pose_io import read_poses

    poses = read_poses(out_dir / "camera_poses.txt", fmt="vggt_long")
    run = RealRun(out_dir=out_dir, poses=poses, restored=restored)
    if ledger is not None:
        run.ledger = ledger.stats_dict()
        run.pairs = [r.to_dict() for r in ledger.pair_list()]
        run.loops = [r.to_dict() for r in ledger.loop_list()]
        run.loop_graph = getattr(ledger, "loop_graph", None)
    return run


# ------------------------------------------------------------------ command line
def main(argv: Sequence[str] | None = None) -> int:
    from kitti_data import trajectory

    import sgia_plugin
    from chunk_adapters.sim.loop_model import LoopSimulatedModel
    from chunk_adapters.sim.model import SimConfig, SimulatedModel
    from vggt_align import evaluation

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vggt-long", default=os.environ.get("VGGT_LONG_CHECKOUT"),
                    help="the VGGT-Long checkout (default: $VGGT_LONG_CHECKOUT)")
    ap.add_argument("--gt", default="07", help="a KITTI sequence of ../shared/data (00, 03, 04, 05, 07)")
    ap.add_argument("--frames", type=int, default=None, help="the sequence's first FRAMES frames")
    ap.add_argument("--out", required=True, help="a new folder for the host's outputs")
    ap.add_argument("--chunk-size", type=int, default=60)
    ap.add_argument("--overlap", type=int, default=30)
    ap.add_argument("--align-method", choices=("numba", "numpy"), default="numba")
    ap.add_argument("--loop", action="store_true", help="loop closure on (the simulator's true loop pairs)")
    ap.add_argument("--sim", default="{}", help="SimConfig fields as JSON (default: height 12, width 40, seed 0)")
    ap.add_argument("--sgia", default=None, help="install SGIA with these SGIAConfig fields (JSON; '{}' for defaults)")
    ap.add_argument("--sample-ratio", type=float, default=0.01, help="Pointcloud_Save.sample_ratio")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if not args.vggt_long:
        ap.error("--vggt-long (or VGGT_LONG_CHECKOUT) is required")
    gt = trajectory(args.gt, args.frames)
    sim_fields = {"height": 12, "width": 40, "seed": 0, **json.loads(args.sim)}
    sim: Any = SimulatedModel(gt, SimConfig(**sim_fields))
    if args.loop:
        sim = LoopSimulatedModel(sim)
    options = json.loads(args.sgia) if args.sgia is not None else None
    install = (lambda p: sgia_plugin.install(p, **options)) if options is not None else None
    cfg = {"Model": {"chunk_size": args.chunk_size, "overlap": args.overlap, "align_method": args.align_method,
                     "Pointcloud_Save": {"sample_ratio": args.sample_ratio}}}
    run = run_vggt_long(args.vggt_long, sim, args.out, config=cfg, loop=args.loop, install=install)
    ate = evaluation.ate_rmse(gt, run.poses)
    record = {"vggt_long_commit": VGGT_LONG_COMMIT, "gt": args.gt, "frames": len(gt), "sim": sim_fields,
              "sgia": options, "loop": args.loop, "config": cfg, "ate_m": ate, "restored": run.restored,
              "ledger": run.ledger, "loop_graph": run.loop_graph, "pairs": run.pairs, "loops": run.loops}
    (run.out_dir / "run.json").write_text(json.dumps(record, indent=1, default=str))
    print(f"real VGGT-Long, {args.gt} ({len(gt)} frames), SGIA {'off' if options is None else options}, "
          f"loop closure {'on' if args.loop else 'off'}: ATE {ate:.3f} m; restored after uninstall: {run.restored}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
