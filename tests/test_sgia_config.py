"""SGIAConfig: paper defaults, validation, construction helpers."""

import pytest

from sgia_plugin import KITTI_CAMERA_HEIGHT_M, SGIAConfig


def test_paper_defaults():
    c = SGIAConfig()
    assert (c.rho, c.tau, c.candidate_budget) == (0.3, 40.0, 10_000)
    assert (c.lambda_g, c.lambda_w, c.alpha) == (0.7, 0.3, 1.0)
    assert c.adaptive_alpha is False and 0 <= c.min_alpha <= c.max_alpha <= 1
    assert c.use_width is True and c.camera_height is None and c.seed == 0
    assert c.camera_down == (0.0, 1.0, 0.0)
    assert KITTI_CAMERA_HEIGHT_M == 1.65


@pytest.mark.parametrize("field,value", [
    ("rho", 0.0), ("rho", 1.5), ("tau", 100.0), ("candidate_budget", 2), ("ransac_iterations", 0),
    ("ransac_threshold_ratio", -0.1), ("alpha", 1.2), ("min_alpha", -0.1), ("lambda_g", 0.0),
    ("camera_height", 0.0), ("camera_height", float("nan")), ("seed", -1), ("max_normal_angle_deg", 0.0),
    ("camera_down", (0.0, 0.0, 0.0)), ("refit_shrink", 0.0), ("width_percentile", 50.0),
])
def test_out_of_range_values_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        SGIAConfig(**{field: value})


def test_max_alpha_below_min_alpha_raises():
    with pytest.raises(ValueError, match="max_alpha"):
        SGIAConfig(min_alpha=0.8, max_alpha=0.5)


def test_from_mapping_and_with():
    c = SGIAConfig.from_mapping({"alpha": 0.5}, seed=3)
    assert c.alpha == 0.5 and c.seed == 3
    assert c.with_(alpha=0.25).alpha == 0.25 and c.alpha == 0.5
    with pytest.raises(TypeError, match="unknown field"):
        SGIAConfig.from_mapping(alpah=0.5)
    d = c.to_dict()
    assert d["alpha"] == 0.5 and d["camera_down"] == [0.0, 1.0, 0.0]


def test_solve_settings_nest_as_one_field():
    import json

    from sgia_plugin import GlobalSettings

    assert SGIAConfig().solve == GlobalSettings()
    c = SGIAConfig.from_mapping({"solve": {"loss": "huber", "iterations": 7}})
    assert isinstance(c.solve, GlobalSettings) and (c.solve.loss, c.solve.iterations) == ("huber", 7)
    assert c.solve.bias_prior == GlobalSettings().bias_prior                  # the others keep their defaults
    assert SGIAConfig(solve=GlobalSettings(loss="l2")).solve.loss == "l2"
    # with_: a mapping changes those fields of the current settings, a GlobalSettings replaces them
    d = c.with_(solve={"bias_prior": 0.05}).solve
    assert (d.loss, d.iterations, d.bias_prior) == ("huber", 7, 0.05)
    assert c.with_(solve=GlobalSettings(iterations=3)).solve == GlobalSettings(iterations=3)
    # to_dict is JSON-friendly and round-trips
    data = json.loads(json.dumps(c.to_dict()))
    assert data["solve"]["loss"] == "huber" and SGIAConfig.from_mapping(data) == c


def test_solve_settings_errors_name_the_field():
    with pytest.raises(TypeError, match=r"SGIAConfig\.solve: unknown field\(s\) \['bogus'\]"):
        SGIAConfig.from_mapping(solve={"bogus": 1})
    with pytest.raises(TypeError, match=r"SGIAConfig\.solve: unknown field\(s\) \['bogus'\]"):
        SGIAConfig().with_(solve={"bogus": 1})
    with pytest.raises(TypeError, match=r"SGIAConfig\.solve=3: must be a GlobalSettings or a mapping"):
        SGIAConfig(solve=3)
    with pytest.raises(ValueError, match=r"GlobalSettings\.iterations=0: must be an integer >= 1"):
        SGIAConfig(solve={"iterations": 0})
    # the flat names are not fields: the error names them and the key to use
    with pytest.raises(TypeError, match=r"unknown field\(s\) \['global_loss'\].*solve=\{'loss': \.\.\.\}"):
        SGIAConfig.from_mapping(global_loss="huber")
    with pytest.raises(TypeError, match=r"unknown field\(s\) \['global_iterations'\]"):
        SGIAConfig().with_(global_iterations=5)
