"""realign knows its input: the overlap read from the cache, mixed runs refused, bad pose
files named.  Each case through the command line (a subprocess) and the Python API."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from chunk_adapters.io.chunk_io import ChunkFileError
from chunk_adapters.io.chunk_run import OverlapMismatchError, scan_chunk_run
from chunk_adapters.io.pose_io import PoseFileError, read_poses
from vggt_align import evaluation
from vggt_align.cli import main
from vggt_align.realign import realign

SIM = ["--max-frames", "130", "--chunk-size", "30", "--overlap", "10", "--height", "16", "--width", "52"]
CLI = [sys.executable, "-m", "vggt_align.cli"]


def cli(*args: str) -> subprocess.CompletedProcess:
    """``vggt-align ARGS`` in a fresh process (exit code, stdout, stderr)."""
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=120, env=env)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """130 frames, chunk 30, overlap 10: six chunk files of 16x52 point maps."""
    d = tmp_path_factory.mktemp("sim") / "chunks"
    assert main(["-q", "simulate", "--out", str(d), *SIM]) == 0
    return d


@pytest.fixture(scope="module")
def other_run(tmp_path_factory):
    """Another run of the same sequence and chunking: 15x48 point maps."""
    d = tmp_path_factory.mktemp("sim2") / "chunks"
    sim = [a if a not in ("16", "52") else {"16": "15", "52": "48"}[a] for a in SIM]
    assert main(["-q", "simulate", "--out", str(d), *sim]) == 0
    return d


def copy_cache(src, dst, edit=None, index=None, replace_with=None):
    """Copy the chunk files of ``src`` to ``dst``; ``edit(dict)`` chunk ``index`` (or every
    chunk when ``index`` is None); or take chunk ``index`` from ``replace_with``."""
    dst.mkdir(parents=True)
    for p in sorted(src.glob("chunk_*.npy")):
        i = int(p.stem.split("_")[1])
        if replace_with is not None and i == index:
            (dst / p.name).write_bytes((replace_with / p.name).read_bytes())
            continue
        d = np.load(p, allow_pickle=True).item()
        if edit is not None and (index is None or i == index):
            edit(d)
        np.save(dst / p.name, d, allow_pickle=True)
    return dst


# ----------------------------------------------------------------------------- row 1: the overlap
def test_overlap_is_read_from_the_cached_images(cache, tmp_path):
    run = scan_chunk_run(cache)
    assert (run.overlap, run.overlap_source, run.chunk_size, run.n_frames) == (10, "images", 30, 130)
    res = realign(cache, tmp_path / "inferred")
    given = realign(cache, tmp_path / "given", overlap=10)
    assert res.overlap == 10 and res.overlap_source == "images"
    assert np.array_equal(res.poses, given.poses)
    diag = json.loads((tmp_path / "inferred" / "diagnostics.json").read_text())
    assert (diag["overlap"], diag["overlap_source"], diag["n_chunks"]) == (10, "images", 6)


def test_a_wrong_overlap_is_refused_with_both_numbers(cache, tmp_path):
    with pytest.raises(OverlapMismatchError) as e:
        realign(cache, tmp_path / "o", overlap=8)
    assert "--overlap 8 does not match" in str(e.value) and "overlap 10" in str(e.value)
    assert not (tmp_path / "o").exists()
    r = cli("realign", str(cache), "--overlap", "8", "--out", str(tmp_path / "o2"))
    assert r.returncode == 2, r.stderr
    assert "--overlap 8 does not match the cache" in r.stderr and "drop --overlap or pass 10" in r.stderr
    assert not (tmp_path / "o2").exists()
    # without --overlap the CLI says where the overlap came from
    r = cli("-q", "realign", str(cache), "--out", str(tmp_path / "o3"))
    assert r.returncode == 0, r.stderr
    assert "overlap 10, read from the cached images" in r.stdout
    assert len((tmp_path / "o3" / "camera_poses.txt").read_text().splitlines()) == 130


def test_without_images_the_given_overlap_is_used_and_said(cache, tmp_path, caplog):
    bare = copy_cache(cache, tmp_path / "bare", edit=lambda d: d.pop("images"))
    with pytest.raises(ValueError, match=r"cannot infer the overlap .* hold no 'images'\); give it with --overlap"):
        realign(bare, tmp_path / "o")
    with caplog.at_level("WARNING"):
        res = realign(bare, tmp_path / "o", overlap=10)
    assert res.overlap_source == "given" and res.overlap == 10
    assert any("overlap not inferred" in r.getMessage() and "using the given overlap 10" in r.getMessage()
               for r in caplog.records)
    assert np.array_equal(res.poses, realign(cache, tmp_path / "ref").poses)
    r = cli("-q", "realign", str(bare), "--overlap", "10", "--out", str(tmp_path / "o2"))
    assert r.returncode == 0 and "overlap 10, as given (the cached images cannot tell)" in r.stdout


def test_images_that_never_repeat_fall_back_to_the_given_overlap(cache, tmp_path):
    """Another model's cache: images normalised per chunk, so no frame repeats."""
    rng = np.random.default_rng(0)

    def per_chunk_noise(d):
        d["images"] = d["images"] + rng.uniform(0.01, 0.02, size=(1, 3, 1, 1)).astype(np.float32)
    d = copy_cache(cache, tmp_path / "norm", edit=per_chunk_noise)
    run = scan_chunk_run(d, overlap=10)
    assert run.overlap_source == "given" and "repeats a frame" in run.overlap_note


