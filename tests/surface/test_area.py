"""The projection area step: pure pieces with known answers, then the whole step on the
virtual rig against its ground truth."""

import cv2
import numpy as np
import pytest

from app.sim import make_rig
from app.surface.area import (AreaDetectionError, ProjectionArea, detect_projection_area, fit_plane,
                              footprint_corners, footprint_mask, largest_rectangle)
from app.warp.geometry import invert_T, transform
from calibration.calfile import load_calibration, save_calibration


# --- largest rectangle on hand-made masks ----------------------------------------------------

def test_largest_rectangle_full_mask_is_the_mask_itself():
    m = np.ones((50, 80), bool)
    assert largest_rectangle(m, 80 / 50) == (0, 0, 80, 50)


def test_largest_rectangle_respects_aspect_and_a_notch():
    m = np.zeros((100, 200), bool)
    m[10:90, 20:180] = True            # 160 x 80 free area
    m[10:40, 20:60] = False            # a notch in the top-left corner
    x, y, w, h = largest_rectangle(m, 2.0)
    assert w == round(2.0 * h)
    assert m[y:y + h, x:x + w].all()
    # the best 2:1 rectangle avoiding the notch: either below it (h = 50, w = 100) or
    # to its right (x >= 60: width 120 -> h = 60); the latter is larger
    assert (w, h) == (120, 60)
    # one row taller does not fit anywhere (independent brute force)
    h2 = h + 1
    w2 = round(2.0 * h2)
    fits = any(m[yy:yy + h2, xx:xx + w2].all() for yy in range(0, 100 - h2 + 1) for xx in range(0, 200 - w2 + 1))
    assert not fits


def test_largest_rectangle_avoids_a_hole_and_fails_on_empty():
    m = np.ones((60, 60), bool)
    m[28:32, 28:32] = False            # a hole in the middle
    x, y, w, h = largest_rectangle(m, 1.0)
    assert m[y:y + h, x:x + w].all()
    # a square must end above row 28, start below row 31, or likewise in columns: 28
    assert w == h == 28
    assert not any(m[yy:yy + 29, xx:xx + 29].all() for yy in range(32) for xx in range(32))
    with pytest.raises(AreaDetectionError):
        largest_rectangle(np.zeros((10, 10), bool), 1.0)
    with pytest.raises(ValueError, match="aspect"):
        largest_rectangle(m, -1.0)


# --- robust plane ---------------------------------------------------------------------------

def test_plane_fit_ignores_boxes_on_a_table():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-200, 200, (20000, 2))
    n_true = np.array([0.05, -0.03, 1.0])
    n_true /= np.linalg.norm(n_true)
    # plane n . p = 480 seen from a camera; points on it plus noise
    z = (480 - n_true[0] * xy[:, 0] - n_true[1] * xy[:, 1]) / n_true[2]
    P = np.column_stack([xy, z + rng.normal(0, 0.5, len(z))])
    box = (np.abs(xy[:, 0] - 50) < 60) & (np.abs(xy[:, 1]) < 45)   # 12 % of the points raised by 60 mm
    P[box] -= 60 * n_true
    n, c, rep = fit_plane(P)
    if n @ n_true < 0:
        n, c = -n, -c
    angle = np.degrees(np.arccos(min(1.0, n @ n_true)))
    assert angle < 0.2
    assert abs(c - 480) < 1.5          # least squares would be pulled 7 mm towards the boxes


def test_plane_fit_of_a_symmetric_v_is_level():
    x = np.linspace(-200, 250, 300)
    y = np.linspace(-120, 120, 100)
    X, Y = np.meshgrid(x, y)
    Z = np.abs(X - 25)                 # the rig's corner surface
    n, c, _ = fit_plane(np.column_stack([X.ravel(), Y.ravel(), Z.ravel()]))
    # not pulled onto one face: tilted by much less than the faces' 45 degrees
    assert np.degrees(np.arccos(abs(n[2]))) < 10


# --- footprint and corners ------------------------------------------------------------------

def _quad_frames(corners, bend=0.0, size=(320, 240)):
    w, h = size
    hi = np.full((h, w), 40, np.uint8)
    lo = hi.copy()
    # a quadrilateral whose edges bulge by `bend` px in the middle
    pts = []
    for i in range(4):
        a, b = np.asarray(corners[i], float), np.asarray(corners[(i + 1) % 4], float)
        nrm = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
        for s in np.linspace(0, 1, 60, endpoint=False):
            pts.append(a + s * (b - a) + bend * 4 * s * (1 - s) * nrm)
    # exact area coverage: rasterise 8x supersampled, then average
    ss = 8
    big = np.zeros((h * ss, w * ss), np.uint8)
    poly = np.round(((np.array(pts) + 0.5) * ss - 0.5) * 16).astype(np.int32)
    cv2.fillPoly(big, [poly], 255, cv2.LINE_8, shift=4)
    cover = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    hi = (40 + 160 * cover).astype(np.uint8)
    return hi, lo


