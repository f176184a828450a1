import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from chunk_adapters.align.irls import irls_config_from_host, weighted_align_point_maps
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.reference_hosts.vggt_long import default_config

TRUE = Sim3(1.37, Rotation.from_rotvec([0.05, -0.3, 0.02]).as_matrix(), [0.4, -0.1, 2.0])


def _maps(rng, frames=6, h=20, w=30):
    pts_b = rng.normal(0, 3, size=(frames, h, w, 3)).astype(np.float32)
    pts_a = TRUE.apply(pts_b.astype(np.float64)).astype(np.float32)
    conf = rng.uniform(1.0, 10.0, size=(frames, h, w)).astype(np.float32)
    return pts_a, pts_b, conf


def test_recovers_sim3_on_clean_data():
    rng = np.random.default_rng(0)
    pa, pb, c = _maps(rng)
    s, R, t = weighted_align_point_maps(pa, c, pb, c, conf_threshold=0.5, config=default_config())
    assert abs(s - TRUE.s) < 1e-6
    assert np.allclose(R, TRUE.R, atol=1e-6)
    assert np.allclose(t, TRUE.t, atol=1e-5)


def test_robust_to_20_percent_outliers():
    rng = np.random.default_rng(1)
    pa, pb, c = _maps(rng)
    noisy = pa + rng.normal(0, 0.01, pa.shape).astype(np.float32)
    out = rng.random(pa.shape[:3]) < 0.2
    noisy[out] += rng.normal(0, 5.0, size=(int(out.sum()), 3)).astype(np.float32)
    s, R, t = weighted_align_point_maps(noisy, c, pb, c, conf_threshold=0.5, config=default_config())
    # plain weighted Umeyama (no IRLS) for comparison
    from chunk_adapters.core.sim3 import umeyama
    plain = umeyama(pb.reshape(-1, 3), noisy.reshape(-1, 3), weights=c.reshape(-1))
    assert abs(s - TRUE.s) < 0.01 * TRUE.s
    assert abs(s - TRUE.s) < abs(plain.s - TRUE.s)
    assert np.degrees(np.arccos(np.clip((np.trace(R @ TRUE.R.T) - 1) / 2, -1, 1))) < 0.5


def test_se3_when_using_sim3_false():
    rng = np.random.default_rng(2)
    rigid = Sim3(1.0, TRUE.R, TRUE.t)
    pb = rng.normal(0, 3, size=(4, 10, 12, 3))
    pa = rigid.apply(pb)
    c = np.full(pb.shape[:3], 3.0)
    old_style = {"Model": {"using_sim3": False}}
    s, R, t = weighted_align_point_maps(pa, c, pb * 1.0, c, None, 0.1, config=old_style)
    assert s == 1.0 and np.allclose(R, rigid.R, atol=1e-8) and np.allclose(t, rigid.t, atol=1e-8)
    s2, _, _ = weighted_align_point_maps(pa, c, pb, c, None, 0.1, config=default_config(using_sim3=False))
    assert s2 == 1.0


def test_confidence_threshold_and_errors():
    rng = np.random.default_rng(3)
    pa, pb, c = _maps(rng)
    with pytest.raises(ValueError, match="No matching point pairs"):
        weighted_align_point_maps(pa, c, pb, c, conf_threshold=1e9)
    with pytest.raises(ValueError, match="must be \\(B,H,W,3\\)"):
        weighted_align_point_maps(pa[..., :2], c, pb, c, None, 0.1)
    with pytest.raises(ValueError, match="align_method"):
        irls_config_from_host({"Model": {"align_method": "affine"}})
    cfg = irls_config_from_host({"Model": {"IRLS": {"delta": 0.2, "max_iters": 7, "tol": "1e-6"}}})
    assert (cfg.delta, cfg.max_iters, cfg.tol, cfg.with_scale) == (0.2, 7, 1e-6, True)


def test_nan_points_are_ignored():
    rng = np.random.default_rng(4)
    pa, pb, c = _maps(rng)
    pa[0, :5] = np.nan
    s, R, t = weighted_align_point_maps(pa, c, pb, c, None, 0.5)
    assert abs(s - TRUE.s) < 1e-6
