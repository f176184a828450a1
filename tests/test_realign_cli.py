"""realign, simulate, eval and demo through the command line."""

import json

import numpy as np
import pytest

from chunk_adapters.io.pose_io import read_poses
from vggt_align.cli import build_parser, main
from vggt_align.realign import infer_chunking

SIM = ["--max-frames", "130", "--chunk-size", "30", "--overlap", "10", "--height", "16", "--width", "52"]


@pytest.fixture(scope="module")
def chunk_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim") / "chunks"
    assert main(["-q", "simulate", "--out", str(d), *SIM]) == 0
    return d


def test_simulate_writes_chunk_files(chunk_dir):
    files = sorted(p.name for p in chunk_dir.glob("chunk_*.npy"))
    assert len(files) == 6  # 130 frames, 30/10 chunking
    truth = json.loads((chunk_dir / "sim_truth.json").read_text())
    assert truth["n_frames"] == 130 and len(truth["chunks"]) == 6
    assert read_poses(chunk_dir / "gt_poses_kitti.txt").shape == (130, 4, 4)
    assert infer_chunking(chunk_dir, 10)[:3] == (30, 6, 130)


def test_realign_writes_three_files_one_pose_per_frame(chunk_dir, tmp_path):
    before = {p.name: p.stat().st_mtime_ns for p in chunk_dir.iterdir()}
    out = tmp_path / "out"
    assert main(["-q", "realign", str(chunk_dir), "--overlap", "10", "--out", str(out), "--no-sgia"]) == 0
    for name, cols in (("camera_poses.txt", 16), ("poses_kitti.txt", 12)):
        lines = (out / name).read_text().strip().splitlines()
        assert len(lines) == 130 and all(len(l.split()) == cols for l in lines)
    diag = json.loads((out / "diagnostics.json").read_text())
    assert len(diag["pairs"]) == 5
    assert all({"pair", "s_host", "s_final", "source", "host_method", "events"} <= set(p) for p in diag["pairs"])
    assert all(p["s_host"] == p["s_final"] and p["source"] == "host" for p in diag["pairs"])
    assert np.allclose(read_poses(out / "camera_poses.txt"), read_poses(out / "poses_kitti.txt"), atol=1e-6)
    # the cached input was only read
    assert {p.name: p.stat().st_mtime_ns for p in chunk_dir.iterdir()} == before


def test_realign_se3_keeps_unit_scale(chunk_dir, tmp_path):
    out = tmp_path / "se3"
    assert main(["-q", "realign", str(chunk_dir), "--overlap", "10", "--out", str(out), "--se3"]) == 0
    diag = json.loads((out / "diagnostics.json").read_text())
    assert all(p["s_host"] == 1.0 for p in diag["pairs"])


def test_eval_command(chunk_dir, tmp_path, capsys):
    out = tmp_path / "ev"
    main(["-q", "realign", str(chunk_dir), "--overlap", "10", "--out", str(out)])
    js = tmp_path / "m.json"
    assert main(["-q", "eval", "--gt", str(chunk_dir / "gt_poses_kitti.txt"), "--est", str(out / "poses_kitti.txt"),
                 "--json", str(js), "--chunk-size", "30", "--overlap", "10"]) == 0
    m = json.loads(js.read_text())
    assert m["n_frames"] == 130 and 0 < m["ate_rmse"] < 20 and len(m["scale_ratios"]) == 6
    assert "ATE rmse" in capsys.readouterr().out


def test_bad_inputs_give_clear_errors(chunk_dir, tmp_path, capsys):
    assert main(["realign", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "chunk folder not found" in capsys.readouterr().err
    assert main(["realign", str(chunk_dir), "--overlap", "30", "--out", str(tmp_path / "o")]) == 2
    assert "--overlap 30 must be in [1, chunk size 30)" in capsys.readouterr().err
    gap = tmp_path / "gap"
    gap.mkdir()
    for i in (0, 2):
        (gap / f"chunk_{i}.npy").write_bytes((chunk_dir / f"chunk_{i}.npy").read_bytes())
    assert main(["realign", str(gap), "--overlap", "10", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "missing chunk file" in err and "chunk_1.npy" in err
    cut = tmp_path / "cut"
    cut.mkdir()
    data = (chunk_dir / "chunk_0.npy").read_bytes()
    (cut / "chunk_0.npy").write_bytes(data[: len(data) // 3])
    assert main(["realign", str(cut), "--overlap", "10", "--out", str(tmp_path / "o")]) == 2
    assert "truncated" in capsys.readouterr().err
    assert main(["simulate", "--out", str(tmp_path / "s"), "--chunk-size", "10", "--overlap", "10"]) == 2
    assert "must be less than --chunk-size" in capsys.readouterr().err
    assert main(["eval", "--gt", str(tmp_path / "missing.txt"), "--est", str(tmp_path / "x.txt")]) == 2
    assert "pose file not found" in capsys.readouterr().err


@pytest.mark.parametrize("cmd", [[], ["simulate"], ["realign"], ["eval"], ["demo"]])
def test_help_on_every_command(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args([*cmd, "--help"])
    assert e.value.code == 0
    assert "usage: vggt-align" in capsys.readouterr().out


def test_realign_sgia_modes(chunk_dir, tmp_path):
    """Global (default) and the paper's pairwise rule both run from the CLI and are recorded."""
    diags = {}
    for mode in ("global", "sequential"):
        out = tmp_path / mode
        assert main(["-q", "realign", str(chunk_dir), "--overlap", "10", "--out", str(out), "--sgia",
                     "--sgia-mode", mode]) == 0
        diags[mode] = json.loads((out / "diagnostics.json").read_text())
    assert diags["global"]["sgia_global"]["mode"] == "global"
    assert {p["sgia"].get("mode") for p in diags["global"]["pairs"]} == {"global"}
    assert diags["sequential"]["sgia_global"] is None
    assert main(["realign", str(chunk_dir), "--overlap", "10", "--out", str(tmp_path / "x"), "--sgia-mode",
                 "global"]) == 2
