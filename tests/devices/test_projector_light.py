"""The virtual rig's model of the projector's light in the depth (DepthNoise.projector_*),
against the documented formula evaluated independently with OpenCV's projection."""

import cv2
import numpy as np

from app.sim import DepthNoise, make_rig
from app.sim.geometry import apply_T, invert_T

SCALE = 0.25


def _expected_excess(rig):
    """Excess light per depth pixel for a full-white projector image, computed from the
    rig's true depth, OpenCV's (un)projection and the plane's geometry."""
    cfg = rig.config
    nz = cfg.depth_noise
    Z = rig.truth.depth_mm().astype(np.float64)
    h, w = Z.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    m = rig.truth.depth_valid()
    n = cv2.undistortPoints(np.stack([u[m], v[m]], 1).astype(np.float64).reshape(-1, 1, 2),
                            cfg.depth.K, cfg.depth.dist).reshape(-1, 2)
    Pw = apply_T(cfg.T_world_depth, np.c_[n * Z[m][:, None], Z[m]])
    T_pw = invert_T(cfg.T_world_proj)
    uv, _ = cv2.projectPoints(Pw, cv2.Rodrigues(T_pw[:3, :3])[0], T_pw[:3, 3], cfg.projector.K, cfg.projector.dist)
    uv = uv.reshape(-1, 2)
    pw, ph = cfg.projector.size
    inside = (uv[:, 0] > 2) & (uv[:, 0] < pw - 3) & (uv[:, 1] > 2) & (uv[:, 1] < ph - 3)
    c = cfg.T_world_proj[:3, 3]
    to_p = c - Pw
    dist = np.linalg.norm(to_p, axis=1)
    cos_i = to_p[:, 2] / dist                       # the plane's normal is +z
    z_proj = apply_T(T_pw, Pw)[:, 2]
    albedo = rig.surface.albedo(Pw[:, 0], Pw[:, 1]).mean(axis=1)
    light = albedo * cfg.lighting.ref_distance_mm ** 2 * cos_i / (z_proj * dist)   # white: linear level 1
    excess = np.clip((light - nz.projector_threshold) / (1 - nz.projector_threshold), 0, 1)
    out = np.full((h, w), np.nan)
    out[m] = np.where(inside, excess, np.nan)
    far = np.zeros((h, w), bool)
    far[m] = ~inside
    return out, far


def _frames(rig, image, n):
    rig.projector.show(image)
    return [rig.camera.read().depth_mm for _ in range(n)]


def test_bright_light_adds_the_modelled_dropouts_and_noise():
    rig = make_rig("plane", SCALE, 11)
    nz = rig.config.depth_noise
    excess, _ = _expected_excess(rig)
    lit = np.isfinite(excess) & (excess > 0.2)
    assert lit.sum() > 500
    w, h = rig.projector.size
    frames = _frames(rig, np.full((h, w), 255, np.uint8), 30)
    truth = rig.truth.depth_mm()
    valid = np.stack([f > 0 for f in frames])[:, lit]
    p_expected = nz.dropout + nz.projector_dropout * excess[lit]
    n = valid.size
    dropped = 1 - valid.mean()
    assert abs(dropped - p_expected.mean()) < 5 * np.sqrt(p_expected.mean() * (1 - p_expected.mean()) / n)
    # noise: sigma(z) = z^2 subpixel / (fx b), times (1 + gain * excess)
    z = truth[lit]
    sigma0 = z * z * nz.subpixel / (rig.config.depth.K[0, 0] * rig.config.baseline_mm)
    err = np.stack([f[lit] - z for f in frames])
    ok = err != -z[None]     # measured pixels only
    ratio = np.sqrt(np.mean((err[ok] / np.broadcast_to(sigma0, err.shape)[ok]) ** 2))
    expected = np.sqrt(np.mean((1 + nz.projector_noise_gain * excess[lit]) ** 2))
    # depth units of 1 mm add rounding noise of 1/sqrt(12) mm
    q = np.sqrt(np.mean(1 / 12 / sigma0 ** 2))
    assert abs(ratio - np.sqrt(expected ** 2 + q ** 2)) < 0.05 * expected


def test_dark_content_leaves_the_depth_exactly_as_without_the_effect():
    a = make_rig("wavy", SCALE, 4)
    b = make_rig("wavy", SCALE, 4, depth_noise=DepthNoise(projector_light=False))
    w, h = a.projector.size
    img = np.full((h, w), 40, np.uint8)      # dim content: below the threshold
    for x in (a, b):
        x.projector.show(img)
    for _ in range(3):
        np.testing.assert_array_equal(a.camera.read().depth_raw, b.camera.read().depth_raw)


def test_dropouts_follow_the_bright_half_of_the_image():
    rig = make_rig("plane", SCALE, 2)
    w, h = rig.projector.size
    img = np.zeros((h, w), np.uint8)
    img[:, : w // 2] = 255                     # left half of the projector image white
    excess, _ = _expected_excess(rig)
    frames = _frames(rig, img, 20)
    # which depth pixels see the white half: from OpenCV's projection (recomputed here)
    cfg = rig.config
    Z = rig.truth.depth_mm().astype(np.float64)
    hh, ww = Z.shape
    u, v = np.meshgrid(np.arange(ww), np.arange(hh))
    m = np.isfinite(excess)
    n = cv2.undistortPoints(np.stack([u[m], v[m]], 1).astype(np.float64).reshape(-1, 1, 2),
                            cfg.depth.K, cfg.depth.dist).reshape(-1, 2)
    Pw = apply_T(cfg.T_world_depth, np.c_[n * Z[m][:, None], Z[m]])
    T_pw = invert_T(cfg.T_world_proj)
    uv, _ = cv2.projectPoints(Pw, cv2.Rodrigues(T_pw[:3, :3])[0], T_pw[:3, 3], cfg.projector.K, cfg.projector.dist)
    pu = uv.reshape(-1, 2)[:, 0]
    white, black = np.zeros_like(m), np.zeros_like(m)
    white[m], black[m] = pu < w / 2 - 3, pu > w / 2 + 2
    drop = 1 - np.mean([f > 0 for f in frames], axis=0)
    assert drop[black].mean() < rig.config.depth_noise.dropout + 0.004
    assert drop[white].mean() > rig.config.depth_noise.dropout + 0.5 * rig.config.depth_noise.projector_dropout * (
        excess[white].mean())
