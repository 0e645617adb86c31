"""Intersection of rays with a depth map (the refined surface).

A ray ``P(Z) = o + (Z - o_z) / d_z * d`` is parametrised by its depth-frame Z. For a
surface given as a depth map ``D(u, v)`` (Z along the depth camera's axis at pixel
centres, bilinear in between), the first hit is the smallest Z with
``f(Z) = D(pi(P(Z))) - Z = 0`` where ``pi`` projects into the depth image. For a
distortion-free depth camera the ray's image is a line, affine in ``w = 1 / Z``
(``x / Z = a_x w + b_x``), so a sample costs two multiply-adds and one bilinear
lookup.

Method (vectorised over all rays at once):

1. march ``n_march`` samples, uniform in ``1 / Z`` (so uniform in depth pixels along
   the ray's image), over the surface's depth range (from just in front of the
   nearest surface point to just behind the farthest), and take the first sample
   where the ray is behind the surface (``f < 0``) after being in front of it
   (``f > 0``): the first crossing, so a ray that passes a box edge and would also
   cross the table behind it takes the box (occlusion handled);
2. refine the bracket with Illinois (modified regula falsi) iterations, a secant
   method that keeps the root bracketed, to ``tol_mm``.

Rays whose samples leave the depth view, or that never cross the surface, miss
(NaN). Where the depth map has invalid pixels (0), a sample is valid only where all
four bilinear neighbours are valid.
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
        lo, hi = cv2.minMaxLoc(d)[:2] if d.size else (0.0, 0.0)
        # a refined surface has no holes (no mask needed); minMaxLoc skips NaN, so look for it
        self.has_holes = not lo > 0 or bool(np.isnan(d).any())
        self.valid = None
        if self.has_holes:
            ok = d > 0                                  # (NaN is not > 0: invalid, like 0)
            self.valid = ok.astype(np.float32)
            if ok.any():
                lo, hi = cv2.minMaxLoc(d, ok.astype(np.uint8))[:2]
            else:
                lo = hi = float("nan")
        self.z_min = float(lo)
        self.z_max = float(hi)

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

    def sample_px(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Surface Z at depth pixels (u, v) (any shape, bilinear); NaN outside the image
        or where not valid."""
        shape = np.shape(u)
        n = int(np.size(u))
        h, w = self.depth.shape
        if 0 < n and (len(shape) == 2 and shape[0] < 32767 and shape[1] < 32767 or len(shape) == 1 and n < 32767):
            # already a map cv2.remap takes as it is (rays x march samples, or one row)
            uu = np.ascontiguousarray(u, dtype=np.float32).reshape(-1, shape[-1])
            vv = np.ascontiguousarray(v, dtype=np.float32).reshape(-1, shape[-1])
        else:
            cols = 4096 if n > 4096 else max(n, 1)
            rows = -(-n // cols)
            uu = np.full(rows * cols, -10.0, np.float32)
            vv = np.full(rows * cols, -10.0, np.float32)
            uu[:n] = np.ravel(u)
            vv[:n] = np.ravel(v)
            uu, vv = uu.reshape(rows, cols), vv.reshape(rows, cols)
        with np.errstate(invalid="ignore"):
            inside = (uu >= 0) & (uu <= w - 1) & (vv >= 0) & (vv <= h - 1)
        z = cv2.remap(self.depth, uu, vv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if self.has_holes:
            ok = cv2.remap(self.valid, uu, vv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            inside &= ok > 0.9999
        if not inside.all():
            z[~inside] = np.nan
        return z.reshape(-1)[:n].reshape(shape)

    def sample(self, P: np.ndarray) -> np.ndarray:
        """Surface Z under points ``P`` (..., 3) (depth frame): NaN where not valid."""
        u, v = self._pixels(P)
        return self.sample_px(np.nan_to_num(u, nan=-10.0, posinf=-10.0, neginf=-10.0),
                              np.nan_to_num(v, nan=-10.0, posinf=-10.0, neginf=-10.0))


def intersect_rays(surface: DepthMapSurface, o: np.ndarray, d: np.ndarray, n_march: int = 32,
                   n_refine: int = 6, tol_mm: float = 0.005, margin_mm: float = 10.0) -> np.ndarray:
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
    bx, by = d[:, 0] / dz, d[:, 1] / dz
    ax, ay = o[0] - o[2] * bx, o[1] - o[2] * by            # x / Z = ax / Z + bx along the ray
    z_lo = max(surface.z_min - margin_mm, o[2] + 1.0)
    z_hi = surface.z_max + margin_mm

    if surface.dist is None:
        K = surface.K
        fx, s_, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
        Au = (fx * ax + s_ * ay).astype(np.float32)
        Bu = (fx * bx + s_ * by + cx).astype(np.float32)
        Av = (fy * ay).astype(np.float32)
        Bv = (fy * by + cy).astype(np.float32)

        def surf_z(sel, Z):
            w = (1.0 / Z).astype(np.float32)
            if Z.ndim == 2:
                return surface.sample_px(Au[sel, None] * w + Bu[sel, None], Av[sel, None] * w + Bv[sel, None])
            return surface.sample_px(Au[sel] * w + Bu[sel], Av[sel] * w + Bv[sel])
    else:
        def surf_z(sel, Z):
            t = (Z - o[2]) / (dz[sel, None] if Z.ndim == 2 else dz[sel])
            dd = d[sel]
            P = o + (t[..., None] * (dd[:, None, :] if Z.ndim == 2 else dd))
            return surface.sample(P)

    # uniform in 1/Z, near to far
    ws = np.linspace(1.0 / z_lo, 1.0 / z_hi, n_march)
    Zs = (1.0 / ws).astype(np.float32)
    if surface.dist is None:
        # all samples' depth pixels in one product: [Au Bu; Av Bv] (2n x 2) @ [w; 1] (2 x m)
        W = np.stack([ws.astype(np.float32), np.ones(n_march, np.float32)])
        UV = np.concatenate([np.stack([Au, Bu], axis=1), np.stack([Av, Bv], axis=1)]) @ W
        f = surface.sample_px(UV[:n], UV[n:]) - Zs[None, :]
    else:
        f = surf_z(np.arange(n), np.broadcast_to(Zs, (n, n_march))) - Zs[None, :]
    behind = f <= 0
    # in front: f > 0; where no sample is NaN (off the view or on a hole), that is ~behind
    front = ~behind if not np.isnan(f).any() else f > 0
    cross = behind[:, 1:] & front[:, :-1]
    k = np.argmax(cross, axis=1)
    has = cross[np.arange(n), k] & fwd                   # the first crossing, if any
    idx = np.nonzero(has)[0]
    if idx.size == 0:
        return out
    a = Zs[k[idx]].astype(np.float64)
    b = Zs[k[idx] + 1].astype(np.float64)
    fa = f[idx, k[idx]].astype(np.float64)
    fb = f[idx, k[idx] + 1].astype(np.float64)
    side = np.zeros(idx.size, np.int8)
    if surface.dist is None:
        Au_i, Bu_i, Av_i, Bv_i = Au[idx], Bu[idx], Av[idx], Bv[idx]

        def surf_z(sel, Z):  # noqa: F811 - the subset's own coefficients, gathered once
            w = (1.0 / Z).astype(np.float32)
            if sel is None:
                return surface.sample_px(Au_i * w + Bu_i, Av_i * w + Bv_i)
            return surface.sample_px(Au_i[sel] * w + Bu_i[sel], Av_i[sel] * w + Bv_i[sel])
        ray_of = None                      # rows of the subset
    else:
        ray_of = idx                       # rays of the full set
    # Illinois iterations on the rays whose bracket has not converged yet (``act``: rows
    # of a, b, fa, fb, side); a ray leaves once its bracket is shorter than tol_mm or
    # its last sample within 0.2 tol_mm of the surface
    act = None                             # None: all rows
    for _ in range(n_refine):
        if act is None:
            a_, b_, fa_, fb_, side_ = a, b, fa, fb, side
            sel = None if ray_of is None else ray_of
        else:
            a_, b_, fa_, fb_, side_ = a[act], b[act], fa[act], fb[act], side[act]
            sel = act if ray_of is None else ray_of[act]
        denom = fb_ - fa_
        safe = np.abs(denom) > 1e-12
        c = np.where(safe, (a_ * fb_ - b_ * fa_) / np.where(safe, denom, 1.0), 0.5 * (a_ + b_))
        c = np.clip(c, a_, b_)
        fc = surf_z(sel, c) - c
        bad = ~np.isfinite(fc)
        if bad.any():
            # a sample that falls off the valid surface inside the bracket: bisect there
            c[bad] = 0.5 * (a_[bad] + b_[bad])
            rows = np.nonzero(bad)[0]
            sel_bad = (rows if act is None else act[rows]) if ray_of is None else \
                (ray_of[rows] if act is None else ray_of[act[rows]])
            fc[bad] = surf_z(sel_bad, c[bad]) - c[bad]
            fc = np.where(np.isfinite(fc), fc, -1e-9)
        in_front = fc > 0
        # Illinois: halve the retained end's value when the same end is kept twice
        a_new = np.where(in_front, c, a_)
        fa_new = np.where(in_front, fc, np.where(side_ == -1, fa_ * 0.5, fa_))
        b_new = np.where(in_front, b_, c)
        fb_new = np.where(in_front, np.where(side_ == 1, fb_ * 0.5, fb_), fc)
        side_new = np.where(in_front, 1, -1).astype(np.int8)
        if act is None:
            a, fa, b, fb, side = a_new, fa_new, b_new, fb_new, side_new
        else:
            a[act], fa[act], b[act], fb[act], side[act] = a_new, fa_new, b_new, fb_new, side_new
        going = ~((b_new - a_new < tol_mm) | (np.abs(fc) < 0.2 * tol_mm))
        if not going.any():
            break
        act = np.nonzero(going)[0] if act is None else act[going]
    denom = fb - fa
    safe = np.abs(denom) > 1e-12
    z_hit = np.clip(np.where(safe, (a * fb - b * fa) / np.where(safe, denom, 1.0), 0.5 * (a + b)), a, b)
    out[idx] = o + ((z_hit - o[2]) / dz[idx])[:, None] * d[idx]
    return out