def test_one_chunk_whose_images_do_not_continue_is_named(cache, tmp_path):
    def shift(d):
        d["images"] = d["images"] + np.float32(0.05)
    d = copy_cache(cache, tmp_path / "mixed", edit=shift, index=3)
    with pytest.raises(ChunkFileError) as e:
        scan_chunk_run(d, overlap=10)
    msg = str(e.value)
    assert "chunk_3.npy: its first frames repeat no frame of chunk_2.npy" in msg and "mixes runs" in msg


# ----------------------------------------------------------------------------- row 2: mixed runs
def test_a_chunk_of_another_run_is_named_with_both_shapes(cache, other_run, tmp_path):
    d = copy_cache(cache, tmp_path / "mixed", index=5, replace_with=other_run)
    with pytest.raises(ChunkFileError) as e:
        realign(d, tmp_path / "o", overlap=10)
    msg = str(e.value)
    assert f"chunk file {d / 'chunk_5.npy'}: point maps are 15x48 pixels, but chunk_0.npy has 16x52" in msg
    r = cli("realign", str(d), "--out", str(tmp_path / "o2"))
    assert r.returncode == 2 and "chunk_5.npy: point maps are 15x48 pixels, but chunk_0.npy has 16x52" in r.stderr
    assert not (tmp_path / "o").exists() and not (tmp_path / "o2").exists()


@pytest.mark.parametrize("edit,text", [
    (lambda d: d["intrinsic"].__setitem__((slice(None), 0, 0), d["intrinsic"][:, 0, 0] * 2.0),
     "chunk_2.npy: focal length fx"),
    (lambda d: d["intrinsic"].__setitem__((slice(None), 0, 2), d["intrinsic"][:, 0, 2] + 10.0),
     "chunk_2.npy: principal point"),
    (lambda d: d.__setitem__("intrinsic", None), "chunk_2.npy: chunk_0.npy has intrinsics and chunk_2.npy has none"),
    (lambda d: d.__setitem__("world_points_conf", d["world_points_conf"] / np.float32(40.0)),
     "chunk_2.npy: confidences have median"),
])
def test_intrinsics_and_confidence_scale_must_agree(cache, tmp_path, edit, text):
    d = copy_cache(cache, tmp_path / "mixed", edit=edit, index=2)
    with pytest.raises(ChunkFileError) as e:
        scan_chunk_run(d)
    assert text in str(e.value) and "mixes runs" in str(e.value)


def test_chunks_of_one_run_pass_the_checks_with_their_own_variation(cache, tmp_path):
    """A real model's focal lengths vary a little from chunk to chunk: 10 % is one run."""
    def vary(d):
        d["intrinsic"][:, :2, :2] *= 1.1
        d["world_points_conf"] *= np.float32(1.5)
    d = copy_cache(cache, tmp_path / "vary", edit=vary, index=4)
    assert scan_chunk_run(d).overlap == 10


