"""Reading a run folder: each chunk's transform recovered from the poses puts the cache's points
where the host's own point cloud has them, for VGGT-Long's, SwiftVGGT's and DA3-Streaming's
runs; the cache's pixel convention is measured, not assumed."""

from __future__ import annotations

import numpy as np
import pytest

from chunk_adapters.sim.model import SimConfig
from chunk_adapters.sim.run import simulate_chunks
from vggt_align.export import PointConfig, export_run, read_run_folder
from vggt_align.realign import realign


@pytest.fixture(scope="module")
def vggt_long_cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("rf")
    simulate_chunks(root / "chunks", None, 16, 6, SimConfig(seed=5), max_frames=46)
    return root


def test_points_land_on_the_hosts_own_cloud(vggt_long_cache):
    """realign's combined_pcd.ply (VGGT-Long's file, every confident point with --pcd-sample-ratio
    1.0, through the host's own transforms) holds every exported point."""
    import trimesh
    from pykdtree.kdtree import KDTree

    root = vggt_long_cache
    realign(root / "chunks", root / "run", sgia=True, camera_height=1.65, pcd_sample_ratio=1.0, pcd_every_chunk=True)
    res = export_run(root / "run", "glb", out=root / "g", config=PointConfig(max_points=3000))
    ours = res.scene.points.xyz
    cloud = np.asarray(trimesh.load(root / "run" / "pcd" / "combined_pcd.ply").vertices)
    d, _ = KDTree(cloud).query(ours, k=1)
    extent = np.ptp(cloud, axis=0).max()
    assert len(ours) == 3000 and d.max() < 1e-5 * extent


def test_each_chunks_transform_reproduces_its_poses_and_chunk_0_is_the_frame(vggt_long_cache):
    root = vggt_long_cache
    realign(root / "chunks", root / "host", pcd=False)
    run = read_run_folder(root / "host")
    try:
        assert run.transforms[0].allclose(type(run.transforms[0]).identity(), atol=1e-6)
        for k, (a, b) in enumerate(run.windows):
            own = run.owned_frames(k)
            c2w = run.chunk(k).cam_to_world[own - a]
            mapped = run.transforms[k].apply_to_poses(c2w)
            assert np.abs(mapped - run.trajectory.poses[own]).max() < 1e-6
        assert run.unit.value == "chunk units" and run.pixel_centre == (0.5, 0.5)
        last = run.windows[-1][1] - run.windows[-1][0]
        assert np.bincount(run.owner).tolist() == [16 - 6] * (run.n_chunks - 1) + [last]   # the last chunk wins
    finally:
        run.release()


def test_swiftvggt_and_da3_streaming_runs(tmp_path):
    pytest.importorskip("pycolmap")
    import pycolmap

    simulate_chunks(tmp_path / "vggt", None, 16, 6, SimConfig(seed=6), max_frames=36)
    realign(tmp_path / "vggt", tmp_path / "swift", host="swiftvggt", pcd=False)
    res = export_run(tmp_path / "swift", "colmap", out=tmp_path / "swift_colmap", config=PointConfig(max_points=2000))
    assert res.info["host"] == "swiftvggt" and res.info["points"] > 1000
    # DA3-Streaming's cache: its unprojection puts pixel (u, v) at integer coordinates, so the
    # measured convention is 0 and the exported (COLMAP) principal point is half a pixel further
    simulate_chunks(tmp_path / "da3", None, 16, 6, SimConfig(seed=6), max_frames=36, fmt="da3")
    realign(tmp_path / "da3", tmp_path / "da3_run", host="da3-streaming", pcd=False)
    res = export_run(tmp_path / "da3_run", "colmap", out=tmp_path / "da3_colmap", config=PointConfig(max_points=2000))
    assert res.info["pixel_centre"] == [0.0, 0.0]
    assert abs(res.info["pixel_centre_measured"][0]) < 0.05
    cam = pycolmap.Reconstruction(str(tmp_path / "da3_colmap" / "sparse" / "0")).cameras[1]
    W, H = SimConfig().width, SimConfig().height
    assert cam.params[2] == pytest.approx(W / 2, abs=1e-4) and cam.params[3] == pytest.approx(H / 2, abs=1e-4)


def test_a_chunk_whose_cameras_stand_still_takes_its_scale_from_the_shared_depths(tmp_path, caplog):
    """A drive that stops for longer than a chunk: that chunk's poses cannot show its scale; the
    shared frames' depths give it, and its points still land on the host's cloud (to 1 %)."""
    import logging

    import trimesh
    from pykdtree.kdtree import KDTree

    from chunk_adapters.io.pose_io import write_poses
    from chunk_adapters.sim.model import load_trajectory

    T = load_trajectory(max_frames=80)
    stop = np.concatenate([T[:40], np.repeat(T[40:41], 30, axis=0), T[40:]])   # 30 frames standing at frame 40
    write_poses(tmp_path / "gt.txt", stop, fmt="kitti")
    simulate_chunks(tmp_path / "chunks", tmp_path / "gt.txt", 16, 6, SimConfig(seed=7).noiseless())
    realign(tmp_path / "chunks", tmp_path / "run", pcd_sample_ratio=1.0, pcd_every_chunk=True)
    with caplog.at_level(logging.WARNING):
        res = export_run(tmp_path / "run", "glb", out=tmp_path / "g", config=PointConfig(max_points=20000))
    assert "cameras do not move: its scale comes from chunk" in caplog.text
    run = read_run_folder(tmp_path / "run")
    still = [k for k, (a, b) in enumerate(run.windows) if np.ptp(run.trajectory.poses[a:b, :3, 3], axis=0).max() < 1e-6]
    run.release()
    assert still
    pts = res.scene.points
    mine = np.isin(pts.chunk, still)
    cloud = np.asarray(trimesh.load(tmp_path / "run" / "pcd" / "combined_pcd.ply").vertices)
    d, _ = KDTree(cloud).query(pts.xyz[mine], k=1)
    centre = res.scene.cam_to_world[pts.frame[mine], :3, 3]
    rel = d / np.linalg.norm(pts.xyz[mine] - centre, axis=1)
    assert mine.sum() > 500 and np.median(rel) < 0.01
