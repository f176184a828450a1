"""ChunkPrediction validation names the bad field and value."""

import numpy as np
import pytest

from chunk_adapters.core.overlap import Overlap
from chunk_adapters.core.prediction import ChunkPrediction, ChunkValidationError


def make(F=3, H=4, W=5):
    return ChunkPrediction(world_points=np.zeros((F, H, W, 3), np.float32), conf=np.ones((F, H, W), np.float32),
                           cam_to_world=np.tile(np.eye(4), (F, 1, 1)), frame_indices=np.arange(F))


def test_valid_chunk_passes():
    c = make().validate()
    assert c.num_frames == 3 and c.image_shape == (4, 5)


@pytest.mark.parametrize("field,value,match", [
    ("world_points", np.zeros((3, 4, 5, 2)), r"world_points: expected shape \(F,H,W,3\), got \(3, 4, 5, 2\)"),
    ("world_points", np.zeros((0, 4, 5, 3)), "empty"),
    ("conf", np.ones((3, 4, 6)), r"conf: expected shape \(3,4,5\), got \(3, 4, 6\)"),
    ("cam_to_world", np.tile(np.eye(4), (2, 1, 1)), r"cam_to_world: expected shape \(3,4,4\)"),
    ("frame_indices", np.arange(4), r"frame_indices: expected shape \(3,\)"),
    ("world_points", np.array([["a"]], dtype=object), "dtype object"),
    ("world_points", np.zeros((3, 4, 5, 3), dtype=bool), "expected a float array, got dtype bool"),
    ("images", np.zeros((3, 4, 5, 3)), r"images: expected shape \(3,3,4,5\)"),
])
def test_bad_fields_are_named(field, value, match):
    c = make()
    setattr(c, field, value)
    with pytest.raises(ChunkValidationError, match=match):
        c.validate()


def test_nan_ratio_is_reported():
    c = make()
    c.world_points[:2] = np.nan
    with pytest.raises(ChunkValidationError, match=r"world_points: 66.7% of values are NaN/inf \(limit 50%\)"):
        c.validate()
    c2 = make()
    c2.world_points[0, 0, 0] = np.nan
    c2.validate()  # a few NaN are tolerated


def test_non_rigid_pose_is_rejected():
    c = make()
    c.cam_to_world[1, :3, :3] *= 1.1
    with pytest.raises(ChunkValidationError, match=r"cam_to_world\[1\]: rotation block is not rigid \(det=1.331"):
        c.validate()


def test_from_vggt_long_reads_world_to_camera_3x4():
    F = 2
    w2c = np.tile(np.eye(4)[:3], (F, 1, 1))
    w2c[1, :, 3] = [0, 0, -2.0]  # camera 1 at z = +2
    d = {"world_points": np.zeros((F, 2, 2, 3), np.float32), "world_points_conf": np.ones((F, 2, 2, 1)),
         "extrinsic": w2c}
    c = ChunkPrediction.from_vggt_long(d)
    assert np.allclose(c.camera_centers[1], [0, 0, 2.0]) and c.conf.shape == (F, 2, 2)
    with pytest.raises(ChunkValidationError, match="missing key 'extrinsic'"):
        ChunkPrediction.from_vggt_long({"world_points": 1, "world_points_conf": 1})


def test_overlap_centroid_is_confidence_weighted():
    pa = np.zeros((1, 1, 2, 3))
    pb = np.array([[[[0, 0, 0], [4, 0, 0]]]], float)
    ov = Overlap(pa, np.array([[[1.0, 9.0]]]), pb, np.array([[[1.0, 1.0]]]), conf_threshold=0.5)
    assert np.allclose(ov.centroid_b(), [3.0, 0, 0])  # weights sqrt(1*1)=1 and sqrt(9*1)=3


def test_the_compiled_value_checks_take_the_same_decisions_as_numpys():
    """validate's one-pass check of the usual chunk answers as the numpy checks: a clean chunk
    passes either way, and each defect is named with the numpy path's message."""
    pytest.importorskip("numba")
    from chunk_adapters.core.prediction import ChunkPrediction, ChunkValidationError

    rng = np.random.default_rng(7)
    pts = rng.normal(size=(3, 8, 9, 3)).astype(np.float32)
    conf = (1 + rng.uniform(size=(3, 8, 9))).astype(np.float32)
    poses = np.tile(np.eye(4), (3, 1, 1))

    def chunk(p, c):
        return ChunkPrediction(world_points=p, conf=c, cam_to_world=poses, frame_indices=np.arange(3))

    assert ChunkPrediction._values_plainly_valid(pts, conf, True)
    chunk(pts, conf).validate()
    bad = conf.copy()
    bad[1, 2, 3] = -0.5
    assert not ChunkPrediction._values_plainly_valid(pts, bad, True)
    with pytest.raises(ChunkValidationError, match="conf: 1 of 216 values are negative"):
        chunk(pts, bad).validate()
    with pytest.raises(ChunkValidationError, match="no pixel has a positive confidence"):
        chunk(pts, np.zeros_like(conf)).validate()
    chunk(pts, np.zeros_like(conf)).validate(require_usable=False)
    nan = pts.copy()
    nan[0] = np.nan
    assert not ChunkPrediction._values_plainly_valid(nan, conf, True)
    chunk(nan, conf).validate()                                     # a third NaN: under the 50 % limit
    nan[1] = np.nan
    with pytest.raises(ChunkValidationError, match="world_points: 66.7% of values are NaN/inf"):
        chunk(nan, conf).validate()
