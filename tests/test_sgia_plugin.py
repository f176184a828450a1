"""The SGIA plugin: the hook, no scale accumulation, caching, fallbacks, metric output, install.

The hook-level tests use the pairwise rule (`mode="sequential"`): in the default global mode
`post_irls_alignment` writes no per-pair answer (tests/test_sgia_global_plugin.py)."""

import json
import logging
import math

import numpy as np
import pytest
import sgia_scenes as sc

import sgia_plugin
import sgia_plugin.plugin as plugin_mod
from chunk_adapters.core.guards import call_guarded, make_plugin_manager, valid_sim3
from chunk_adapters.core.records import Ledger
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.hosts.registry import get_attachment
from sgia_plugin import SGIAPlugin

RECORD_KEYS = {"pair", "s_host", "s_sgia", "s_final", "alpha", "source", "g_a", "g_b", "w_a", "w_b", "ms",
               "metric_scale", "reason"}


@pytest.fixture(scope="module")
def chain():
    """Six overlapping chunks of one drive, each in its own unknown units."""
    scales = [0.5, 1.7, 0.9, 2.6, 0.35, 1.2]
    return sc.make_chain(6, chunk_size=12, overlap=6, scales=scales, H=64, W=128, seed=1, noise_std=0.01,
                         outlier_ratio=0.05, yaw_rate_deg=0.8) + (scales,)


def host_alignments(truths, seed=0, err=0.03):
    """The host's transforms: right rotation and translation, scale off by up to +-3 %."""
    rng = np.random.default_rng(seed)
    return [Sim3(T.s * (1.0 + rng.uniform(-err, err)), T.R, T.t) for T in truths]


def run_pairs(plugin, chunks, hosts, overlaps):
    outs = []
    for i, H in enumerate(hosts):
        outs.append(plugin.post_irls_alignment(pipeline=None, pair_index=i, alignment=H, chunk_a=chunks[i],
                                               chunk_b=chunks[i + 1], overlap=overlaps[i], record=None))
    return outs


def test_alpha_one_cumulative_scale_is_g1_over_gk(chain):
    chunks, truths, overlaps, _, scales = chain
    plugin = SGIAPlugin(mode="sequential", use_width=False)
    outs = run_pairs(plugin, chunks, host_alignments(truths), overlaps)
    assert all(isinstance(o, Sim3) for o in outs)
    g = [plugin.chunk_invariants[k].g for k in range(len(chunks))]
    cum = 1.0
    for k, out in enumerate(outs, start=1):
        cum *= out.s
        assert cum == pytest.approx(g[0] / g[k], rel=1e-12)          # telescoping, no accumulation
        assert cum == pytest.approx(scales[0] / scales[k], rel=5e-3)  # and the true relative scale
    for rec, H, out in zip(plugin.diagnostics, host_alignments(truths), outs):
        assert rec["source"] == "ground" and rec["alpha"] == 1.0 and rec["s_final"] == out.s == rec["s_sgia"]
        assert rec["s_host"] == H.s and np.array_equal(out.R, H.R)


def test_with_width_the_chain_stays_close(chain):
    chunks, truths, overlaps, _, scales = chain
    plugin = SGIAPlugin(mode="sequential")
    outs = run_pairs(plugin, chunks, host_alignments(truths), overlaps)
    cum = np.cumprod([o.s for o in outs])
    assert np.allclose(cum, [scales[0] / s for s in scales[1:]], rtol=0.01)


def test_diagnostics_are_complete_and_json_clean(chain):
    chunks, truths, overlaps, _, _ = chain
    plugin = SGIAPlugin(mode="sequential", camera_height=1.65)
    run_pairs(plugin, chunks, host_alignments(truths), overlaps)
    assert len(plugin.diagnostics) == len(truths)
    for i, rec in enumerate(plugin.diagnostics):
        assert RECORD_KEYS <= set(rec) and rec["pair"] == i and rec["ms"] >= 0
    json.dumps(plugin.diagnostics, allow_nan=False)
    json.dumps([inv.to_dict() for inv in plugin.chunk_invariants.values()], allow_nan=False)
    s = plugin.summary()
    assert s["pairs"] == len(truths) and sum(s["sources"].values()) == len(truths)


def test_each_chunk_is_extracted_once(chain, monkeypatch):
    chunks, truths, overlaps, _, _ = chain
    calls = []
    real = plugin_mod.estimate_invariants

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(plugin_mod, "estimate_invariants", counting)
    plugin = SGIAPlugin(mode="sequential")
    run_pairs(plugin, chunks, host_alignments(truths), overlaps)
    assert len(calls) == len(chunks)
    run_pairs(plugin, chunks, host_alignments(truths), overlaps)      # a re-run hits the cache
    assert len(calls) == len(chunks)


