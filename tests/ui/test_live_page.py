"""The Live step on the quarter-resolution virtual rig with its true calibration:
the three live views (projector frame, refined depth with a fixed colour range,
the camera), the content picker, symbols placed by clicking in the projector-frame
view (checked against the rig's ground truth), the viewing model, and Verify with
the camera (forced on the rig) against the ground-truth route. Waits are on
signals or conditions; the file dialog is patched."""

import os
import sys
import threading

import cv2
import numpy as np
import pytest
from PySide6.QtCore import QPointF, Qt
from PySide6.QtTest import QTest

from app.content import GridContent, ImageContent, Symbol, SymbolScene
from app.warp import Perspective
from app.warp.geometry import invert_T, transform
from ui.pages.devices import DEPTH_RANGE_MM
from app.content.dots import DOTS_SPACING_MM, DotsGrid


@pytest.fixture(params=["plane"])
def win(request, make_live_window):
    w = make_live_window(request.param)
    # these tests are about the views, not the fail-closed rule (its own test below sets it):
    # under the suite's load a frame can reach the window more than 100 ms after its depth
    # frame, and a black frame then stands where the picture under test should be
    w.live_page.safety_stale_s = 1.0
    return w


def area_of(page):
    from app.surface.area import ProjectionArea

    return ProjectionArea.from_calibration(page.session.calibration)


def T_world_plane(win):
    return win.controller.device.rig.config.T_world_color @ area_of(win.live_page).T_color_plane


def projector_px_of_plane(win, xy):
    """Projector pixel (u, v) of a plane point, by the rig's true projector model."""
    cfg = win.controller.device.rig.config
    Pw = transform(T_world_plane(win), np.array([[xy[0], xy[1], 0.0]]))
    u, v, front = cfg.projector.project(transform(invert_T(cfg.T_world_proj), Pw))
    assert front.all()
    return float(u[0]), float(v[0])


def plane_of_projector_px(win, u, v):
    """Where projector pixel (u, v) lands, in the plane frame, by the rig's ray caster."""
    Pw = win.controller.device.rig.truth.projector_points([u], [v])
    return transform(invert_T(T_world_plane(win)), Pw)[0]


def start(qtbot, page, frames=3):
    assert page.start()
    n = page.frames_shown
    qtbot.waitUntil(lambda: page.frames_shown >= n + frames, timeout=60000)


def choose_content(page, key):
    i = page.content_combo.findData(key)
    page.content_combo.setCurrentIndex(i)
    page.content_combo.activated.emit(i)


def test_live_views_projector_depth_and_camera(qtbot, win):
    page = win.live_page
    area = area_of(page)
    W, H = area.size_mm
    # a large red stop sign in the middle of the area: the camera must see it there
    page.set_content(SymbolScene([Symbol("stop", (W / 2, H / 2), 100.0, 0.0, (0, 0, 255))]))
    items = (page.frame_item, page.depth_item, page.camera_item)
    start(qtbot, page, frames=4)
    p = page.pipeline
    p.stop()  # the threads end; the last frame, frame set and surface stay
    page.feeder.prepare()  # the views' thread has seen the last of them (it may be behind by one)
    page.pull_frames()
    out = page.output._latest
    assert np.array_equal(page.frame_item.image, out[..., ::-1])  # shown as RGB, not shrunk at this size
    fs = p.last_frameset
    assert np.array_equal(page.camera_item.image, fs.color[..., ::-1])
    # the refined depth in false colour over the fixed range: what the colour bar's own map
    # gives each depth (to within one of its 256 steps), and no depth black
    d = page.depth_item.image
    surf = p.surface_mm
    valid = surf > 0
    lo, hi = DEPTH_RANGE_MM
    want = page.depth_bar.colorMap().map(np.clip((surf[valid] - lo) / (hi - lo), 0, 1), mode="byte")[:, :3]
    assert d.shape == surf.shape + (3,) and d.dtype == np.uint8
    # (the map changes by at most 8 per channel from one step to the next)
    assert np.abs(d[valid].astype(int) - want.astype(int)).max() <= 9 and not d[~valid].any()
    assert 0.02 < valid.mean() and len(np.unique(d[valid].reshape(-1, 3), axis=0)) > 5  # colours, not one
    # fixed colours: uint8 RGB shown as it is (no levels, no lookup table), a bar over the range
    assert tuple(page.depth_bar.values) == DEPTH_RANGE_MM
    assert all(it.levels is None and it.lut is None for it in (page.frame_item, page.depth_item, page.camera_item))
    assert (page.frame_item, page.depth_item, page.camera_item) == items  # one image item per view, reused
    # the refined depth is the rig's true depth (mm) over the refined crop
    rig = win.controller.device.rig
    x0, y0, x1, y1 = p.depth_roi
    truth = rig.truth.depth_mm()[y0:y1, x0:x1]
    both = valid & (truth > 0)
    assert both.mean() > 0.5 and np.median(np.abs(surf[both] - truth[both])) < 2.0
    # the camera sees the stop sign where the truth puts the area's middle, and black beside it
    Tw = T_world_plane(win)
    pts = transform(Tw, np.array([[W / 2, H / 2, 0.0], [W * 0.08, H * 0.1, 0.0]]))
    (uc, vc), (uo, vo) = np.round(rig.truth.color_pixels(pts)).astype(int)
    red_in, red_out = fs.color[vc, uc].astype(int), fs.color[vo, uo].astype(int)
    assert red_in[2] > red_in[1] + 60 and red_in[2] > red_out[2] + 60, (red_in, red_out)
    page.stop()


