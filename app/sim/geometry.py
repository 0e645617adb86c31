"""Rigid-transform helpers of the virtual rig (its own, shared with no algorithm it judges)."""

from __future__ import annotations

import numpy as np


def make_T(R: np.ndarray, t) -> np.ndarray:
    """4x4 rigid transform from a rotation matrix and a translation (mm)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    R = T[:3, :3]
    return make_T(R.T, -R.T @ T[:3, 3])


def apply_T(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply ``T`` to points ``p`` of shape (..., 3)."""
    return p @ T[:3, :3].T + T[:3, 3]


def rot_axis_angle(axis, angle_rad: float) -> np.ndarray:
    """Rodrigues rotation matrix about ``axis`` by ``angle_rad``."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * K + (1 - np.cos(angle_rad)) * (K @ K)


def rot_xyz_deg(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation ``Rz @ Ry @ Rx`` from angles in degrees."""
    r = np.radians([rx, ry, rz])
    return rot_axis_angle([0, 0, 1], r[2]) @ rot_axis_angle([0, 1, 0], r[1]) @ rot_axis_angle([1, 0, 0], r[0])


def pose_looking_at(center, target, ray_cam, x_hint=(1.0, 0.0, 0.0)) -> np.ndarray:
    """``T_world_cam`` for a camera at ``center`` whose ray ``ray_cam`` (camera frame)
    passes through ``target`` (world), with the camera x axis as close to ``x_hint``
    (world) as the constraint allows."""
    c = np.asarray(center, dtype=np.float64)
    w = np.asarray(target, dtype=np.float64) - c
    w /= np.linalg.norm(w)
    d = np.asarray(ray_cam, dtype=np.float64)
    d = d / np.linalg.norm(d)

    def frame(v, hint):
        e2 = hint - (hint @ v) * v
        e2 /= np.linalg.norm(e2)
        return np.stack([v, e2, np.cross(v, e2)], axis=1)

    A = frame(d, np.array([1.0, 0.0, 0.0]))
    B = frame(w, np.asarray(x_hint, dtype=np.float64))
    return make_T(B @ A.T, c)
