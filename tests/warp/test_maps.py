"""The fixed-point maps made strip by strip inside ``apply`` (resize of a few coarse rows,
``cv2.convertMaps`` into the kept maps, each strip remapped at once, strips shared
over threads) against the documented reference: the whole padded coarse map
upsampled with one ``cv2.resize`` and converted with one ``cv2.convertMaps``."""

import threading

import cv2
import numpy as np
import pytest

from app.warp import ContentGrid, GeometricWarper, pick_step
from test_prewarp import AREA, PROJ, T_COLOR_PLANE, make_cal, plane_depth


def fixed(m1, m2):
    """Fixed-point coordinates in 1/32 px: (x, y) integer arrays."""
    x = m1[..., 0].astype(np.int64) * 32 + (m2 & 31)
    y = m1[..., 1].astype(np.int64) * 32 + (m2 >> 5)
    return x, y


def wavy_depth(cal, amp=10.0):
    """The test plane with a 2-D wave on it (10 mm), as a depth map."""
    D = plane_depth(cal, T_COLOR_PLANE)
    h, w = D.shape
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    return (D - amp * np.sin(uu / 23.0) * np.cos(vv / 31.0)).astype(np.float32)


def reference_maps(w):
    """One resize of the padded coarse crop, one convertMaps, at the crop."""
    x0, x1, y0, y1 = w._crop
    s = w.step
    sub = w._warp.sub
    up = cv2.resize(sub, (sub.shape[1] * s, sub.shape[0] * s), interpolation=cv2.INTER_LINEAR)
    return cv2.convertMaps(np.ascontiguousarray(up[s:s + y1 - y0, s:s + x1 - x0]), None, cv2.CV_16SC2)


@pytest.mark.parametrize("step, strip_cells, threads", [(6, 2, 2), (5, 1, 1), (6, 3, 2), (10, 2, 3), (15, 1, 2)])
def test_strip_maps_equal_convertmaps_of_the_float_map_within_1_32_px(step, strip_cells, threads):
    cal = make_cal()
    grid = ContentGrid.for_area(AREA.size_mm, 2.0)
    w = GeometricWarper(cal, AREA, grid, step=step)
    w.strip_cells, w.threads = strip_cells, threads
    assert w._aligned                                 # the step divides the projector's size
    w.update(wavy_depth(cal))
    strips = list(w._strips(w._warp))
    assert len(strips) > 3
    # the strips cover the crop's rows once, in order
    x0, x1, y0, y1 = w._crop
    assert strips[0][0] == 0 and strips[-1][1] == y1 - y0
    assert all(a[1] == b[0] for a, b in zip(strips[:-1], strips[1:]))
    r1, r2 = reference_maps(w)
    m1, m2 = w.map1, w.map2
    assert m1.shape == r1.shape and m2.shape == r2.shape
    gx, gy = fixed(m1, m2)
    rx, ry = fixed(r1, r2)
    # where the map points into (or near) the content: at most one 1/32 px step apart
    gw, gh = grid.size_px
    near = (rx > -64 * 32) & (rx < (gw + 64) * 32) & (ry > -64 * 32) & (ry < (gh + 64) * 32)
    assert near.sum() > 5000
    assert np.abs(gx - rx)[near].max() <= 1 and np.abs(gy - ry)[near].max() <= 1
    # ... and such a step (float rounding of the strip's own origin) is rare
    assert np.mean((gx != rx) | (gy != ry)) < 2e-3
    # everywhere else both point far outside the content (black)
    far = ~near
    assert np.all((gx[far] < 0) | (gx[far] > gw * 32) | (gy[far] < 0) | (gy[far] > gh * 32))


