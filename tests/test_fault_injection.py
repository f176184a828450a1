"""Fault injection on the loops: the in-tree VGGT-Long loop and ``realign``.

Faults: a chunk whose prediction is all NaN, a chunk file deleted while the run is going,
a plugin that raises, TTA whose loss explodes.  For each: what the host does (the in-tree
loop mimics VGGT-Long, which crashes where VGGT-Long crashes), and that ``realign`` (ours)
completes with one finite pose per frame and reports what it skipped.

Every run here is 70 frames in 5 chunks of 20 (overlap 5) at 12 x 40 px, or, for TTA,
14 frames in 3 chunks of 6 (overlap 2) of the tiny VGGT; the assertions print
"N finite poses for N frames".
"""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest

from chunk_adapters import hookimpl
from chunk_adapters.hosts.registry import attach, detach
from chunk_adapters.io.chunk_io import ChunkFileError, chunk_path
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.model import SimConfig, SimulatedModel, frame_number
from vggt_align.cli import main
from vggt_align.evaluation import evaluate_trajectory
from vggt_align.realign import realign

N_FRAMES, CHUNK, OVERLAP = 70, 20, 5          # chunks (0,20) (15,35) (30,50) (45,65) (60,70)
N_CHUNKS, N_PAIRS = 5, 4
SIM = SimConfig(height=12, width=40)


def assert_one_finite_pose_per_frame(poses: np.ndarray, n: int = N_FRAMES) -> None:
    finite = int(np.isfinite(poses).all(axis=(1, 2)).sum())
    assert poses.shape == (n, 4, 4) and finite == n, f"{finite} finite poses for {n} frames"
    R = poses[:, :3, :3]
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-6)


class NaNChunkModel:
    """The simulated VGGT, except that chunk ``bad`` comes back with NaN points, confidences
    and depth (its camera head still gives finite poses, as when a dense head overflows)."""

    def __init__(self, model: SimulatedModel, bad_first_frame: int):
        self.inner = model
        self.bad = bad_first_frame
        self.model = None
        self.calls = 0

    def infer_chunk(self, paths):
        self.calls += 1
        d = self.inner.infer_chunk(paths)
        if frame_number(paths[0]) == self.bad:
            for key in ("world_points", "world_points_conf", "depth", "depth_conf"):
                d[key] = np.full_like(d[key], np.nan)
        return d


def make_loop(tmp_path, gt, name, model=None, **kw):
    model = model if model is not None else SimulatedModel(gt[:N_FRAMES], SIM)
    inner = model.inner if isinstance(model, NaNChunkModel) else model
    return VGGT_Long(None, tmp_path / name, default_config(CHUNK, OVERLAP), model=model,
                     img_list=inner.image_paths(), **kw)


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory, kitti07_gt):
    """A clean in-tree run: its chunk folder (the cache realign reads) and its poses."""
    root = tmp_path_factory.mktemp("clean")
    p = make_loop(root, kitti07_gt, "run")
    p.run()
    return root / "run" / "_tmp_results_unaligned", p.camera_poses()


@pytest.fixture(scope="module")
def nan_run(tmp_path_factory, kitti07_gt):
    """An in-tree run whose chunk 2 (frames 30..49) is all NaN: the loop raises as VGGT-Long
    does, but only after every chunk was inferred and cached."""
    root = tmp_path_factory.mktemp("nan")
    model = NaNChunkModel(SimulatedModel(kitti07_gt[:N_FRAMES], SIM), bad_first_frame=30)
    p = make_loop(root, kitti07_gt, "run", model=model)
    with pytest.raises(ValueError, match=r"aligning chunk 2 to chunk 1 failed: No matching point pairs were found!"):
        p.run()
    return root / "run" / "_tmp_results_unaligned", model


# ----------------------------------------------------------------------------- all-NaN chunk
def test_all_nan_chunk_host_loop_crashes_like_vggt_long_but_caches_every_chunk(nan_run):
    """The host behaviour, documented: VGGT-Long's IRLS raises 'No matching point pairs were
    found!' for a pair without a usable pixel.  The in-tree loop does the same (naming the
    pair), but it saved the NaN chunk with a warning instead of stopping inference, so all
    5 chunks were inferred and cached and nothing of the GPU work is lost."""
    chunk_dir, model = nan_run
    assert model.calls == N_CHUNKS
    assert sorted(p.name for p in chunk_dir.glob("chunk_*.npy")) == [f"chunk_{i}.npy" for i in range(N_CHUNKS)]


