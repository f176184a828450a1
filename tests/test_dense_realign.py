"""realign writes the host's point clouds: VGGT-Long's files (matching the real host's own output),
SwiftVGGT's ``points_3d.ply`` (matching its ``align_chunks`` rule), seeded, one chunk at a time,
without reading a chunk file again; and the seams in diagnostics.json."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from chunk_adapters.io.chunk_run import scan_chunk_run
from chunk_adapters.sim.model import SimConfig
from chunk_adapters.sim.run import simulate_chunks
from vggt_align.cli import main
from vggt_align.dense.ply import VERTEX_DTYPE, write_ply_stream
from vggt_align.dense.vggt_long_points import vggt_long_file_chunks, vggt_long_merge_order
from vggt_align.realign import realign

REF = Path(__file__).resolve().parents[2] / "shared" / "data" / "host_reference" / "vggt_long_kitti04"
PATH_LENGTH = 19.5     # chunk units, the reference trajectory (README there)


def read_ply(path: Path) -> tuple[bytes, np.ndarray]:
    """(header, records) of a binary PLY in VGGT-Long's vertex layout."""
    b = Path(path).read_bytes()
    i = b.index(b"end_header\n") + len(b"end_header\n")
    return b[:i], np.frombuffer(b[i:], dtype=VERTEX_DTYPE)


def xyz(rec: np.ndarray) -> np.ndarray:
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)


@pytest.fixture(scope="module")
def ref():
    if not (REF / "pcd_numpy_ratio1" / "combined_pcd.ply").is_file():
        pytest.skip(f"VGGT-Long's reference point cloud not found at {REF}")
    return REF


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """5 simulated chunks (28x91 px, 40 frames, overlap 20) of the shipped KITTI 07."""
    d = tmp_path_factory.mktemp("dense_sim") / "chunks"
    simulate_chunks(d, None, 40, 20, SimConfig(height=28, width=91, seed=2), max_frames=120)
    return d


def test_combined_cloud_matches_vggt_long_own_file(ref, tmp_path):
    """The must-show: same count, every point within 1e-4 of the trajectory length, equal colours, same order."""
    out = tmp_path / "O"
    code = main(["-q", "realign", str(ref / "chunks"), "--out", str(out), "--no-sgia", "--align-method", "numpy",
                 "--pcd-sample-ratio", "1.0"])
    assert code == 0
    h_ref, a = read_ply(ref / "pcd_numpy_ratio1" / "combined_pcd.ply")
    h_out, b = read_ply(out / "pcd" / "combined_pcd.ply")
    assert h_out == h_ref and len(a) == len(b) == 478_251
    assert np.abs(xyz(a) - xyz(b)).max() <= 1e-4 * PATH_LENGTH
    for c in ("red", "green", "blue"):
        assert np.array_equal(a[c], b[c])
    import trimesh
    cams, cams_ref = trimesh.load(out / "camera_poses.ply"), trimesh.load(ref / "pcd_numpy_ratio1" / "camera_poses.ply")
    assert np.abs(np.asarray(cams.vertices) - np.asarray(cams_ref.vertices)).max() <= 1e-4 * PATH_LENGTH
    assert (np.asarray(cams.colors)[:, :3] == [255, 0, 0]).all()
    diag = json.loads((out / "diagnostics.json").read_text())
    assert diag["pcd"]["points"] == 478_251 and diag["pcd"]["file_chunks"] == [0, 0, 1, 2, 3, 4, 5]
    assert diag["chunk_reads"] == [1] * 7                       # no chunk file read again for the clouds
    per_chunk = [int(trimesh.load(out / "pcd" / f"{i}_pcd.ply").vertices.shape[0]) for i in range(7)]
    assert per_chunk == diag["pcd"]["points_per_file"] and sum(per_chunk) == 478_251
    # the per-chunk files have the host's layout: merge_ply_files' byte concatenation is the combined file
    bodies = [read_ply(out / "pcd" / f"{i}_pcd.ply") for i in vggt_long_merge_order(7)]
    assert all(h.startswith(h_ref.split(b"element vertex")[0]) for h, _ in bodies)
    assert b"".join(r.tobytes() for _, r in bodies) == b.tobytes()


def test_vggt_long_file_layout_and_merge_order():
    assert vggt_long_file_chunks(7) == [0, 0, 1, 2, 3, 4, 5]          # its pair loop: chunk 0 twice, no last chunk
    assert vggt_long_file_chunks(1) == [] and vggt_long_file_chunks(3, every_chunk=True) == [0, 1, 2]
    # sorted(glob('*_pcd.ply')): '10_pcd.ply' < '1_pcd.ply' because '0' < '_'
    assert vggt_long_merge_order(12) == [0, 10, 11, 1, 2, 3, 4, 5, 6, 7, 8, 9]
    assert vggt_long_merge_order(7) == list(range(7))


