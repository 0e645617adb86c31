"""Pinhole + Brown-Conrady optics of the simulated devices.

The rig's own projection and ray generation, written independently of
``calibration/`` and of OpenCV's projection functions, so that the rig can judge
them. Distortion follows OpenCV's definition (k1, k2, p1, p2, k3) so the true
models can be compared with estimated ones coefficient by coefficient.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.models import CameraModel


@dataclass
class SimCamera:
    """A simulated pinhole device (camera or projector).

    ``K`` is 3x3 (px), ``dist`` = (k1, k2, p1, p2, k3), ``size`` = (width, height).
    """

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]
    name: str

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64)
        self.dist = np.zeros(5) + np.asarray(self.dist, dtype=np.float64).reshape(-1)[:5]
        self.size = (int(self.size[0]), int(self.size[1]))

    def model(self) -> CameraModel:
        return CameraModel(K=self.K.copy(), dist=self.dist.copy(), size=self.size, name=self.name)

    def scaled(self, factor: float) -> "SimCamera":
        """The same optics at ``factor`` times the resolution (for fast tests)."""
        K = self.K.copy()
        K[0, 0] *= factor
        K[1, 1] *= factor
        # pixel centres are integers: x' + 0.5 = factor * (x + 0.5)
        K[0, 2] = factor * (K[0, 2] + 0.5) - 0.5
        K[1, 2] = factor * (K[1, 2] + 0.5) - 0.5
        w, h = self.size
        return SimCamera(K, self.dist.copy(), (round(w * factor), round(h * factor)), self.name)

    # --- normalized <-> distorted ------------------------------------------------
    def distort(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k1, k2, p1, p2, k3 = self.dist
        r2 = xn * xn + yn * yn
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        return xd, yd

    def undistort(self, xd: np.ndarray, yd: np.ndarray, iters: int = 30) -> tuple[np.ndarray, np.ndarray]:
        """Invert :meth:`distort` by Newton's method (to ~1e-12 in normalized units)."""
        k1, k2, p1, p2, k3 = self.dist
        x, y = xd.copy(), yd.copy()
        for _ in range(iters):
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
            fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
            fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
            j11 = radial + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
            j12 = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
            j21 = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
            j22 = radial + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
            det = j11 * j22 - j12 * j21
            dx = (j22 * fx - j12 * fy) / det
            dy = (-j21 * fx + j11 * fy) / det
            x -= dx
            y -= dy
            if np.max(np.abs(dx), initial=0) < 1e-13 and np.max(np.abs(dy), initial=0) < 1e-13:
                break
        return x, y

    # --- 3-D <-> pixels ----------------------------------------------------------
    def project(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel coordinates (u, v) of points ``P`` (..., 3) in this device's frame,
        and a mask of points in front of the device."""
        z = P[..., 2]
        front = z > 1e-6
        zs = np.where(front, z, 1.0)
        xd, yd = self.distort(P[..., 0] / zs, P[..., 1] / zs)
        K = self.K
        u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
        v = K[1, 1] * yd + K[1, 2]
        return u, v, front

    def rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Unit ray directions (..., 3) in this device's frame through pixels (u, v)."""
        K = self.K
        yd = (v - K[1, 2]) / K[1, 1]
        xd = (u - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        xn, yn = self.undistort(np.asarray(xd, dtype=np.float64), np.asarray(yd, dtype=np.float64))
        d = np.stack([xn, yn, np.ones_like(xn)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def rays_grid(self, supersample: int = 1) -> np.ndarray:
        """Unit rays (H*s, W*s, 3) through an s x s sub-sample grid per pixel.

        Exact (Newton undistortion) at pixel centres; sub-sample rays are
        bilinearly interpolated in normalized coordinates (error < 1e-7 rad for
        the distortions used here)."""
        w, h = self.size
        s = supersample
        uc, vc = np.meshgrid(np.arange(-1, w + 1, dtype=np.float64), np.arange(-1, h + 1, dtype=np.float64))
        K = self.K
        yd = (vc - K[1, 2]) / K[1, 1]
        xd = (uc - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        xn, yn = self.undistort(xd, yd)  # (h+2, w+2), padded by one pixel
        out = np.empty((h * s, w * s, 3), dtype=np.float32)
        out[..., 0] = upsample_bilinear(xn, s)
        out[..., 1] = upsample_bilinear(yn, s)
        out[..., 2] = 1.0
        out /= np.linalg.norm(out, axis=-1, keepdims=True)
        return out

    def pixel_grid(self, supersample: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates of an s x s sub-sample grid per pixel, shape (H*s, W*s)."""
        w, h = self.size
        s = supersample
        offs = (np.arange(s) + 0.5) / s - 0.5
        us = (np.arange(w)[:, None] + offs[None, :]).reshape(-1)
        vs = (np.arange(h)[:, None] + offs[None, :]).reshape(-1)
        return np.meshgrid(us, vs)


def upsample_bilinear(padded: np.ndarray, s: int) -> np.ndarray:
    """Exact bilinear values at an s x s sub-sample grid per pixel.

    ``padded`` is (h + 2, w + 2): the values at pixel centres with a one-pixel
    border; the result is (h * s, w * s) float64, sub-sample (i*s + a, j*s + b)
    lying at pixel (i, j) + ((b + 0.5) / s - 0.5, (a + 0.5) / s - 0.5)."""
    h, w = padded.shape[0] - 2, padded.shape[1] - 2
    offs = (np.arange(s) + 0.5) / s - 0.5
    out = np.empty((h, s, w, s))
    for a, dy in enumerate(offs):
        r0, fy = (1, dy) if dy >= 0 else (0, 1 + dy)
        for b, dx in enumerate(offs):
            c0, fx = (1, dx) if dx >= 0 else (0, 1 + dx)
            a00 = padded[r0:r0 + h, c0:c0 + w]
            a01 = padded[r0:r0 + h, c0 + 1:c0 + 1 + w]
            a10 = padded[r0 + 1:r0 + 1 + h, c0:c0 + w]
            a11 = padded[r0 + 1:r0 + 1 + h, c0 + 1:c0 + 1 + w]
            out[:, a, :, b] = (1 - fy) * ((1 - fx) * a00 + fx * a01) + fy * ((1 - fx) * a10 + fx * a11)
    return out.reshape(h * s, w * s)


def pad_linear(a: np.ndarray) -> np.ndarray:
    """Pad a 2-D array by one pixel, extrapolating linearly."""
    p = np.pad(a, 1, mode="edge").astype(np.float64)
    p[0, :] = 2 * p[1, :] - p[2, :]
    p[-1, :] = 2 * p[-2, :] - p[-3, :]
    p[:, 0] = 2 * p[:, 1] - p[:, 2]
    p[:, -1] = 2 * p[:, -2] - p[:, -3]
    return p
