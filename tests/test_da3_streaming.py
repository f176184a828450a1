"""DA3-Streaming as a host: its cache, its numerics against the real host, the adapter, SGIA on it."""

from __future__ import annotations

import dataclasses
import sys
import types
from pathlib import Path

import numpy as np
import pytest

import sgia_plugin
from chunk_adapters import backbone_of
from chunk_adapters.align.da3 import Da3Config, chunk_from_da3, default_config, depth_scale, depth_to_points
from chunk_adapters.hosts import registry
from chunk_adapters.io.chunk_io import ChunkFileError, load_chunk_file
from chunk_adapters.io.da3_cache import Da3Prediction, load_da3_chunk_file, save_da3_chunk_file
from chunk_adapters.io.pose_io import read_poses
from chunk_adapters.reference_hosts.da3_streaming import DA3_Streaming
from chunk_adapters.sim.formats import Da3SimModel, cached
from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory
from vggt_align.cli import main as cli_main
from vggt_align.evaluation import ate_rmse, path_length
from vggt_align.realign import realign

REF = Path(__file__).parent / "data" / "da3_streaming_kitti04"
KITTI = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_odometry_gt"


def _pred(n=3, h=4, w=5) -> Da3Prediction:
    rng = np.random.default_rng(0)
    K = np.array([[4.0, 0, 2.0], [0, 4.0, 1.5], [0, 0, 1]], np.float32)
    ext = np.tile(np.eye(4, dtype=np.float32)[:3], (n, 1, 1))
    ext[:, 2, 3] = np.arange(n)                       # camera k at z = -k (world-to-camera t = +k)
    return Da3Prediction(depth=rng.uniform(1, 5, (n, h, w)).astype(np.float32), is_metric=0,
                         conf=rng.uniform(0, 3, (n, h, w)).astype(np.float32), extrinsics=ext,
                         intrinsics=np.repeat(K[None], n, 0), processed_images=rng.integers(0, 256, (n, h, w, 3),
                                                                                             dtype=np.uint8))


@pytest.fixture(scope="module")
def da3_chunks(tmp_path_factory) -> Path:
    """The reference inputs, regenerated exactly as README.md says."""
    out = tmp_path_factory.mktemp("da3") / "chunks"
    assert cli_main(["-q", "simulate", "--gt", str(KITTI / "04.txt"), "--out", str(out), "--chunk-size", "60",
                     "--overlap", "20", "--seed", "5", "--height", "21", "--width", "70", "--format", "da3"]) == 0
    return out


# --------------------------------------------------------------------------- the cache
def test_cache_round_trip_and_the_real_class_reads_our_files(tmp_path, monkeypatch):
    p = _pred()
    save_da3_chunk_file(tmp_path / "chunk_0.npy", p)
    back = load_da3_chunk_file(tmp_path / "chunk_0.npy")
    for f in ("depth", "conf", "extrinsics", "intrinsics", "processed_images"):
        assert np.array_equal(getattr(back, f), getattr(p, f))
    # a stand-in of the package's class, at the package's import path: np.load (the host) builds it from our file
    pkg, specs = types.ModuleType("depth_anything_3"), types.ModuleType("depth_anything_3.specs")

    @dataclasses.dataclass
    class Prediction:  # the fields of depth_anything_3.specs.Prediction, in order
        depth: np.ndarray
        is_metric: int
        sky: object = None
        conf: object = None
        extrinsics: object = None
        intrinsics: object = None
        processed_images: object = None
        gaussians: object = None
        aux: object = None
        scale_factor: object = None

    Prediction.__module__ = "depth_anything_3.specs"
    Prediction.__qualname__ = "Prediction"
    specs.Prediction = Prediction
    monkeypatch.setitem(sys.modules, "depth_anything_3", pkg)
    monkeypatch.setitem(sys.modules, "depth_anything_3.specs", specs)
    real = np.load(tmp_path / "chunk_0.npy", allow_pickle=True).item()
    assert type(real) is Prediction and np.array_equal(real.depth, p.depth)
    np.save(tmp_path / "chunk_1.npy", real)                        # the host's own np.save
    assert np.array_equal(load_da3_chunk_file(tmp_path / "chunk_1.npy").conf, p.conf)


def test_cache_errors_name_the_layout(tmp_path):
    save_da3_chunk_file(tmp_path / "chunk_0.npy", _pred())
    with pytest.raises(ChunkFileError, match="DA3-Streaming Prediction.*--host da3-streaming"):
        load_chunk_file(tmp_path / "chunk_0.npy")
    np.save(tmp_path / "vggt.npy", {"world_points": np.zeros((2, 2, 2, 3))})
    with pytest.raises(ChunkFileError, match="VGGT-Long chunk dict"):
        load_da3_chunk_file(tmp_path / "vggt.npy")
    (tmp_path / "cut.npy").write_bytes((tmp_path / "chunk_0.npy").read_bytes()[:300])
    with pytest.raises(ChunkFileError, match="cannot be read"):
        load_da3_chunk_file(tmp_path / "cut.npy")