def test_sampling_is_seeded_and_takes_the_host_fraction(small_run, tmp_path):
    a = realign(small_run, tmp_path / "a", seed=3, pcd_every_chunk=True)
    b = realign(small_run, tmp_path / "b", seed=3, pcd_every_chunk=True)
    c = realign(small_run, tmp_path / "c", seed=4, pcd_every_chunk=True)
    full = realign(small_run, tmp_path / "f", pcd_sample_ratio=1.0, pcd_every_chunk=True)
    ca, cb, cc = (read_ply(r.out_dir / "pcd" / "combined_pcd.ply")[1] for r in (a, b, c))
    assert ca.tobytes() == cb.tobytes() and ca.tobytes() != cc.tobytes()
    n_full = full.dense["pcd"]["points_per_file"]
    assert a.dense["pcd"]["points_per_file"] == [int(n * 0.015) for n in n_full]
    # the sample is a subset of the full cloud
    pts_full, pts_a = xyz(read_ply(full.out_dir / "pcd" / "combined_pcd.ply")[1]), xyz(ca)
    from scipy.spatial import cKDTree
    assert cKDTree(pts_full).query(pts_a)[0].max() < 1e-6


def test_colours_come_from_the_cached_images(small_run, tmp_path):
    from chunk_adapters.io.chunk_io import load_chunk_file
    r = realign(small_run, tmp_path / "o", pcd_sample_ratio=1.0, pcd_every_chunk=True)
    d = load_chunk_file(small_run / "chunk_0.npy")
    conf = d["world_points_conf"].reshape(-1)
    keep = (conf >= np.mean(conf) * 0.75) & (conf > 1e-5)
    expect = (np.moveaxis(d["images"], 1, -1).reshape(-1, 3)[keep] * 255).astype(np.uint8)
    import trimesh
    got = np.asarray(trimesh.load(r.out_dir / "pcd" / "0_pcd.ply").colors)[:, :3]
    assert np.array_equal(got, expect)
    assert np.allclose(np.asarray(trimesh.load(r.out_dir / "pcd" / "0_pcd.ply").vertices),
                       d["world_points"].reshape(-1, 3)[keep], atol=1e-6)


def test_no_pcd_and_reads_above_the_memory_budget(small_run, tmp_path):
    r = realign(small_run, tmp_path / "n", pcd=False)
    assert not (tmp_path / "n" / "pcd").exists() and r.dense["pcd"] is None
    assert r.dense["seams"]["median"] is not None                         # seams are measured all the same
    low = realign(small_run, tmp_path / "low", max_cache_bytes=0)
    assert low.chunk_reads == [2] * 5                                    # scan + pairs: nothing more for the clouds
    kept = realign(small_run, tmp_path / "kept")
    assert kept.chunk_reads == [1] * 5
    assert (tmp_path / "low" / "pcd" / "combined_pcd.ply").read_bytes() == \
        (tmp_path / "kept" / "pcd" / "combined_pcd.ply").read_bytes()


def test_metric_output_scales_points_and_poses_alike(small_run, tmp_path):
    r = realign(small_run, tmp_path / "m", sgia=True, camera_height=1.65, pcd_sample_ratio=1.0, pcd_every_chunk=True)
    assert r.dense["pcd"]["unit"] == "m" and r.dense["seams"]["unit"] == "m"
    pts = xyz(read_ply(r.out_dir / "pcd" / "combined_pcd.ply")[1])
    from scipy.spatial import cKDTree
    d, _ = cKDTree(r.poses[:, :3, 3]).query(pts)
    assert np.median(d) < 40.0 and np.median(d) > 1.0                    # metres from the cameras, not chunk units


def test_single_chunk_follows_the_host(tmp_path):
    d = tmp_path / "one"
    simulate_chunks(d, None, 30, 10, SimConfig(height=21, width=70), max_frames=30)
    host = realign(d, tmp_path / "h")
    assert host.dense["pcd"]["points"] == 0 and not (tmp_path / "h" / "pcd" / "combined_pcd.ply").exists()
    every = realign(d, tmp_path / "e", pcd_every_chunk=True)
    assert every.dense["pcd"]["points"] > 0 and (tmp_path / "e" / "pcd" / "0_pcd.ply").is_file()


