"""TTAConfig's validation errors name the field and the value (needs torch)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch", reason="TTA tests need torch")

from test_reliability_validation import raises  # noqa: E402

import tta_plugin as tta  # noqa: E402


@pytest.mark.parametrize("kw,text", [
    ({"lr": "1e-4"}, "TTAConfig.lr: expected a finite number > 0, got '1e-4'"),
    ({"lr": float("inf")}, "TTAConfig.lr: expected a finite number > 0, got inf"),
    ({"steps": True}, "TTAConfig.steps: expected an int >= 0, got True"),
    ({"accumulate": "no"}, "TTAConfig.accumulate: expected True or False, got 'no'"),
    ({"measure_after": None}, "TTAConfig.measure_after: expected True or False, got None"),
    ({"betas": "ab"}, "TTAConfig.betas: expected two numbers in [0, 1), got 'ab'"),
    ({"grad_clip": float("nan")}, "TTAConfig.grad_clip: expected None or a finite number > 0, got nan"),
    ({"w_photo": 0.0, "w_geo": 0.0, "w_smooth": 0.0}, "TTAConfig.w_photo: expected a weight > 0 in at least one of "
                                                      "w_photo, w_geo, w_smooth (all three are 0), got 0.0"),
    ({"oom_resolutions": ("x",)}, "TTAConfig.oom_resolutions: expected a sequence of widths (ints) >= 14, got ('x',)"),
])
def test_tta_config_errors_name_the_field_and_value(kw, text):
    with raises(ValueError, text):
        tta.TTAConfig(**kw)


def test_tta_config_accepts_numpy_scalars():
    c = tta.TTAConfig(lr=np.float32(1e-3), steps=np.int64(2), revert_on_divergence=np.bool_(False))
    assert c.steps == 2 and c.revert_on_divergence == False  # noqa: E712 - np.bool_


