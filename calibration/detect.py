"""Board detection: checkerboard corners and ChArUco corners, in OpenCV's order."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.boards import BoardSpec


@dataclass
class Detection:
    """Board corners found in one image.

    Attributes:
        image_px: (N, 2) float64 corner pixels.
        object_mm: (N, 3) float64 corner positions in the board frame (mm, z = 0).
        ids: (N,) int corner indices in the board's corner order.
    """

    image_px: np.ndarray
    object_mm: np.ndarray
    ids: np.ndarray
    name: str = ""


def board_object_points(spec: BoardSpec) -> np.ndarray:
    """(N, 3) corner positions in the board frame, OpenCV's order (row-major over the corners)."""
    if spec.kind == "chess":
        i, j = np.meshgrid(np.arange(spec.cols), np.arange(spec.rows))
        return np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * np.array([spec.square_mm] * 2 + [1.0])
    i, j = np.meshgrid(np.arange(1, spec.cols), np.arange(1, spec.rows))
    return np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * np.array([spec.square_mm] * 2 + [1.0])


def _gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


def detect_board(image: np.ndarray, spec: BoardSpec, method: str = "classic", name: str = "",
                 subpix_half_window: int = 5, subpix_criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.1)
                 ) -> Detection | None:
    """Find the board; None when it is not (completely, for a checkerboard) visible.

    Checkerboard ``method``: ``"classic"`` (default: findChessboardCorners with its
    default flags + cornerSubPix with ``subpix_half_window`` and ``subpix_criteria``,
    the settings of OpenCV's own calibration test), falling back to ``"sb"``
    (findChessboardCornersSB with CALIB_CB_ACCURACY) when it finds nothing. Measured
    against the virtual rig's true corners over 8 tilted poses: at 1280x720 both give
    0.041 px RMS; at 640x360 classic gives 0.076 px with no radial bias, SB 0.103 px
    with a +0.03 px outward bias that moved the focal length by -1.4 %. On OpenCV's
    9x6 sample images classic reaches RMS 0.196 px, SB 0.235 px.
    ChArUco: OpenCV's CharucoDetector, which accepts partial views (at least 4 corners).
    """
    gray = _gray(np.asarray(image))
    obj = board_object_points(spec)
    if spec.kind == "chess":
        size = (spec.cols, spec.rows)
        ok = False
        if method == "classic":
            ok, corners = cv2.findChessboardCorners(gray, size)
            if ok:
                hw = subpix_half_window
                corners = cv2.cornerSubPix(gray, corners, (hw, hw), (-1, -1), subpix_criteria)
        if not ok:
            ok, corners = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_ACCURACY)
        if not ok:
            return None
        return Detection(corners.reshape(-1, 2).astype(np.float64), obj.copy(), np.arange(len(obj)), name)
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary))
    board = cv2.aruco.CharucoBoard((spec.cols, spec.rows), spec.square_mm, spec.marker_mm, dictionary)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    if ids is None or len(ids) < 4:
        return None
    ids = ids.ravel().astype(int)
    return Detection(corners.reshape(-1, 2).astype(np.float64), obj[ids].copy(), ids, name)
