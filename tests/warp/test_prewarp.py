"""Known answers for the warp: ray-depth-map intersection against analytic geometry, and
a plane at a known pose, whose pre-warp is a homography (checked against OpenCV's own
``warpPerspective``)."""

import cv2
import numpy as np
import pytest

from app.surface.area import ProjectionArea
from app.warp import ContentGrid, GeometricWarper, Orthographic, PaperWarper, Perspective, make_warper, pick_step
from app.warp.intersect import DepthMapSurface, intersect_rays
from calibration.calfile import Calibration
from calibration.models import CameraModel


def rot(rx, ry, rz):
    return cv2.Rodrigues(np.radians([rx, 0, 0]))[0] @ cv2.Rodrigues(np.radians([0, ry, 0]))[0] @ \
        cv2.Rodrigues(np.radians([0, 0, rz]))[0]


def make_T(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


DEPTH = CameraModel(K=[[200.0, 0, 159.5], [0, 200.0, 119.5], [0, 0, 1]], dist=np.zeros(5), size=(320, 240),
                    name="depth")
CAMERA = CameraModel(K=[[300.0, 0, 199.5], [0, 300.0, 149.5], [0, 0, 1]], dist=np.zeros(5), size=(400, 300))
PROJ = CameraModel(K=[[600.0, 0, 239.5], [0, 600.0, 260.0], [0, 0, 1]], dist=np.zeros(5), size=(480, 270),
                   name="projector")


def make_cal(T_color_depth=None):
    return Calibration(camera=CAMERA, projector=PROJ,
                       T_proj_color=make_T(rot(1.5, -8.0, 0.7), [-120.0, 5.0, 10.0]),
                       depth=DEPTH, T_color_depth=make_T(rot(0.3, -0.2, 0.1), [15.0, 0.0, 0.0])
                       if T_color_depth is None else T_color_depth)


def plane_depth(cal, T_color_plane, z_offset=0.0):
    """Analytic depth map of the plane z = z_offset (plane frame), in the depth camera."""
    T_depth_plane = np.linalg.inv(cal.T_color_depth) @ T_color_plane
    n = T_depth_plane[:3, 2]
    p0 = T_depth_plane[:3, 3] + z_offset * n
    w, h = DEPTH.size
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    K = DEPTH.K
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], axis=-1)
    Z = (n @ p0) / (rays @ n)
    return Z.astype(np.float32)


# a tilted plane about 500 mm from the colour camera; plane origin at an area corner
T_COLOR_PLANE = make_T(rot(180 + 10, 6, 3), [-100.0, 60.0, 520.0])
AREA = ProjectionArea(T_color_plane=T_COLOR_PLANE, size_mm=(200.0, 125.0))


def test_intersection_with_an_analytic_plane():
    cal = make_cal()
    D = plane_depth(cal, T_COLOR_PLANE)
    surf = DepthMapSurface(D, DEPTH.K)
    rng = np.random.default_rng(0)
    o = np.array([80.0, -20.0, -5.0])
    d = np.column_stack([rng.uniform(-0.3, 0.3, 500), rng.uniform(-0.2, 0.2, 500), np.ones(500)])
    P = intersect_rays(surf, o, d)
    T_depth_plane = np.linalg.inv(cal.T_color_depth) @ T_COLOR_PLANE
    n, c = T_depth_plane[:3, 2], T_depth_plane[:3, 2] @ T_depth_plane[:3, 3]
    t = (c - n @ o) / (d @ n)
    expected = o + t[:, None] * d
    # rays that stay inside the depth view hit; compare them (the depth map is float32:
    # its rounding, 0.03 mm at 500 mm, bounds the agreement)
    ok = np.all(np.isfinite(P), axis=1)
    assert ok.mean() > 0.9
    assert np.max(np.linalg.norm(P[ok] - expected[ok], axis=1)) < 0.05
    # rays that leave the depth view miss
    far = intersect_rays(surf, o, np.array([[2.0, 0.0, 1.0]]))
    assert np.all(np.isnan(far))