def test_metric_scale_puts_the_trajectory_in_metres(chain):
    chunks, truths, overlaps, _, scales = chain
    plugin = SGIAPlugin(mode="sequential", camera_height=1.65)
    assert plugin.metric_scale() is None                 # nothing seen yet
    run_pairs(plugin, chunks, host_alignments(truths), overlaps)
    m = plugin.metric_scale()
    assert m == pytest.approx(1.0 / scales[0], rel=5e-3)  # chunk 0 units -> metres
    assert all(rec["metric_scale"] == m for rec in plugin.diagnostics[1:])
    poses = plugin.to_metric(chunks[0].cam_to_world)
    assert np.allclose(poses[:, :3, 3], chunks[0].cam_to_world[:, :3, 3] * m)
    assert SGIAPlugin(mode="sequential").metric_scale() is None
    with pytest.raises(ValueError, match="camera_height"):
        SGIAPlugin(mode="sequential").to_metric(chunks[0].cam_to_world)


def test_metric_scale_when_chunk_0_has_no_ground(chain):
    chunks, truths, overlaps, _, scales = chain
    blind = sc.make_chunk(sc.trajectory(12, pitch_deg=60.0), 64, 128, unit_scale=scales[0])
    plugin = SGIAPlugin(mode="sequential", camera_height=1.65)
    run_pairs(plugin, [blind] + chunks[1:], host_alignments(truths), overlaps)
    assert plugin.diagnostics[0]["source"] == "fallback" and plugin.diagnostics[0]["reason"].startswith("chunk a")
    # chunk 1's height, carried to chunk 0 through the host's scale of pair 0
    expected = 1.65 / (plugin.chunk_invariants[1].g * plugin.diagnostics[0]["s_final"])
    assert plugin.metric_scale() == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("scene", ["sky", "occluded"])
def test_no_ground_keeps_the_host_transform_and_records_why(chain, scene, caplog):
    chunks, truths, overlaps, _, scales = chain
    if scene == "sky":
        bad = sc.make_chunk(sc.trajectory(12, pitch_deg=60.0), 64, 128, unit_scale=scales[1])
    else:
        bad = sc.make_chunk(sc.trajectory(12, step=0.1), 64, 128, unit_scale=scales[1], obstacle=sc.Obstacle(z=2.0))
    H = host_alignments(truths)[0]
    plugin = SGIAPlugin(mode="sequential")
    with caplog.at_level(logging.INFO, logger="sgia_plugin"):
        out = plugin.post_irls_alignment(pipeline=None, pair_index=0, alignment=H, chunk_a=chunks[0], chunk_b=bad,
                                         overlap=overlaps[0], record=None)
    assert out is None                                  # None: the host's transform is kept
    rec = plugin.diagnostics[0]
    assert rec["source"] == "fallback" and rec["reason"].startswith("chunk b: ")
    assert rec["s_final"] == rec["s_host"] == H.s and rec["s_sgia"] is None and rec["alpha"] == 0.0
    assert "keeping the host transform" in caplog.text


@pytest.mark.parametrize("damage", ["nan", "inf", "zero_conf"])
def test_damaged_chunks_never_raise_or_give_nan(chain, damage):
    chunks, truths, overlaps, _, _ = chain
    b = chunks[1]
    pts, conf = b.world_points.copy(), b.conf.copy()
    if damage == "nan":
        pts[:] = np.nan
    elif damage == "inf":
        pts[:, ::2] = np.inf
        pts[:, 1::2] = -np.inf
    else:
        conf[:] = 0.0
    bad = type(b)(world_points=pts, conf=conf, cam_to_world=b.cam_to_world, frame_indices=b.frame_indices)
    plugin = SGIAPlugin(mode="sequential")
    out = plugin.post_irls_alignment(pipeline=None, pair_index=0, alignment=host_alignments(truths)[0],
                                     chunk_a=chunks[0], chunk_b=bad, overlap=overlaps[0], record=None)
    assert out is None and plugin.diagnostics[0]["source"] == "fallback" and plugin.diagnostics[0]["reason"]
    json.dumps(plugin.diagnostics, allow_nan=False)


def test_an_internal_error_is_recorded_and_reaches_the_guard(chain, monkeypatch, caplog):
    """SGIA records its failure (source 'error' and the reason) and re-raises it: the hook's
    guard keeps the host's transform and counts the fallback on the pair's record."""
    chunks, truths, overlaps, _, _ = chain

    def boom(*args, **kwargs):
        raise RuntimeError("synthetic failure")

    monkeypatch.setattr(plugin_mod, "decide_scale", boom)
    plugin = SGIAPlugin(mode="sequential")
    with pytest.raises(RuntimeError, match="synthetic failure"):
        plugin.post_irls_alignment(pipeline=None, pair_index=3, alignment=host_alignments(truths)[0],
                                   chunk_a=chunks[0], chunk_b=chunks[1], overlap=overlaps[0], record=None)
    assert plugin.diagnostics[0]["source"] == "error"
    assert plugin.diagnostics[0]["reason"] == "RuntimeError: synthetic failure"
    assert plugin.diagnostics[0]["s_final"] == plugin.diagnostics[0]["s_host"]
    pm, ledger = make_plugin_manager(), Ledger()
    pm.register(plugin, name="sgia")
    with caplog.at_level(logging.WARNING):
        out = call_guarded(pm, ledger, "post_irls_alignment", 3, validate=valid_sim3, pipeline=None, pair_index=3,
                           alignment=host_alignments(truths)[0], chunk_a=chunks[0], chunk_b=chunks[1],
                           overlap=overlaps[0], record=ledger.pair(3))
    assert out is None and ledger.fallbacks == {"post_irls_alignment": 1}
    rec = ledger.pair(3)
    assert rec.source.value == "fallback" and rec.events[0].reason == "RuntimeError: synthetic failure"
    assert rec.details["sgia"]["source"] == "error"
    assert "synthetic failure" in caplog.text


