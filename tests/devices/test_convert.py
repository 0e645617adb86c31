"""librealsense <-> project conversions, checked against librealsense's own functions
(rs2_project_point_to_pixel, rs2_transform_point_to_point) and OpenCV's."""

import cv2
import numpy as np
import pytest

from app.devices.realsense import load_pyrealsense2
from app.devices.realsense.convert import (T_from_extrinsics, camera_model_from_intrinsics, depth_unit_mm_from_scale,
                                           extrinsics_from_T, intrinsics_from_camera_model)
from app.devices.realsense.source import StreamConfig, check_modes, is_usb2
from app.sim.geometry import make_T, rot_xyz_deg
from calibration.models import CameraModel

rs = load_pyrealsense2()


def _points(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-300, 300, n), rng.uniform(-200, 200, n), rng.uniform(300, 900, n)]


def test_brown_conrady_intrinsics_project_like_opencv():
    model = CameraModel(K=[[910.4, 0, 644.3], [0, 909.8, 358.7], [0, 0, 1]],
                        dist=[0.085, -0.17, 0.0004, -0.0003, 0.06], size=(1280, 720), name="color")
    intr = intrinsics_from_camera_model(model)
    assert intr.model == rs.distortion.brown_conrady
    P = _points()
    ours, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), model.K, model.dist)
    theirs = np.array([rs.rs2_project_point_to_pixel(intr, list(p)) for p in P])
    # librealsense computes in float32
    np.testing.assert_allclose(theirs, ours.reshape(-1, 2), atol=2e-3)
    back = camera_model_from_intrinsics(intr, "color")
    np.testing.assert_allclose(back.K, model.K, rtol=1e-7)
    np.testing.assert_allclose(back.dist, model.dist, rtol=1e-6)
    assert back.size == model.size


def test_no_distortion_model_gives_zero_coefficients():
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = 848, 480, 425.0, 425.5, 423.0, 239.0
    intr.model = rs.distortion.none
    intr.coeffs = [0.3, 0.1, 0, 0, 0]    # ignored: no distortion model
    m = camera_model_from_intrinsics(intr, "depth")
    np.testing.assert_array_equal(m.dist, np.zeros(5))
    assert (m.fx, m.fy, m.cx, m.cy, m.size) == (425.0, 425.5, 423.0, 239.0, (848, 480))


def test_skewed_models_are_refused():
    model = CameraModel(K=[[500, 2.0, 320], [0, 500, 240], [0, 0, 1]], dist=np.zeros(5), size=(640, 480))
    with pytest.raises(ValueError, match="skew"):
        intrinsics_from_camera_model(model)


def test_extrinsics_transform_points_like_librealsense():
    T = make_T(rot_xyz_deg(4.0, -7.0, 11.0), [14.7, -3.2, 1.1])
    ext = extrinsics_from_T(T)
    P = _points(50)
    theirs = np.array([rs.rs2_transform_point_to_point(ext, list(p / 1000.0)) for p in P]) * 1000.0
    ours = P @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(theirs, ours, atol=1e-3)
    np.testing.assert_allclose(T_from_extrinsics(ext), T, atol=1e-6)


@pytest.mark.parametrize("scale_m, mm", [(np.float32(0.001), 1.0), (np.float32(0.0001), 0.1),
                                         (np.float32(0.0005), 0.5), (0.00025, 0.25)])
def test_depth_scale_to_mm(scale_m, mm):
    assert depth_unit_mm_from_scale(float(scale_m)) == mm


def test_bad_depth_scale_is_refused():
    with pytest.raises(ValueError):
        depth_unit_mm_from_scale(0.0)


def test_usb2_links_report_the_modes_that_work():
    assert is_usb2("2.1") and is_usb2("2.0") and not is_usb2("3.2")
    usb2_depth = [(640, 480, 30), (640, 480, 15), (480, 270, 30), (424, 240, 30)]
    usb2_color = [(640, 480, 30), (640, 480, 15), (424, 240, 30)]
    msg = check_modes(StreamConfig(), usb2_depth, usb2_color, "2.1")
    assert "USB 2.1 link" in msg and "depth 848x480@30 is not offered" in msg
    assert "colour 1280x720@30 is not offered" in msg and "640x480@30" in msg and "USB 3" in msg
    ok = StreamConfig(depth_size=(640, 480), color_size=(640, 480), fps=30)
    assert check_modes(ok, usb2_depth, usb2_color, "2.1") is None
    usb3 = [(848, 480, 30), (848, 480, 90)]
    assert check_modes(StreamConfig(), usb3, [(1280, 720, 30)], "3.2") is None
    msg = check_modes(StreamConfig(fps=60), usb3, [(1280, 720, 30)], "3.2")
    assert "depth 848x480@60 is not offered" in msg and "USB 2" not in msg
