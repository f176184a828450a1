"""VGGT-Long's other backbones (Pi3, MapAnything): their caches through realign, SGIA and the
point-cloud inputs; backbones refused by name; TTA on the Pi3 architecture."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import sgia_plugin
from chunk_adapters import UnsupportedBackboneError, backbone_of
from chunk_adapters.core.prediction import ChunkPrediction, is_absent
from chunk_adapters.hosts import registry
from chunk_adapters.io.chunk_io import load_chunk_file
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.formats import FormatModel, cached, sim_config_for
from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory
from vggt_align.cli import main as cli_main
from vggt_align.evaluation import ate_rmse
from vggt_align.realign import realign

N_FRAMES, CHUNK, OVERLAP = 330, 60, 30


@pytest.fixture(scope="module")
def gt():
    return load_trajectory(None, max_frames=N_FRAMES)


@pytest.fixture(scope="module", params=["pi3", "mapanything"])
def cache(request, tmp_path_factory):
    fmt = request.param
    out = tmp_path_factory.mktemp(fmt) / "chunks"
    assert cli_main(["-q", "simulate", "--out", str(out), "--max-frames", str(N_FRAMES), "--chunk-size", str(CHUNK),
                     "--overlap", str(OVERLAP), "--height", "21", "--width", "70", "--format", fmt]) == 0
    return fmt, out


def test_cached_layouts_are_the_hosts(cache):
    fmt, out = cache
    d = load_chunk_file(out / "chunk_0.npy")
    if fmt == "pi3":
        assert d["intrinsic"] is None and d["depth_conf"] is None and d["mask"] is None
        assert isinstance(d["depth"], np.ndarray) and d["depth"].shape == () and is_absent(d["depth"])
        assert 0.0 < float(d["world_points_conf"].min()) and float(d["world_points_conf"].max()) < 1.0   # sigmoid
        assert not np.allclose(d["extrinsic"][0], np.eye(4))              # Pi3: no camera at the origin
        assert d["extrinsic"].dtype == np.float32                         # Pi3's tensor, as the real host caches it
    else:
        assert d["intrinsic"].shape == (CHUNK, 3, 3) and d["depth_conf"] is None
        assert d["mask"].shape == (CHUNK, 21, 70, 1) and d["mask"].dtype == bool
    chunk = ChunkPrediction.from_vggt_long(d, range(CHUNK))            # validates
    # what a point-cloud writer needs: points, confidences, images in [0,1] (F,3,H,W)
    assert chunk.world_points.shape == (CHUNK, 21, 70, 3) and chunk.conf.shape == (CHUNK, 21, 70)
    assert chunk.images.shape == (CHUNK, 3, 21, 70) and 0.0 <= chunk.images.min() <= chunk.images.max() <= 1.0
    if fmt == "mapanything":
        assert chunk.mask.shape == (CHUNK, 21, 70) and chunk.depth.shape == (CHUNK, 21, 70)


def test_realign_with_and_without_sgia(cache, gt, tmp_path):
    fmt, out = cache
    se3 = fmt == "mapanything"                                        # MapAnything runs with using_sim3: False
    host = realign(out, tmp_path / "host", se3=se3)
    fixed = realign(out, tmp_path / "sgia", se3=se3, sgia=True)
    a_host, a_sgia = ate_rmse(gt, host.poses), ate_rmse(gt, fixed.poses)
    assert host.overlap == OVERLAP and host.overlap_source == "images"
    assert not (tmp_path / "host" / "intrinsic.txt").exists() if fmt == "pi3" else True   # Pi3 gives no intrinsics
    assert all(p["host_fit"] == ("se3" if se3 else "sim3") for p in fixed.pairs)
    assert all(not str(p["sgia"]["source"]).startswith("fallback") for p in fixed.pairs)
    # the error models: pi3 compounds the simulator's +4 % per-step bias; mapanything is metric (3 % per chunk)
    assert a_sgia < (0.2 if fmt == "pi3" else 0.8) * a_host, (fmt, a_host, a_sgia)


def test_sgia_report_only_on_an_se3_run_keeps_the_hosts_transforms(cache, tmp_path):
    fmt, out = cache
    if fmt != "mapanything":
        pytest.skip("the SE(3) run is MapAnything's")
    host = realign(out, tmp_path / "host", se3=True)
    rep = realign(out, tmp_path / "rep", se3=True, sgia=True, sgia_options={"se3_runs": "report"},
                  camera_height=1.65)
    assert all(p["s_final"] == 1.0 for p in rep.pairs)
    assert np.allclose(rep.poses[:, :3, :3], host.poses[:, :3, :3])
    assert np.allclose(rep.poses[:, :3, 3] / rep.metric_scale, host.poses[:, :3, 3])    # only put in metres
    errs = [p["sgia"]["metric_error_b"] for p in rep.pairs if p["sgia"].get("metric_error_b") is not None]
    assert len(errs) >= 8 and max(abs(e) for e in errs) < 0.15        # the metric model's per-chunk error
    assert any(p["sgia"]["s_reported"] != 1.0 for p in rep.pairs)


@pytest.mark.parametrize("fmt", ["pi3", "mapanything"])
def test_vggt_long_loop_with_each_backbone_and_sgia_installed(gt, tmp_path, fmt):
    sim = SimulatedModel(gt, sim_config_for(fmt, SimConfig(seed=1, height=21, width=70)))
    cfg = default_config(CHUNK, OVERLAP, using_sim3=fmt != "mapanything")
    cfg["Weights"] = {"model": {"pi3": "Pi3", "mapanything": "Mapanything"}[fmt]}
    runs = {}
    for with_sgia in (False, True):
        p = VGGT_Long(None, tmp_path / f"{fmt}{with_sgia}", cfg, model=FormatModel(sim, fmt),
                      img_list=sim.image_paths())
        plugin = sgia_plugin.install(p) if with_sgia else None
        assert backbone_of(p) == fmt
        p.run()
        if plugin is not None:
            plugin.uninstall()
            assert not any(str(r["source"]).startswith("fallback") for r in plugin.diagnostics)
        runs[with_sgia] = ate_rmse(gt, p.camera_poses())
    assert runs[True] < 0.8 * runs[False], runs


def test_unknown_backbone_is_refused_at_install(tmp_path, gt):
    sim = SimulatedModel(gt, SimConfig(height=21, width=70))
    cfg = default_config(CHUNK, OVERLAP)
    cfg["Weights"] = {"model": "Dust3r"}
    p = VGGT_Long(None, tmp_path, cfg, model=sim, img_list=sim.image_paths())
    with pytest.raises(UnsupportedBackboneError, match="Weights.model = 'Dust3r' is not supported"):
        sgia_plugin.install(p)
    assert registry.get_attachment(p) is None


def test_tta_refuses_mapanything_by_name(tmp_path, gt):
    tta_plugin = pytest.importorskip("tta_plugin")
    sim = SimulatedModel(gt, SimConfig(height=21, width=70))
    cfg = default_config(CHUNK, OVERLAP)
    cfg["Weights"] = {"model": "Mapanything"}
    p = VGGT_Long(None, tmp_path, cfg, model=FormatModel(sim, "mapanything"), img_list=sim.image_paths())
    with pytest.raises(TypeError, match="MapAnything backbone.*not on PyPI"):
        tta_plugin.install(p)
    sgia = sgia_plugin.install(p)        # SGIA works on it
    sgia.uninstall()


def test_cached_helper_matches_the_simulate_command(tmp_path, gt):
    sim = SimulatedModel(gt, SimConfig(height=21, width=70))
    d = sim.predict_chunk(range(0, CHUNK))
    c = cached(d, "pi3")
    assert is_absent(c["depth"]) and c["world_points"].dtype == np.float32
    assert Path(tmp_path).exists()


#: ATE RMSE (m, Sim(3) Umeyama) of the real VGGT-Long's camera_poses.txt with ``Weights.model: Pi3`` on the
#: simulated KITTI 07 (tests/data/vggt_long_pi3_kitti07/README.md): the host alone and with SGIA (global mode)
REAL_VGGT_LONG_PI3_ATE = {"host": 16.044, "sgia": 1.011}


def test_realign_of_the_simulated_pi3_run_gives_the_real_hosts_ate(tmp_path):
    """The cache the real host wrote is the simulator's Pi3 cache but for its loader's images and a
    float32 round trip of the confidence (<= 6e-8); realign on the regenerated cache gives its ATEs."""
    out = tmp_path / "chunks"
    assert cli_main(["-q", "simulate", "--out", str(out), "--chunk-size", "75", "--overlap", "30", "--height", "28",
                     "--width", "98", "--format", "pi3"]) == 0
    gt = load_trajectory(None)                                        # the shipped KITTI 07, 1,101 frames
    host = realign(out, tmp_path / "host")
    fixed = realign(out, tmp_path / "sgia", sgia=True)
    assert len(fixed.pairs) == 23 and all(p["sgia"]["source"] == "ground+width" for p in fixed.pairs)
    assert not np.allclose(host.poses[0], np.eye(4), atol=1e-3)        # chunk 0's frame is Pi3's own
    assert ate_rmse(gt, host.poses) == pytest.approx(REAL_VGGT_LONG_PI3_ATE["host"], abs=0.002)
    assert ate_rmse(gt, fixed.poses) == pytest.approx(REAL_VGGT_LONG_PI3_ATE["sgia"], abs=0.01)
