"""Depth registered to the colour camera: librealsense's ``align`` and the project's own.

Both map every depth pixel to the colour image the way librealsense does: the
pixel's footprint (its corners at +-0.5 px) is deprojected at its depth,
transformed by ``T_color_depth`` and projected into the colour camera; the
covered colour pixels take the depth (nearest wins). The result is Z in the
colour camera's frame, in mm, 0 where nothing maps.

:class:`DepthRegistration` precomputes the depth rays once; a frame then costs
two projections and a z-buffered splat (numpy + OpenCV). ``python -m
app.devices.realsense.registration`` times both against each other.
"""

from __future__ import annotations

import numpy as np

from calibration.models import CameraModel


def _undistort_grid(model: CameraModel, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    pts = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64).reshape(-1, 1, 2)
    n = cv2.undistortPoints(pts, model.K, model.dist, R=None, P=None,
                            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)).reshape(-1, 2)
    return n[:, 0].reshape(u.shape), n[:, 1].reshape(u.shape)


class DepthRegistration:
    """Registers depth frames of ``depth_model`` to ``color_model`` (``T_color_depth`` in mm)."""

    def __init__(self, depth_model: CameraModel, color_model: CameraModel, T_color_depth: np.ndarray) -> None:
        self.depth_model, self.color_model = depth_model, color_model
        self.T = np.asarray(T_color_depth, dtype=np.float64)
        w, h = depth_model.size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        # normalized coordinates of each pixel's top-left and bottom-right corners
        self._x0, self._y0 = (a.astype(np.float32).ravel() for a in _undistort_grid(depth_model, u - 0.5, v - 0.5))
        self._x1, self._y1 = (a.astype(np.float32).ravel() for a in _undistort_grid(depth_model, u + 0.5, v + 0.5))
        self._xc, self._yc = (a.astype(np.float32).ravel() for a in _undistort_grid(depth_model, u, v))
        self._R = self.T[:3, :3].astype(np.float32)
        self._t = self.T[:3, 3].astype(np.float32)
        self._dist = np.zeros(5, np.float32)
        d = np.asarray(color_model.dist, dtype=np.float64)[:5]
        self._dist[:d.size] = d
        if color_model.dist.size > 5 and np.any(color_model.dist[5:] != 0):
            raise ValueError("registration supports up to 5 colour distortion coefficients")

    def _project(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        R, t = self._R, self._t
        X = (R[0, 0] * x + R[0, 1] * y + R[0, 2]) * z + t[0]
        Y = (R[1, 0] * x + R[1, 1] * y + R[1, 2]) * z + t[1]
        Z = (R[2, 0] * x + R[2, 1] * y + R[2, 2]) * z + t[2]
        xn, yn = X / Z, Y / Z
        k1, k2, p1, p2, k3 = self._dist
        r2 = xn * xn + yn * yn
        rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = xn * rad + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
        yd = yn * rad + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        K = self.color_model.K
        return (np.float32(K[0, 0]) * xd + np.float32(K[0, 1]) * yd + np.float32(K[0, 2]),
                np.float32(K[1, 1]) * yd + np.float32(K[1, 2]), Z)

    def _footprints(self) -> tuple[np.ndarray, np.ndarray]:
        """Half-extents (colour px) of every depth pixel's footprint, from its exactly
        projected corners at 1 m (they change by under t/z, ~3 % at 0.5 m, with depth)."""
        z = np.full(self._xc.shape, 1000.0, np.float32)
        u0, v0, _ = self._project(self._x0, self._y0, z)
        u1, v1, _ = self._project(self._x1, self._y1, z)
        return (0.5 * np.abs(u1 - u0)).astype(np.float32), (0.5 * np.abs(v1 - v0)).astype(np.float32)

    def __call__(self, depth_mm: np.ndarray) -> np.ndarray:
        """(h, w) depth in mm (0 = invalid) -> (H, W) float32 Z in the colour frame, mm."""
        if not hasattr(self, "_hu"):
            self._hu, self._hv = self._footprints()
        z = np.asarray(depth_mm, dtype=np.float32).ravel()
        ok = np.nonzero(z > 0)[0]
        W, H = self.color_model.size
        zv = z[ok]
        uc, vc, Zc = self._project(self._xc[ok], self._yc[ok], zv)
        hu, hv = self._hu[ok], self._hv[ok]
        # covered colour pixels: centres within the footprint (at least the nearest one)
        cu0 = np.ceil(uc - hu - 0.5).astype(np.int32)
        cv0 = np.ceil(vc - hv - 0.5).astype(np.int32)
        nu = np.maximum(np.floor(uc + hu - 0.5).astype(np.int32) + 1 - cu0, 1)
        nv = np.maximum(np.floor(vc + hv - 0.5).astype(np.int32) + 1 - cv0, 1)
        zbuf = np.full(W * H, np.inf, np.float32)
        Zc = np.where(Zc > 0, Zc, np.inf).astype(np.float32)
        base = cv0 * W + cu0
        # footprints inside the image (one that crosses its border is left out)
        inside = np.flatnonzero((cu0 >= 0) & (cv0 >= 0) & (cu0 + nu <= W) & (cv0 + nv <= H))
        nu, nv, base, Zc = nu[inside], nv[inside], base[inside], Zc[inside]
        for dv in range(int(min(4, nv.max(initial=1)))):
            for du in range(int(min(4, nu.max(initial=1)))):
                idx = slice(None) if du == 0 and dv == 0 else np.flatnonzero((dv < nv) & (du < nu))
                np.minimum.at(zbuf, base[idx] + (dv * W + du), Zc[idx])
        out = zbuf
        out[~np.isfinite(out)] = 0
        return out.reshape(H, W)