def test_unprojection_is_the_hosts_pixel_corner_rule():
    p = _pred(n=2)
    pts = depth_to_points(p.depth, p.intrinsics, p.extrinsics)
    K = p.intrinsics[1]
    v, u = 3, 4                                   # pixel (row 3, column 4): ray K^-1 (4, 3, 1)
    z = p.depth[1, v, u]
    cam = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
    assert np.allclose(pts[1, v, u], cam - np.array([0, 0, 1.0]), atol=1e-5)     # c2w = translate by -1 in z
    chunk = chunk_from_da3(p, [10, 11], validate=True)
    assert chunk.images.shape == (2, 3, 4, 5) and chunk.images.max() <= 1.0 and chunk.images.dtype == np.float32
    assert np.allclose(chunk.cam_to_world[1, :3, 3], [0, 0, -1])


def test_config_defaults_are_base_config_yaml_and_bad_values_are_named():
    d = Da3Config()
    assert (d.chunk_size, d.overlap, d.align_lib, d.align_method, d.scale_compute_method, d.depth_threshold,
            d.irls_delta, d.irls_max_iters) == (120, 60, "triton", "sim3", "auto", 15.0, 0.1, 5)
    with pytest.raises(ValueError, match="align_method.*'scale\\+se3'"):
        Da3Config(align_method="sim2")
    # scale+se3 on numpy starts rigid and reweights with scale (the host's branch); the compiled paths stay rigid
    assert Da3Config(align_method="scale+se3", align_lib="numpy").fits() == (False, True)
    assert Da3Config(align_method="scale+se3", align_lib="numba").fits() == (False, False)


def test_depth_scale_recovers_a_known_ratio():
    rng = np.random.default_rng(1)
    d2 = rng.uniform(2, 40, (4, 10, 30)).astype(np.float32)
    d1 = (1.37 * d2 * (1 + 0.002 * rng.standard_normal(d2.shape))).astype(np.float32)
    c = np.full(d2.shape, 2.0, np.float32)
    s_w, _, m_w = depth_scale(d1, c, d2, c, "weighted")
    s_a, _, m_a = depth_scale(d1, c, d2, c, "auto", np.random.RandomState(0))
    assert m_w == "weighted" and abs(s_w / 1.37 - 1) < 0.01       # the 0.9 quantile of the ratios
    assert abs(s_a / 1.37 - 1) < 0.01 and m_a in ("ransac", "average", "weighted")


# --------------------------------------------------------------------------- against the real host
@pytest.mark.parametrize("method,lib", [("sim3", "numpy"), ("scale+se3", "numpy"), ("se3", "numpy"),
                                        ("scale+se3", "numba")])
def test_realign_reproduces_the_real_da3_streaming(da3_chunks, tmp_path, method, lib):
    res = realign(da3_chunks, tmp_path / "out", host="da3-streaming",
                  host_options={"align_method": method, "align_lib": lib}, seed=0)
    ref = read_poses(REF / f"camera_poses_{method.replace('+', '_')}_{lib}.txt")
    ours = read_poses(tmp_path / "out" / "camera_poses.txt")
    length = path_length(ref[:, :3, 3])
    assert res.overlap == 20 and ours.shape == ref.shape == (271, 4, 4)
    assert np.abs(ours[:, :3, 3] - ref[:, :3, 3]).max() < 1e-4 * length          # the requirement
    assert np.abs(ours[:, :3, 3] - ref[:, :3, 3]).max() < 1e-5 * length          # what it achieves (2e-6)
    assert np.abs(ours[:, :3, :3] - ref[:, :3, :3]).max() < 1e-5
    if method == "scale+se3":
        assert all("depth scale" in p["host_method"] for p in res.pairs)


def test_realign_da3_refuses_options_of_other_hosts_and_a_vggt_cache(da3_chunks, tmp_path):
    with pytest.raises(ValueError, match="--align-method 'numba': DA3-Streaming's are"):
        realign(da3_chunks, tmp_path / "a", host="da3-streaming", host_options={"align_method": "numba"})
    with pytest.raises(ValueError, match="--depth-diff-threshold is a SwiftVGGT option"):
        realign(da3_chunks, tmp_path / "b", host="da3-streaming", host_options={"depth_diff_threshold": 0.2})
    with pytest.raises(ValueError, match="--align-lib is a DA3-Streaming option"):
        realign(da3_chunks, tmp_path / "c", host="vggt-long", host_options={"align_lib": "numpy"})
    with pytest.raises(ChunkFileError, match="use --host da3-streaming"):
        realign(da3_chunks, tmp_path / "d", host="vggt-long")


