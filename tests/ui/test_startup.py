"""The start-up offer to go straight to Live: with the last calibration (QSettings) or
--calib, when the camera connects; accepted it loads the calibration and runs Live; a
calibration made with another device is named in the question and never taken
silently, not even with --live. The message box is patched."""

import types

import pytest
from PySide6.QtWidgets import QApplication

from calibration.calfile import calibration_from_json, save_calibration
from ui.app import build_window
from app.rigs.match import device_mismatch

SCALE = 0.25


def opts(**kw):
    base = dict(rig="sim", surface="plane", projector_screen=None, calib=None, live=False, sim_scale=SCALE)
    return types.SimpleNamespace(**{**base, **kw})


def window(qtbot, settings, **kw):
    w = build_window(opts(**kw), QApplication.instance(), settings)
    qtbot.addWidget(w)
    w.ask_unsaved = lambda: "discard"
    w.asked = []
    w.answer = True
    w.ask_go_live = lambda text, mismatch: (w.asked.append((text, mismatch)), w.answer)[1]
    w.show()
    return w


def connect(qtbot, w):
    with qtbot.waitSignal(w.controller.connected, timeout=60000):
        w.devices_page.connect_button.click()


def test_last_calibration_of_this_device_offered_and_accepted(qtbot, settings, tmp_path, plane_calibration_json):
    path = save_calibration(calibration_from_json(plane_calibration_json), tmp_path / "last.json")
    settings.setValue("calibration_path", str(path))
    w = window(qtbot, settings)
    assert w.session.calibration is None  # not loaded before the operator says so
    connect(qtbot, w)
    qtbot.waitUntil(lambda: w.live_page.pipeline is not None, timeout=30000)
    assert len(w.asked) == 1
    text, mismatch = w.asked[0]
    assert not mismatch and "last.json" in text and "Omnisurface virtual D435, serial virtual" in text
    assert w.session.calibration_path == str(path) and w.session.calibration.projection_area is not None
    assert w.session.current_step == "live" and w.stack.currentWidget() is w.live_page
    assert all(w.session.steps[k].state == "ok" for k in ("camera", "projector", "area"))
    n = w.live_page.frames_shown
    qtbot.waitUntil(lambda: w.live_page.frames_shown > n, timeout=30000)
    w.close()


@pytest.mark.parametrize("live", [False, True])
def test_calibration_of_another_device_is_named_and_not_taken_silently(qtbot, settings, tmp_path, live,
                                                                       plane_calibration_json):
    cal = calibration_from_json(plane_calibration_json)
    cal.device = {"kind": "realsense", "name": "Intel RealSense D435", "serial": "123456789012", "firmware": ""}
    path = save_calibration(cal, tmp_path / "other.json")
    w = window(qtbot, settings, calib=str(path), live=live)
    w.answer = False
    connect(qtbot, w)
    qtbot.waitUntil(lambda: len(w.asked) == 1, timeout=30000)   # asked even with --live
    text, mismatch = w.asked[0]
    assert mismatch
    assert "Intel RealSense D435, serial 123456789012" in text and "Omnisurface virtual D435, serial virtual" in text
    assert w.session.current_step == "devices" and w.live_page.pipeline is None
    assert "123456789012" in w.statusBar().currentMessage()
    w.close()


def test_device_mismatch_rules():
    from app.devices.base import DeviceIdentity

    here = DeviceIdentity("realsense", "Intel RealSense D435", "111")
    assert device_mismatch({"kind": "realsense", "name": "Intel RealSense D435", "serial": "111"}, here) == ""
    assert "serial 222" in device_mismatch({"name": "Intel RealSense D435", "serial": "222"}, here)
    assert "does not record" in device_mismatch({"kind": "images", "name": "pics", "serial": ""}, here)
    assert "does not say" in device_mismatch({"serial": "111"}, None)


def test_file_open_of_another_devices_calibration_warns_naming_both(qtbot, settings, tmp_path,
                                                                    plane_calibration_json):
    w = window(qtbot, settings)
    warned = []
    w.show_warning = lambda title, text: warned.append((title, text))
    ours = save_calibration(calibration_from_json(plane_calibration_json), tmp_path / "ours.json")
    cal = calibration_from_json(plane_calibration_json)
    cal.device = {"kind": "realsense", "name": "Intel RealSense D435", "serial": "123456789012", "firmware": ""}
    other = save_calibration(cal, tmp_path / "other.json")
    assert w.open_calibration(str(other)) and warned == []      # no camera yet: nothing to compare
    w.answer = False
    connect(qtbot, w)
    # the camera that connects is not the calibration's: the status bar says so, naming both
    qtbot.waitUntil(lambda: "123456789012" in w.statusBar().currentMessage(), timeout=10000)
    assert "serial virtual" in w.statusBar().currentMessage()
    assert w.open_calibration(str(other))                        # loaded (the operator chose it), with a warning
    assert len(warned) == 1 and "Intel RealSense D435, serial 123456789012" in warned[0][1]
    assert "Omnisurface virtual D435, serial virtual" in warned[0][1] and "other.json" in warned[0][1]
    assert w.session.calibration_path == str(other) and "although" in w.statusBar().currentMessage()
    assert w.open_calibration(str(ours)) and len(warned) == 1    # this device's own: no warning
    assert "although" not in w.statusBar().currentMessage()
    w.close()


def test_file_open_of_a_calibration_for_another_depth_size_warns_naming_both(qtbot, settings, tmp_path,
                                                                             plane_calibration_json):
    """Issue 16: a calibration whose depth model is not the connected camera's depth stream
    size (same device) is loaded with a warning naming both sizes, and never offered for
    Live without saying so."""
    from calibration.models import CameraModel

    w = window(qtbot, settings)
    warned = []
    w.show_warning = lambda title, text: warned.append((title, text))
    w.answer = False
    connect(qtbot, w)
    cal = calibration_from_json(plane_calibration_json)
    d = cal.depth
    cal.depth = CameraModel(d.K, d.dist, (d.size[0] * 2, d.size[1] * 2), d.name)
    path = save_calibration(cal, tmp_path / "bigger.json")
    assert w.open_calibration(str(path))
    (W, H), (w2, h2) = d.size, cal.depth.size
    assert len(warned) == 1
    text = warned[0][1]
    assert f"depth model is {w2}x{h2} px" in text and f"depth stream {W}x{H} px" in text, text
    assert "although" in w.statusBar().currentMessage()
    w.close()
