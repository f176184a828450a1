"""The docs test: every ``bash`` and ``python`` block of README.md and docs/*.md runs, with Sybil.

The root ``conftest.py`` hands README.md and every ``docs/*.md`` (:data:`DOC_PATTERNS`, so a
new page is picked up by itself) to :data:`SYBIL`; ``pytest`` (``bash scripts/test.sh``) then
collects each block as a test, named after its file and line.

* ``python`` blocks run in one namespace per document (a later block sees an earlier one's
  names).  A block that needs names it does not define is preceded by an invisible setup block,
  ``<!-- invisible-code-block: python ... -->``, usually from :func:`in_tree_pipeline`.
* ``bash`` blocks run through ``bash -e -o pipefail`` (the first failing command fails the
  block), with this environment's ``bin`` first on ``PATH`` (``vggt-align``, ``python``).
* ``toml`` and ``csv`` blocks are parsed; a manifest (one with ``[[sequence]]``, or a CSV
  header starting ``name,chunks,gt``) is written to ``manifest.toml`` / ``manifest.csv`` in
  the document's folder and read by ``vggt_align.batch.read_manifest``, so a later block can
  run it.  ``text`` blocks are not run.
* A block that cannot run on a CPU machine is preceded by ``<!-- skip: next "reason" -->``
  (Sybil's skip directive; the reason is a quoted string).  It is reported as skipped with
  that reason, and the run ends with a list of every skipped block (``pytest_terminal_summary``
  in the root conftest.py).

Every document runs in its own folder (:func:`doc_folder`) holding small inputs made once per
session (:func:`doc_inputs`), under the names the docs use:

* ``EXP/_tmp_results_unaligned``: a VGGT-Long chunk cache (the in-tree VGGT-Long loop with loop
  closure on every fourth frame of the shipped KITTI 07, 276 frames, simulated VGGT at 14x46 px,
  chunks 60 / overlap 30), with ``EXP/_tmp_results_loop`` and ``EXP/loop_closures.txt``;
* ``DA3EXP/_tmp_results_unaligned``: a simulated DA3-Streaming cache (150 frames of 07);
* ``KITTI/poses/07.txt``: the ground truth of ``EXP`` (KITTI layout, metres);
* ``runs/07``, ``runs/00``, ``kitti/poses/07.txt``, ``kitti/poses/00.txt``,
  ``kitti/clouds/07.ply``: the batch manifest's example paths (00: 120 simulated frames of
  KITTI 00 from ../shared/data, or of 07 when that is absent);
* ``benchmarks``, ``examples``, ``scripts``: the repository's (links), and ``../shared`` (a
  link to the repository's ``../shared``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
try:
    import tomllib
except ImportError:  # pragma: no cover - Python 3.10
    import tomli as tomllib
from pathlib import Path

import pytest
from sybil import Sybil
from sybil.parsers.markdown import CodeBlockParser, PythonCodeBlockParser, SkipParser

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
#: the documents that are tested (relative to the repository root)
DOC_PATTERNS = ["README.md", "docs/*.md"]
#: seconds a bash block may take
BLOCK_TIMEOUT = 300
#: the fenced-block languages the docs may use; tests/test_docs.py refuses any other (it would not be run)
LANGUAGES = ("bash", "python", "toml", "csv", "text")
#: the simulated VGGT's point-map size in the docs' inputs
SIZE = ["--height", "14", "--width", "46"]


def _env() -> dict:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.setdefault("MPLBACKEND", "Agg")
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    return env


def run_bash(example) -> str | None:
    """Sybil evaluator of a ``bash`` block: run it in the current folder; a failure message or None."""
    try:
        proc = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", example.parsed], cwd=os.getcwd(), env=_env(),
                              capture_output=True, text=True, timeout=BLOCK_TIMEOUT, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        return f"{example.path}:{example.line}: the bash block ran past {BLOCK_TIMEOUT} s"
    if proc.returncode != 0:
        tail = (proc.stdout + proc.stderr)[-4000:]
        return f"{example.path}:{example.line}: the bash block exited {proc.returncode}:\n{tail}"
    return None


def check_toml(example) -> str | None:
    """Sybil evaluator of a ``toml`` block: it parses; a manifest is written and read."""
    data = tomllib.loads(example.parsed)
    if "sequence" in data:
        Path("manifest.toml").write_text(example.parsed)
        from vggt_align.batch import read_manifest

        read_manifest("manifest.toml")
    return None


def check_csv(example) -> str | None:
    """Sybil evaluator of a ``csv`` block: a manifest is written and read."""
    if example.parsed.startswith("name,chunks,gt"):
        Path("manifest.csv").write_text(example.parsed)
        from vggt_align.batch import read_manifest

        read_manifest("manifest.csv")
    return None


SYBIL = Sybil(
    parsers=[SkipParser(), PythonCodeBlockParser(), CodeBlockParser("bash", run_bash),
             CodeBlockParser("toml", check_toml), CodeBlockParser("csv", check_csv)],
    patterns=["*.md"],
    path=str(ROOT),
    fixtures=["doc_folder"],
)
_collect = SYBIL.pytest()


def doc_files() -> list[Path]:
    """The documents the docs test runs (:data:`DOC_PATTERNS`)."""
    return sorted(p for pattern in DOC_PATTERNS for p in ROOT.glob(pattern))


def pytest_collect_file(file_path: Path, parent):
    """The root conftest's collector: README.md and docs/*.md (not the READMEs of test data)."""
    if Path(file_path).resolve() in doc_files():
        return _collect(file_path, parent)
    return None


