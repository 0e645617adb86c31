"""The calibration's parameter covariance (calibration/covariance.py) against Monte Carlo.

A synthetic camera + projector (no virtual rig: OpenCV's own projection of a flat board)
is calibrated by the app's real solve (calibrate_camera, then calibrate_procam) many
times, each time with fresh Gaussian noise on the corners (0.03 px in the camera; the
projector corners are the noisy camera corners carried through the board's plane, as the
local homography over the decoded code does, plus 0.10 px of their own: the sizes the
simulated flow's residuals show). The spread of the
estimates around the truth is what the covariance must predict, and it is computed here
by the solve itself, independently of the covariance's linear algebra.
"""

import cv2
import numpy as np
import pytest

from calibration.calfile import Calibration
from calibration.camera import calibrate_camera
from calibration.covariance import ProcamCovariance, procam_covariance, projector_param_names
from calibration.detect import Detection
from calibration.models import CameraModel
from calibration.procam import ProcamPose, calibrate_procam

SIGMA_C, SIGMA_P = 0.03, 0.10
CAM = CameraModel(np.array([[455.0, 0, 322.0], [0, 455.0, 178.0], [0, 0, 1]]),
                  np.array([0.08, -0.15, 0.0, 0.0, 0.05]), (640, 360), name="camera")
PRJ = CameraModel(np.array([[1100.0, 0, 478.0], [0, 1100.0, 530.0], [0, 0, 1]]),
                  np.array([0.02, -0.05, 0.0, 0.0, 0.0]), (960, 540), name="projector")


def _rot(ax, ay, az):
    return cv2.Rodrigues(np.radians([ax, 0, 0]))[0] @ cv2.Rodrigues(np.radians([0, ay, 0]))[0] @ \
        cv2.Rodrigues(np.radians([0, 0, az]))[0]


T_PROJ_COLOR = np.eye(4)
T_PROJ_COLOR[:3, :3] = _rot(-4.0, 2.0, 0.5)
T_PROJ_COLOR[:3, 3] = [-70.0, 35.0, 8.0]
BOARD = np.stack(np.meshgrid(np.arange(7), np.arange(5)), -1).reshape(-1, 2) * 22.0
BOARD = np.c_[BOARD, np.zeros(len(BOARD))]


def _pose(k, n, spread, z):
    a = 2 * np.pi * k / n
    R = _rot(25 * np.cos(a), 25 * np.sin(a), 10 * k)
    c = np.array([spread[0] * np.cos(1.7 * a), spread[1] * np.sin(2.3 * a), z + 30 * np.sin(a)])
    return R, c - R @ BOARD.mean(0)


def _proj(model, R, t, P):
    q, _ = cv2.projectPoints(P, cv2.Rodrigues(R)[0], t, model.K, model.dist)
    return q.reshape(-1, 2)


POSES = [_pose(k, 6, (40, 25), 480) for k in range(6)]
VIEWS = [_pose(k + 0.5, 6, (120, 70), 430) for k in range(6)]
TRUE_CAM = [_proj(CAM, R, t, BOARD) for R, t in POSES + VIEWS]
TRUE_PRJ = [_proj(PRJ, T_PROJ_COLOR[:3, :3] @ R, T_PROJ_COLOR[:3, :3] @ t + T_PROJ_COLOR[:3, 3], BOARD)
            for R, t in POSES]


def _transfer(cam_px, R, t):
    """Camera pixels carried into the projector through the true board plane: what the
    local homography over the decoded code does with a corner the camera found (so a camera
    corner's error reaches its projector corner too)."""
    m = R[:, 2]
    e = float(m @ t)
    xn = cv2.undistortPoints(cam_px.reshape(-1, 1, 2), CAM.K, CAM.dist).reshape(-1, 2)
    ray = np.c_[xn, np.ones(len(xn))]
    X = ray * (e / (ray @ m))[:, None]
    q, _ = cv2.projectPoints(X.reshape(-1, 1, 3), cv2.Rodrigues(T_PROJ_COLOR[:3, :3])[0], T_PROJ_COLOR[:3, 3],
                             PRJ.K, PRJ.dist)
    return q.reshape(-1, 2)


def _solve(rng):
    """One calibration from noisy corners, by the app's own solve: camera corners with
    SIGMA_C, projector corners the camera's carried over plus their own SIGMA_P (the decode)."""
    cam_px = [q + SIGMA_C * rng.standard_normal(q.shape) for q in TRUE_CAM]
    prj_px = [_transfer(cam_px[i], *POSES[i]) + SIGMA_P * rng.standard_normal(TRUE_PRJ[i].shape)
              for i in range(len(POSES))]
    ids = np.arange(len(BOARD))
    views = [Detection(c, BOARD.copy(), ids, f"v{i}") for i, c in enumerate(cam_px)]
    cam = calibrate_camera(views, CAM.size, reject_outliers=False, board_shape=False).model
    poses = [ProcamPose(f"pose {i}", BOARD.copy(), cam_px[i], prj_px[i]) for i in range(len(POSES))]
    pc = calibrate_procam(poses, CAM.size, PRJ.size, camera=cam, projector_model="radial2")
    return pc, poses, [(BOARD.copy(), c) for c in cam_px[len(POSES):]]


def _params(projector, T):
    K, d = projector.K, projector.dist
    return np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], d[0], d[1], cv2.Rodrigues(T[:3, :3])[0].ravel(), T[:3, 3]]


N_SOLVES = 20


