"""The projector window: fullscreen on the projector's screen with exactly its
geometry, pixel-exact frames (several screens and device pixel ratios, offscreen
and under a real X server), keys, and screens coming and going.

The multi-screen and X server checks need another QT_QPA_PLATFORM than the rest of
the suite, so they run ``projector_check.py`` in a subprocess and compare its
report with the screen configuration written here."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QApplication

from app.live.output import ProjectorTee
from app.viz import fit_1to1, grid_test_pattern
from ui.projector_window import ProjectorWindow

REPO = Path(__file__).resolve().parents[2]
CHECK = Path(__file__).with_name("projector_check.py")


def run_check(screen: str, env: dict) -> dict:
    env = {**os.environ, "PYTHONPATH": str(REPO), **env}
    r = subprocess.run([sys.executable, str(CHECK), screen], cwd=REPO, env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("REPORT "))
    return json.loads(line[len("REPORT "):])


# (main screen, projector screen, QT_SCREEN_SCALE_FACTORS or None, expected logical size, expected frame size)
CONFIGS = {
    "1080p-main_720p-projector": (dict(width=1920, height=1080, dpr=1.0), dict(width=1280, height=720, dpr=1.0),
                                  None, (1280, 720), (1280, 720)),
    "main-dpr2_1080p-projector": (dict(width=2560, height=1440, dpr=2.0), dict(width=1920, height=1080, dpr=1.0),
                                  None, (1920, 1080), (1920, 1080)),
    "main-dpr1.25_720p-projector": (dict(width=1536, height=864, dpr=1.25), dict(width=1280, height=720, dpr=1.0),
                                    None, (1280, 720), (1280, 720)),
    # Qt's own high-DPI scaling on the projector's screen too: 1920x1080 device pixels are 1536x864 logical
    "scaled-main-2_scaled-projector-1.25": (dict(width=2560, height=1600, dpr=1.0),
                                            dict(width=1920, height=1080, dpr=1.0),
                                            "main=2;projector=1.25", (1536, 864), (1920, 1080)),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_two_screens_offscreen_fullscreen_on_the_projector_and_pixel_exact(tmp_path, name):
    main, proj, factors, logical, frame = CONFIGS[name]
    screens = [{"name": "main", "x": 0, "y": 0, **main}, {"name": "projector", "x": main["width"], "y": 0, **proj}]
    cfg = tmp_path / "screens.json"
    cfg.write_text(json.dumps({"screens": screens}))
    env = {"QT_QPA_PLATFORM": f"offscreen:configfile={cfg}"}
    if factors:
        env["QT_SCREEN_SCALE_FACTORS"] = factors
    rep = run_check("projector", env)
    assert [s["name"] for s in rep["screens"]] == ["main", "projector"]
    assert rep["window_screen"] == "projector"
    assert rep["fullscreen"] and rep["frameless"]
    # exactly the projector screen's geometry, frame and all (no decorations)
    assert rep["geometry"] == [main["width"], 0, *logical]
    assert rep["frame_geometry"] == rep["geometry"]
    assert rep["size"] == list(frame)
    # the painted window equals the frame sent, pixel for pixel
    assert rep["grab_shape"] == [frame[1], frame[0], 3]
    assert rep["pixels_differing"] == 0 and rep["max_abs_diff"] == 0


def _xvfb():
    return shutil.which("Xvfb")


@pytest.fixture
def xvfb_display():
    if _xvfb() is None:
        pytest.skip("Xvfb is not installed (.ci/run installs Debian's xvfb and the xcb libraries)")
    r_fd, w_fd = os.pipe()
    proc = subprocess.Popen([_xvfb(), "-displayfd", str(w_fd), "-screen", "0", "1920x1080x24", "-nolisten", "tcp"],
                            pass_fds=(w_fd,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(w_fd)
    try:
        with os.fdopen(r_fd) as f:
            number = f.readline().strip()  # Xvfb writes the display number when it is ready
        if not number:
            pytest.fail("Xvfb did not start")
        yield f":{number}"
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.mark.parametrize("scale", ["1", "1.25"])
def test_real_x_server_fullscreen_geometry_and_framebuffer_pixels(xvfb_display, scale):
    rep = run_check("0", {"QT_QPA_PLATFORM": "xcb", "DISPLAY": xvfb_display, "QT_SCALE_FACTOR": scale})
    assert rep["platform"] == "xcb"
    s = float(scale)
    logical = [round(1920 / s), round(1080 / s)]
    assert rep["screens"][0]["geometry"] == [0, 0, *logical]
    assert rep["fullscreen"] and rep["geometry"] == [0, 0, *logical] and rep["frame_geometry"] == rep["geometry"]
    assert rep["size"] == [1920, 1080]
    assert rep["pixels_differing"] == 0
    # read back from the X server's framebuffer: the screen shows exactly the frame
    assert rep["screen_grab_shape"] == [1080, 1920, 3] and rep["screen_grab_differing"] == 0


# --- in-process (the suite's single offscreen screen) ----------------------------------------

@pytest.fixture
def window(qtbot):
    pw = ProjectorWindow()
    yield pw
    pw.dispose()


def test_fullscreen_black_and_the_seam(qtbot, window):
    scr = QApplication.primaryScreen()
    window.open_on(scr)
    qtbot.waitExposed(window.widget)
    assert window.widget.isFullScreen() and window.widget.geometry() == scr.geometry()
    w, h = window.size
    assert (w, h) == (scr.geometry().width(), scr.geometry().height())
    window.blank()
    assert not window.grab_frame().any()  # black
    with pytest.raises(ValueError, match=rf"\({h}, {w}\)"):
        window.show(np.zeros((h, w + 1), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        window.show(np.zeros((h, w), np.float32))
    grey = (np.arange(w * h) % 251).astype(np.uint8).reshape(h, w)
    window.show(grey)
    assert np.array_equal(window.grab_frame(), np.repeat(grey[..., None], 3, axis=2))
    # the window keeps its own copy: the sender may reuse its buffer at once
    sent = grey.copy()
    grey[:] = 7
    assert np.array_equal(window.grab_frame(), np.repeat(sent[..., None], 3, axis=2))
    assert np.array_equal(window.frame, sent)
    colour = np.dstack([grey * 0 + 10, sent, 255 - sent])
    window.show(colour)
    assert np.array_equal(window.grab_frame(), colour) and np.array_equal(window.frame, colour)


def test_keys_escape_blanks_and_leaves_fullscreen_b_blanks(qtbot, window):
    window.open_on(QApplication.primaryScreen())
    qtbot.waitExposed(window.widget)
    w, h = window.size
    white = np.full((h, w), 255, np.uint8)
    window.show(white)
    qtbot.keyClick(window.widget, Qt.Key.Key_B)
    assert window.widget.isFullScreen() and not window.frame.any() and not window.grab_frame().any()
    window.show(white)
    qtbot.keyClick(window.widget, Qt.Key.Key_Escape)
    assert not window.widget.isFullScreen() and not window.frame.any()


def test_screen_removed_closes_and_returned_screen_offers_put_back(qtbot, window):
    scr = QApplication.primaryScreen()
    window.open_on(scr)
    qtbot.waitExposed(window.widget)
    app = QApplication.instance()
    with qtbot.waitSignal(window.screen_lost, timeout=2000) as lost:
        app.screenRemoved.emit(scr)  # what Qt emits when the screen is unplugged
    assert lost.args == [scr.name()] and not window.is_open()
    with qtbot.waitSignal(window.screen_back, timeout=2000):
        app.screenAdded.emit(scr)
    assert window.put_back() and window.widget.isFullScreen()


def test_mirror_gets_the_frames_and_the_tee_feeds_the_rig_on_the_pump_thread(qtbot, window):
    from app.sim import make_rig

    rig = make_rig("plane", 0.25, 1, noise_free=True)
    window.open_on(QApplication.primaryScreen())
    tee = ProjectorTee(window, rig)
    assert tee.size == rig.projector.size == (480, 270)
    rig.camera.set_auto_exposure(False)
    pattern = grid_test_pattern(tee.size)
    tee.show(pattern)
    # the window shows it 1:1 at the top-left of its own (800x800) frame, black elsewhere
    shown = window.grab_frame()
    assert np.array_equal(shown[:270, :480], pattern) and not shown[270:].any() and not shown[:, 480:].any()
    before = rig.camera.read().color.astype(float)
    tee.apply_pending()  # what the frame pump does before its next read
    after = rig.camera.read().color.astype(float)
    # where the truth says projector pixel (100, 100) (a crossing of the 3-px lines) lands, the
    # camera now sees the projector's light; halfway between lines it stays dark
    on = np.round(rig.truth.color_pixels(rig.truth.projector_points([100], [100]))[0]).astype(int)
    off = np.round(rig.truth.color_pixels(rig.truth.projector_points([130], [130]))[0]).astype(int)
    assert after[on[1], on[0]].mean() > before[on[1], on[0]].mean() + 40
    assert abs(after[off[1], off[0]].mean() - before[off[1], off[0]].mean()) < 10


def test_test_grid_has_one_pixel_lines_and_fit_never_resamples():
    g = grid_test_pattern((400, 300))
    assert g.shape == (300, 400, 3)
    assert (g[:, 40] == 255).all() and not (g[:, 41] == 255).all() and not (g[:, 39] == 255).all()
    big = np.arange(500 * 700 * 3, dtype=np.uint32).astype(np.uint8).reshape(500, 700, 3)
    assert np.array_equal(fit_1to1(big, (400, 300)), big[:300, :400])
    small = fit_1to1(g, (640, 480))
    assert np.array_equal(small[:300, :400], g) and not small[300:].any()
