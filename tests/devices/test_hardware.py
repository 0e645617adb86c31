"""Checks on a real camera (``pytest -m hardware``); skipped when none is connected."""

import numpy as np
import pytest

from app.devices.realsense.source import RealSenseSource, StreamConfig, list_devices

pytestmark = pytest.mark.hardware

DEVICES = list_devices()
needs_camera = pytest.mark.skipif(not DEVICES, reason="no RealSense camera connected")


@needs_camera
def test_the_camera_is_listed_on_usb3():
    d = DEVICES[0]
    assert d.serial and d.firmware and d.name.startswith("Intel RealSense")
    assert not d.usb2, f"{d.name} {d.serial} is on a USB {d.usb_type} link; use a USB 3 port and cable"


@needs_camera
def test_default_streams_deliver_frames_with_factory_calibration():
    src = RealSenseSource(DEVICES[0].serial)
    try:
        frames = [src.read(timeout_s=5.0) for _ in range(30)]
        assert src.depth_model.size == (848, 480) and src.color_model.size == (1280, 720)
        assert 300 < src.depth_model.fx < 600 and 500 < src.color_model.fx < 1300
        # the colour imager sits 15 mm (D435) to 60 mm (D455) from the depth origin
        assert 10.0 < np.linalg.norm(src.T_color_depth[:3, 3]) < 70.0
        np.testing.assert_allclose(src.T_color_depth[:3, :3] @ src.T_color_depth[:3, :3].T, np.eye(3), atol=1e-5)
        assert src.depth_unit_mm in (1.0, 0.1, 0.05, 0.25, 0.5)
        f = frames[-1]
        assert f.color.shape == (720, 1280, 3) and f.depth_raw.shape == (480, 848)
        assert (f.depth_raw > 0).mean() > 0.3, "little valid depth: is the camera looking at something 0.3-3 m away?"
        numbers = [fr.depth_frame_number for fr in frames]
        assert numbers == sorted(numbers)
        dt = np.diff([fr.depth_timestamp_ms for fr in frames])
        assert 25.0 < np.median(dt) < 42.0      # 30 fps
    finally:
        src.close()


@needs_camera
def test_controls_lock_exposure_and_switch_the_emitter():
    src = RealSenseSource(DEVICES[0].serial)
    try:
        src.lock_for_calibration(exposure=100.0)
        src.set_emitter(False)
        src.read(5.0)
        opts = src.options()
        assert opts["color"]["enable_auto_exposure"] == 0.0 and opts["color"]["enable_auto_white_balance"] == 0.0
        assert opts["depth"]["emitter_enabled"] == 0.0
        src.set_emitter(True)
        src.set_visual_preset("default")
        with pytest.raises(ValueError, match="unknown visual preset"):
            src.set_visual_preset("sharpest")
    finally:
        src.close()


@needs_camera
def test_recording_the_camera_plays_back_with_its_calibration(tmp_path):
    from app.devices.realsense.record import record_camera

    path, n = record_camera(tmp_path / "cam.db3", 2.0, DEVICES[0].serial)
    assert n > 30
    live = RealSenseSource(DEVICES[0].serial)
    live_K = live.depth_model.K.copy()
    live.close()
    src = RealSenseSource(bag=path, real_time=False)
    try:
        np.testing.assert_allclose(src.depth_model.K, live_K)
        assert src.identity.serial == DEVICES[0].serial
        assert src.read(5.0).depth_raw.shape == (480, 848)
    finally:
        src.close()


@needs_camera
def test_90_fps_depth_mode():
    src = RealSenseSource(DEVICES[0].serial, StreamConfig(depth_fps=90, color_fps=30))
    try:
        frames = [src.read(5.0) for _ in range(60)]
    finally:
        src.close()
    n = frames[-1].depth_frame_number - frames[0].depth_frame_number
    dt_s = (frames[-1].depth_timestamp_ms - frames[0].depth_timestamp_ms) / 1000.0
    # the depth counter advances at 90 Hz however the frame sets pair it with colour
    assert n / dt_s > 80.0