@pytest.mark.parametrize("in_child", [True, False], ids=["pipeline-process", "pipeline-threads"])
def test_click_in_the_projector_view_places_a_symbol_at_that_plane_position(qtbot, win, in_child):
    page = win.live_page
    page.pipeline_in_child = in_child
    W, H = area_of(page).size_mm
    choose_content(page, "symbols")
    assert isinstance(page.content, SymbolScene) and page.content.symbols == []
    page.symbol_kind.setCurrentText("stop")
    page.symbol_size.setValue(40.0)
    page.symbol_rotation.setValue(15.0)
    page.symbol_colour.setCurrentText("red")
    start(qtbot, page)
    page.freeze.setChecked(True)  # the warp map stays as it is: the frame on view and the warper agree
    n = page.frames_shown
    qtbot.waitUntil(lambda: page.frames_shown >= n + 2, timeout=30000)
    view, vb = page.view, page.vb
    u0, v0 = projector_px_of_plane(win, (0.3 * W, 0.6 * H))
    pos = view.mapFromScene(vb.mapViewToScene(QPointF(u0 + 0.5, v0 + 0.5)))
    with qtbot.waitSignal(page.symbol_placed, timeout=5000):
        QTest.mouseClick(view.viewport(), Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier, pos)
    # the projector pixel actually clicked (the viewport has whole pixels), OpenCV centres
    X = vb.mapSceneToView(view.mapToScene(pos))
    u, v = X.x() - 0.5, X.y() - 0.5
    assert abs(u - u0) < 2 and abs(v - v0) < 2
    sym = page.content.symbols[-1]
    assert (sym.kind, sym.size_mm, sym.rotation_deg, sym.color) == ("stop", 40.0, 15.0, (0, 0, 255))
    assert page.pipeline.content is page.content
    # 1. where the rig's own ray caster says projector pixel (u, v) lands on the plane
    expected = plane_of_projector_px(win, u, v)
    assert abs(expected[2]) < 1.0  # the plane rig: on the plane
    assert np.hypot(*(np.asarray(sym.position_mm) - expected[:2])) < 1.0, (sym.position_mm, expected)
    # 2. the warper's full-resolution map (OpenCV's bilinear) at (u, v), content px -> mm by hand
    #    (the warper is in this process only when the pipeline runs on threads here)
    if not in_child:
        fm = page.pipeline.warper.full_map()
        c = cv2.remap(fm, np.float32([[u]]), np.float32([[v]]), cv2.INTER_LINEAR)[0, 0]
        grid = page.pipeline.grid
        sx, sy = grid.scale
        by_map = ((c[0] + 0.5) / sx, H - (c[1] + 0.5) / sy)
        assert np.hypot(*(np.asarray(sym.position_mm) - by_map)) <= 1.0 / sx
    # the next frames show the red sign at the clicked projector pixel
    iu, iv = int(round(u)), int(round(v))
    qtbot.waitUntil(lambda: page.output._latest[iv, iu, 2] > 200, timeout=30000)
    assert page.output._latest[iv, iu, 0] < 60
    # a click on a pixel that shows no content places nothing
    corner = view.mapFromScene(vb.mapViewToScene(QPointF(1.5, 1.5)))
    QTest.mouseClick(view.viewport(), Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier, corner)
    assert len(page.content.symbols) == 1 and "no content" in page.note.text()
    page.clear_button.click()
    assert page.content.symbols == [] and page.pipeline.content is page.content
    qtbot.waitUntil(lambda: page.output._latest[iv, iu].max() == 0, timeout=30000)
    page.stop()


