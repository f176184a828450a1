"""The command line as a new user meets it: each command answers what it was asked, or says in
one line what is wrong.  Small simulated runs (120 frames of the shipped KITTI 07, chunks of 40
with 20 overlap, 14x46 point maps): the chunking is not the default 60 / 30 on purpose."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vggt_align.cli import main

ROOT = Path(__file__).resolve().parents[1]
SIM = ["--max-frames", "120", "--chunk-size", "40", "--overlap", "20", "--height", "14", "--width", "46"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A simulated cache (with its LiDAR ground truth) and realign's SGIA output on it."""
    root = tmp_path_factory.mktemp("cli_paths")
    chunks = root / "chunks"
    assert main(["-q", "simulate", "--out", str(chunks), "--lidar-stride", "10", *SIM]) == 0
    assert main(["-q", "realign", str(chunks), "--out", str(root / "sgia"), "--sgia"]) == 0
    return root


def _cli(capsys, *argv) -> tuple[int, str, str]:
    rc = main(["-q", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


# --- batch: the chamfer column, a wrong cluster address, a manifest's types -----------------------

def test_batch_task_fills_the_chamfer_column_as_eval_measures_it(run, tmp_path, capsys):
    from vggt_align.batch.manifest import SequenceJob
    from vggt_align.batch.task import run_task

    chunks = run / "chunks"
    job = SequenceJob(name="s", chunks=chunks, gt=chunks / "gt_poses_kitti.txt", gt_cloud=chunks / "gt_cloud.ply",
                      methods=("sgia-global",))
    rec = run_task(job, "sgia-global", tmp_path, plots=False)
    assert rec["status"] == "ok", rec["error"]
    est = tmp_path / "s" / "sgia-global" / "realign"
    rc, _, err = _cli(capsys, "eval", "--gt", job.gt, "--est", est / "poses_kitti.txt", "--cloud",
                      est / "pcd" / "combined_pcd.ply", "--gt-cloud", job.gt_cloud, "--json", tmp_path / "m.json")
    assert rc == 0, err
    ref = json.loads((tmp_path / "m.json").read_text())
    assert math.isfinite(rec["chamfer"]) and 0 < rec["chamfer"] < 5.0   # metres; uncropped, 1.5k estimated points
    assert rec["chamfer"] == pytest.approx(ref["chamfer"], rel=1e-12)
    assert rec["dense"]["accuracy"] == pytest.approx(ref["accuracy"], rel=1e-12)
    # a GT cloud that is not there fails the task, naming the file
    missing = SequenceJob(name="m", chunks=chunks, gt=job.gt, gt_cloud=chunks / "nope.ply", methods=("host",))
    bad = run_task(missing, "host", tmp_path, plots=False)
    assert bad["status"] == "failed" and "nope.ply" in bad["error"]


def test_batch_with_a_wrong_address_fails_in_seconds_naming_it(tmp_path):
    pytest.importorskip("ray")
    with socket.socket() as s:            # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    (tmp_path / "m.toml").write_text('[[sequence]]\nname = "a"\nchunks = "c"\ngt = "g.txt"\n')
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "vggt_align.cli", "batch", str(tmp_path / "m.toml"), "--out",
                             str(tmp_path / "o"), "--address", f"127.0.0.1:{port}"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _, err = proc.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)       # Ray's own processes too
        proc.communicate()
        pytest.fail(f"vggt-align batch --address 127.0.0.1:{port} still running after 90 s")
    elapsed = time.monotonic() - t0
    assert proc.returncode == 2, err[-2000:]
    assert f"--address 127.0.0.1:{port}: no Ray cluster reachable" in err
    assert elapsed < 60


def test_batch_manifest_refuses_a_quoted_number(tmp_path):
    from vggt_align.batch import ManifestError, read_manifest

    (tmp_path / "m.toml").write_text('[[sequence]]\nname = "a"\nchunks = "c"\ngt = "g"\noverlap = "30"\n')
    with pytest.raises(ManifestError, match=r"sequence 1: overlap must be an integer, got '30' \(str; write it "
                                            r"without quotes\)"):
        read_manifest(tmp_path / "m.toml")
    (tmp_path / "m.csv").write_text("name,chunks,gt,overlap\na,c,g,30\n")      # CSV cells are text
    assert read_manifest(tmp_path / "m.csv").sequences[0].options == {"overlap": 30}


# --- realign ---------------------------------------------------------------------------------------

def test_alpha_is_refused_where_it_changes_nothing_and_blends_where_it_does(run, tmp_path, capsys):
    chunks = run / "chunks"
    rc, _, err = _cli(capsys, "realign", chunks, "--out", tmp_path / "g", "--sgia", "--alpha", "0.5")
    assert rc == 2 and "--alpha 0.5 has no effect in SGIA's global mode" in err and "--sgia-mode sequential" in err
    rc, _, err = _cli(capsys, "realign", chunks, "--out", tmp_path / "n", "--alpha", "0.5")
    assert rc == 2 and "--alpha needs --sgia" in err
    poses = {}
    for alpha in ("0.5", "1.0"):
        out = tmp_path / f"a{alpha}"
        rc, _, err = _cli(capsys, "realign", chunks, "--out", out, "--sgia", "--sgia-mode", "sequential",
                          "--alpha", alpha, "--no-pcd")
        assert rc == 0, err
        poses[alpha] = np.loadtxt(out / "poses_kitti.txt")
        diag = json.loads((out / "diagnostics.json").read_text())
        assert diag["alpha"] == float(alpha)
        for p in diag["pairs"]:
            s = p["sgia"]
            if s["source"] in ("ground", "ground+width"):      # s = alpha s_sgia + (1 - alpha) s_host
                assert s["s_final"] == pytest.approx(float(alpha) * s["s_sgia"] + (1 - float(alpha)) * s["s_host"],
                                                     rel=1e-12)
    assert np.abs(poses["0.5"] - poses["1.0"]).max() > 1e-3


def test_loops_file_that_is_not_there_is_named(run, tmp_path, capsys):
    rc, _, err = _cli(capsys, "realign", run / "chunks", "--out", tmp_path / "o", "--loops", tmp_path / "nope.txt")
    assert rc == 2 and f"--loops {tmp_path / 'nope.txt'}: not found; it is the run's loop_closures.txt" in err


def test_swiftvggt_realign_without_loops_prints_no_loop_closure(run, tmp_path, capsys):
    rc, out, err = _cli(capsys, "realign", run / "chunks", "--out", tmp_path / "o", "--host", "swiftvggt", "--no-pcd")
    assert rc == 0, err
    assert "aligned 4 pairs" in out and "loop closure" not in out


def test_loop_graph_line_counts_edges_in_english():
    from vggt_align.cli import _loop_graph_text

    assert _loop_graph_text({"optimizer": "host", "edges": 1}) == "the host's Sim(3) pose graph, 1 edge"
    assert _loop_graph_text({"optimizer": "host", "edges": 3}) == "the host's Sim(3) pose graph, 3 edges"


# --- eval --------------------------------------------------------------------------------------------

def test_eval_takes_the_runs_chunking_and_refuses_another(run, tmp_path, capsys):
    from vggt_align.evaluation import evaluate_files

    gt, est = run / "chunks" / "gt_poses_kitti.txt", run / "sgia" / "poses_kitti.txt"
    rc, _, err = _cli(capsys, "eval", "--gt", gt, "--est", est, "--overlap", "25")
    assert rc == 2
    assert f"--overlap 25 does not match the run: {run / 'sgia' / 'diagnostics.json'} says chunk size 40, " \
           f"overlap 20" in err
    rc, out, err = _cli(capsys, "eval", "--gt", gt, "--est", est, "--json", tmp_path / "m.json")
    assert rc == 0, err
    assert "chunks: 40 frames, overlap 20 (the run's" in out
    got = json.loads((tmp_path / "m.json").read_text())
    ref = evaluate_files(gt, est, chunk_size=40, overlap=20)
    assert got["n_chunks"] == 5 and got["scale_ratio_std"] == pytest.approx(ref["scale_ratio_std"], rel=1e-12)


def test_eval_names_a_folder_given_as_the_estimate(run, capsys):
    rc, _, err = _cli(capsys, "eval", "--gt", run / "chunks" / "gt_poses_kitti.txt", "--est", run / "sgia")
    assert rc == 2 and f"--est {run / 'sgia'} is a folder, not a pose file (it holds poses_kitti.txt" in err


def test_pose_file_message_counts_one_number(tmp_path, capsys):
    (tmp_path / "p.txt").write_text("7\n")
    rc, _, err = _cli(capsys, "eval", "--gt", tmp_path / "p.txt", "--est", tmp_path / "p.txt")
    assert rc == 2 and "p.txt:1: 1 number on the line; expected" in err


def test_eval_plot_help_names_the_files_it_writes(tmp_path, kitti07_gt):
    from vggt_align.cli import build_parser
    from vggt_align.evaluation import chunk_ranges
    from vggt_align.plots import write_evaluation_plots

    pytest.importorskip("matplotlib")
    gt = kitti07_gt[:120]
    paths = write_evaluation_plots(gt, {"e": gt}, tmp_path, chunk_ranges=chunk_ranges(120, 40, 20))
    eval_parser = build_parser()._subparsers._group_actions[0].choices["eval"]
    help_text = " ".join(eval_parser.format_help().split())
    names = [Path(p).name for p in paths]
    assert names == ["trajectory.png", "scale_ratios.png"]
    assert "write trajectory.png and scale_ratios.png here" in help_text


# --- seams, simulate, demo, the suite ------------------------------------------------------------

def test_seams_out_folder_gets_seams_png_inside(run, tmp_path, capsys):
    target = tmp_path / "plots"
    rc, _, err = _cli(capsys, "seams", "--gt", run / "chunks" / "gt_poses_kitti.txt", run / "sgia", "--out",
                      f"{target}/")
    assert rc == 0, err
    assert target.is_dir() and (target / "seams.png").stat().st_size > 1000


def test_interrupted_simulation_reruns_in_place(tmp_path, monkeypatch, capsys):
    from chunk_adapters.sim.model import SimulatedModel

    real = SimulatedModel.predict_chunk
    calls = []

    def interrupted(self, frames):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(self, frames)

    out = tmp_path / "sim"
    monkeypatch.setattr(SimulatedModel, "predict_chunk", interrupted)
    assert main(["-q", "simulate", "--out", str(out), "--no-gt-cloud", *SIM]) == 130
    assert len(list(out.glob("chunk_*.npy"))) == 2 and not json.loads((out / "sim_truth.json").read_text())["complete"]
    monkeypatch.setattr(SimulatedModel, "predict_chunk", real)
    assert main(["-q", "simulate", "--out", str(out), "--no-gt-cloud", *SIM]) == 0, capsys.readouterr().err
    truth = json.loads((out / "sim_truth.json").read_text())
    assert truth["complete"] and len(truth["chunks"]) == 5 and len(list(out.glob("chunk_*.npy"))) == 5


def test_demo_says_what_it_leaves_on_disk(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["-q", "demo", "--out", str(out), "--max-frames", "90", "--no-plots"]) == 0
    text = capsys.readouterr().out
    total = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    chunks = sum(p.stat().st_size for p in (out / "chunks").rglob("*") if p.is_file())
    assert f"{out} holds {total / 1e6:.0f} MB ({chunks / 1e6:.0f} MB of it the simulated chunk files" in text
    assert json.loads((out / "demo_results.json").read_text())["disk_bytes"]["chunks"] == chunks


def test_suite_refuses_to_put_a_partial_run_into_the_readme(tmp_path, capsys):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import run_suite
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    before = (ROOT / "README.md").read_bytes()
    for extra in (["--tiny"], ["--quick"], ["--sequences", "07"]):
        with pytest.raises(SystemExit) as exc:
            run_suite.main([*extra, "--update-readme", "--out", str(tmp_path / "o")])
        assert exc.value.code == 2
        assert f"--update-readme with {extra[0]}: the README's results are the full suite's" in capsys.readouterr().err
    assert (ROOT / "README.md").read_bytes() == before and not (tmp_path / "o").exists()
