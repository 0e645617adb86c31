"""Conversions between librealsense's structures and the project's (pure functions).

* ``rs2_intrinsics`` <-> :class:`calibration.models.CameraModel`. librealsense's
  ``brown_conrady`` model is OpenCV's (k1, k2, p1, p2, k3) distortion applied in
  projection, coefficient for coefficient. The D400 colour stream reports
  ``inverse_brown_conrady``; its coefficients are zero on the D415/D435 and,
  per librealsense pull request 13833 ("D400 color intrinsics are Brown
  Conrady, not inverse"), Brown-Conrady on the others, so they are taken as
  OpenCV coefficients too. ``modified_brown_conrady`` (tangential terms on the
  radially distorted point) is converted the same way with a warning when it
  has non-zero tangential terms, since OpenCV has no exact equivalent.
* ``rs2_extrinsics`` (rotation column-major, translation in metres, mapping
  ``from`` -> ``to`` coordinates) <-> a 4x4 rigid transform in mm.
* The depth scale (metres per unit, stored as float32 by the device) -> mm per unit.
"""

from __future__ import annotations

import warnings

import numpy as np

from calibration.models import CameraModel


def _rs():
    from app.devices.realsense._loader import load_pyrealsense2

    return load_pyrealsense2()


def camera_model_from_intrinsics(intr, name: str = "camera") -> CameraModel:
    """A :class:`CameraModel` from a ``pyrealsense2.intrinsics``."""
    rs = _rs()
    coeffs = np.asarray(list(intr.coeffs)[:5], dtype=np.float64)
    model = intr.model
    if model == rs.distortion.none:
        coeffs = np.zeros(5)
    elif model == rs.distortion.modified_brown_conrady and np.any(coeffs[2:4] != 0):
        warnings.warn(f"{name}: modified Brown-Conrady distortion with tangential terms is approximated by "
                      "OpenCV's model", RuntimeWarning, stacklevel=2)
    elif model not in (rs.distortion.brown_conrady, rs.distortion.inverse_brown_conrady,
                       rs.distortion.modified_brown_conrady):
        if np.any(coeffs != 0):
            raise ValueError(f"{name}: distortion model {model} is not supported (only Brown-Conrady kinds)")
        coeffs = np.zeros(5)
    K = np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]], dtype=np.float64)
    return CameraModel(K=K, dist=coeffs, size=(int(intr.width), int(intr.height)), name=name)


def intrinsics_from_camera_model(model: CameraModel):
    """A ``pyrealsense2.intrinsics`` (Brown-Conrady) for a :class:`CameraModel` without skew."""
    rs = _rs()
    if abs(model.K[0, 1]) > 1e-12:
        raise ValueError(f"{model.name}: librealsense intrinsics have no skew term (K[0, 1] = {model.K[0, 1]})")
    dist = np.zeros(5)
    d = np.asarray(model.dist, dtype=np.float64)
    if d.size > 5 and np.any(d[5:] != 0):
        raise ValueError(f"{model.name}: librealsense intrinsics hold at most 5 distortion coefficients")
    dist[:min(5, d.size)] = d[:5]
    intr = rs.intrinsics()
    intr.width, intr.height = int(model.size[0]), int(model.size[1])
    intr.fx, intr.fy = float(model.K[0, 0]), float(model.K[1, 1])
    intr.ppx, intr.ppy = float(model.K[0, 2]), float(model.K[1, 2])
    intr.model = rs.distortion.brown_conrady
    intr.coeffs = [float(c) for c in dist]
    return intr


def T_from_extrinsics(ext) -> np.ndarray:
    """4x4 transform (mm) of a ``pyrealsense2.extrinsics`` (``from`` -> ``to``)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(list(ext.rotation), dtype=np.float64).reshape(3, 3, order="F")
    T[:3, 3] = np.asarray(list(ext.translation), dtype=np.float64) * 1000.0
    return T


def extrinsics_from_T(T: np.ndarray):
    """A ``pyrealsense2.extrinsics`` for a 4x4 transform in mm."""
    rs = _rs()
    T = np.asarray(T, dtype=np.float64)
    ext = rs.extrinsics()
    ext.rotation = [float(x) for x in T[:3, :3].reshape(-1, order="F")]
    ext.translation = [float(x) / 1000.0 for x in T[:3, 3]]
    return ext


def depth_unit_mm_from_scale(scale_m: float) -> float:
    """Millimetres per depth unit from a device depth scale (metres, a float32 on the
    device: 0.001 arrives as 0.0010000000474974513). Rounded to float32's seven
    significant digits, so 0.001 m gives exactly 1.0 mm."""
    mm = float(scale_m) * 1000.0
    if not np.isfinite(mm) or mm <= 0:
        raise ValueError(f"invalid depth scale {scale_m!r}")
    return float(f"{mm:.7g}")