def test_content_picker_grid_image_file_and_dots(qtbot, win, tmp_path, monkeypatch):
    from PySide6.QtWidgets import QFileDialog

    page = win.live_page
    W, H = area_of(page).size_mm
    img = np.zeros((100, 160, 3), np.uint8)
    img[:] = (0, 200, 0)  # green (BGR)
    path = tmp_path / "green.png"
    cv2.imwrite(str(path), img)
    asked = []
    monkeypatch.setattr(QFileDialog, "getOpenFileName",
                        staticmethod(lambda *a, **k: (asked.append(a), (str(path), "Images"))[1]))
    start(qtbot, page)
    seen = []
    page.content_changed.connect(seen.append)
    choose_content(page, "image")
    assert asked and isinstance(page.content, ImageContent) and page.pipeline.content is page.content
    assert np.array_equal(page.content.image, img) and seen == [page.content]
    u, v = (int(round(x)) for x in projector_px_of_plane(win, (W / 2, H / 2)))
    qtbot.waitUntil(lambda: page.output._latest[v, u, 1] > 150, timeout=30000)
    assert page.output._latest[v, u, 0] < 40 and page.output._latest[v, u, 2] < 40
    # cancelled: the picker goes back, the content stays
    monkeypatch.setattr(QFileDialog, "getOpenFileName", staticmethod(lambda *a, **k: ("", "")))
    before = page.content
    choose_content(page, "image")
    assert page.content is before and page.content_combo.currentData() == "image"
    choose_content(page, "grid")
    assert isinstance(page.pipeline.content, GridContent) and page.pipeline.content.spacing_mm == 50.0
    assert page.content_combo.currentData() == "grid"
    choose_content(page, "dots")
    dots = page.pipeline.content
    assert isinstance(dots, DotsGrid)
    xy = np.array([s.position_mm for s in dots.symbols])
    assert len(xy) == int(W // 50) * int(H // 50)
    assert xy[:, 0].min() > 0 and xy[:, 0].max() < W and xy[:, 1].min() > 0 and xy[:, 1].max() < H
    steps = np.diff(np.unique(np.round(xy[:, 0], 6)))
    assert np.allclose(steps, DOTS_SPACING_MM)
    # the API's door: a symbol scene set from outside becomes the symbols clicks add to
    scene = SymbolScene([Symbol("arrow", (50.0, 50.0), 30.0)])
    page.set_content(scene)
    assert page.content_combo.currentData() == "symbols" and page.symbols == scene.symbols
    assert page.pipeline.content is scene
    page.stop()


@pytest.mark.parametrize("win", ["wavy"], indirect=True)
def test_perspective_view_changes_the_warp_and_the_projector_frame(qtbot, win):
    page = win.live_page
    W, H = area_of(page).size_mm
    start(qtbot, page)
    p = page.pipeline
    assert p.warper.view == p.view and type(p.view).__name__ == "Orthographic"
    page.freeze.setChecked(True)
    n = p.frames
    qtbot.waitUntil(lambda: p.frames >= n + 2, timeout=30000)
    before = page.output._latest.copy()
    eye = (W / 2, H / 2 - 500.0, 400.0)
    for sb, value in zip(page.eye, eye):
        sb.setValue(value)
    assert page.view_model() is None  # still orthographic
    page.view_combo.setCurrentIndex(page.view_combo.findData("perspective"))
    assert all(sb.isEnabled() for sb in page.eye)
    qtbot.waitUntil(lambda: isinstance(p.warper.view, Perspective), timeout=30000)
    n = p.frames
    qtbot.waitUntil(lambda: p.frames >= n + 2, timeout=30000)
    assert p.warper.view == Perspective(eye)
    # each coarse node's content coordinate is where the line from the eye through its
    # surface point meets the plane z = 0 (computed here by hand)
    P = p.warper.coarse_plane.reshape(-1, 3)
    c = p.warper.coarse.reshape(-1, 2).astype(np.float64)
    ok = np.all(np.isfinite(P), axis=1) & (c[:, 0] > -1e5)
    E = np.array(eye)
    s = E[2] / (E[2] - P[ok, 2])
    xy = E[:2] + s[:, None] * (P[ok, :2] - E[:2])
    sx, sy = p.grid.scale
    expect = np.stack([xy[:, 0] * sx - 0.5, (H - xy[:, 1]) * sy - 0.5], axis=1)
    assert ok.sum() > 50 and np.abs(c[ok] - expect).max() < 0.01
    shift_mm = np.hypot(*(xy - P[ok, :2]).T)
    assert shift_mm.max() > 5.0   # the relief seen from the side moves content by millimetres
    after = page.output._latest
    changed = np.any(after != before, axis=-1).mean()
    assert changed > 0.01, changed
    page.stop()


def test_verify_with_the_camera_on_the_rig_agrees_with_the_ground_truth(qtbot, win):
    page = win.live_page
    assert page.verify_camera.isVisibleTo(page)   # the virtual rig: the camera route is an option
    start(qtbot, page)
    page.verify_camera.setChecked(True)
    with qtbot.waitSignal(page.verify_finished, timeout=120000):
        page.verify_button.click()
        assert page.pipeline is None  # live stops for it: the camera has one reader
    cam = page.verify_result
    assert cam is not None, page.verify_label.text()
    s = cam.summary
    assert s["route"] == "camera" and s["n"] >= 18 and s["rmse_mm"] < 2.0, s
    assert "camera" in page.verify_label.text() and "RMSE" in page.verify_label.text()
    assert page.pipeline is not None, page.note.text()  # live resumed
    n = page.frames_shown
    qtbot.waitUntil(lambda: page.frames_shown > n, timeout=30000)
    page.stop()
    with qtbot.waitSignal(page.verify_finished, timeout=120000):
        page.verify("truth")
    gt = page.verify_result
    assert gt.summary.get("route") is None and np.allclose(gt.targets_mm, cam.targets_mm)
    both = np.all(np.isfinite(gt.landed_mm), axis=1) & np.all(np.isfinite(cam.landed_mm), axis=1)
    diff = np.linalg.norm(gt.landed_mm[both] - cam.landed_mm[both], axis=1)
    print(f"\nVerify, camera route: {s['rmse_mm']:.3f} mm RMSE ({s['n']} dots); ground truth: "
          f"{gt.summary['rmse_mm']:.3f} mm; per dot camera vs truth: median {np.median(diff):.3f}, "
          f"max {diff.max():.3f} mm")
    assert both.sum() >= 18 and diff.max() < 0.5


def check_safety_policy_off_asks_first_and_the_state_is_said(page):
    """(in a test that has a window already: a window costs seconds)"""
    asked = []
    page.confirm_safety_off = lambda: asked.append("off?") is None and False      # the operator declines
    assert not page.choose_safety_policy("off")
    assert asked == ["off?"] and page.safety_policy == "mask" and page.safety_combo.currentText() == "mask"
    page.confirm_safety_off = lambda: True
    assert page.choose_safety_policy("off") and page.safety_policy == "off"
    page.show_safety({"state": "ok", "masked_pct": 0.0, "blank_ms": 0.0, "policy": "off"})
    assert page.safety_label.text().startswith("MASKING OFF") and "c00000" in page.safety_label.styleSheet()
    page.show_safety({"state": "blanked", "masked_pct": 0.0, "blank_ms": 134.0, "policy": "mask", "why": ""})
    assert page.safety_label.text() == "blanked: no depth for 134 ms"
    page.show_safety({"state": "masked", "masked_pct": 3.25, "blank_ms": 0.0, "policy": "mask"})
    assert page.safety_label.text() == "masked (3.2 % of the projector)"
    page.confirm_safety_off = None                 # no dialog for the others
    assert page.choose_safety_policy("dim") and page.choose_safety_policy("mask") and page.safety_policy == "mask"


@pytest.mark.parametrize("in_child", [True, False], ids=["pipeline-process", "pipeline-threads"])
def test_the_camera_going_away_is_said_and_safety_blanks_the_frozen_image(qtbot, win, monkeypatch, in_child):
    from app.devices.base import DeviceDisconnected

    page = win.live_page
    page.safety_stale_s = 0.1  # the default rule (--safety-stale-ms 100), under test here
    if not in_child:
        check_safety_policy_off_asks_first_and_the_state_is_said(page)
    page.pipeline_in_child = in_child
    start(qtbot, page, frames=2)
    last = page.output._latest.copy()

    def unplugged(timeout_s=1.0):
        raise DeviceDisconnected("the camera was unplugged")

    monkeypatch.setattr(win.controller.device.source, "read", unplugged)
    qtbot.waitUntil(lambda: "unplugged" in page.stats.text(), timeout=30000)
    assert not page.pipeline.stats()["connected"]
    # frozen is the default, but safety wins: no depth for 100 ms -> black, said in red
    qtbot.waitUntil(lambda: not page.output._latest.any(), timeout=5000)
    assert page.output._latest.shape == last.shape
    qtbot.waitUntil(lambda: page.safety_label.text().startswith("blanked: no depth for"), timeout=5000)
    assert "c00000" in page.safety_label.styleSheet()
    page.stop()
    assert page.safety_label.text() == "safety: not running"



@pytest.mark.parametrize("in_child", [True, False], ids=["pipeline-process", "pipeline-threads"])
def test_live_refines_with_the_pages_refiner_in_either_mode(qtbot, win, in_child):
    """The page's refiner (``refiner_spec``) is the one the pipeline runs, in a child
    process too (which builds it from the spec: tests/live/test_live_process.py)."""
    from app.live.seams import RefinerSpec
    from app.surface.refine import DepthRefiner

    page = win.live_page
    page.pipeline_in_child = in_child
    page.refiner_spec = RefinerSpec(DepthRefiner, "default", {"sigma_px": 9.0, "edge_mm": None})
    start(qtbot, page, frames=2)
    r = page.pipeline.refiner
    assert isinstance(r, DepthRefiner) and r.params["sigma_px"] == 9.0 and r.params["edge_mm"] is None
    page.stop()
    start(qtbot, page, frames=1)
    assert page.pipeline.refiner is not r          # each start: a fresh one (no temporal state carried over)
    page.stop()


def test_a_pipeline_process_that_cannot_start_is_said_and_the_preview_resumes(qtbot, win, monkeypatch):
    import app.live.process as lp

    def no_room(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(lp.os, "posix_fallocate", no_room, raising=False)
    page = win.live_page
    assert not page.start()
    assert "cannot start live" in page.note.text() and "No space left" in page.note.text()
    assert page.pipeline is None and win.controller.pump is not None     # the preview reads the camera again
    monkeypatch.undo()
    start(qtbot, page, frames=2)                                           # and Live starts once it can
    page.stop()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are Linux's")
@pytest.mark.parametrize("in_child", [True, False], ids=["pipeline-process", "pipeline-threads"])
def test_live_threads_yield_the_cpu_to_the_gui_thread(qtbot, win, in_child):
    """While Live runs, every thread of the pipeline (in its child process, or here), the
    views' thread, and the virtual rig's process have the workers' lower priority; the
    GUI thread keeps its own, so it never waits behind them for a CPU."""
    from app.system import threads

    gui_nice = threads.nice_of()
    page = win.live_page
    page.pipeline_in_child = in_child
    start(qtbot, page, frames=3)
    here = {t.name: threads.nice_of(t.native_id) for t in threading.enumerate()
            if t.name.startswith(("live-", "warp-strips"))}
    want = {"live-reader", "live-receiver", "live-sender", "live-views"} if in_child else \
        {"live-reader", "live-surface", "live-show", "live-views"}
    assert want <= set(here) and all(n >= threads.WORKER_NICE for n in here.values()), here
    assert threads.nice_of() == gui_nice
    children = [win.controller.device.source._proc.pid] + ([page.pipeline._proc.pid] if in_child else [])
    for pid in children:          # every thread of the rig's process (and of the pipeline's)
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        assert len(tids) >= (3 if pid != children[0] else 1)
        assert all(os.getpriority(os.PRIO_PROCESS, t) >= threads.WORKER_NICE for t in tids), pid
    page.stop()


def test_gui_thread_stalls_while_live_runs(qtbot, win):
    """The issue's target: the GUI thread never stalls for more than 50 ms while Live
    runs. On a shared virtual machine the whole process is sometimes not run for
    50-100 ms (a plain Qt loop with nothing to do sees that), so the stalls are
    measured with the machine's own pauses watched beside them (a real-time watcher
    per CPU, app.system.host_pauses) and the part of each stall no pause explains is what
    must stay under 50 ms. Figures are printed (-s); ``python -m tools.lagbench --live``
    measures at full resolution and at a sensor's frame rate."""
    from app.system.host_pauses import HostPauseWatch
    from ui.workers import LagProbe

    page = win.live_page
    start(qtbot, page, frames=3)
    n0, v0, f0 = page.frames_shown, page.views_shown, page.pipeline.frames
    probe = LagProbe(5)
    with HostPauseWatch() as watch:
        probe.start()
        qtbot.wait(4000)
        probe.stop()
    fps = (page.pipeline.frames - f0) / 4.0
    lenient, strict = probe.worst_unexplained_ms(watch.pauses), probe.worst_unexplained_ms(watch.pauses, True)
    print(f"\nGUI lag probe while Live runs (rig scale 0.25, {fps:.1f} fps, {page.views_shown - v0} view updates): "
          f"{probe.summary()}; host pauses up to {watch.worst_pause_ms():.1f} ms (real-time watchers: "
          f"{watch.realtime}); worst stall not explained by them {lenient:.1f} ms (strict {strict:.1f} ms)")
    assert probe.summary()["ticks"] > 300 and fps > 2 and page.frames_shown - n0 > 8
    assert probe.percentile_ms(99) < 50, f"99th percentile lag {probe.percentile_ms(99):.1f} ms"
    if not watch.realtime:
        pytest.skip("no real-time priority for the host-pause watchers here: the worst stall cannot be told "
                    "from the machine's pauses")
    assert lenient < 50, f"a GUI stall of {lenient:.1f} ms that no pause of the machine explains"
    page.stop()


def test_a_camera_fault_is_shown_on_the_live_page_and_clears_when_frames_come_again(qtbot, win, monkeypatch):
    """Issue 16: the operator reads a fault of the live pipeline (here a driver error from
    the camera's read) on the Live page within a second, in red, while no frame comes;
    it goes once the camera delivers again and frames are shown."""
    import time

    page = win.live_page
    start(qtbot, page)
    source = page.pipeline.source
    read = source.read

    def broken(timeout_s=1.0):
        raise RuntimeError("injected driver error")

    monkeypatch.setattr(source, "read", broken)
    t0 = time.monotonic()
    qtbot.waitUntil(lambda: "FAULT: camera read failed: RuntimeError: injected driver error" in page.stats.text(),
                    timeout=5000)
    assert time.monotonic() - t0 < 1.5
    assert "c00000" in page.stats.styleSheet()
    monkeypatch.setattr(source, "read", read)
    n = page.frames_shown
    qtbot.waitUntil(lambda: page.frames_shown >= n + 10, timeout=20000)
    assert "FAULT" not in page.stats.text() and page.stats.styleSheet() == ""


def test_predicted_error_map_is_drawn_over_the_correction_area(qtbot, win):
    """Live > Predicted error: the map (app.accuracy.uncertainty) computed off the GUI thread,
    drawn over the correction area in mm (its extent the area's), its range in the note, the
    colour scale from dark (0) to yellow at the largest sigma."""
    import pyqtgraph as pg

    page = win.live_page
    assert page.predict_button.isEnabled()
    page.predict_button.click()
    qtbot.waitUntil(lambda: page._predict_worker is None, timeout=60000)
    text = page.verify_label.text()
    assert text.startswith("Predicted error (1 sigma"), text
    assert "no calibration covariance" in text      # the rig's exact calibration has none: said
    items = [i for i in page.verify_item.items if isinstance(i, pg.ImageItem)]
    assert len(items) == 1
    W, H = area_of(page).size_mm
    r = items[0].mapRectToParent(items[0].boundingRect())
    assert r.width() == pytest.approx(W, rel=1e-3) and r.height() == pytest.approx(H, rel=1e-3)
    lo, hi = (float(x) for x in text.split(" over the area")[0].split(", ")[-1].replace(" mm", "").split(" to "))
    print("\n" + text)
    assert 0.0 <= lo <= hi < 5.0 and hi > 0.0
    img = items[0].image.reshape(-1, 3).astype(int)
    top = img[np.argmax(img.sum(axis=1))]
    assert top[0] > 200 and top[1] > 200 and top[2] < 80       # viridis' yellow at the largest sigma


def test_live_measures_camera_to_projector_window_paint_and_shows_it(qtbot, win):
    """Issue 18: each new frame wakes the GUI, which paints it in the projector window; the
    latency from its camera frame's capture to the end of that paint is measured there
    (the pipeline's ``stats()["end_to_end"]``, ``at == "paint"``), and the page says it."""
    import time

    from PySide6.QtWidgets import QApplication

    page = win.live_page
    pwin = win.controller.window
    pwin.open_on(QApplication.primaryScreen())
    qtbot.waitUntil(pwin.is_open, timeout=10000)
    paints = []
    start(qtbot, page, frames=2)
    record = pwin.on_painted
    assert record is not None and page.pipeline.e2e.at == "paint"
    pwin.on_painted = lambda c: (paints.append((time.perf_counter(), c)), record(c))
    qtbot.waitUntil(lambda: len(paints) >= 8, timeout=30000)
    e = page.pipeline.stats()["end_to_end"]
    # the frames' capture times are their reads (the rig renders when read): the window's
    # paint comes after the pipeline's show of the same frame, never before it
    lat = [1000.0 * (t - c) for t, c in paints if c is not None]
    assert len(lat) >= 8 and min(lat) > 0
    assert e["at"] == "paint" and e["frames"] >= len(paints) and e["median_ms"] > 0
    qtbot.waitUntil(lambda: "camera to projector window: median" in page.stats.text(), timeout=10000)
    page.stop()
    assert pwin.on_painted is None
    pwin.close()


def test_the_page_says_when_the_pipeline_does_not_keep_up_with_the_camera(win):
    """Issue 18: from the pipeline's own counters over the last 2 s, the page says what share
    of the camera's frames it showed when that is under 90 %, and how many went out black
    for being too late; once it keeps up again, nothing. A new pipeline's first 2 s (its
    warm-up) are not judged."""
    page = win.live_page

    def stats(frames, dropped, blanks):
        return {"frames": frames, "dropped": dropped, "safety": {"blanks": blanks}}

    assert page.keeping_up(stats(0, 0, 0), 98.0) == ""
    assert page.keeping_up(stats(10, 30, 0), 100.0) == ""          # the warm-up window (25 %): not judged
    assert page.keeping_up(stats(50, 40, 8), 101.0) == ""          # under 2 s: not judged yet
    said = page.keeping_up(stats(90, 90, 12), 102.5)                # 80 shown of 140 in 2.5 s
    assert said == ("not keeping up with the camera: 57 % of its frames shown in the last 2 s, 12 black for "
                    "being too late (stale frames are skipped, never queued)")
    assert page.keeping_up(stats(170, 92, 12), 103.0) == said       # (held until the next window)
    assert page.keeping_up(stats(270, 94, 12), 105.0) == ""         # 180 of 184: keeps up