def test_intersection_takes_the_first_hit_in_front_of_a_box():
    D = np.full((240, 320), 500.0, np.float32)
    D[110:130, 150:170] = 440.0                       # a small box top 60 mm closer
    surf = DepthMapSurface(D, DEPTH.K)
    K = DEPTH.K
    o = np.array([300.0, 0.0, 0.0])                   # a projector 300 mm to the side
    # a ray through the box top's centre at Z = 440 (pixel (159.5, 119.5)) ...
    d = (np.array([0.0, 0.0, 440.0]) - o)[None, :]
    # ... whose continuation would meet the floor (Z = 500) outside the box
    u_floor = K[0, 0] * (o[0] + 500.0 / d[0, 2] * d[0, 0]) / 500.0 + K[0, 2]
    assert not (149 <= u_floor <= 171)
    P = intersect_rays(surf, o, d)[0]
    assert abs(P[2] - 440.0) < 0.01
    # a ray that misses the box lands on the floor
    P2 = intersect_rays(surf, o, np.array([[-0.6, 0.1, 1.0]]))[0]
    assert abs(P2[2] - 500.0) < 0.01


def test_intersection_with_holes_and_empty_maps():
    D = np.full((240, 320), 500.0, np.float32)
    D[:, :160] = 0.0                                  # no depth on the left half
    surf = DepthMapSurface(D, DEPTH.K)
    P = intersect_rays(surf, np.zeros(3), np.array([[-0.3, 0.0, 1.0], [0.3, 0.0, 1.0]]))
    assert np.all(np.isnan(P[0])) and abs(P[1, 2] - 500.0) < 0.01
    empty = DepthMapSurface(np.zeros((240, 320), np.float32), DEPTH.K)
    assert np.all(np.isnan(intersect_rays(empty, np.zeros(3), np.array([[0.0, 0.0, 1.0]]))))


def homography_proj_from_content(cal, grid):
    """Projector pixel <- content pixel for content drawn on the plane z = 0 (analytic)."""
    T_proj_plane = cal.T_proj_color @ T_COLOR_PLANE
    G = PROJ.K @ np.column_stack([T_proj_plane[:3, 0], T_proj_plane[:3, 1], T_proj_plane[:3, 3]])  # plane -> proj
    sx, sy = grid.scale
    W, H = grid.size_mm
    # content px -> plane mm: x = (c + 0.5) / sx, y = H - (r + 0.5) / sy
    C = np.array([[1 / sx, 0, 0.5 / sx], [0, -1 / sy, H - 0.5 / sy], [0, 0, 1]])
    return G @ C


