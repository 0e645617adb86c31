"""The per-pose correspondence step and the calibration record builders."""

import cv2
import numpy as np

from calibration.boards import BoardSpec
from calibration.calfile import Calibration, calibration_from_json, device_record, observations_record
from calibration.correspondences import corner_spacing_px, homography_window, pose_correspondences
from calibration.detect import Detection, board_object_points
from calibration.graycode import GrayCodeLayout, decode, patterns
from calibration.models import CameraModel
from calibration.procam import ProcamCalibration

H = np.array([[1.45, 0.12, 40.0], [-0.08, 1.5, 30.0], [0.0002, 0.0001, 1.0]])   # projector -> camera


def _capture(layout, cam_size=(700, 560)):
    return [np.clip(cv2.warpPerspective(p.astype(np.float32), H, cam_size) * 0.7 + 20, 0, 255).astype(np.uint8)
            for p in patterns(layout.size)]


def _board_detection(spec, origin=(150.0, 130.0), px_per_mm=2.0, keep=None):
    obj = board_object_points(spec)
    ids = np.arange(len(obj)) if keep is None else np.asarray(keep)
    return Detection(obj[ids, :2] * px_per_mm + origin, obj[ids].copy(), ids, "pose 00")


def test_corner_spacing_uses_row_neighbours_only():
    spec = BoardSpec.parse("chess:9x6:18")
    det = _board_detection(spec)
    assert np.isclose(corner_spacing_px(det), 36.0)      # the row wrap jumps do not count
    # a partial (ChArUco-like) view: corners 0, 1, 3 of the first row and one of the second
    assert np.isclose(corner_spacing_px(_board_detection(spec, keep=[0, 1, 3, 9])), 36.0)
    # no two row neighbours: the nearest-neighbour distance
    assert np.isclose(corner_spacing_px(_board_detection(spec, keep=[0, 9])), np.hypot(0, 36.0))
    assert homography_window(36.0) == (22, 121) and homography_window(float("nan")) == (6, 20)


def test_pose_correspondences_map_the_corners_and_report_both_layouts():
    layout = GrayCodeLayout((400, 300))
    dec = decode(_capture(layout), layout)
    spec = BoardSpec.parse("chess:6x5:20")
    det = _board_detection(spec, origin=(200.0, 160.0), px_per_mm=2.5)
    corr = pose_correspondences("pose 00", det, dec)
    assert corr.kept.all() and corr.dropped_px.shape == (0, 2)
    q = np.c_[det.image_px, np.ones(len(det.image_px))] @ np.linalg.inv(H).T
    assert np.abs(corr.corners.proj_px - q[:, :2] / q[:, 2:]).max() < 0.2
    pose = corr.pose()
    assert set(pose.info) == {"corners_found", "corners_dropped", "homography_residual_px_median",
                              "decode_valid_of_lit", "resolved_bits"}
    full = corr.pose(full_decode=True).info
    assert set(full) == {"corners_found", "corners_dropped", "homography_residual_px_median",
                         "homography_residual_px_max", "decode"} and full["decode"] is dec.report
    assert corr.summary().startswith("pose 00: decoded ") and f"{len(det.image_px)}/{len(det.image_px)} corners" \
        in corr.summary()


def _model(size, name):
    K = np.array([[500.0, 0, size[0] / 2], [0, 500.0, size[1] / 2], [0, 0, 1]])
    return CameraModel(K, np.zeros(5), size, name=name)


def test_the_record_builders_write_the_documented_fields():
    cam, prj = _model((640, 360), "color"), _model((960, 540), "projector")
    cal = Calibration.for_camera(cam, board="chess:9x6:18", report={"rms_px": 0.1},
                                 device=device_record("images", "cam1"), app_version="9")
    assert cal.observations == {"board": "chess:9x6:18", "camera_size": [640, 360]}
    assert cal.device == {"kind": "images", "name": "cam1", "serial": ""} and cal.reports == {"camera": {"rms_px": 0.1}}
    T = np.eye(4)
    T[0, 3] = 100.0
    pc = ProcamCalibration(cam, prj, T, 0.1, 0.2, 0.3, [], [])
    spec = BoardSpec.parse("chess:9x6:18")
    det = _board_detection(spec)
    cal = Calibration.for_procam(pc, board=str(spec), poses=[], camera_views=[det], source={"kind": "test"},
                                 device=device_record(), app_version="9", extra_reports={"timing_s": {"total": 1}})
    assert list(cal.reports) == ["procam", "timing_s"] and cal.camera is cam and cal.projector is prj
    assert list(cal.observations) == ["board", "camera_size", "projector_size", "camera_views", "procam_poses",
                                      "source"]
    assert cal.observations["camera_views"][0]["ids"] == list(range(54))
    back = calibration_from_json(cal.to_json())
    assert back.observations == cal.observations and np.allclose(back.T_proj_color, T)
    assert observations_record("b", (1, 2)) == {"board": "b", "camera_size": [1, 2]}
    cal.set_projection_area({"version": 1})
    assert cal.projection_area == {"version": 1}
