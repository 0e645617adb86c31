"""The pre-warp resamples only the part of the projector image that can show content;
the result must equal resampling the whole frame through the fully upsampled map."""

import cv2
import numpy as np

from app.warp import ContentGrid, GeometricWarper, pick_step
from test_prewarp import AREA, PROJ, T_COLOR_PLANE, make_cal, plane_depth


def test_cropped_warp_equals_the_whole_frame_warp():
    cal = make_cal()
    grid = ContentGrid.for_area(AREA.size_mm, 2.0)
    w = GeometricWarper(cal, AREA, grid, step=pick_step(PROJ.size, 8))
    w.update(plane_depth(cal, T_COLOR_PLANE))
    x0, x1, y0, y1 = w._crop
    pw, ph = PROJ.size
    assert (x1 - x0) * (y1 - y0) < 0.9 * pw * ph  # the content covers only part of the projector image
    # reference: the whole coarse map upsampled the documented way (padded resize), one remap
    s = w.step
    padded = cv2.resize(w.coarse, (pw + 2 * s, ph + 2 * s), interpolation=cv2.INTER_LINEAR)
    full = np.ascontiguousarray(padded[s:s + ph, s:s + pw])
    m1, m2 = cv2.convertMaps(full, None, cv2.CV_16SC2)
    rng = np.random.default_rng(2)
    content = (rng.random((grid.size_px[1], grid.size_px[0], 3)) * 255).astype(np.uint8)
    ref = cv2.remap(content, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    out = w.apply(content)
    inside = np.zeros(full.shape[:2], bool)
    inside[y0:y1, x0:x1] = True
    # the same map up to float rounding (the resize computes source positions from the
    # sub-image's own origin) ...
    assert np.abs(w.full_map()[inside] - full[inside]).max() < 1e-3
    # ... so the images are equal but where that rounding flips a 1/32 px fixed-point step
    differ = np.any(out != ref, axis=2)
    assert differ.mean() < 1e-4 and not differ[~inside].any()
    # the same buffer again, after a different content: nothing of the first is left
    out2 = w.apply(np.zeros_like(content), dst=out)
    assert out2 is out and out.max() == 0
    assert np.all(w.full_map()[~inside] < -1e5)  # nothing outside the crop
