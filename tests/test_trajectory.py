"""The trajectory type: frame convention, unit, metric scaling in one place."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from chunk_adapters.core.trajectory import PoseFrame, Trajectory, Unit


def _poses(n: int = 5, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = rng.normal(size=(n, 3)) * 10
    return T


def test_to_metric_scales_centres_only_and_marks_the_unit():
    T = _poses()
    out = Trajectory(T).to_metric(1.65)
    assert out.unit is Unit.METRES and out.frame is PoseFrame.C2W
    np.testing.assert_array_equal(out.poses[:, :3, :3], T[:, :3, :3])
    np.testing.assert_allclose(out.poses[:, :3, 3], 1.65 * T[:, :3, 3], rtol=1e-15)
    with pytest.raises(ValueError, match="already in metres"):
        out.to_metric(2.0)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="finite positive"):
            Trajectory(T).to_metric(bad)


def test_world_to_camera_round_trip_and_metric_scaling_of_w2c():
    T = _poses(seed=3)
    w2c = Trajectory(T).world_to_camera()
    assert w2c.frame is PoseFrame.W2C
    np.testing.assert_allclose(w2c.poses @ T, np.tile(np.eye(4), (len(T), 1, 1)), atol=1e-12)
    np.testing.assert_allclose(w2c.camera_to_world().poses, T, atol=1e-12)
    np.testing.assert_allclose(w2c.centers, T[:, :3, 3], atol=1e-12)
    m = w2c.to_metric(2.0)                       # scaled about the world origin whatever the frame
    assert m.frame is PoseFrame.W2C and m.unit is Unit.METRES
    np.testing.assert_allclose(m.centers, 2.0 * T[:, :3, 3], atol=1e-12)


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match=r"\(N,4,4\), got shape \(3, 3, 4\)"):
        Trajectory(np.zeros((3, 3, 4)))
    with pytest.raises(ValueError, match="timestamps must be"):
        Trajectory(_poses(4), timestamps=np.arange(3.0))
