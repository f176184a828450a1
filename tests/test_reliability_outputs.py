"""realign's outputs: bit-identical across runs, atomic, never written over its input.

One simulated cache (70 frames, 5 chunks of 20 with overlap 5, 16 x 52 px) is shared.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import tempfile
from pathlib import Path

import numpy as np
import pytest

from chunk_adapters.io import atomic
from chunk_adapters.io.atomic import atomic_save_npy, atomic_write_json, atomic_write_text
from chunk_adapters.sim.model import SimConfig
from chunk_adapters.sim.run import simulate_chunks
from vggt_align.cli import main
from vggt_align.realign import realign

OVERLAP = 5


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    d = tmp_path_factory.mktemp("cache") / "chunks"
    simulate_chunks(d, None, 20, OVERLAP, SimConfig(height=16, width=52, seed=3), max_frames=70)
    return d


def snapshot(folder: Path) -> dict:
    """name -> (sha256, size, mtime_ns, inode, mode) of every entry of ``folder``."""
    out = {}
    for p in sorted(folder.iterdir()):
        st = p.stat()
        out[p.name] = (hashlib.sha256(p.read_bytes()).hexdigest(), st.st_size, st.st_mtime_ns, st.st_ino,
                       st.st_mode)
    return out


def without_timing(obj):
    """The diagnostics without wall-clock fields (``seconds``, ``ms``, ``hook_ms``)."""
    if isinstance(obj, dict):
        return {k: without_timing(v) for k, v in obj.items() if k not in ("seconds", "ms", "hook_ms")}
    if isinstance(obj, list):
        return [without_timing(v) for v in obj]
    return obj


# ----------------------------------------------------------------------------- determinism
def test_realign_with_sgia_is_bit_identical_across_runs(cache, tmp_path):
    """Two realign runs with SGIA and the same seed (metric output on): camera_poses.txt,
    poses_kitti.txt and intrinsic.txt are byte-identical, the returned poses are equal
    bit for bit, and diagnostics.json differs only in its timing fields."""
    runs = [realign(cache, tmp_path / f"run{i}", overlap=OVERLAP, sgia=True, camera_height=1.65, seed=7)
            for i in range(2)]
    assert np.array_equal(runs[0].poses, runs[1].poses)
    assert runs[0].metric_scale == runs[1].metric_scale and runs[0].metric_scale is not None
    for name in ("camera_poses.txt", "poses_kitti.txt", "intrinsic.txt"):
        assert (tmp_path / "run0" / name).read_bytes() == (tmp_path / "run1" / name).read_bytes(), name
    d0, d1 = (json.loads((tmp_path / f"run{i}" / "diagnostics.json").read_text()) for i in range(2))
    assert without_timing(d0) == without_timing(d1)
    assert any(not str(p["source"]).startswith(("host", "fallback")) for p in d0["pairs"])  # SGIA acted


def test_realign_seed_reaches_sgia(cache, tmp_path):
    """The seed is not ignored: SGIA's RANSAC draws follow it (the scales differ slightly)."""
    a = realign(cache, tmp_path / "a", overlap=OVERLAP, sgia=True, seed=1)
    b = realign(cache, tmp_path / "b", overlap=OVERLAP, sgia=True, seed=2)
    assert [p["s_final"] for p in a.pairs] != [p["s_final"] for p in b.pairs]


