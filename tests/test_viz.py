"""Pictures for people: the depth view's false colours."""

import numpy as np
import pytest

from app.viz import depth_rgb


def test_depth_rgb_maps_the_range_onto_the_table_and_no_depth_to_black():
    lut = np.stack([np.arange(256), 255 - np.arange(256), np.full(256, 9)], axis=1).astype(np.uint8)
    lo, hi = 300.0, 812.0                                    # 2 mm per table entry
    d = np.array([[300.0, 301.9, 302.0, 555.0],
                  [811.9, 812.0, 2000.0, 250.0],
                  [0.0, -5.0, np.nan, 556.1]], np.float32)
    rgb = depth_rgb(d, lo, hi, lut)
    assert rgb.shape == (3, 4, 3) and rgb.dtype == np.uint8
    # entry i covers [lo + 2 i, lo + 2 (i + 1)); nearer than lo: entry 0; from hi on: the last
    want_idx = {(0, 0): 0, (0, 1): 0, (0, 2): 1, (0, 3): 127, (1, 0): 255, (1, 1): 255, (1, 2): 255, (1, 3): 0,
                (2, 3): 128}
    for (r, c), i in want_idx.items():
        assert tuple(rgb[r, c]) == tuple(lut[i]), (r, c, rgb[r, c], i)
    assert not rgb[2, :3].any()                               # 0, negative, NaN: no depth, black


def test_depth_rgb_refuses_a_bad_table_or_range():
    d = np.full((2, 2), 400.0, np.float32)
    with pytest.raises(ValueError, match="table"):
        depth_rgb(d, 300.0, 800.0, np.zeros((257, 3), np.uint8))
    with pytest.raises(ValueError, match="hi > lo"):
        depth_rgb(d, 800.0, 300.0, np.zeros((256, 3), np.uint8))
