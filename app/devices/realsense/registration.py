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


def _bench(frames: int = 15) -> dict:
    """Median ms per frame of librealsense's align and of DepthRegistration, 848x480 -> 1280x720,
    on a recording of the virtual rig (written to a temporary folder)."""
    import statistics
    import tempfile
    import time
    from pathlib import Path

    from app.devices.realsense._loader import load_pyrealsense2
    from app.devices.realsense.record import export_rig_recording
    from app.devices.realsense.source import RealSenseSource
    from app.sim import RigConfig, VirtualRig

    rs = load_pyrealsense2()
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "align.db3"
        rig = VirtualRig("wavy", RigConfig())
        export_rig_recording(rig, bag, frames)
        src = RealSenseSource(bag=bag, real_time=False)
        reg = DepthRegistration(src.depth_model, src.color_model, src.T_color_depth)
        align = rs.align(rs.stream.color)
        t_rs, t_own, agree = [], [], []
        for _ in range(frames):
            ok, fs = src._pipe.try_wait_for_frames(2000)
            if not ok:
                break
            fs.keep()
            t0 = time.perf_counter()
            out = align.process(fs)
            a = np.asanyarray(out.get_depth_frame().get_data())
            t_rs.append(time.perf_counter() - t0)
            depth = np.asanyarray(fs.get_depth_frame().get_data()).astype(np.float32) * np.float32(src.depth_unit_mm)
            t0 = time.perf_counter()
            b = reg(depth)
            t_own.append(time.perf_counter() - t0)
            both = (a > 0) & (b > 0)
            agree.append(float(np.median(np.abs(a[both] * src.depth_unit_mm - b[both]))))
        src.close()
    return {"frames": len(t_rs), "librealsense_align_ms": 1000 * statistics.median(t_rs),
            "own_registration_ms": 1000 * statistics.median(t_own),
            "median_abs_difference_mm": statistics.median(agree)}


if __name__ == "__main__":
    import json

    print(json.dumps(_bench(), indent=1))
