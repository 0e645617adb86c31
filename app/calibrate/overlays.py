"""What the calibration steps draw over the colour image, computed without Qt:
the projection area's outlines in colour pixels."""

from __future__ import annotations

import numpy as np

from calibration.quality import project_points


def area_outlines_px(area, camera) -> dict[str, np.ndarray | None]:
    """The area step's outlines in the colour image (each (4, 2) px, corners in order):
    ``footprint`` (detected), ``predicted`` (the footprint predicted from the
    calibration; None where a corner is unknown or behind the camera), ``plane`` (the
    footprint on the fitted plane) and ``rect`` (the correction rectangle,
    ``[0, W] x [0, H]`` mm of the plane frame)."""
    pred = np.asarray(area.report.get("predicted_corners_color_mm", np.full((4, 3), np.nan)), np.float64)
    uv = project_points(camera, pred)
    T = area.T_color_plane
    fp = np.column_stack([area.footprint_plane_mm, np.zeros(4)])
    W, H = area.size_mm
    rect = np.array([[0, H, 0], [W, H, 0], [W, 0, 0], [0, 0, 0]], np.float64)
    return {"footprint": np.asarray(area.footprint_px, np.float64),
            "predicted": uv if np.all(np.isfinite(uv)) else None,
            "plane": project_points(camera, fp @ T[:3, :3].T + T[:3, 3]),
            "rect": project_points(camera, rect @ T[:3, :3].T + T[:3, 3])}
