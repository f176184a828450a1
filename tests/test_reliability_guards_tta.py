"""TTA's own guard inside the in-tree VGGT-Long loop (needs torch; the torch-free guard
tests are in ``test_reliability_guards.py``)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="TTA tests need torch")

from test_reliability_guards import pipeline  # noqa: E402,F401  (fixture)


def test_tta_internal_failure_is_a_skip_reason_not_a_crash(pipeline):
    """TTA whose frames cannot be loaded (the simulated model's image paths do not exist):
    TTA's own guard records the error per chunk ('error: FileNotFoundError ...' naming the
    file), nothing reaches the adapter's guard, the host completes."""
    import tta_plugin

    model = torch.nn.Sequential(torch.nn.LayerNorm(4))
    plugin = tta_plugin.install(pipeline, model=model, source="current", resolution=28)
    try:
        pipeline.run()
    finally:
        plugin.uninstall()
    reasons = [s.skip_reason for s in plugin.stats]
    assert len(reasons) == 5 and all(r.startswith("error: FileNotFoundError") for r in reasons)
    assert "sim/000008.png" in reasons[0]               # the centre frames of chunk 0
    assert np.isfinite(pipeline.camera_poses()).all()