def test_same_input_same_seed_bit_identical(chain):
    chunks, truths, overlaps, _, _ = chain
    a = run_pairs(SGIAPlugin(mode="sequential"), chunks, host_alignments(truths), overlaps)
    b = run_pairs(SGIAPlugin(mode="sequential"), chunks, host_alignments(truths), overlaps)
    for x, y in zip(a, b):
        assert x.s == y.s and np.array_equal(x.R, y.R) and np.array_equal(x.t, y.t)


def test_hook_through_pluggy(chain):
    chunks, truths, overlaps, _, _ = chain
    pm = make_plugin_manager()
    pm.register(SGIAPlugin(mode="sequential"), name="sgia")
    out = pm.hook.post_irls_alignment(pipeline=None, pair_index=0, alignment=host_alignments(truths)[0],
                                      chunk_a=chunks[0], chunk_b=chunks[1], overlap=overlaps[0], record=None)
    assert isinstance(out, Sim3) and math.isfinite(out.s)


def _small_vggt_long(tmp_path, n_frames=60, chunk_size=20, overlap=10):
    from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
    from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory

    model = SimulatedModel(load_trajectory(max_frames=n_frames), SimConfig(height=24, width=80))
    return VGGT_Long(None, tmp_path, default_config(chunk_size, overlap), model=model,
                     img_list=model.image_paths()[:n_frames])


def test_install_and_uninstall_restore_the_pipeline(tmp_path):
    p = _small_vggt_long(tmp_path)
    before = dict(vars(p))
    plugin = sgia_plugin.install(p, alpha=0.8, seed=3)
    assert plugin.installed and plugin.config.alpha == 0.8 and plugin.config.seed == 3
    assert get_attachment(p) is not None
    plugin.uninstall()
    assert not plugin.installed and get_attachment(p) is None
    assert set(vars(p)) == set(before) and all(vars(p)[k] is before[k] for k in before)
    plugin.uninstall()                                   # idempotent
    with pytest.raises(TypeError, match="unknown field"):
        sgia_plugin.install(p, alpah=1.0)
    assert get_attachment(p) is None
    with pytest.raises(TypeError):
        sgia_plugin.install(object())


def test_install_on_the_in_tree_loop_replaces_every_sequential_scale(tmp_path):
    p = _small_vggt_long(tmp_path)
    plugin = sgia_plugin.install(p)
    try:
        p.run()
    finally:
        plugin.uninstall()
    n_pairs = len(p.chunk_indices) - 1
    assert len(plugin.diagnostics) == n_pairs and len(plugin.chunk_invariants) == n_pairs + 1
    assert all(not rec["source"].startswith("fallback") for rec in plugin.diagnostics)
    # the host's accumulated scales are the products of SGIA's (within float rounding)
    cum = np.cumprod([rec["s_final"] for rec in plugin.diagnostics])
    assert np.allclose([s for s, _, _ in p.sim3_list], cum, rtol=1e-12)


def test_a_chunk_without_ground_is_bridged_not_accumulated(chain):
    """Chunk 2 looks at the sky: pair 1 keeps the host's scale, pair 2 is anchored on chunk 1's
    ground, so from chunk 3 on the cumulative scale is g_0 / g_k again."""
    chunks, truths, overlaps, _, scales = chain
    blind = sc.make_chunk(sc.trajectory(12, pitch_deg=60.0), 64, 128, unit_scale=scales[2],
                          frame_indices=chunks[2].frame_indices)
    seq = chunks[:2] + [blind] + chunks[3:]
    hosts = host_alignments(truths)
    plugin = SGIAPlugin(mode="sequential", use_width=False)
    outs = run_pairs(plugin, seq, hosts, overlaps)
    src = [r["source"] for r in plugin.diagnostics]
    assert src[0] == "ground" and src[1] == "fallback" and src[2] == "bridge"
    assert plugin.diagnostics[1]["reason"].startswith("chunk b")
    assert outs[1] is None and "anchored on chunk 1" in plugin.diagnostics[2]["note"]
    s = [o.s if o is not None else h.s for o, h in zip(outs, hosts)]
    g = {k: plugin.chunk_invariants[k].g for k in (0, 3, 4, 5)}
    for k in (3, 4, 5):
        assert np.prod(s[:k]) == pytest.approx(g[0] / g[k], rel=1e-12)
    # disabled: the host's error on the blind chunk carries on
    plain = SGIAPlugin(mode="sequential", use_width=False, max_bridge_chunks=0)
    run_pairs(plain, seq, hosts, overlaps)
    assert plain.diagnostics[2]["source"] == "fallback" and plain.diagnostics[2]["reason"].startswith("chunk a")
