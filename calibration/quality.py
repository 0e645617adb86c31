"""The calibration steps' quality gates and the advice when one fails, and the
pose bookkeeping of automatic capture (is the board still, is its pose new)."""

from __future__ import annotations

import cv2
import numpy as np

from calibration.boards import BoardSpec

#: camera step quality gate: reprojection RMS and the share of image cells with corners
CAMERA_GATE_RMS_PX = 0.5
CAMERA_GATE_COVERAGE = 0.5
#: projector step quality gate: stereo RMS (px)
PROJECTOR_GATE_STEREO_RMS_PX = 1.0
#: poses generated for the virtual board
VIRTUAL_CAMERA_POSES = 12
VIRTUAL_PROJECTOR_POSES = 8


def camera_advice(cc) -> list[str]:
    """What to do when the camera step's gate fails (which views to drop, which regions/tilts are missing)."""
    out = []
    per = cc.per_view_rms_px
    med = float(np.median(list(per.values())))
    for k, v in sorted(per.items(), key=lambda kv: -kv[1]):
        if v > max(2 * med, CAMERA_GATE_RMS_PX):
            out.append(f"drop {k} (RMS {v:.2f} px, the median view has {med:.2f} px)")
    for k, why in cc.views_rejected.items():
        out.append(f"{k} was left out: {why}")
    gy, gx = cc.coverage.shape
    names = {(0, 0): "top left", (0, 1): "top right", (1, 0): "bottom left", (1, 1): "bottom right"}
    for (r, c), label in names.items():
        cell = cc.coverage[r * gy // 2:(r + 1) * gy // 2, c * gx // 2:(c + 1) * gx // 2]
        if (cell > 0).mean() < 0.5:
            out.append(f"few corners in the {label} of the image: capture views there")
    tilts = list(cc.tilts_deg.values())
    if len(tilts) and np.ptp(tilts) < 10:
        out.append("the views have similar tilts: tilt the board more, in different directions")
    if cc.rms_px > CAMERA_GATE_RMS_PX and not out:
        out.append("the reprojection error is high: check the focus and hold the board still")
    return out


#: automatic capture: the board counts as still when its corners move less than this
#: (px) over AUTO_STILL_FRAMES detections in a row, and as new when its pose descriptor
#: differs from every captured view's by more than AUTO_NEW_DISTANCE
AUTO_STILL_PX = 1.0
AUTO_STILL_FRAMES = 3
AUTO_NEW_DISTANCE = 0.08


def pose_descriptor(det, spec: BoardSpec, size: tuple[int, int]) -> np.ndarray:
    """Where the board is in the image and how it is tilted, from its corners alone:
    centroid (fractions of the image), apparent size (fraction of the diagonal), and the
    foreshortening of opposite edges (log length ratios: a tilt about each board axis)."""
    w, h = size
    c = det.image_px
    if spec.kind == "chess" and len(c) == spec.rows * spec.cols:
        g = c.reshape(spec.rows, spec.cols, 2)
        top, bottom = g[0, -1] - g[0, 0], g[-1, -1] - g[-1, 0]
        left, right = g[-1, 0] - g[0, 0], g[-1, -1] - g[0, -1]
        lr = np.log(np.linalg.norm(top) / np.linalg.norm(bottom))
        ud = np.log(np.linalg.norm(left) / np.linalg.norm(right))
    else:
        lr = ud = 0.0
    extent = np.linalg.norm(c.max(axis=0) - c.min(axis=0)) / np.hypot(w, h)
    return np.array([c[:, 0].mean() / w, c[:, 1].mean() / h, extent, lr, ud])


def is_new_pose(desc: np.ndarray, captured: list[np.ndarray], min_distance: float = AUTO_NEW_DISTANCE) -> bool:
    return all(np.linalg.norm(desc - d) > min_distance for d in captured)


def project_points(model, P: np.ndarray) -> np.ndarray:
    """(N, 3) colour-frame points -> (N, 2) pixels (NaN behind the camera)."""
    P = np.asarray(P, np.float64).reshape(-1, 3)
    uv, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), model.K, model.dist)
    uv = uv.reshape(-1, 2)
    uv[P[:, 2] <= 0] = np.nan
    return uv


def camera_gate_passed(cc) -> bool:
    """Whether a camera calibration passes its gate: RMS <= ``CAMERA_GATE_RMS_PX`` and
    corners in at least ``CAMERA_GATE_COVERAGE`` of the coverage grid's cells."""
    return cc.rms_px <= CAMERA_GATE_RMS_PX and coverage_fraction(cc.coverage) >= CAMERA_GATE_COVERAGE


def coverage_fraction(grid: np.ndarray) -> float:
    """Share of the coverage grid's cells with at least one corner."""
    return float((np.asarray(grid) > 0).mean())


def projector_gate_passed(pc) -> bool:
    """Whether a camera + projector calibration passes its gate: stereo RMS <= ``PROJECTOR_GATE_STEREO_RMS_PX``."""
    return pc.stereo_rms_px <= PROJECTOR_GATE_STEREO_RMS_PX