def test_footprint_corners_of_a_quadrilateral():
    corners = np.array([[40.3, 30.7], [270.2, 42.1], [262.8, 200.4], [50.6, 190.2]])
    hi, lo = _quad_frames(corners)
    m = footprint_mask(hi, lo)
    c = footprint_corners(m)
    assert np.max(np.linalg.norm(c - corners, axis=1)) < 1.0


def test_footprint_corners_with_bent_edges():
    corners = np.array([[40.3, 30.7], [270.2, 42.1], [262.8, 200.4], [50.6, 190.2]])
    hi, lo = _quad_frames(corners, bend=-6.0)     # edges bow outwards by 6 px
    c = footprint_corners(footprint_mask(hi, lo))
    err = np.linalg.norm(c - corners, axis=1)
    # a straight-line fit over the whole edges would be off by several px
    assert np.max(err) < 1.5


def test_footprint_needs_light():
    dark = np.full((100, 100), 30, np.uint8)
    with pytest.raises(AreaDetectionError, match="not visible"):
        footprint_mask(dark, dark)


# --- the whole step on the virtual rig -------------------------------------------------------

@pytest.fixture(scope="module")
def floor_rig():
    rig = make_rig("floor", 0.5, 3)
    cal = rig.truth.calibration()
    area = detect_projection_area(rig.camera, rig.projector, cal)
    return rig, cal, area


def test_area_plane_frame_matches_the_true_floor(floor_rig):
    rig, cal, area = floor_rig
    T_world_plane = rig.config.T_world_color @ area.T_color_plane
    # the floor is tilted 1.5 and 0.7 degrees with 0.3 mm unevenness: its true mean
    # plane, by least squares on the rig's own height field over the footprint
    X, Y = np.meshgrid(np.linspace(-180, 180, 61), np.linspace(-100, 100, 41))
    Z = rig.surface.h(X.ravel(), Y.ravel())
    a, b, _ = np.linalg.lstsq(np.column_stack([X.ravel(), Y.ravel(), np.ones(X.size)]), Z, rcond=None)[0]
    n_true = np.array([-a, -b, 1.0]) / np.linalg.norm([-a, -b, 1.0])
    n = T_world_plane[:3, 2]
    assert np.degrees(np.arccos(min(1.0, n @ n_true))) < 0.15
    assert n[2] > 0                                    # towards the devices
    # right-handed, orthonormal
    R = T_world_plane[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
    # the origin lies on the true surface
    o = T_world_plane[:3, 3]
    assert abs(o[2] - rig.surface.h(np.array([o[0]]), np.array([o[1]]))[0]) < 1.0
    # the correction area: aspect 1.6, and every corner lit by the projector (true footprint)
    W, H = area.size_mm
    assert abs(W / H - 1.6) < 0.01
    assert W > 300                                     # the footprint is ~417 x 234 mm
    corners = np.array([[0, 0, 0], [W, 0, 0], [W, H, 0], [0, H, 0]], float)
    Pw = transform(T_world_plane, corners)
    Pp = transform(invert_T(rig.config.T_world_proj), Pw)
    u, v, front = rig.config.projector.project(Pp)
    pw, ph = rig.config.projector.size
    assert front.all() and (u > -0.5).all() and (u < pw - 0.5).all() and (v > -0.5).all() and (v < ph - 0.5).all()
    # x runs along the camera's image rows (content upright as the devices see it)
    assert T_world_plane[0, 0] > 0.99


def test_area_cross_check_and_bumped_calibration(floor_rig):
    rig, cal, area = floor_rig
    assert area.report["cross_check_ok"]
    assert area.report["cross_check_max_mm"] < 3.0
    # a calibration whose projector pose was bumped by 1 degree is flagged
    bumped = rig.truth.calibration()
    Rz = cv2.Rodrigues(np.array([0.0, np.radians(1.0), 0.0]))[0]
    T = bumped.T_proj_color.copy()
    T[:3, :3] = Rz @ T[:3, :3]
    bumped.T_proj_color = T
    a2 = detect_projection_area(rig.camera, rig.projector, bumped)
    assert not a2.report["cross_check_ok"]
    assert a2.report["cross_check_max_mm"] > 5.0
    assert "recalibrate" in a2.report["warning"]


def test_area_is_saved_with_the_calibration(floor_rig, tmp_path):
    rig, cal, area = floor_rig
    assert cal.projection_area is not None
    p = save_calibration(cal, tmp_path / "cal.json")
    back = ProjectionArea.from_calibration(load_calibration(p))
    assert np.allclose(back.T_color_plane, area.T_color_plane)
    assert back.size_mm == area.size_mm
    assert np.allclose(back.footprint_px, area.footprint_px)
    with pytest.raises(ValueError, match="version"):
        ProjectionArea.from_json({**area.to_json(), "version": 99})