def _cli(*argv: str) -> None:
    from vggt_align.cli import main

    assert main(["-q", *argv]) == 0, argv


def _loop_cache(exp: Path, gt_path: Path) -> None:
    """A VGGT-Long run with loop closure (in-tree loop, simulated VGGT) on every fourth frame
    of KITTI 07, which ends where it started: its chunk cache, loop chunks and loop file."""
    import numpy as np

    from chunk_adapters.align.loop_closure import write_loop_closures
    from chunk_adapters.io.pose_io import write_poses
    from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
    from chunk_adapters.sim.loop_model import LoopSimulatedModel
    from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory

    gt = load_trajectory()[::4]
    base = SimulatedModel(gt, SimConfig(height=14, width=46))
    model = LoopSimulatedModel(base)
    p = VGGT_Long(None, exp, default_config(60, 30, loop_enable=True), model=model, img_list=base.image_paths())
    p.run()
    write_loop_closures(exp / "loop_closures.txt", model.loop_pairs())
    gt_path.parent.mkdir(parents=True, exist_ok=True)
    write_poses(gt_path, np.asarray(gt), fmt="kitti")


@pytest.fixture(scope="session")
def doc_inputs(tmp_path_factory) -> Path:
    """The small inputs every document's folder links to (see the module docstring)."""
    base = tmp_path_factory.getbasetemp()
    if SHARED.is_dir() and not (base / "shared").exists():
        (base / "shared").symlink_to(SHARED)
    root = tmp_path_factory.mktemp("doc_inputs")
    _loop_cache(root / "EXP", root / "KITTI" / "poses" / "07.txt")
    _cli("simulate", "--out", str(root / "DA3EXP" / "_tmp_results_unaligned"), "--format", "da3", "--max-frames",
         "150", "--no-gt-cloud", *SIZE)
    # the batch manifest's example paths
    _cli("simulate", "--out", str(root / "runs" / "07" / "_tmp_results_unaligned"), "--max-frames", "120",
         "--lidar-stride", "10", *SIZE)
    kitti00 = SHARED / "data" / "kitti_odometry_gt" / "00.txt"
    _cli("simulate", "--out", str(root / "runs" / "00" / "_tmp_results_unaligned"), "--max-frames", "120",
         "--no-gt-cloud", *SIZE, *(["--gt", str(kitti00)] if kitti00.is_file() else []))
    for seq in ("07", "00"):
        (root / "kitti" / "poses").mkdir(parents=True, exist_ok=True)
        shutil.copy(root / "runs" / seq / "_tmp_results_unaligned" / "gt_poses_kitti.txt",
                    root / "kitti" / "poses" / f"{seq}.txt")
    (root / "kitti" / "clouds").mkdir()
    shutil.copy(root / "runs" / "07" / "_tmp_results_unaligned" / "gt_cloud.ply", root / "kitti" / "clouds" / "07.ply")
    (root / "manifest.toml").write_text(
        '[[sequence]]\nname = "07"\nchunks = "EXP/_tmp_results_unaligned"\ngt = "KITTI/poses/07.txt"\n')
    return root


@pytest.fixture(scope="module")
def doc_folder(doc_inputs, tmp_path_factory, request):
    """The current folder while one document's blocks run (Sybil's module scope is the
    document): links to :func:`doc_inputs` and to the repository's benchmarks, examples and
    scripts; blocks write here."""
    folder = tmp_path_factory.mktemp(Path(str(request.node.path)).stem)
    for entry in doc_inputs.iterdir():
        (folder / entry.name).symlink_to(entry, target_is_directory=entry.is_dir())
        if entry.name == "manifest.toml":     # a copy: a document may write its own manifest
            (folder / entry.name).unlink()
            shutil.copy(entry, folder / entry.name)
    for name in ("benchmarks", "examples", "scripts"):
        (folder / name).symlink_to(ROOT / name, target_is_directory=True)
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(folder)
        yield folder


def in_tree_pipeline(n_frames: int = 150, out: str | os.PathLike = "pipeline_out"):
    """A VGGT-Long-style pipeline to install plugins on: the in-tree ``VGGT_Long`` loop with
    the simulated VGGT (14x46 px) on the first ``n_frames`` of the shipped KITTI 07, chunks of
    60 with 30 overlap, writing into ``out``."""
    from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
    from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory

    model = SimulatedModel(load_trajectory(max_frames=n_frames), SimConfig(height=14, width=46))
    return VGGT_Long(None, out, default_config(60, 30), model=model, img_list=model.image_paths())


def tiny_model_and_frames(n_frames: int = 4):
    """(a small VGGT-format torch model, (F,3,H,W) frames in [0,1]) for the TTA examples."""
    import torch

    from tta_plugin.testing.tiny_model import TinyVGGT

    torch.manual_seed(0)
    return TinyVGGT(embed_dim=32, depth=2), torch.rand(n_frames, 3, 28, 56)


def skipped_blocks(stats: dict) -> list[str]:
    """``file:line: reason`` of every skipped documentation block in a pytest run's reports
    (``terminalreporter.stats``)."""
    lines = []
    for rep in stats.get("skipped", []):
        path = str(rep.location[0]) if getattr(rep, "location", None) else ""
        if not path.endswith(".md") or not isinstance(rep.longrepr, tuple):
            continue
        reason = rep.longrepr[2].removeprefix("Skipped: ")
        lines.append(f"{path}:{rep.location[1]}: {reason}")
    return sorted(lines, key=lambda s: (s.split(":")[0], int(s.split(":")[1])))