def test_stream_writer_refuses_a_wrong_count_and_leaves_no_file(tmp_path):
    blocks = [(np.zeros((3, 3)), np.zeros((3, 3), np.uint8))]
    with pytest.raises(ValueError, match="the blocks hold 3 vertices, the header says 4"):
        write_ply_stream(tmp_path / "c.ply", 4, iter(blocks))
    assert list(tmp_path.iterdir()) == []


def swift_align_chunks_reference(pipeline, sim3_list, images, conf_coef=0.75):
    """SwiftVGGT's ``align_chunks`` (swiftvggt.py) with sampling_ratio 1 (no reservoir draw)."""
    frame_points, frame_confs = {}, {}
    for idx, ((start, end), data) in enumerate(pipeline.temporal_chunk_list):
        pts = data["points_3d"]
        if idx != 0:
            s, R, t = sim3_list[idx - 1]
            pts = s * np.matmul(R, pts[..., None])[..., 0] + t
        for lf in range(pts.shape[0]):
            frame_points.setdefault(start + lf, []).append(pts[lf])
            frame_confs.setdefault(start + lf, []).append(data["depth_conf"][lf])
    P, C = [], []
    for f in sorted(frame_points):
        pa = np.stack(frame_points[f]).mean(axis=0).reshape(-1, 3)
        ca = np.stack(frame_confs[f]).mean(axis=0).reshape(-1)
        col = (images[f].transpose(1, 2, 0).reshape(-1, 3) * 255).astype(np.uint8)
        m = (ca >= ca.mean() * conf_coef) & (ca > 1e-5)
        P.append(pa[m].astype(np.float32))
        C.append(col[m])
    return np.concatenate(P), np.concatenate(C)


def test_swiftvggt_points_match_its_align_chunks_rule(small_run, tmp_path):
    from chunk_adapters.io.chunk_io import load_chunk_file
    from vggt_align.realign_hosts import HostOptions, PluginSession, run_host

    r = realign(small_run, tmp_path / "s", host="swiftvggt", pcd_sample_ratio=1.0)
    assert r.dense["pcd"]["files"] == ["points_3d.ply"] and r.chunk_reads == [1] * 5
    run = scan_chunk_run(small_run)
    host_run = run_host("swiftvggt", run, tmp_path / "w", HostOptions(), PluginSession(n_pairs=run.n_chunks - 1))
    p = host_run.pipeline
    images = {}
    for k, (a, b) in enumerate(run.windows):
        imgs = load_chunk_file(small_run / f"chunk_{k}.npy")["images"]
        for f in range(a, b):
            images.setdefault(f, imgs[f - a])
    P, C = swift_align_chunks_reference(p, p.aligned_sim3_list, images)
    _, rec = read_ply(tmp_path / "s" / "points_3d.ply")
    assert len(rec) == len(P)
    assert np.abs(xyz(rec) - P).max() < 1e-5
    assert np.array_equal(np.stack([rec["red"], rec["green"], rec["blue"]], 1), C)
    low = realign(small_run, tmp_path / "s0", host="swiftvggt", max_cache_bytes=0)
    assert low.chunk_reads == [2] * 5


def test_seams_in_diagnostics(small_run, tmp_path):
    r = realign(small_run, tmp_path / "d")
    diag = json.loads((tmp_path / "d" / "diagnostics.json").read_text())
    seams = diag["seams"]
    assert seams["unit"] == "chunk units" and len(seams["pairs"]) == 4
    for row in seams["pairs"]:
        assert row["n_sampled"] > 1000 and row["median"] > 0 and row["p90"] >= row["median"]
        assert row["frames"][1] - row["frames"][0] == 20
    assert (tmp_path / "d" / "seams.npz").is_file() and seams == r.dense["seams"]


def test_a_chunk_file_lost_during_the_run_leaves_it_out_of_the_cloud(small_run, tmp_path):
    import shutil

    from chunk_adapters.core.hookspecs import hookimpl

    cache = tmp_path / "cache"
    shutil.copytree(small_run, cache)

    class Vanish:
        @hookimpl
        def post_irls_alignment(self, pair_index):
            if pair_index == 0:
                (cache / "chunk_3.npy").unlink(missing_ok=True)   # before pairs 2 and 3 read it again

    r = realign(cache, tmp_path / "o", max_cache_bytes=0, plugins=[Vanish()], pcd_every_chunk=True)
    pcd = r.dense["pcd"]
    assert list(pcd["missing_chunks"]) == ["3"] and "chunk_3.npy" in pcd["missing_chunks"]["3"]
    assert pcd["points_per_file"][3] == 0 and all(n > 0 for i, n in enumerate(pcd["points_per_file"]) if i != 3)
    assert (tmp_path / "o" / "pcd" / "combined_pcd.ply").is_file()
