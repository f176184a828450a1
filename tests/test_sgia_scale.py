"""Scale fusion and injection: direction, exactness, blending, fallbacks."""

import math

import numpy as np
import pytest
import sgia_scenes as sc
from scipy.spatial.transform import Rotation

from chunk_adapters.core.sim3 import Sim3
from sgia_plugin import Invariants, SGIAConfig, decide_scale, estimate_invariants, fuse_scale, inject_scale
from sgia_plugin.solve.pairwise import blend_alpha
from sgia_plugin.status import Decision


def inv(g, w=None, conf_g=1.0, conf_w=1.0, reason=None, width_reason=None):
    return Invariants(g=g, conf_g=conf_g, w=w, conf_w=conf_w if w else 0.0, reason=reason,
                      width_reason=width_reason if w or width_reason else "no width")


def host(s=1.3, seed=0):
    R = Rotation.from_rotvec(np.random.default_rng(seed).normal(0, 0.3, 3)).as_matrix()
    return Sim3(s, R, np.array([0.4, -0.2, 3.0]))


def test_inject_scale_keeps_rotation_and_the_centroid():
    H = host()
    c2 = np.array([0.3, 1.2, 7.5])
    out = inject_scale(H, 0.77, c2)
    assert out.s == 0.77 and np.array_equal(out.R, H.R)
    assert np.allclose(out.apply(c2), H.apply(c2), atol=1e-12)


def test_direction_is_g_a_over_g_b():
    """Chunk b in units twice chunk a's: the camera height reads 2x in b; s maps b into a: 1/2."""
    d = decide_scale(host(0.55), inv(1.0), inv(2.0), SGIAConfig(use_width=False))
    assert d.source == "ground" and d.s_sgia == 0.5 and d.s_final == 0.5 and d.alpha == 1.0


def test_alpha_one_is_exactly_the_invariant_ratio_and_alpha_blends():
    a, b = inv(1.3), inv(1.0)
    assert decide_scale(host(1.25), a, b, SGIAConfig(use_width=False)).s_final == 1.3
    d = decide_scale(host(1.25), a, b, SGIAConfig(use_width=False, alpha=0.25))
    assert math.isclose(d.s_final, 0.25 * 1.3 + 0.75 * 1.25, rel_tol=1e-15)
    d0 = decide_scale(host(1.25), a, b, SGIAConfig(use_width=False, alpha=0.0))
    assert d0.s_final == 1.25


def test_adaptive_alpha_follows_the_confidence():
    cfg = SGIAConfig(adaptive_alpha=True, min_alpha=0.4, max_alpha=0.9)
    assert blend_alpha(inv(1.0, conf_g=1.0), inv(1.0, conf_g=1.0), cfg) == pytest.approx(0.9)
    assert blend_alpha(inv(1.0, conf_g=0.0), inv(1.0, conf_g=0.5), cfg) == pytest.approx(0.4)
    assert blend_alpha(inv(1.0, conf_g=0.5), inv(1.0, conf_g=0.8), cfg) == pytest.approx(0.65)


def test_width_fusion_weights_and_guards():
    cfg = SGIAConfig()
    a, b = inv(1.0, w=4.0, conf_w=0.5), inv(1.0, w=3.9, conf_w=1.0)
    s, source, r_g, r_w, wg, ww, note = fuse_scale(a, b, cfg)
    assert source == "ground+width" and r_g == 1.0 and r_w == pytest.approx(4.0 / 3.9)
    assert ww / wg == pytest.approx(0.3 * 0.5 / 0.7) and wg + ww == pytest.approx(1.0)
    assert s == pytest.approx(wg * 1.0 + ww * 4.0 / 3.9)
    # a width ratio far from the ground ratio is dropped (an intersection, a parked truck)
    s, source, *_, note = fuse_scale(inv(1.0, w=4.0), inv(1.0, w=3.0), cfg)
    assert source == "ground" and s == 1.0 and "disagrees" in note
    # no width in one chunk, or width disabled: ground only
    assert fuse_scale(inv(1.0, w=4.0), inv(1.0), cfg)[1] == "ground"
    assert fuse_scale(inv(1.0, w=4.0), inv(1.0, w=4.0), SGIAConfig(use_width=False))[1] == "ground"


def test_fallbacks_keep_the_host_scale_and_say_why():
    H = host(1.1)
    d = decide_scale(H, inv(None, reason="no plane"), inv(1.0), SGIAConfig())
    assert d.fallback and d.s_final == 1.1 and d.s_sgia is None and d.reason == "chunk a: no plane"
    d = decide_scale(H, inv(1.0), inv(None, reason="too few candidates"), SGIAConfig())
    assert d.source is Decision.FALLBACK and d.reason == "chunk b: too few candidates"
    d = decide_scale(H, inv(1.0), inv(0.5), SGIAConfig(use_width=False))   # 2.0 vs host 1.1
    assert d.fallback and d.reason == "disagrees with the host"
    d = decide_scale(H, inv(1.0), inv(0.5), SGIAConfig(use_width=False, max_host_deviation=None))
    assert not d.fallback and d.s_final == 2.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_two_chunks_with_known_relative_scale(seed):
    """The corrected transform has the true scale to 1e-3, the host's rotation, and maps the
    overlap centroid where the host's transform does."""
    chunks, truths, overlaps, _ = sc.make_chain(2, chunk_size=16, overlap=8, scales=[0.4, 1.3], H=96, W=192,
                                                seed=seed, noise_std=0.003, outlier_ratio=0.05, yaw_rate_deg=0.5)
    truth = truths[0]
    H = Sim3(truth.s * 1.04, truth.R, truth.t)            # the host's overlap scale is 4 % off
    cfg = SGIAConfig(use_width=False)
    a = estimate_invariants(chunks[0].world_points, chunks[0].conf, chunks[0].cam_to_world, cfg)
    b = estimate_invariants(chunks[1].world_points, chunks[1].conf, chunks[1].cam_to_world, cfg)
    d = decide_scale(H, a, b, cfg)
    c2 = overlaps[0].centroid_b()
    out = inject_scale(H, d.s_final, c2)
    assert abs(out.s / truth.s - 1.0) < 1e-3
    assert np.array_equal(out.R, H.R)
    assert np.allclose(out.apply(c2), H.apply(c2), rtol=0, atol=1e-9 * np.linalg.norm(H.apply(c2)))
