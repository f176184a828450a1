"""``vggt-align batch``: the manifest (TOML and CSV, errors named) and a real local Ray with 2
CPUs running 3 small simulated sequences, one of them corrupted: it is reported, the others
finish, the table has their numbers, and a rerun skips what finished."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vggt_align.batch import ManifestError, read_manifest, run_batch
from vggt_align.batch.table import to_markdown
from vggt_align.cli import main

SIM = ["--max-frames", "120", "--chunk-size", "60", "--overlap", "30", "--height", "14", "--width", "46"]


@pytest.fixture(scope="module")
def sequences(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch")
    for name, seed in (("s1", 1), ("s2", 2), ("bad", 3)):
        assert main(["-q", "simulate", "--out", str(root / name), "--seed", str(seed), *SIM]) == 0
    cut = root / "bad" / "chunk_2.npy"
    data = cut.read_bytes()
    cut.write_bytes(data[: len(data) // 2])                     # a chunk file cut in half
    (root / "m.toml").write_text(
        'methods = ["host"]\n'
        '[[sequence]]\nname = "s1"\nchunks = "s1"\ngt = "s1/gt_poses_kitti.txt"\nmethods = ["host", "sgia-global"]\n'
        '[[sequence]]\nname = "s2"\nchunks = "s2"\ngt = "s2/gt_poses_kitti.txt"\ngt_cloud = "s2/gt_cloud.ply"\n'
        '[[sequence]]\nname = "bad"\nchunks = "bad"\ngt = "bad/gt_poses_kitti.txt"\n')
    return root


def test_manifest_toml_and_csv(sequences):
    m = read_manifest(sequences / "m.toml")
    assert [(j.name, m_) for j, m_ in m.tasks()] == [("s1", "host"), ("s1", "sgia-global"), ("s2", "host"),
                                                       ("bad", "host")]
    assert m.sequences[0].chunks == (sequences / "s1").resolve() and m.sequences[1].gt_cloud is not None
    (sequences / "m.csv").write_text("name,chunks,gt,methods,overlap\ns1,s1,s1/gt_poses_kitti.txt,host;sgia-online,30\n")
    c = read_manifest(sequences / "m.csv")
    assert c.sequences[0].methods == ("host", "sgia-online") and c.sequences[0].options == {"overlap": 30}


@pytest.mark.parametrize("text,error", [
    ('[[sequence]]\nname = "a"\nchunks = "a"\n', "sequence 1: missing 'gt'"),
    ('[[sequence]]\nname = "a"\nchunks = "a"\ngt = "g"\nmethods = ["magic"]\n', "unknown method 'magic'"),
    ('[[sequence]]\nname = "a b"\nchunks = "a"\ngt = "g"\n', "name 'a b' must be letters"),
    ('[[sequence]]\nname = "a"\nchunks = "a"\ngt = "g"\noverlap = "x"\n', "overlap must be an integer, got 'x'"),
    ('[[sequence]]\nname = "a"\nchunks = "a"\ngt = "g"\nspeed = 3\n', "unknown field 'speed'"),
    ('[[sequence]]\nname = "a"\nchunks = "a"\ngt = "g"\n[[sequence]]\nname = "a"\nchunks = "b"\ngt = "g"\n',
     "two sequences named 'a'"),
    ("methods = [", "not valid TOML"),
])
def test_manifest_errors_name_the_problem(tmp_path, text, error):
    (tmp_path / "m.toml").write_text(text)
    with pytest.raises(ManifestError, match=error.replace("(", r"\(").replace("[", r"\[")):
        read_manifest(tmp_path / "m.toml")


def test_batch_on_a_local_ray_reports_the_corrupted_sequence_and_resumes(sequences, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "out"
    res = run_batch(sequences / "m.toml", out, num_cpus=2)
    by = {(r["sequence"], r["method"]): r for r in res}
    assert set(by) == {("s1", "host"), ("s1", "sgia-global"), ("s2", "host"), ("bad", "host")}
    bad = by[("bad", "host")]
    assert bad["status"] == "failed" and "ChunkFileError" in bad["error"] and "bad/chunk_2.npy" in bad["error"]
    for key in (("s1", "host"), ("s1", "sgia-global"), ("s2", "host")):
        r = by[key]
        assert r["status"] == "ok" and r["n_frames"] == 120 and 0 < r["ate_rmse"] < 5 and r["scale_ratio_std"] > 0
        assert [p.rsplit("/", 1)[1] for p in r["plots"]] == ["trajectory.png", "scale_ratios.png"]
    assert by[("s1", "sgia-global")]["ate_rmse"] < by[("s1", "host")]["ate_rmse"]   # SGIA helps on the simulator
    assert by[("s1", "host")]["chamfer"] is None                                   # no GT cloud named
    assert 0 < by[("s2", "host")]["chamfer"] < 10 and by[("s2", "host")]["dense"]["n_gt"] > 0   # metres
    csv_text = (out / "results.csv").read_text().splitlines()
    assert csv_text[0].startswith("sequence,method,status,ATE RMSE [m]") and len(csv_text) == 5
    md = (out / "results.md").read_text()
    assert "| bad | host | failed |" in md and "chunk_2.npy" in md
    assert json.loads((out / "results.json").read_text())["records"][0]["sequence"] == "s1"
    # resume: the finished tasks are skipped, the failed one is tried again (and fails again)
    again = run_batch(sequences / "m.toml", out, num_cpus=2)
    assert sorted((r["sequence"], r["method"]) for r in again.skipped) == [("s1", "host"), ("s1", "sgia-global"),
                                                                        ("s2", "host")]
    assert [r["sequence"] for r in again.failed] == ["bad"]
    assert np.isclose(again[0]["ate_rmse"], by[("s1", "host")]["ate_rmse"])
    print("\n" + to_markdown(again))


def test_batch_without_ray_says_how_to_install_it(sequences, tmp_path, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray":
            raise ImportError("no ray")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(RuntimeError, match=r"pip install '\.\[batch\]' \(from a checkout of this repository\)"):
        run_batch(sequences / "m.toml", tmp_path / "o", num_cpus=1)


def test_gpu_example_reports_a_failing_sequence_without_raising(tmp_path):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "batch_host_gpu.py"
    spec = importlib.util.spec_from_file_location("batch_host_gpu", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.run_host_sequence(str(tmp_path / "no-checkout"), str(tmp_path / "none.yaml"), str(tmp_path), str(tmp_path),
                                1.65)
    assert res["status"] == "failed" and res["error"]
    with pytest.raises(SystemExit):
        mod.main(["seq07", "--vggt-long", "x", "--config", "y", "--out", str(tmp_path)])   # not NAME=IMAGE_DIR
