"""Point-cloud export: confidence filter, seeded subsampling, colours, PLY round trip through trimesh."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.sim3 import Sim3
from vggt_align.pointcloud import chunk_colour, collect_points, export_point_cloud

F, H, W = 3, 8, 10


def _chunk(k: int, images: bool, start: int) -> ChunkPrediction:
    rng = np.random.default_rng(k)
    pts = rng.normal(0, 1, (F, H, W, 3)).astype(np.float32)
    conf = rng.uniform(1, 5, (F, H, W)).astype(np.float32)
    return ChunkPrediction(
        world_points=pts,
        conf=conf,
        cam_to_world=np.tile(np.eye(4), (F, 1, 1)),
        frame_indices=np.arange(start, start + F),
        images=rng.uniform(0, 1, (F, 3, H, W)).astype(np.float32) if images else None,
    )


def test_roundtrip_counts_and_image_colours(tmp_path):
    chunks = [_chunk(0, True, 0), _chunk(1, True, 3)]
    S = [Sim3(), Sim3(2.0, np.eye(3), [100.0, 0, 0])]
    n = export_point_cloud(chunks, S, tmp_path / "c.ply", conf_percentile=0.0, max_points=None)
    assert n == 2 * F * H * W
    cloud = trimesh.load(tmp_path / "c.ply")
    assert isinstance(cloud, trimesh.PointCloud)
    assert cloud.vertices.shape == (n, 3)
    assert cloud.colors.shape == (n, 4) and cloud.colors.dtype == np.uint8
    # Points of chunk 1 were moved by its Sim(3); colours come from the images.
    expect = np.concatenate([chunks[0].world_points.reshape(-1, 3), S[1].apply(chunks[1].world_points.reshape(-1, 3))])
    assert np.allclose(cloud.vertices, expect, atol=1e-4)
    rgb = np.concatenate([np.moveaxis(c.images, 1, -1).reshape(-1, 3) for c in chunks])
    assert np.array_equal(cloud.colors[:, :3], np.rint(rgb * 255).astype(np.uint8))


def test_confidence_filter_subsampling_and_seed(tmp_path):
    chunks = [_chunk(k, False, 3 * k) for k in range(3)]
    S = [Sim3()] * 3
    pts, col, ids = collect_points(chunks, S, conf_percentile=50.0)
    assert pts.shape[0] == pytest.approx(3 * F * H * W / 2, abs=3)
    for k in range(3):
        assert np.all(col[ids == k] == chunk_colour(k))
    n = export_point_cloud(chunks, S, tmp_path / "a.ply", conf_percentile=50.0, max_points=100, seed=3)
    assert n == 100
    export_point_cloud(chunks, S, tmp_path / "b.ply", conf_percentile=50.0, max_points=100, seed=3)
    export_point_cloud(chunks, S, tmp_path / "c.ply", conf_percentile=50.0, max_points=100, seed=4)
    a, b, c = (trimesh.load(tmp_path / f"{x}.ply") for x in "abc")
    assert len(a.vertices) == 100
    assert np.array_equal(a.vertices, b.vertices) and not np.array_equal(a.vertices, c.vertices)
    kept = {tuple(np.round(v, 4)) for v in pts}
    assert all(tuple(np.round(v, 4)) in kept for v in a.vertices)
    assert len({tuple(x) for x in a.colors[:, :3]}) == 3  # chunk colours


def test_overlap_frames_exported_once_nan_and_mask_dropped(tmp_path):
    a, b = _chunk(0, False, 0), _chunk(1, False, 1)  # b shares frames 1 and 2 with a
    a.world_points[0, 0, 0] = np.nan
    b.mask = np.ones((F, H, W), dtype=bool)
    b.mask[2, :, :5] = False  # frame 3 (global), half masked
    n = export_point_cloud([a, b], [Sim3(), Sim3()], tmp_path / "o.ply", conf_percentile=0.0, max_points=None)
    assert n == (F * H * W - 1) + (H * W - H * 5)
    n_all = export_point_cloud([a, b], [Sim3(), Sim3()], tmp_path / "p.ply", conf_percentile=0.0,
                               max_points=None, unique_frames=False)
    assert n_all == (F * H * W - 1) + (F * H * W - H * 5)
    assert len(trimesh.load(tmp_path / "p.ply").vertices) == n_all


def test_bad_input_errors_name_the_problem(tmp_path):
    c = _chunk(0, False, 0)
    with pytest.raises(ValueError, match="1 chunks but 2 transforms"):
        export_point_cloud([c], [Sim3(), Sim3()], tmp_path / "x.ply")
    with pytest.raises(ValueError, match="conf_percentile"):
        export_point_cloud([c], [Sim3()], tmp_path / "x.ply", conf_percentile=150)
    with pytest.raises(TypeError, match="transforms\\[0\\]"):
        export_point_cloud([c], [np.eye(4)], tmp_path / "x.ply")
    c.world_points[:] = np.nan
    with pytest.raises(ValueError, match="no point passed"):
        export_point_cloud([c], [Sim3()], tmp_path / "x.ply")
    assert not (tmp_path / "x.ply").exists()