def test_plane_warp_is_the_homography():
    cal = make_cal()
    grid = ContentGrid.for_area(AREA.size_mm, 2.0)
    w = GeometricWarper(cal, AREA, grid, step=pick_step(PROJ.size, 8))
    w.update(plane_depth(cal, T_COLOR_PLANE))
    Hpc = homography_proj_from_content(cal, grid)
    # coarse samples: exactly the inverse homography
    uu, vv = np.meshgrid(w.us, w.vs)
    q = np.linalg.inv(Hpc) @ np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])
    expected = (q[:2] / q[2]).T.reshape(uu.shape + (2,))
    inside = (expected[..., 0] > -20) & (expected[..., 0] < grid.size_px[0] + 20) & \
             (expected[..., 1] > -20) & (expected[..., 1] < grid.size_px[1] + 20)
    assert inside.sum() > 100
    assert np.max(np.abs(w.coarse[inside] - expected[inside])) < 0.02
    # the pre-warped image: what OpenCV's warpPerspective makes of the content
    rng = np.random.default_rng(1)
    content = cv2.GaussianBlur((rng.random((grid.size_px[1], grid.size_px[0], 3)) * 255).astype(np.uint8),
                               (0, 0), 3)
    # the full-resolution map (bilinear between coarse samples) against the exact one
    pu, pv = np.meshgrid(np.arange(PROJ.size[0], dtype=float), np.arange(PROJ.size[1], dtype=float))
    q = np.linalg.inv(Hpc) @ np.stack([pu.ravel(), pv.ravel(), np.ones(pu.size)])
    exact = (q[:2] / q[2]).T.reshape(pu.shape + (2,))
    fm = w.full_map()
    inside_full = (exact[..., 0] > 0) & (exact[..., 0] < grid.size_px[0] - 1) & (exact[..., 1] > 0) & \
        (exact[..., 1] < grid.size_px[1] - 1)
    assert np.abs(fm[inside_full] - exact[inside_full]).max() < 0.05
    got = w.apply(content)
    ref = cv2.warpPerspective(content, Hpc, PROJ.size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    # compare away from the content's border (both blend with black there)
    m = cv2.warpPerspective(np.ones(content.shape[:2], np.uint8), Hpc, PROJ.size, flags=cv2.INTER_NEAREST)
    m = cv2.erode(m, np.ones((5, 5), np.uint8)).astype(bool)
    assert m.sum() > 10000
    diff = np.abs(got.astype(int) - ref.astype(int))[m]
    print(np.percentile(diff, [50, 90, 99]), diff.mean())
    assert np.percentile(diff, 99) <= 3 and diff.mean() < 0.6
    # outside the correction area: black
    outside = cv2.dilate(cv2.warpPerspective(np.ones(content.shape[:2], np.uint8), Hpc, PROJ.size,
                                             flags=cv2.INTER_NEAREST), np.ones((5, 5), np.uint8)) == 0
    assert got[outside].max() == 0


def test_perspective_view_on_a_raised_plane():
    cal = make_cal()
    grid = ContentGrid.for_area(AREA.size_mm, 2.0)
    D = plane_depth(cal, T_COLOR_PLANE, z_offset=40.0)            # the surface 40 mm above the plane
    eye = (100.0, -300.0, 600.0)
    wo = GeometricWarper(cal, AREA, grid, view=Orthographic(), step=8)
    wp = GeometricWarper(cal, AREA, grid, view=Perspective(eye), step=8)
    wo.update(D)
    wp.update(D)
    P = wo.coarse_plane.reshape(-1, 3)
    ok = np.all(np.isfinite(P), axis=1)
    assert np.allclose(P[ok, 2], 40.0, atol=0.05)
    E = np.array(eye)
    s = E[2] / (E[2] - 40.0)
    xy = E[:2] + s * (P[ok, :2] - E[:2])                          # where the eye sees them on z = 0
    expected = grid.plane_to_px(xy)
    assert np.max(np.abs(wp.coarse.reshape(-1, 2)[ok] - expected)) < 0.01
    # orthographic: the plain (x, y)
    assert np.max(np.abs(wo.coarse.reshape(-1, 2)[ok] - grid.plane_to_px(P[ok, :2]))) < 0.01
    with pytest.raises(ValueError, match="in front"):
        Perspective((0.0, 0.0, -5.0))


def test_paper_method_is_exact_on_a_plane_facing_the_camera():
    # depth camera = colour camera, plane perpendicular to its axis: D'' = D
    cal = make_cal(T_color_depth=np.eye(4))
    T_cp = make_T(rot(180, 0, 0), [-100.0, 60.0, 500.0])
    area = ProjectionArea(T_color_plane=T_cp, size_mm=(200.0, 125.0))
    grid = ContentGrid.for_area(area.size_mm, 2.0)
    D = plane_depth(cal, T_cp)
    assert np.ptp(D) < 1e-3
    geo = GeometricWarper(cal, area, grid, step=8)
    pap = PaperWarper(cal, area, grid, step=8)
    geo.update(D)
    pap.update(D)
    both = (geo.coarse[..., 0] > 5) & (geo.coarse[..., 0] < grid.size_px[0] - 5) & \
           (geo.coarse[..., 1] > 5) & (geo.coarse[..., 1] < grid.size_px[1] - 5) & (pap.coarse[..., 0] > -1e5)
    assert both.sum() > 100
    assert np.max(np.abs(geo.coarse[both] - pap.coarse[both])) < 0.05
    # on a tilted plane the opposite surface flips the tilt: the two differ
    pap2 = PaperWarper(cal, AREA, ContentGrid.for_area(AREA.size_mm, 2.0), step=8)
    geo2 = GeometricWarper(cal, AREA, ContentGrid.for_area(AREA.size_mm, 2.0), step=8)
    D2 = plane_depth(cal, T_COLOR_PLANE)
    pap2.update(D2)
    geo2.update(D2)
    ok = (pap2.coarse[..., 0] > -1e5) & (geo2.coarse[..., 0] > 0) & (geo2.coarse[..., 0] < 400)
    assert np.median(np.linalg.norm(pap2.coarse[ok] - geo2.coarse[ok], axis=1)) > 3.0


def test_bad_input_is_named():
    cal = make_cal()
    grid = ContentGrid.for_area(AREA.size_mm, 2.0)
    w = make_warper(cal, AREA, grid)
    with pytest.raises(RuntimeError, match="update"):
        w.apply(np.zeros((grid.size_px[1], grid.size_px[0], 3), np.uint8))
    w.update(plane_depth(cal, T_COLOR_PLANE))
    with pytest.raises(ValueError, match="content must be"):
        w.apply(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="unknown warp method"):
        make_warper(cal, AREA, grid, method="magic")
