"""The prediction <-> original pixel map of the hosts' preprocessing (vggt_align.export.preprocess).

The expected sizes are written here from the rule VGGT documents for
``load_and_preprocess_images(mode="crop")`` -- "sets width to 518px and center crops height if
needed", "maintaining aspect ratio", "dimensions are adjusted to be divisible by 14" -- not from
its code; and the sub-pixel claim (resizing scales continuous coordinates, pixel centres at +0.5)
is checked on PIL's own bicubic resize, the one VGGT's loader uses.
"""

from __future__ import annotations

import numpy as np
import pytest

from vggt_align.export.preprocess import PixelMap, PreprocessRule, crop_size, pixel_map


def documented_crop(width: int, height: int) -> tuple[int, int, int]:
    """(height after the resize to width 518, rows cropped on top, final height), from VGGT's docstring."""
    h = 518 * height / width                      # keep the aspect ratio at width 518
    h14 = int(14 * round(h / 14))                 # nearest multiple of 14
    if h14 > 518:                                 # centre-crop the height to 518
        return h14, (h14 - 518) // 2, 518
    return h14, 0, h14


@pytest.mark.parametrize("size", [(1241, 376), (1242, 375), (1226, 370), (1920, 1080), (640, 480), (480, 640),
                                  (1000, 1400), (518, 518), (333, 1000)])
def test_crop_rule_matches_the_documented_rule(size):
    assert crop_size(*size) == documented_crop(*size)


def test_kitti_becomes_518_by_154_and_its_intrinsics_map_per_axis():
    assert documented_crop(1241, 376) == (154, 0, 154)
    m = pixel_map("crop", 1241, 376, 518, 154)
    K_pred = np.array([[303.6, 0.0, 259.0], [0.0, 301.2, 77.0], [0.0, 0.0, 1.0]])
    before = K_pred.copy()
    K = m.intrinsics_to_original(K_pred)
    assert np.array_equal(K_pred, before)                      # a copy, never in place
    assert K[0, 0] == pytest.approx(303.6 * 1241 / 518, rel=1e-12)
    assert K[1, 1] == pytest.approx(301.2 * 376 / 154, rel=1e-12)
    assert K[0, 2] == pytest.approx(1241 / 2, rel=1e-12)       # the image centre maps to the image centre
    assert K[1, 2] == pytest.approx(376 / 2, rel=1e-12)
    assert 518 / 1241 != pytest.approx(154 / 376, rel=1e-3)    # the two axes really scale differently


def test_a_blob_lands_where_the_map_says_after_pils_bicubic_resize():
    from PIL import Image

    W0, H0 = 1241, 376
    x0, y0 = 700.3, 201.7                                       # continuous coordinates of the blob centre
    u, v = np.meshgrid(np.arange(W0) + 0.5, np.arange(H0) + 0.5)
    img = np.exp(-((u - x0) ** 2 + (v - y0) ** 2) / (2 * 6.0 ** 2))
    small = np.asarray(Image.fromarray(img.astype(np.float32), mode="F").resize((518, 154), Image.BICUBIC))
    us, vs = np.meshgrid(np.arange(518) + 0.5, np.arange(154) + 0.5)
    w = np.clip(small, 0, None)
    centroid = np.array([(w * us).sum() / w.sum(), (w * vs).sum() / w.sum()])
    m = pixel_map("crop", W0, H0, 518, 154)
    assert np.abs(centroid - m.to_prediction([x0, y0])).max() < 0.05
    assert np.abs(m.to_original(m.to_prediction([x0, y0])) - [x0, y0]).max() < 1e-9


def test_tall_images_are_cropped_and_mixed_sizes_padded():
    m = pixel_map("crop", 480, 640, 518, 518)                   # 518 x 686 -> rows 84.. kept
    assert documented_crop(480, 640) == (686, 84, 518)
    assert m.oy == -84 and m.sy == pytest.approx(686 / 640)
    # a 1241 x 376 image in a chunk whose largest image is 518 x 294: padded 70 rows on top
    p = pixel_map("crop", 1241, 376, 518, 294, padded=True)
    assert p.oy == (294 - 154) // 2
    with pytest.raises(ValueError, match="518x154 by VGGT's crop rule, but the predictions are 518x140"):
        pixel_map("crop", 1241, 376, 518, 140)


def test_resize_rule_and_identity():
    m = pixel_map(PreprocessRule.RESIZE, 1920, 1080, 504, 280)
    assert (m.sx, m.sy, m.ox, m.oy) == (504 / 1920, 280 / 1080, 0.0, 0.0)
    i = PixelMap.identity(518, 154)
    assert np.array_equal(i.to_original([[3.5, 7.5]]), [[3.5, 7.5]])