# ----------------------------------------------------------------------------- input untouched
def test_realign_never_writes_into_the_chunk_folder(cache, tmp_path, monkeypatch):
    """Every write primitive is watched during realign (temp files, renames, deletions,
    np.save): none touches the chunk folder, whose files keep their bytes, inode, mtime and
    mode; the folder can even be read-only."""
    before = snapshot(cache)
    root = cache.resolve()
    touched: list[str] = []

    def watch(fn, *path_args):
        def wrapped(*args, **kwargs):
            for i in path_args:
                if i < len(args):
                    touched.append(str(Path(os.fspath(args[i])).resolve()))
            if "dir" in kwargs and kwargs["dir"] is not None:
                touched.append(str(Path(kwargs["dir"]).resolve()))
            return fn(*args, **kwargs)
        return wrapped

    monkeypatch.setattr(os, "replace", watch(os.replace, 0, 1))
    monkeypatch.setattr(os, "rename", watch(os.rename, 0, 1))
    monkeypatch.setattr(os, "unlink", watch(os.unlink, 0))
    monkeypatch.setattr(os, "remove", watch(os.remove, 0))
    monkeypatch.setattr(tempfile, "mkstemp", watch(tempfile.mkstemp))
    monkeypatch.setattr(tempfile, "mkdtemp", watch(tempfile.mkdtemp))
    mode = cache.stat().st_mode
    cache.chmod(0o555)
    try:
        res = realign(cache, tmp_path / "out", overlap=OVERLAP, sgia=True, camera_height=1.65)
    finally:
        cache.chmod(mode)
    assert touched and not [t for t in touched if t.startswith(str(root))]
    assert snapshot(cache) == before
    assert np.isfinite(res.poses).all() and res.poses.shape == (70, 4, 4)
    # realign's own scratch folder is gone
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["camera_poses.ply", "camera_poses.txt",
                                                                   "diagnostics.json", "intrinsic.txt", "pcd",
                                                                   "poses_kitti.txt", "seams.npz"]


def test_realign_refuses_output_folders_that_would_lose_data(cache, tmp_path, capsys):
    """--out may not be the chunk folder, nor a folder with a camera_poses.txt that realign
    did not write (the host's own result); a previous realign output is overwritten."""
    before = snapshot(cache)
    assert main(["realign", str(cache), "--overlap", "5", "--out", str(cache)]) == 2
    assert "is the chunk folder: realign never writes into its input" in capsys.readouterr().err
    host_dir = tmp_path / "host_run"
    host_dir.mkdir()
    (host_dir / "camera_poses.txt").write_text("the host's poses\n")
    assert main(["realign", str(cache), "--overlap", "5", "--out", str(host_dir)]) == 2
    assert "already holds a camera_poses.txt that realign did not write" in capsys.readouterr().err
    assert (host_dir / "camera_poses.txt").read_text() == "the host's poses\n"
    assert snapshot(cache) == before
    again = tmp_path / "again"
    assert main(["-q", "realign", str(cache), "--overlap", "5", "--out", str(again)]) == 0
    assert main(["-q", "realign", str(cache), "--overlap", "5", "--out", str(again), "--sgia"]) == 0
    assert json.loads((again / "diagnostics.json").read_text())["sgia"] is True


def test_simulate_never_overwrites_a_real_chunk_cache(cache, tmp_path, capsys):
    """``vggt-align simulate --out`` into a host's chunk folder is refused; re-simulating into
    an earlier simulation removes its stale chunks (70 -> 40 frames: 5 -> 2 chunk files)."""
    real = tmp_path / "real_cache"
    shutil.copytree(cache, real)
    (real / "sim_truth.json").unlink()              # now it looks like a host's cache
    before = snapshot(real)
    assert main(["simulate", "--out", str(real), "--max-frames", "40", "--chunk-size", "20", "--overlap", "5",
                 "--height", "8", "--width", "24"]) == 2
    assert "chunk files that are not a simulation" in capsys.readouterr().err
    assert snapshot(real) == before
    sim = tmp_path / "sim"
    shutil.copytree(cache, sim)
    assert main(["-q", "simulate", "--out", str(sim), "--max-frames", "40", "--chunk-size", "20", "--overlap", "5",
                 "--height", "8", "--width", "24"]) == 0
    assert sorted(p.name for p in sim.glob("chunk_*.npy")) == ["chunk_0.npy", "chunk_1.npy", "chunk_2.npy"]
    assert main(["-q", "realign", str(sim), "--overlap", "5", "--out", str(tmp_path / "o")]) == 0


# ----------------------------------------------------------------------------- atomic writes
def temp_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp") or p.name.startswith("."))


