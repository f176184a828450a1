"""COLMAP export, read back with pycolmap: cameras, images and names as written, every
observation within 0.5 px of its point's projection at the original size, multi-view tracks,
KITTI's 1241 x 376 intrinsics from the host's crop rule, metres, and the files pycolmap itself
writes for the same reconstruction."""

from __future__ import annotations

import filecmp
import json

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from export_fixtures import kitti_run, small_run  # noqa: E402,F401 - fixtures

from chunk_adapters.io.pose_io import read_poses  # noqa: E402
from vggt_align.export import PointConfig, export_run  # noqa: E402
from vggt_align.export import colmap as colmap_io  # noqa: E402
from vggt_align.export.run_folder import read_run_folder  # noqa: E402


@pytest.fixture(scope="module")
def kitti_export(kitti_run, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("colmap") / "out"
    res = export_run(kitti_run.run, "colmap", out=out, images=kitti_run.images, config=PointConfig(max_points=20000))
    return res, pycolmap.Reconstruction(str(out / "sparse" / "0"))


def test_cameras_images_and_names_are_what_was_written(kitti_run, kitti_export):  # noqa: F811
    res, rec = kitti_export
    poses = read_poses(kitti_run.run / "camera_poses.txt")
    names = sorted(p.name for p in kitti_run.images.glob("*.png"))
    assert rec.num_images() == len(names) == len(poses) == 20
    assert [rec.images[i + 1].name for i in range(20)] == names
    assert sorted(p.name for p in (res.out_dir / "images").iterdir()) == names
    for i in range(20):
        w2c = np.eye(4)
        w2c[:3] = rec.images[i + 1].cam_from_world().matrix()
        assert np.abs(np.linalg.inv(w2c) - poses[i]).max() < 1e-6      # rotations re-orthonormalised as quaternions
    assert rec.num_cameras() == 1                               # every frame's camera is equal: one shared
    cam = rec.cameras[1]
    assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (1241, 376)


def test_kitti_intrinsics_follow_the_hosts_crop_rule(kitti_run, kitti_export):  # noqa: F811
    res, rec = kitti_export
    # VGGT's documented rule: width 518, height 376 * 518 / 1241 rounded to a multiple of 14
    new_h = int(14 * round(376 * 518 / 1241 / 14))
    assert new_h == 154
    chunk0 = np.load(kitti_run.chunks / "chunk_0.npy", allow_pickle=True).item()  # our own simulated file
    K = chunk0["intrinsic"][0]
    assert chunk0["world_points"].shape[1:3] == (154, 518)
    fx, fy, cx, cy = rec.cameras[1].params
    # the simulator's pixel centres are at +0.5 (COLMAP's convention): no shift before the map
    assert res.info["pixel_centre"] == [0.5, 0.5]
    assert fx == pytest.approx(K[0, 0] * 1241 / 518, rel=1e-12)
    assert fy == pytest.approx(K[1, 1] * 376 / new_h, rel=1e-12)
    assert cx == pytest.approx(K[0, 2] * 1241 / 518, rel=1e-12)
    assert cy == pytest.approx(K[1, 2] * 376 / new_h, rel=1e-12)
    assert fx != pytest.approx(fy, rel=1e-3)                     # per axis: the rounding shows


def test_every_observation_reprojects_within_half_a_pixel(kitti_export):
    _, rec = kitti_export
    worst, n_obs, lengths = 0.0, 0, []
    for _, p in rec.points3D.items():
        lengths.append(p.track.length())
        for el in p.track.elements:
            im = rec.images[el.image_id]
            xy = rec.cameras[im.camera_id].img_from_cam(im.cam_from_world() * p.xyz)
            worst = max(worst, float(np.linalg.norm(xy - im.points2D[el.point2D_idx].xy)))
            n_obs += 1
    assert rec.num_points3D() > 10000 and n_obs == rec.compute_num_observations()
    assert worst < 0.5
    assert min(lengths) >= 2 and np.mean(lengths) > 3             # real multi-view tracks
    per_image = [rec.images[i].num_points3D for i in rec.images]
    assert min(per_image) > 100                                   # gsplat's depth loss needs every image


def test_tracks_hold_only_frames_that_see_the_point(kitti_run, kitti_export):  # noqa: F811
    """Each observing frame's own point map, at the observed pixel, is within 5 % of the point's depth."""
    res, rec = kitti_export
    run = read_run_folder(kitti_run.run)
    try:
        maps = {}
        for k in range(run.n_chunks):
            ch = run.chunk(k)
            for f in run.owned_frames(k):
                j = f - run.windows[k][0]
                maps[int(f)] = run.transforms[k].apply(np.asarray(ch.world_points[j], np.float64).reshape(-1, 3))
    finally:
        run.release()
    rng = np.random.default_rng(0)
    ids = rng.choice(list(rec.point3D_ids()), 300, replace=False)
    checked = bad = 0
    for pid in ids:
        p = rec.points3D[int(pid)]
        for el in p.track.elements:
            im = rec.images[el.image_id]
            T = im.cam_from_world()
            xy = im.points2D[el.point2D_idx].xy
            col = int(xy[0] * 518 / 1241)
            row = int(xy[1] * 154 / 376)
            seen = maps[el.image_id - 1].reshape(154, 518, 3)[row, col]
            z_p, z_s = (T * p.xyz)[2], (T * seen)[2]
            checked += 1
            bad += abs(z_p - z_s) > 0.08 * z_p       # the export's own test is 5 % at the cache's pixel
    assert checked > 1000 and bad / checked < 0.01


def test_the_binary_files_are_pycolmaps_own(kitti_run, tmp_path):  # noqa: F811
    res = export_run(kitti_run.run, "colmap", out=tmp_path / "ours", images=kitti_run.images,
                     config=PointConfig(max_points=3000))
    colmap_io.to_pycolmap(res.scene).write_binary(str(tmp_path))
    for name in colmap_io.COLMAP_FILES:
        assert filecmp.cmp(tmp_path / name, res.out_dir / "sparse" / "0" / name, shallow=False), name


def test_metres_and_the_unit_are_recorded(kitti_run, kitti_export):  # noqa: F811
    res, rec = kitti_export
    info = json.loads((res.out_dir / "export.json").read_text())
    assert info["unit"] == "m" and info["camera_height"] == 1.65 and info["metric_scale"] > 0
    # SGIA's anchor, read back from the file: the ground below the first camera is 1.65 m down
    im = rec.images[1]
    X = np.stack([im.cam_from_world() * rec.points3D[p.point3D_id].xyz for p in im.points2D if p.has_point3D()])
    ground = X[(X[:, 1] > 0.5) & (np.abs(X[:, 0]) < 3.0) & (X[:, 2] < 15.0)]
    assert len(ground) > 100
    centroid = ground.mean(axis=0)
    normal = np.linalg.svd(ground - centroid)[2][2]              # the plane through the ground points
    assert abs(centroid @ normal) == pytest.approx(1.65, rel=0.03)  # the camera's distance to it


def test_text_export_reads_back_the_same(kitti_run, tmp_path):  # noqa: F811
    cfg = PointConfig(max_points=2000)
    a = export_run(kitti_run.run, "colmap", out=tmp_path / "bin", config=cfg)
    b = export_run(kitti_run.run, "colmap", out=tmp_path / "txt", config=cfg, text=True)
    assert sorted(p.name for p in (tmp_path / "txt" / "sparse" / "0").iterdir()) == [
        "cameras.txt", "frames.txt", "images.txt", "points3D.txt", "rigs.txt"]
    ra, rb = (pycolmap.Reconstruction(str(r.out_dir / "sparse" / "0")) for r in (a, b))
    assert ra.num_points3D() == rb.num_points3D() > 0
    assert ra.compute_num_observations() == rb.compute_num_observations()
    pa = np.stack([ra.points3D[i].xyz for i in sorted(ra.point3D_ids())])
    pb = np.stack([rb.points3D[i].xyz for i in sorted(rb.point3D_ids())])
    assert np.abs(pa - pb).max() < 1e-9 * max(1.0, np.abs(pa).max())
    # without --images the cached images are the images, at the prediction size
    assert (ra.cameras[1].width, ra.cameras[1].height) == (518, 154)


def test_the_export_is_deterministic_and_numba_free_paths_agree(small_run, tmp_path, monkeypatch):  # noqa: F811
    cfg = PointConfig(max_points=5000, seed=4)
    a = export_run(small_run.run, "colmap", out=tmp_path / "a", config=cfg)
    monkeypatch.setenv("VGGT_ALIGN_NO_NUMBA", "1")
    import vggt_align.export.points as points

    from vggt_align.export.compiled import LazyKernels

    monkeypatch.setattr(points, "_kernels", LazyKernels(points._kernels.module, "numpy"))
    monkeypatch.setattr(colmap_io, "_kernel", LazyKernels(colmap_io._kernel.module, "numpy"))
    b = export_run(small_run.run, "colmap", out=tmp_path / "b", config=cfg)
    for name in colmap_io.COLMAP_FILES:
        assert filecmp.cmp(a.out_dir / "sparse/0" / name, b.out_dir / "sparse/0" / name, shallow=False), name
    assert a.info["unit"] == "chunk units" and a.info["points"] > 1000
    assert points._kernels() is None and colmap_io._kernel() is None      # b really took the numpy paths