def test_all_nan_chunk_realign_completes_on_camera_poses(nan_run, clean_run, tmp_path, capsys):
    """realign on that cache: pairs 1 and 2 (the NaN chunk's) fall back to the camera-pose
    alignment, everything is reported, and there are 70 finite poses for 70 frames."""
    chunk_dir, _ = nan_run
    out = tmp_path / "out"
    assert main(["-q", "realign", str(chunk_dir), "--overlap", str(OVERLAP), "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "host alignment 2 of 4 pairs: pair 1 (camera poses), pair 2 (camera poses)" in stdout
    diag = json.loads((out / "diagnostics.json").read_text())
    assert [f["pair"] for f in diag["host_fallbacks"]] == [1, 2]
    assert all(f["method"] == "camera poses" and "No matching point pairs" in f["reason"]
               for f in diag["host_fallbacks"])
    assert [p["host_method"] for p in diag["pairs"]] == ["irls", "camera poses", "camera poses", "irls"]
    poses = np.loadtxt(out / "camera_poses.txt").reshape(-1, 4, 4)
    assert_one_finite_pose_per_frame(poses)
    # the fallback is a sensible alignment, not just a finite one
    gt = np.loadtxt(out / "poses_kitti.txt")  # noqa: F841 - the file parses
    from chunk_adapters.sim.model import load_trajectory
    truth = load_trajectory(max_frames=N_FRAMES)
    ate_fb = evaluate_trajectory(truth, poses)["ate_rmse"]
    ate_clean = evaluate_trajectory(truth, clean_run[1])["ate_rmse"]
    assert ate_fb < 3.0 * ate_clean + 0.5, (ate_fb, ate_clean)


def test_all_nan_chunk_realign_with_sgia_reports_the_skipped_pairs(nan_run, tmp_path):
    """With SGIA the NaN chunk cannot be read for the hook (100 % NaN): both of its pairs keep
    the host's (fallback) transform, counted in hook_stats and marked in the pair records; the
    global solve cannot read that chunk either, so it keeps the host's transforms (counted once)."""
    chunk_dir, _ = nan_run
    res = realign(chunk_dir, tmp_path / "sgia", overlap=OVERLAP, sgia=True)
    assert_one_finite_pose_per_frame(res.poses)
    assert res.stats["fallbacks"] == {"post_irls_alignment": 2, "post_sequential_alignment": 1}
    assert [e["index"] for e in res.stats["events"]] == [1, 2, None]
    assert all("world_points: 100.0% of values are NaN/inf" in e["reason"] for e in res.stats["events"])
    by_pair = {p["pair"]: p for p in res.pairs}
    for k in (1, 2):
        assert by_pair[k]["source"] == "fallback"
        assert [e["hook"] for e in by_pair[k]["events"]] == ["post_irls_alignment"]
        assert "100.0% of values are NaN/inf" in by_pair[k]["events"][0]["reason"]
        assert by_pair[k]["s_final"] == by_pair[k]["s_host"]
    assert by_pair[0]["events"] == by_pair[3]["events"] == []


def test_all_nan_chunk_in_tree_loop_with_align_fallback_completes(tmp_path, kitti07_gt, caplog):
    """The same fault with ``align_fallback=True`` (what realign uses): the loop itself
    completes, logs each fallback pair and lists them in ``align_fallbacks``."""
    model = NaNChunkModel(SimulatedModel(kitti07_gt[:N_FRAMES], SIM), bad_first_frame=30)
    p = make_loop(tmp_path, kitti07_gt, "fb", model=model, align_fallback=True)
    with caplog.at_level(logging.WARNING):
        p.run()
    assert_one_finite_pose_per_frame(p.camera_poses())
    assert [(f["pair"], f["method"]) for f in p.align_fallbacks] == [(1, "camera poses"), (2, "camera poses")]
    assert "chunk 2: the model returned 100.0% NaN/inf world_points" in caplog.text
    assert "pair 1 (chunk 2 -> chunk 1): host alignment failed" in caplog.text
    assert np.isfinite(np.loadtxt(tmp_path / "fb" / "camera_poses.txt")).all()


# ----------------------------------------------------------------------------- deleted chunk file
class DeleteChunkFile:
    """A plugin that, just before chunk ``when`` is processed, deletes chunk ``victim``'s file
    (a clean-up job, a full disk, a user: anything outside the loop)."""

    def __init__(self, folder, victim: int, when: int):
        self.folder, self.victim, self.when = folder, victim, when
        self.deleted = False

    @hookimpl
    def pre_chunk_inference(self, pipeline, chunk_index, frame_indices, images, model):
        if chunk_index == self.when:
            chunk_path(self.folder, self.victim).unlink()
            self.deleted = True


def test_chunk_file_deleted_mid_run_host_loop_raises_naming_the_file(tmp_path, kitti07_gt):
    """Host behaviour: VGGT-Long reloads the chunk files for the alignment and crashes on a
    missing one; the in-tree loop raises ChunkFileError naming the pair and the file."""
    p = make_loop(tmp_path, kitti07_gt, "host")
    deleter = DeleteChunkFile(p.result_unaligned_dir, victim=1, when=3)
    attach(p, deleter)
    try:
        with pytest.raises(ChunkFileError, match=r"aligning chunk 1 to chunk 0 failed: chunk file not found: .*chunk_1\.npy"):
            p.run()
    finally:
        detach(p, deleter)
    assert deleter.deleted


def test_chunk_file_deleted_mid_run_loop_with_fallback_uses_the_poses_in_memory(tmp_path, kitti07_gt):
    """With ``align_fallback`` the two pairs of the lost chunk are aligned on the camera poses
    the loop keeps in memory: 70 finite poses for 70 frames."""
    p = make_loop(tmp_path, kitti07_gt, "fb", align_fallback=True)
    deleter = DeleteChunkFile(p.result_unaligned_dir, victim=1, when=3)
    attach(p, deleter)
    try:
        p.run()
    finally:
        detach(p, deleter)
    assert_one_finite_pose_per_frame(p.camera_poses())
    assert [f["pair"] for f in p.align_fallbacks] == [0, 1]
    assert all("chunk file not found" in f["reason"] and "chunk_1.npy" in f["reason"] for f in p.align_fallbacks)


def test_chunk_file_deleted_during_realign_completes_and_reports(clean_run, tmp_path):
    """realign (with SGIA) while chunk_2.npy disappears after it was read.  Chunks kept in
    memory (the default for a folder under the memory budget): nothing changes.  Chunks
    re-read per pair (``max_cache_bytes=0``, a folder over the budget): pairs 1 and 2 fall
    back to the camera poses, SGIA's two hook calls fall back, all reported."""
    chunk_dir = tmp_path / "cache"
    shutil.copytree(clean_run[0], chunk_dir)
    ref = realign(chunk_dir, tmp_path / "ref", overlap=OVERLAP, sgia=True)
    deleter = DeleteChunkFile(chunk_dir, victim=2, when=4)
    kept = realign(chunk_dir, tmp_path / "kept", overlap=OVERLAP, sgia=True, plugins=[deleter])
    assert deleter.deleted and kept.host_fallbacks == [] and np.array_equal(kept.poses, ref.poses)
    shutil.copytree(clean_run[0], chunk_dir, dirs_exist_ok=True)
    deleter = DeleteChunkFile(chunk_dir, victim=2, when=4)
    res = realign(chunk_dir, tmp_path / "out", overlap=OVERLAP, sgia=True, plugins=[deleter], max_cache_bytes=0)
    assert deleter.deleted
    assert_one_finite_pose_per_frame(res.poses)
    assert [(f["pair"], f["method"]) for f in res.host_fallbacks] == [(1, "camera poses"), (2, "camera poses")]
    assert res.stats["fallbacks"].get("post_irls_alignment") == 2
    assert all("chunk file not found" in e["reason"] for e in res.stats["events"])
    diag = json.loads((tmp_path / "out" / "diagnostics.json").read_text())
    assert [f["pair"] for f in diag["host_fallbacks"]] == [1, 2]
    assert diag["hook_stats"]["fallbacks"] == {"post_irls_alignment": 2, "post_sequential_alignment": 1}


# ----------------------------------------------------------------------------- raising plugin
class Raiser:
    """Raises in every hook it implements."""

    @hookimpl
    def pre_chunk_inference(self, pipeline, chunk_index, frame_indices, images, model):
        raise RuntimeError(f"boom before chunk {chunk_index}")

    @hookimpl
    def post_irls_alignment(self, pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):
        raise ZeroDivisionError(f"boom at pair {pair_index}")

    @hookimpl
    def post_sequential_alignment(self, pipeline, alignments, chunk_store):
        raise MemoryError("boom after the pairs")


def test_raising_plugin_does_not_change_sgia_or_the_trajectory(clean_run, tmp_path, monkeypatch, capsys):
    """A plugin that raises in all three hooks: every failure is counted and named, the
    poses are bit-identical to a run without it (with SGIA: SGIA's answers are kept; SGIA
    answers every pair first, so the raiser's post_irls_alignment is never asked, as
    firstresult says), and the CLI prints the counts at the end."""
    chunk_dir = clean_run[0]
    seq = {"mode": "sequential"}  # SGIA answers every pair itself only in the pairwise mode
    ref = realign(chunk_dir, tmp_path / "ref", overlap=OVERLAP, sgia=True, sgia_options=seq)
    res = realign(chunk_dir, tmp_path / "raise", overlap=OVERLAP, sgia=True, plugins=[Raiser()], sgia_options=seq)
    assert_one_finite_pose_per_frame(res.poses)
    assert np.array_equal(res.poses, ref.poses)
    assert [p["s_final"] for p in res.pairs] == [p["s_final"] for p in ref.pairs]
    assert res.stats["fallbacks"] == {"pre_chunk_inference": N_CHUNKS, "post_sequential_alignment": 1}
    assert all(e["plugin"].startswith("Raiser@") for e in res.stats["events"])

    host = realign(chunk_dir, tmp_path / "host", overlap=OVERLAP)
    res = realign(chunk_dir, tmp_path / "host_raise", overlap=OVERLAP, plugins=[Raiser()])
    assert np.array_equal(res.poses, host.poses)
    assert res.stats["fallbacks"] == {"pre_chunk_inference": N_CHUNKS, "post_irls_alignment": N_PAIRS,
                                      "post_sequential_alignment": 1}
    assert {e["reason"].split(":")[0] for e in res.stats["events"]} == {"RuntimeError", "ZeroDivisionError",
                                                                        "MemoryError"}
    assert [[e["reason"] for e in p["events"]] for p in res.pairs] == [[f"ZeroDivisionError: boom at pair {i}"]
                                                                       for i in range(N_PAIRS)]

    import vggt_align.realign as realign_mod
    monkeypatch.setattr(realign_mod, "realign", lambda *a, **k: realign(*a, **k, plugins=[Raiser()]))
    out = tmp_path / "cli"
    assert main(["-q", "realign", str(chunk_dir), "--overlap", str(OVERLAP), "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert ("fallbacks: hooks 10 (post_irls_alignment: 4 of 4 calls, post_sequential_alignment: 1 of 1 calls, "
            "pre_chunk_inference: 5 of 5 calls); host alignment 0 of 4 pairs") in stdout
    diag = json.loads((out / "diagnostics.json").read_text())
    assert diag["hook_stats"]["fallbacks"] == res.stats["fallbacks"]


def test_raising_plugin_on_the_in_tree_loop_logs_a_summary_at_the_end(tmp_path, kitti07_gt, caplog):
    p = make_loop(tmp_path, kitti07_gt, "loop")
    plugin = Raiser()
    att = attach(p, plugin)
    try:
        with caplog.at_level(logging.WARNING):
            p.run()
    finally:
        detach(p, plugin)
    assert_one_finite_pose_per_frame(p.camera_poses())
    assert att.ledger.total_fallbacks == N_CHUNKS + N_PAIRS + 1
    assert "VGGT-Long run: 10 hook fallbacks to the host's result" in caplog.text
    assert "post_irls_alignment failed at index 2 in plugin" in caplog.text
