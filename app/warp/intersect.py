"""Intersection of rays with a depth map (the refined surface).

A ray ``P(Z) = o + (Z - o_z) / d_z * d`` is parametrised by its depth-frame Z. For a
surface given as a depth map ``D(u, v)`` (Z along the depth camera's axis at pixel
centres, bilinear in between), the first hit is the smallest Z with
``f(Z) = D(pi(P(Z))) - Z = 0`` where ``pi`` projects into the depth image.

Method (vectorised over all rays at once):

1. march ``n_march`` samples of Z over the surface's depth range (from just in front
   of the nearest surface point to just behind the farthest) and take the first
   sample where the ray is behind the surface (``f < 0``) after being in front of it
   (``f > 0``): the first crossing, so a ray that grazes past a box edge and would
   also cross the table behind it takes the box (occlusion handled);
2. refine the bracket with Illinois (modified regula falsi) iterations, a
   secant method that keeps the root bracketed, to ``tol_mm``.

Rays whose samples leave the depth view, or that never cross the surface, miss
(NaN). A sample is valid only where all four bilinear neighbours are valid.
"""

from __future__ import annotations

import cv2
import numpy as np


class DepthMapSurface:
    """A refined depth map with the depth camera's intrinsics (no distortion assumed
    for the inner loop; a distorted depth model is handled by an undistortion map).

    Args:
        depth_mm: (h, w) float32 Z in mm, 0 = invalid (a refined surface has no holes).
        K: (3, 3) depth intrinsics.
        dist: depth distortion (OpenCV vector); zero for the D435's depth stream.
    """

    def __init__(self, depth_mm: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None) -> None:
        d = np.ascontiguousarray(depth_mm, dtype=np.float32)
        if d.ndim != 2:
            raise ValueError(f"depth map must be (h, w), got shape {d.shape}")
        self.depth = d
        self.K = np.asarray(K, np.float64)
        self.dist = None if dist is None or not np.any(np.asarray(dist) != 0) else np.asarray(dist, np.float64)
        valid = (d > 0).astype(np.float32)
        self.valid = valid
        if valid.any():
            vals = d[d > 0]
            self.z_min = float(vals.min())
            self.z_max = float(vals.max())
        else:
            self.z_min = self.z_max = float("nan")

    def _pixels(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z = P[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = P[..., 0] / z
            y = P[..., 1] / z
        if self.dist is not None:
            pts = np.stack([x.ravel(), y.ravel(), np.ones(x.size)], axis=1).reshape(-1, 1, 3)
            img, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
            img = img.reshape(x.shape + (2,))
            return img[..., 0], img[..., 1]
        K = self.K
        return K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]

    def sample(self, P: np.ndarray) -> np.ndarray:
        """Surface Z under points ``P`` (..., 3) (depth frame): NaN where not valid."""
        u, v = self._pixels(P)
        shape = u.shape
        n = u.size
        cols = 4096 if n > 4096 else max(n, 1)
        rows = -(-n // cols)
        uu = np.full(rows * cols, -10.0, np.float32)
        vv = np.full(rows * cols, -10.0, np.float32)
        uu[:n] = np.nan_to_num(u.ravel(), nan=-10.0, posinf=-10.0, neginf=-10.0)
        vv[:n] = np.nan_to_num(v.ravel(), nan=-10.0, posinf=-10.0, neginf=-10.0)
        uu, vv = uu.reshape(rows, cols), vv.reshape(rows, cols)
        z = cv2.remap(self.depth, uu, vv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        ok = cv2.remap(self.valid, uu, vv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        z = np.where(ok > 0.9999, z, np.nan).reshape(-1)[:n]
        return z.reshape(shape)


def intersect_rays(surface: DepthMapSurface, o: np.ndarray, d: np.ndarray, n_march: int = 40,
                   n_refine: int = 8, tol_mm: float = 0.005, margin_mm: float = 10.0) -> np.ndarray:
    """First hits of rays with the surface, in the depth frame.

    Args:
        surface: the depth map.
        o: (3,) ray origin in the depth frame (mm).
        d: (N, 3) ray directions in the depth frame (need not be unit; ``d_z > 0``).
    Returns:
        (N, 3) float64 hit points in the depth frame, NaN for rays that miss.
    """
    o = np.asarray(o, np.float64).reshape(3)
    d = np.asarray(d, np.float64).reshape(-1, 3)
    n = d.shape[0]
    out = np.full((n, 3), np.nan)
    if n == 0 or not np.isfinite(surface.z_min):
        return out
    fwd = d[:, 2] > 1e-9
    dz = np.where(fwd, d[:, 2], 1.0)

    def point(Z):  # Z: (N,) or (N, k)
        t = (Z - o[2]) / (dz if Z.ndim == 1 else dz[:, None])
        if Z.ndim == 1:
            return o + t[:, None] * d
        return o[None, None, :] + t[..., None] * d[:, None, :]

    z_lo = max(surface.z_min - margin_mm, o[2] + 1.0)
    z_hi = surface.z_max + margin_mm
    Zs = np.linspace(z_lo, z_hi, n_march)[None, :].repeat(n, axis=0)
    f = surface.sample(point(Zs)) - Zs                       # (N, k); NaN = no surface there
    front = f > 0
    behind = f <= 0
    # first sample behind the surface whose predecessor is in front of it
    cross = behind[:, 1:] & front[:, :-1]
    has = cross.any(axis=1) & fwd
    k = np.argmax(cross, axis=1)
    idx = np.nonzero(has)[0]
    if idx.size == 0:
        return out
    a = Zs[idx, k[idx]]
    b = Zs[idx, k[idx] + 1]
    fa = f[idx, k[idx]]
    fb = f[idx, k[idx] + 1]
    dd = d[idx]
    dzi = dz[idx]
    side = np.zeros(idx.size, np.int8)
    c = b.copy()
    for _ in range(n_refine):
        denom = fa - fb
        c = np.where(np.abs(denom) > 1e-12, (a * fb - b * fa) / np.where(np.abs(denom) > 1e-12, -denom, 1.0),
                     0.5 * (a + b))
        c = np.clip(c, np.minimum(a, b), np.maximum(a, b))
        Pc = o + ((c - o[2]) / dzi)[:, None] * dd
        fc = surface.sample(Pc) - c
        bad = ~np.isfinite(fc)
        # a sample that falls off the valid surface inside the bracket: bisect instead
        if bad.any():
            c[bad] = 0.5 * (a[bad] + b[bad])
            Pc[bad] = o + ((c[bad] - o[2]) / dzi[bad])[:, None] * dd[bad]
            fc[bad] = surface.sample(Pc[bad]) - c[bad]
            fc = np.where(np.isfinite(fc), fc, -1e-9)
        in_front = fc > 0
        # Illinois: halve the retained end's value when the same end is kept twice
        a_new = np.where(in_front, c, a)
        fa_new = np.where(in_front, fc, np.where(side == -1, fa * 0.5, fa))
        b_new = np.where(in_front, b, c)
        fb_new = np.where(in_front, np.where(side == 1, fb * 0.5, fb), fc)
        side = np.where(in_front, 1, -1).astype(np.int8)
        a, fa, b, fb = a_new, fa_new, b_new, fb_new
        if np.all(np.abs(b - a) < tol_mm):
            break
    denom = fa - fb
    z_hit = np.where(np.abs(denom) > 1e-12, (a * fb - b * fa) / np.where(np.abs(denom) > 1e-12, fb - fa, 1.0),
                     0.5 * (a + b))
    z_hit = np.clip(z_hit, np.minimum(a, b), np.maximum(a, b))
    out[idx] = o + ((z_hit - o[2]) / dzi)[:, None] * dd
    return out