# ----------------------------------------------------------------------------- read once
def test_each_chunk_file_is_read_once(cache, tmp_path):
    seq = {"mode": "sequential"}
    res = realign(cache, tmp_path / "once", sgia=True, sgia_options=seq)
    assert res.chunk_reads == [1] * 6
    diag = json.loads((tmp_path / "once" / "diagnostics.json").read_text())
    assert diag["chunk_reads"] == [1] * 6 and diag["chunks_in_memory"] is True
    # above the memory budget: one scan, then one read per chunk for its pairs; same result
    low = realign(cache, tmp_path / "low", sgia=True, sgia_options=seq, max_cache_bytes=0)
    assert low.chunk_reads == [2] * 6
    assert np.array_equal(low.poses, res.poses)
    assert [p["s_final"] for p in low.pairs] == [p["s_final"] for p in res.pairs]


# ----------------------------------------------------------------------------- row 3: pose files
def test_eval_on_a_binary_file_names_it_and_the_expected_layout(cache, tmp_path):
    r = cli("eval", "--gt", str(cache / "chunk_0.npy"), "--est", str(cache / "gt_poses_kitti.txt"))
    assert r.returncode == 2
    assert f"error: ground truth: {cache / 'chunk_0.npy'}: not a text pose file (it holds a .npy array)" in r.stderr
    assert "12 numbers (KITTI" in r.stderr and "16 (VGGT-Long" in r.stderr
    assert "codec" not in r.stderr


def _kitti_lines(n=5):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = np.arange(n)
    return [" ".join(f"{v:.6f}" for v in t[:3].ravel()) for t in T]


@pytest.mark.parametrize("lines,text", [
    (lambda L: L[:2] + ["1 0 0 0 0 1 0 0 0 0 1"] + L[3:], ":3: 11 numbers on the line, expected 12 numbers a line "
                                                          "for the kitti layout"),
    (lambda L: L[:3] + [L[3].replace("3.000000", "nan")] + L[4:], ":4: NaN/inf in the pose"),
    (lambda L: L[:1] + [L[1].replace("1.000000", "one", 1)] + L[2:], ":2: not a number"),
    (lambda L: ["1 2 3 4 5"] + L, ":1: 5 numbers on the line; expected a text file with one pose a line: 12 numbers"),
    (lambda L: ["# header only"], ": no poses in file"),
])
def test_pose_file_errors_name_file_line_and_layout(tmp_path, lines, text):
    p = tmp_path / "est.txt"
    p.write_text("\n".join(lines(_kitti_lines())) + "\n")
    with pytest.raises(PoseFileError) as e:
        read_poses(p)
    assert str(e.value).startswith(str(p)) and text in str(e.value)
    with pytest.raises(PoseFileError, match=r"^ground truth: "):
        evaluation.evaluate_files(p, p)


def test_eval_cli_names_the_line_of_a_nan_pose(cache, tmp_path):
    L = _kitti_lines()
    L[2] = L[2].replace("2.000000", "nan")
    p = tmp_path / "est.txt"
    p.write_text("\n".join(L) + "\n")
    r = cli("eval", "--gt", str(p), "--est", str(p))
    assert r.returncode == 2 and f"{p}:3: NaN/inf in the pose" in r.stderr


def test_a_zero_tum_quaternion_names_the_line(tmp_path):
    p = tmp_path / "tum.txt"
    p.write_text("0 0 0 0 0 0 0 1\n1 0 0 1 0 0 0 0\n")
    with pytest.raises(PoseFileError, match=r"tum.txt:2: the quaternion \(qx qy qz qw\) is zero; expected 8 numbers"):
        read_poses(p)


def test_non_utf8_text_names_the_line(tmp_path):
    p = tmp_path / "latin.txt"
    p.write_bytes(("\n".join(_kitti_lines(3)) + "\n").encode() + b"1 0 0 0 \xe9\n")
    with pytest.raises(PoseFileError, match=r"latin.txt:4: not a text pose file \(byte 0xe9"):
        read_poses(p)