# --------------------------------------------------------------------------- adapter and SGIA
@pytest.fixture(scope="module")
def short_drive():
    gt = load_trajectory(None, max_frames=330)
    return gt, SimulatedModel(gt, SimConfig(seed=0, height=21, width=70))


def _run(short_drive, tmp_path, method, sgia):
    gt, sim = short_drive
    cfg = default_config(60, 30, align_lib="numba", align_method=method, scale_compute_method="weighted")
    p = DA3_Streaming(None, tmp_path, cfg, model=Da3SimModel(sim), img_list=sim.image_paths())
    plugin = sgia_plugin.install(p) if sgia else None
    p.run()
    if plugin is not None:
        plugin.uninstall()
    return ate_rmse(gt, p.camera_poses()), p, plugin


@pytest.mark.parametrize("method", ["sim3", "se3", "scale+se3"])
def test_sgia_lowers_the_ate_on_each_align_method(short_drive, tmp_path, method):
    host, _, _ = _run(short_drive, tmp_path / "h", method, False)
    fixed, p, plugin = _run(short_drive, tmp_path / "s", method, True)
    assert fixed < 0.5 * host, (method, host, fixed)
    recs = plugin.diagnostics
    assert len(recs) == 9 and all(r["source"].startswith("ground") for r in recs)
    if method == "se3":                      # an SE(3) run: the invariant ratios, no joint solve
        assert all(r["se3_run"] == "correct" for r in recs)
    assert isinstance(p.sim3_list, list) and type(p.sim3_list) is list     # restored after the run


def test_adapter_is_picked_before_vggt_long_and_restores_the_object(short_drive, tmp_path):
    _, sim = short_drive
    p = DA3_Streaming(None, tmp_path, default_config(60, 30, align_lib="numpy"), model=Da3SimModel(sim),
                      img_list=sim.image_paths()[:90])
    before = dict(vars(p))
    assert backbone_of(p) == "da3"
    assert registry.select_adapter(p)[0] == "DA3-Streaming"
    plugin = sgia_plugin.install(p)
    assert p.process_single_chunk is not before["process_single_chunk"] if "process_single_chunk" in before else True
    plugin.uninstall()
    assert vars(p).keys() == before.keys() and all(vars(p)[k] is v for k, v in before.items())


def test_tta_refuses_da3_by_name(short_drive, tmp_path):
    tta_plugin = pytest.importorskip("tta_plugin")
    _, sim = short_drive
    p = DA3_Streaming(None, tmp_path, default_config(60, 30), model=Da3SimModel(sim), img_list=sim.image_paths())
    with pytest.raises(TypeError, match="DA3-Streaming.*DepthAnything3"):
        tta_plugin.install(p)
    assert registry.get_attachment(p) is None


def test_cached_layout_is_what_the_host_saves(short_drive):
    _, sim = short_drive
    d = sim.predict_chunk(range(0, 60))
    c = cached(d, "da3")
    assert c.extrinsics.shape == (60, 3, 4) and c.processed_images.dtype == np.uint8
    assert float(c.conf.min()) >= 0.0                      # minus 1, as the host stores it
    back = chunk_from_da3(c, range(60), validate=True)     # the host's unprojection gives back the simulated points
    assert np.abs(back.world_points - d["world_points"]).max() < 1e-3 * np.abs(d["world_points"]).max()


def test_realign_writes_da3_streamings_point_clouds_by_its_rule(da3_chunks, tmp_path):
    """DA3-Streaming saves every chunk once (``{i}_pcd.ply``; chunk 0 and chunk i+1 after pair i)
    by VGGT-Long's ``save_confident_pointcloud_batch`` rule on its stored conf, coloured by its
    uint8 ``processed_images`` as stored."""
    import trimesh

    res = realign(da3_chunks, tmp_path / "out", host="da3-streaming", pcd_sample_ratio=1.0, seed=0)
    n = len(res.chunk_windows)
    files = sorted(f for f in (tmp_path / "out" / "pcd").glob("*_pcd.ply") if f.name != "combined_pcd.ply")
    assert sorted(int(f.name.split("_")[0]) for f in files) == list(range(n))     # every chunk once
    last = load_da3_chunk_file(da3_chunks / f"chunk_{n - 1}.npy")
    conf = np.asarray(last.conf, dtype=np.float32)
    keep = conf >= np.mean(conf) * np.float32(0.75)
    cloud = trimesh.load(tmp_path / "out" / "pcd" / f"{n - 1}_pcd.ply", process=False)
    assert len(cloud.vertices) == int((keep & (conf > 1e-5)).sum())               # ratio 1: every confident pixel
    colours = np.asarray(cloud.visual.vertex_colors)[:, :3]
    stored = np.asarray(last.processed_images)[keep & (conf > 1e-5)]               # (P,3) uint8, pixel order
    assert np.array_equal(colours, stored)                                        # the host's own colours, exactly