@pytest.fixture(scope="module")
def monte_carlo():
    rng = np.random.default_rng(7)
    truth = _params(PRJ, T_PROJ_COLOR)
    errs, covs = [], []
    for _ in range(N_SOLVES):
        pc, poses, views = _solve(rng)
        errs.append(_params(pc.projector, pc.T_proj_color) - truth)
        covs.append(procam_covariance(pc.camera, pc.projector, pc.T_proj_color, poses, views,
                                      projector_model="radial2"))
    return np.array(errs), covs, (pc, poses, views)


def test_the_covariance_predicts_the_spread_of_the_real_solve(monte_carlo):
    errs, covs, _ = monte_carlo
    names = projector_param_names("radial2")
    # the Mahalanobis distance of each solve's error under its own predicted covariance:
    # chi-square with 12 degrees of freedom if the covariance is right (mean 12; over 20
    # solves the mean's own spread is 1.1; 60 solves gave 12.9). A covariance 2x too small in
    # sigma gives 4x (48), 2x too large a quarter (3): both fail.
    m2 = [float(e @ np.linalg.solve(c.block(names), e)) for e, c in zip(errs, covs)]
    print("mean Mahalanobis^2", np.mean(m2))
    assert 8.0 < np.mean(m2) < 17.0
    # per parameter: the spread over the solves against the predicted sigma (20 solves:
    # the measured spread is itself within about +-16 % (1 sigma) of the true one)
    pred = np.sqrt(np.mean([np.diag(c.block(names)) for c in covs], axis=0))
    meas = np.sqrt(np.mean(errs ** 2, axis=0))
    ratio = meas / pred
    print(dict(zip(names, np.round(ratio, 2))))
    assert np.all((ratio > 0.6) & (ratio < 1.5)), dict(zip(names, np.round(ratio, 2)))


def test_the_corner_noise_is_estimated_from_the_residuals(monte_carlo):
    _, covs, _ = monte_carlo
    sc = np.mean([c.sigma_camera_px for c in covs])
    sp = np.mean([c.sigma_projector_px for c in covs])
    # the projector corners' residual noise: their own plus the camera's carried over (the
    # transfer's scale, about fx_projector / fx_camera = 2.4 here)
    H = [np.linalg.norm(_transfer(TRUE_CAM[0] + [0.5, 0], *POSES[0]) - _transfer(TRUE_CAM[0] - [0.5, 0], *POSES[0]),
                        axis=1)]
    carried = float(np.mean(H)) * SIGMA_C
    expect_p = np.hypot(SIGMA_P, carried)
    print(f"sigma camera {sc:.4f} px (true {SIGMA_C}), projector {sp:.4f} px (expected {expect_p:.4f})")
    assert sc == pytest.approx(SIGMA_C, rel=0.08)
    assert sp == pytest.approx(expect_p, rel=0.08)
    # ... and the projector corners' own noise, the camera's share taken out, is SIGMA_P
    own = np.mean([c.sigma_projector_own_px for c in covs])
    print(f"projector corners' own noise {own:.4f} px (true {SIGMA_P})")
    assert own == pytest.approx(SIGMA_P, rel=0.08)


def test_the_camera_share_and_the_file_form(monte_carlo):
    _, covs, (pc, poses, views) = monte_carlo
    c = covs[0]
    names = projector_param_names("radial2")
    # a camera taken as exact (factory values) has no rows; the projector's block is there
    fixed = procam_covariance(pc.camera, pc.projector, pc.T_proj_color, poses, views, projector_model="radial2",
                              camera_fixed=True)
    full = procam_covariance(pc.camera, pc.projector, pc.T_proj_color, poses, views, projector_model="radial2")
    assert "camera.fx" in full.names and "camera.fx" not in fixed.names
    assert np.all(np.diag(fixed.block(names)) > 0)
    back = ProcamCovariance.from_json(c.to_json())
    assert back.names == c.names and np.allclose(back.cov, c.cov)
    with pytest.raises(ValueError):
        ProcamCovariance.from_json({"version": 2})


def test_from_the_calibration_file_stored_and_stale(monte_carlo, tmp_path):
    """The covariance from a calibration's own observations equals the one from the solve's
    data; kept in the file's optional ``covariance`` field it is read back, and it is not
    used once the models change (a re-registration, an edit): it is computed afresh."""
    from calibration.calfile import load_calibration, save_calibration
    from calibration.covariance import attach_covariance, calibration_covariance, model_fingerprint

    _, _, (pc, poses, views) = monte_carlo
    cam_views = [Detection(im, o, np.arange(len(o)), f"camera view {i}") for i, (o, im) in enumerate(views)]
    cal = Calibration.for_procam(pc, board="chess:7x5:22", poses=poses, camera_report={"rms_px": 0.03},
                                 camera_views=cam_views, device={"kind": "test"}, app_version="test")
    direct = procam_covariance(pc.camera, pc.projector, pc.T_proj_color, poses, views, projector_model="radial2")
    from_file = calibration_covariance(cal)
    assert from_file.names == direct.names and np.allclose(from_file.cov, direct.cov, rtol=1e-6, atol=1e-15)
    attach_covariance(cal)
    path = save_calibration(cal, tmp_path / "cal.json")
    back = load_calibration(path)
    assert back.extra["covariance"]["fingerprint"] == model_fingerprint(back)
    assert np.allclose(calibration_covariance(back).cov, direct.cov, rtol=1e-6, atol=1e-15)
    # the projector moved in the file: the stored covariance is not this calibration's
    T = back.T_proj_color.copy()
    T[0, 3] += 0.5
    back.T_proj_color = T
    again = calibration_covariance(back)
    assert again.fingerprint == model_fingerprint(back) != back.extra["covariance"]["fingerprint"]
