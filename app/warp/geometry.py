"""Small geometry helpers of the warp (its own code: the virtual rig is the referee,
so nothing here is shared with ``app/sim``)."""

from __future__ import annotations

import cv2
import numpy as np

from calibration.models import CameraModel


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def transform(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to points ``P`` (..., 3)."""
    T = np.asarray(T, np.float64)
    return np.asarray(P, np.float64) @ T[:3, :3].T + T[:3, 3]


def has_distortion(model: CameraModel) -> bool:
    return bool(np.any(model.dist != 0))


def pixel_rays(model: CameraModel, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unnormalised ray directions (x, y, 1) in the camera frame of pixels (u, v) (any shape).

    Lens distortion is inverted with OpenCV's iterative undistortion (tight criteria,
    so the residual is far below 0.01 px for the models this app meets)."""
    u = np.asarray(u, np.float64)
    v = np.asarray(v, np.float64)
    shape = u.shape
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    if has_distortion(model):
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        n = cv2.undistortPoints(pts, model.K, model.dist, None, None, None, crit).reshape(-1, 2)
    else:
        K = model.K
        y = (pts[:, 0, 1] - K[1, 2]) / K[1, 1]
        x = (pts[:, 0, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        n = np.stack([x, y], axis=1)
    d = np.concatenate([n, np.ones((n.shape[0], 1))], axis=1)
    return d.reshape(shape + (3,))


def project(model: CameraModel, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (u, v) of points ``P`` (N, 3) in the camera frame (with distortion).
    Points behind the camera give NaN."""
    P = np.asarray(P, np.float64).reshape(-1, 3)
    front = P[:, 2] > 1e-9
    u = np.full(P.shape[0], np.nan)
    v = np.full(P.shape[0], np.nan)
    if np.any(front):
        if has_distortion(model):
            img, _ = cv2.projectPoints(P[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), model.K, model.dist)
            img = img.reshape(-1, 2)
            u[front], v[front] = img[:, 0], img[:, 1]
        else:
            K = model.K
            x = P[front, 0] / P[front, 2]
            y = P[front, 1] / P[front, 2]
            u[front] = K[0, 0] * x + K[0, 1] * y + K[0, 2]
            v[front] = K[1, 1] * y + K[1, 2]
    return u, v


def depth_to_points(depth_mm: np.ndarray, rays_xy1: np.ndarray) -> np.ndarray:
    """(h, w, 3) points in the depth frame from Z depth and per-pixel rays (x, y, 1)."""
    return rays_xy1 * depth_mm[..., None]