def test_fused_apply_equals_remap_with_the_kept_maps():
    cal = make_cal()
    grid = ContentGrid.for_area(AREA.size_mm, 2.0)
    w = GeometricWarper(cal, AREA, grid, step=pick_step(PROJ.size, 8))
    rng = np.random.default_rng(3)
    content = (rng.random((grid.size_px[1], grid.size_px[0], 3)) * 255).astype(np.uint8)
    w.update(wavy_depth(cal))
    first = w.apply(content).copy()                  # maps made strip by strip, remapped at once
    assert w.timings["upsample_ms"] > 0
    again = w.apply(content)                          # the kept maps, one remap
    assert w.timings["upsample_ms"] == 0.0
    assert np.array_equal(first, again)
    x0, x1, y0, y1 = w._crop
    ref = np.zeros_like(first)
    ref[y0:y1, x0:x1] = cv2.remap(content, w.map1, w.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    assert np.array_equal(first, ref)
    # one thread or three: the same image
    for n in (1, 3):
        w2 = GeometricWarper(cal, AREA, grid, step=pick_step(PROJ.size, 8))
        w2.threads = n
        w2.update(wavy_depth(cal))
        assert np.array_equal(w2.apply(content), first)
    # a new surface: apply uses the new warp, not the kept maps
    w.update(plane_depth(cal, T_COLOR_PLANE))
    flat = w.apply(content)
    assert not np.array_equal(flat, first)
    w3 = GeometricWarper(cal, AREA, grid, step=pick_step(PROJ.size, 8))
    w3.update(plane_depth(cal, T_COLOR_PLANE))
    assert np.array_equal(flat, w3.apply(content))


def test_apply_on_one_thread_while_update_runs_on_another():
    """apply uses the last finished update's warp as a whole: every image equals one
    of the two surfaces' images, never a mix."""
    cal = make_cal()
    grid = ContentGrid.for_area(AREA.size_mm, 2.0)
    surfaces = [wavy_depth(cal), plane_depth(cal, T_COLOR_PLANE)]
    rng = np.random.default_rng(4)
    content = (rng.random((grid.size_px[1], grid.size_px[0], 3)) * 255).astype(np.uint8)
    expected = []
    for D in surfaces:
        r = GeometricWarper(cal, AREA, grid, step=8)
        r.update(D)
        expected.append(r.apply(content).copy())
    w = GeometricWarper(cal, AREA, grid, step=8)
    w.update(surfaces[0])
    stop = threading.Event()

    def updater():
        k = 0
        while not stop.is_set():
            k += 1
            w.update(surfaces[k % 2])

    th = threading.Thread(target=updater)
    th.start()
    try:
        seen = set()
        for _ in range(60):
            img = w.apply(content)
            match = [i for i, e in enumerate(expected) if np.array_equal(img, e)]
            assert len(match) == 1
            seen.add(match[0])
    finally:
        stop.set()
        th.join()
    assert seen == {0, 1}


def test_strip_job_shared_by_threads_does_each_strip_once_and_raises_a_strip_failure():
    from app.warp.prewarp import _StripJob

    cal = make_cal()
    grid = ContentGrid.for_area(AREA.size_mm, 2.0)
    w = GeometricWarper(cal, AREA, grid, step=5)
    w.strip_cells = 1
    w.update(wavy_depth(cal))
    rng = np.random.default_rng(6)
    content = (rng.random((grid.size_px[1], grid.size_px[0], 3)) * 255).astype(np.uint8)
    ref = w.apply(content, threads=1).copy()
    warp = w.current_warp()
    x0, x1, y0, y1 = warp.crop
    strips = list(w._strips(warp))
    assert len(strips) > 10
    m1 = np.zeros_like(w.map1)
    m2 = np.zeros_like(w.map2)
    dst = np.zeros_like(ref)
    job = _StripJob(w, warp, strips, m1, m2, content, dst[y0:y1, x0:x1])
    done = []
    ths = [threading.Thread(target=lambda: done.append(job.run())) for _ in range(3)]
    for th in ths:
        th.start()
    job.run()
    job.wait()
    for th in ths:
        th.join()
    assert len(done) == 3
    assert np.array_equal(dst, ref) and np.array_equal(m1, w.map1) and np.array_equal(m2, w.map2)
    # help() with no apply running has nothing to do
    assert w.help() is False
    # a strip that fails (here: map buffers too short, so a strip's maps are empty) is
    # raised by the thread that ran it and by wait(), which does not hang
    bad = _StripJob(w, warp, strips, m1[:3], m2[:3], content, dst[y0:y1, x0:x1])
    with pytest.raises(cv2.error):
        bad.run()
    with pytest.raises(cv2.error):
        bad.wait()
