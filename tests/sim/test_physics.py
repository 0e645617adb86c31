"""Tests that pin the virtual rig's physics against independent expectations
(analytic geometry, OpenCV's own projection functions, the noise model)."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from app.sim import DepthNoise, Lighting, VirtualRig, from_callable, make_rig, rig_config
from app.sim.geometry import make_T

DOWN = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # camera axes looking straight down, x along world x


def _rvec_t(T_cam_world):
    rvec, _ = cv2.Rodrigues(T_cam_world[:3, :3])
    return rvec, T_cam_world[:3, 3]


def test_noise_free_plane_depth_matches_analytic_ray_plane():
    rig = make_rig("plane", 0.5, noise_free=True, depth_unit_mm=0.02)
    cfg = rig.config
    depth = rig.render_depth().astype(np.float64) * cfg.depth_unit_mm
    K = cfg.depth.K
    assert np.all(cfg.depth.dist == 0)
    T = cfg.T_world_depth
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    r = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=float)], -1)
    dz = r @ T[:3, :3].T[:, 2]
    expected = -T[2, 3] / dz  # Z in the depth frame where the ray meets z_world = 0
    valid = depth > 0
    assert valid.mean() > 0.97
    err = np.abs(depth - expected)[valid]
    assert err.max() < 0.1, f"max depth error {err.max():.4f} mm"


def dot_centroids(scale, surface="plane", points=((0.5, 0.5), (0.2, 0.3), (0.8, 0.25), (0.3, 0.8), (0.75, 0.7))):
    light = replace(Lighting(), ambient=0.0, exposure=8.0)
    rig = make_rig(surface, scale, noise_free=True, lighting=light)
    cfg = rig.config
    pw, ph = cfg.projector.size
    found, predicted = [], []
    gamma = cfg.lighting.camera_gamma
    # the projector's black level lights the footprint a little: subtract it
    background = (rig.render_color(np.zeros((ph, pw), np.uint8)).astype(np.float64).mean(axis=2) / 255.0) ** gamma
    for fx, fy in points:
        up, vp = int(fx * pw), int(fy * ph)
        img = np.zeros((ph, pw), np.uint8)
        img[vp, up] = 255
        lin = (rig.render_color(img).astype(np.float64).mean(axis=2) / 255.0) ** gamma - background
        # independent prediction: OpenCV undistorts the projector pixel, the ray meets the
        # plane z = 0, OpenCV projects the point into the colour camera
        xn = cv2.undistortPoints(np.array([[[up, vp]]], np.float64), cfg.projector.K, cfg.projector.dist,
                                 criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)).reshape(2)
        Tp = cfg.T_world_proj
        d = Tp[:3, :3] @ np.array([xn[0], xn[1], 1.0])
        P = Tp[:3, 3] + d * (-Tp[2, 3] / d[2])
        rvec, tvec = _rvec_t(np.linalg.inv(cfg.T_world_color))
        uv, _ = cv2.projectPoints(P.reshape(1, 1, 3), rvec, tvec, cfg.color.K, cfg.color.dist)
        uc, vc = uv.reshape(2)
        x0, y0 = int(round(uc)), int(round(vc))
        win = lin[y0 - 5:y0 + 6, x0 - 5:x0 + 6]
        yy, xx = np.mgrid[y0 - 5:y0 + 6, x0 - 5:x0 + 6]
        assert win.sum() > 0, "the dot did not appear"
        found.append(((win * xx).sum() / win.sum(), (win * yy).sum() / win.sum()))
        predicted.append((uc, vc))
    return np.array(found), np.array(predicted)


def test_single_pixel_dot_lands_at_the_analytic_pixel():
    found, predicted = dot_centroids(0.5)
    err = np.linalg.norm(found - predicted, axis=1)
    assert err.max() < 0.05, f"dot centroid errors {np.round(err, 4)} px"


def straight_down_config(distance_mm, scale=1.0, **kw):
    return rig_config(scale, T_world_color=make_T(DOWN, [0.0, 0.0, distance_mm]), T_color_depth=np.eye(4), **kw)


@pytest.mark.parametrize("distance_mm", [500.0, 1000.0])
def test_depth_noise_sigma_matches_the_model(distance_mm):
    cfg = straight_down_config(distance_mm)
    rig = VirtualRig("plane", cfg)
    z = rig.render_depth().astype(np.float64) * cfg.depth_unit_mm
    truth = rig.truth.depth_mm()
    valid = z > 0
    resid = (z - truth)[valid]
    model = distance_mm ** 2 * cfg.depth_noise.subpixel / (cfg.depth.K[0, 0] * cfg.baseline_mm)
    measured = resid.std()
    assert abs(measured / model - 1) < 0.10, f"sigma {measured:.3f} mm vs model {model:.3f} mm"
    assert abs(resid.mean()) < 0.05 * model


def test_occlusion_shadow_behind_a_box_edge_has_the_predicted_width():
    D, H, x_edge = 500.0, 80.0, -20.0     # box of height H over x > x_edge, camera over the box at x = 0
    box = from_callable(lambda x, y: np.where(x > x_edge, H, 0.0) + 0.0 * y, name="step",
                        z_range=(0.0, H), step_mm=0.5)
    cfg = straight_down_config(D, depth_noise=replace(DepthNoise(), enabled=False))
    rig = VirtualRig(box, cfg)
    valid = rig.truth.depth_valid()
    hit = rig.truth.depth_mm() > 0
    # a floor point is hidden from a device at x_dev when it lies in [x_s, x_edge],
    # x_s = k x_edge - (k - 1) x_dev with k = D / (D - H)
    k = D / (D - H)
    x_s = lambda x_dev: k * x_edge - (k - 1) * x_dev  # noqa: E731
    x_left, x_right = 0.0, cfg.baseline_mm
    fx, cx = cfg.depth.K[0, 0], cfg.depth.K[0, 2]
    u_a = cx + fx * (x_s(x_right) - x_left) / D
    u_b = cx + fx * (x_s(x_left) - x_left) / D
    predicted = u_b - u_a
    cols = np.arange(valid.shape[1])
    near = (cols > u_a - 30) & (cols < u_b + 30)
    band = (hit & ~valid)[:, near].sum(axis=1)
    assert predicted > 5
    assert np.all(np.abs(band - predicted) <= 1.0), f"shadow widths {np.unique(band)} px, predicted {predicted:.2f}"
    # and it sits where predicted
    first = np.argmax((hit & ~valid)[:, near], axis=1) + np.nonzero(near)[0][0]
    assert np.all(np.abs(first - u_a) <= 1.0)


def test_depth_shows_nothing_at_grazing_angles():
    # a steep ramp (80 degrees) facing away from the camera a little: seen at more than
    # the 78 degree limit, it gives no depth
    ramp = from_callable(lambda x, y: np.clip(np.tan(np.radians(80)) * (30 - x), 0, 60) + 0 * y, name="ramp",
                         z_range=(0, 60), max_slope=np.tan(np.radians(80)))
    cfg = straight_down_config(500.0, scale=0.5, depth_noise=replace(DepthNoise(), enabled=False))
    rig = VirtualRig(ramp, cfg)
    P_depth_z = rig.truth.depth_mm()
    valid = rig.truth.depth_valid()
    on_ramp = (P_depth_z > 441) & (P_depth_z < 499)  # points on the ramp itself
    assert on_ramp.any()
    assert not np.any(valid & on_ramp)