@pytest.mark.parametrize("where", ["os.replace", "writer", "fsync", "interrupt"])
def test_interrupted_atomic_write_leaves_the_old_file_and_no_temp_file(tmp_path, monkeypatch, where):
    """A failure at each stage of a write (half-way through the writer, at fsync, at the
    rename, a KeyboardInterrupt) leaves the old file byte-identical and no temp file."""
    target = tmp_path / "camera_poses.txt"
    atomic_write_text(target, "old\n")
    old = target.read_bytes()
    exc_type = KeyboardInterrupt if where == "interrupt" else OSError

    def boom(*a, **k):
        raise exc_type(f"injected at {where}")

    def half_then_boom(f):
        f.write("new, but only ha")
        boom()

    if where == "os.replace":
        monkeypatch.setattr(atomic.os, "replace", boom)
    elif where == "fsync":
        monkeypatch.setattr(atomic.os, "fsync", boom)
    if where in ("writer", "interrupt"):
        with pytest.raises(exc_type, match="injected"):
            atomic.atomic_write(target, half_then_boom, mode="w")
    else:
        with pytest.raises(exc_type, match="injected"):
            atomic_write_text(target, "new\n" * 1000)
    assert target.read_bytes() == old
    assert temp_files(tmp_path) == []


def test_interrupted_realign_leaves_each_output_old_or_new(cache, tmp_path, monkeypatch):
    """realign killed while writing its outputs (the rename of poses_kitti.txt fails): the
    files already renamed are new, the others old and intact; no temp file and no scratch
    folder is left; a rerun then succeeds."""
    out = tmp_path / "out"
    realign(cache, out, overlap=OVERLAP)
    old = {n: (out / n).read_bytes() for n in ("camera_poses.txt", "poses_kitti.txt", "diagnostics.json")}
    real_replace = os.replace

    def failing_replace(src, dst, *a, **k):
        if Path(dst).name == "poses_kitti.txt":
            raise KeyboardInterrupt("killed while writing poses_kitti.txt")
        return real_replace(src, dst, *a, **k)

    monkeypatch.setattr(atomic.os, "replace", failing_replace)
    with pytest.raises(KeyboardInterrupt):
        realign(cache, out, overlap=OVERLAP, sgia=True)
    new_poses = (out / "camera_poses.txt").read_bytes()
    assert new_poses != old["camera_poses.txt"]                  # renamed before the kill: the new file
    np.loadtxt(out / "camera_poses.txt")                          # ... and complete
    assert (out / "poses_kitti.txt").read_bytes() == old["poses_kitti.txt"]
    assert (out / "diagnostics.json").read_bytes() == old["diagnostics.json"]
    assert temp_files(out) == []
    monkeypatch.setattr(atomic.os, "replace", real_replace)
    realign(cache, out, overlap=OVERLAP, sgia=True)
    assert json.loads((out / "diagnostics.json").read_text())["sgia"] is True


def test_atomic_writes_keep_normal_permissions(tmp_path):
    """A new output is 0o666 & ~umask (not mkstemp's owner-only 0o600); a replaced file keeps
    its mode."""
    umask = os.umask(0o022)
    try:
        p = atomic_write_json(tmp_path / "d.json", {"a": 1})
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
        p.chmod(0o640)
        atomic_write_json(p, {"a": 2})
        assert stat.S_IMODE(p.stat().st_mode) == 0o640 and json.loads(p.read_text()) == {"a": 2}
        q = atomic_save_npy(tmp_path / "chunk_0.npy", {"x": np.zeros(3)})
        assert stat.S_IMODE(q.stat().st_mode) == 0o644
    finally:
        os.umask(umask)


def test_json_outputs_refuse_nan(tmp_path):
    """diagnostics are strict JSON: a NaN would raise before anything is written."""
    with pytest.raises(ValueError):
        atomic_write_json(tmp_path / "d.json", {"s": float("nan")})
    assert not (tmp_path / "d.json").exists() and temp_files(tmp_path) == []
