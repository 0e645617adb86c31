"""The robot frame: ``T_plane_robot`` (robot frame -> plane frame, mm), registered
by the robot touching marks the app shows, and stored with the calibration.

Registration: the app shows ``n`` numbered marks spread over the correction area
(:func:`mark_positions`); the robot touches each with its tool tip and reports the
tip's position in its own frame. Each mark's 3-D position in the plane frame is the
surface point under it (on a flat surface z = 0). :func:`fit_rigid` solves the rigid
transform that best maps the robot points onto those (Kabsch / Umeyama without
scale, least squares, proper rotation), and reports the residual per touch, so a
wrong mark number or a slipped tool shows up as a large residual.

Stored in the calibration file as ``robot_frame`` (see
``docs/calibration-format.md``): ``{"version": 1, "T_plane_robot": 4x4, "rms_mm",
"max_mm", "touches", "registered"}``.
"""

from __future__ import annotations

from datetime import datetime, timezone

import numpy as np

ROBOT_FRAME_VERSION = 1
MAX_REGISTRATION_RMS_MM = 5.0


def mark_positions(size_mm: tuple[float, float], n: int = 4, margin: float = 0.15) -> np.ndarray:
    """``n`` (3..9) marks (x, y) mm spread over the correction area: the four corners
    of an inset rectangle first, then its centre, then edge midpoints."""
    if not 3 <= n <= 9:
        raise ValueError(f"between 3 and 9 marks, got {n}")
    W, H = size_mm
    x0, x1, y0, y1 = margin * W, (1 - margin) * W, margin * H, (1 - margin) * H
    order = [(x0, y0), (x1, y0), (x1, y1), (x0, y1), ((x0 + x1) / 2, (y0 + y1) / 2),
             ((x0 + x1) / 2, y0), (x1, (y0 + y1) / 2), ((x0 + x1) / 2, y1), (x0, (y0 + y1) / 2)]
    if n == 3:
        order = [order[0], order[1], order[3]]
    return np.asarray(order[:n], np.float64)


def fit_rigid(P_robot: np.ndarray, P_plane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rigid ``T_plane_robot`` minimising sum |T p_robot - p_plane|^2, and the
    per-point residuals (mm). Raises ``ValueError`` for fewer than 3 points or points
    (nearly) on a line."""
    A = np.asarray(P_robot, np.float64).reshape(-1, 3)
    B = np.asarray(P_plane, np.float64).reshape(-1, 3)
    if len(A) != len(B) or len(A) < 3:
        raise ValueError("need at least 3 pairs of points")
    ca, cb = A.mean(axis=0), B.mean(axis=0)
    s = np.linalg.svd(B - cb, compute_uv=False)
    if s[1] < 1e-3 * max(s[0], 1e-9) or s[1] < 1.0:
        raise ValueError("the points lie (nearly) on a line: touch marks that span the area")
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ ca
    res = np.linalg.norm(A @ R.T + T[:3, 3] - B, axis=1)
    return T, res


#: the largest translation of a robot frame (mm), as the calibration file allows
MAX_TRANSLATION_MM = 1e5


def check_rigid(T) -> np.ndarray:
    """``T`` as a 4x4 float array if it is rigid (orthonormal rotation within 1e-4, det
    +1, last row 0 0 0 1, translation below 100 m). The rotation returned is the nearest
    exact one (SVD), so the record stored passes the calibration loader's tighter check."""
    try:
        T = np.array(T, np.float64)
    except (TypeError, ValueError, OverflowError):
        raise ValueError("T_plane_robot must be a finite 4x4 matrix") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("T_plane_robot must be a finite 4x4 matrix")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or abs(np.linalg.det(R) - 1.0) > 1e-4:
        raise ValueError("T_plane_robot's rotation part is not orthonormal with determinant +1")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError("T_plane_robot's last row must be (0, 0, 0, 1)")
    if not np.linalg.norm(T[:3, 3]) < MAX_TRANSLATION_MM:
        raise ValueError(f"T_plane_robot's translation is not plausible (below {MAX_TRANSLATION_MM:g} mm)")
    U, _, Vt = np.linalg.svd(R)
    T[:3, :3] = U @ Vt
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


def robot_frame_record(T: np.ndarray, residuals: np.ndarray | None = None, touches: int = 0) -> dict:
    rec = {"version": ROBOT_FRAME_VERSION, "T_plane_robot": np.asarray(T).tolist(), "touches": int(touches),
           "registered": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    if residuals is not None and len(residuals):
        rec["rms_mm"] = float(np.sqrt(np.mean(np.square(residuals))))
        rec["max_mm"] = float(np.max(residuals))
    return rec


def from_record(rec) -> np.ndarray | None:
    if not rec:
        return None
    version = rec.get("version", 1) if isinstance(rec, dict) else None
    if type(version) is not int or not 1 <= version <= ROBOT_FRAME_VERSION:
        raise ValueError("robot_frame: unknown or newer version")
    return check_rigid(rec.get("T_plane_robot"))
