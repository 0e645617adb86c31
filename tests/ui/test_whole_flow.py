"""The whole operator flow on the virtual rig, driven through the GUI: Devices ->
Camera calibration (virtual board, captures, Calibrate) -> Projector calibration
(Gray code per pose through the projector output, Calibrate) -> Projection area
(detect, accept) -> Live (start, frames reach the projector) -> Verify, whose
RMSE (dots cast by the rig's own ray caster onto the TRUE surface) is under 2 mm.
Dialogs are patched; every wait is on a signal or a condition, no sleeps."""

import types

import numpy as np
import pytest
from PySide6.QtWidgets import QApplication

from ui.app import build_window

SCALE = 0.5
CAMERA_VIEWS = 8
PROJECTOR_POSES = 5
JOB_TIMEOUT_MS = 120000


@pytest.fixture
def win(qtbot, settings):
    opts = types.SimpleNamespace(rig="sim", surface="wavy", projector_screen=None, calib=None, live=False,
                                 sim_scale=SCALE)
    w = build_window(opts, QApplication.instance(), settings)
    qtbot.addWidget(w)
    w.ask_unsaved = lambda: "discard"  # the dialog on close, patched
    w.show()
    yield w
    w.close()


def run_job(qtbot, page, click):
    """Click a button whose job runs on a worker; wait for the job's end; return the page's last error."""
    page.last_error = ""
    with qtbot.waitSignal(page.job_finished, timeout=JOB_TIMEOUT_MS):
        click()
    return page.last_error


def test_devices_to_live_on_the_virtual_rig_verifies_under_2_mm(qtbot, win):
    s = win.session
    # 1 Devices
    with qtbot.waitSignal(win.controller.connected, timeout=60000):
        win.devices_page.connect_button.click()
    assert s.steps["devices"].state == "ok"
    win.next_button.click()
    assert s.current_step == "camera"

    # 2 Camera calibration: the virtual board at generated poses, one capture each
    cam = win.camera_page
    assert cam.virtual_button.isVisible() and cam.calibrate_button.isEnabled() is False
    for k in range(CAMERA_VIEWS):
        assert run_job(qtbot, cam, cam.virtual_button.click) == ""
        assert run_job(qtbot, cam, cam.capture_button.click) == ""
    assert len(cam.views) >= CAMERA_VIEWS - 1
    assert run_job(qtbot, cam, cam.calibrate_button.click) == ""
    true_cam = win.controller.device.rig.config.color
    K, Kt = cam.model.K, true_cam.K
    assert abs(K[0, 0] / Kt[0, 0] - 1) < 0.01 and abs(K[0, 2] - Kt[0, 2]) < 3   # against the rig's truth
    assert s.steps["camera"].state == "ok", s.steps["camera"].message
    assert len(cam.err_bars.opts["height"]) == len(cam.result.views_used)
    win.next_button.click()
    assert s.current_step == "projector"

    # 3 Projector calibration: Gray code per pose, progress reported, then Calibrate
    prj = win.projector_page
    fractions = []
    prj.progress.valueChanged.connect(fractions.append)
    for k in range(PROJECTOR_POSES):
        assert run_job(qtbot, prj, prj.virtual_button.click) == ""
        assert run_job(qtbot, prj, prj.capture_button.click) == ""
    assert len(prj.captures) == PROJECTOR_POSES
    assert max(fractions) >= 900 and len(set(fractions)) > 10   # progress went through the sequence
    assert prj.map_item.image is not None and np.isfinite(prj.map_item.image).any()
    # each pose's decoded corner -> projector correspondences against the rig's truth: the
    # board corners (known pose) projected by the true projector model
    cfg = win.controller.device.rig.config
    T_proj_world = np.linalg.inv(cfg.T_world_proj)
    for k, c in enumerate(prj.captures):
        T = prj._virtual_poses[k]
        P = c["pose"].object_mm @ T[:3, :3].T + T[:3, 3]
        u, v, front = cfg.projector.project(P @ T_proj_world[:3, :3].T + T_proj_world[:3, 3])
        err = np.hypot(u - c["pose"].projector_px[:, 0], v - c["pose"].projector_px[:, 1])
        assert front.all() and len(err) >= 40 and np.median(err) < 0.5 and err.max() < 2.0, (k, err)
    assert run_job(qtbot, prj, prj.calibrate_button.click) == ""
    assert s.steps["projector"].state == "ok", s.steps["projector"].message
    assert len(prj.rig_plot.listDataItems()) >= 2 * 5 + PROJECTOR_POSES   # two frusta and the board poses
    cal = s.calibration
    assert cal is not None and cal.projector is not None and s.dirty
    T, Tt = cal.T_proj_color, win.controller.device.rig.config.T_proj_color
    assert np.linalg.norm(T[:3, 3] - Tt[:3, 3]) < 10.0    # against the rig's true extrinsics (mm)
    win.next_button.click()
    assert s.current_step == "area"

    # 4 Projection area: detect, accept
    area = win.area_page
    assert run_job(qtbot, area, area.detect_button.click) == ""
    assert area.accept_button.isEnabled()
    area.accept_button.click()
    assert s.calibration.projection_area is not None
    assert s.steps["area"].state == "ok", s.steps["area"].message
    win.next_button.click()
    assert s.current_step == "live"

    # 5 Live: frames reach the projector, then Verify
    live = win.live_page
    assert live.start_button.isEnabled()
    live.start_button.click()
    qtbot.waitUntil(lambda: live.frames_shown >= 3, timeout=60000)
    live.stop_button.click()
    with qtbot.waitSignal(live.verify_finished, timeout=JOB_TIMEOUT_MS):
        live.verify_button.click()
    res = live.verify_result
    assert res is not None, live.verify_label.text()
    summary = res.summary
    assert summary["n"] >= 15
    assert summary["rmse_mm"] < 2.0, summary
    assert "RMSE" in live.verify_label.text()
    assert len(live.verify_item.listDataItems()) == 3   # the area outline, the targets, the landed dots
