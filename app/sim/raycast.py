"""Ray casting against the rig's surfaces and board: the rig's own, robust method.

Height field: clip the ray to the slab ``zmin <= z <= zmax``, march from the
slab entry with steps that can never cross a Lipschitz surface
(``f / (|dz| + L |d_xy|)``, where ``f`` is the height above the surface),
never shorter than the surface's ``step_mm``, until the ray goes below the
surface; then bisect the last step to under 0.005 mm along the ray and finish
with one regula-falsi step. Board: analytic ray-plane intersection.
"""

from __future__ import annotations

import numpy as np

from app.sim.surfaces import Surface

CHUNK = 1 << 18
BISECT_TOL_MM = 0.004


def _slab(o: np.ndarray, d: np.ndarray, zlo: float, zhi: float, t_min: np.ndarray, t_max: np.ndarray):
    dz = d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (zhi - o[:, 2]) / dz
        tb = (zlo - o[:, 2]) / dz
    t0 = np.minimum(ta, tb)
    t1 = np.maximum(ta, tb)
    flat = np.abs(dz) < 1e-12
    inside = (o[:, 2] >= zlo) & (o[:, 2] <= zhi)
    t0 = np.where(flat, np.where(inside, -np.inf, np.inf), t0)
    t1 = np.where(flat, np.where(inside, np.inf, -np.inf), t1)
    return np.maximum(t0, t_min), np.minimum(t1, t_max)


def _cast_chunk(surf: Surface, o, d, t_min, t_max):
    n = o.shape[0]
    zlo, zhi = surf.z_range
    t_enter, t_exit = _slab(o, d, zlo - 1e-6, zhi + 1e-6, t_min, t_max)
    t_hit = np.full(n, np.inf)
    dxy = np.hypot(d[:, 0], d[:, 1])
    rate = np.abs(d[:, 2]) + (surf.max_slope if surf.max_slope is not None else np.inf) * dxy
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_rate = np.where(np.isfinite(rate), 1.0 / rate, 0.0)

    def f_at(idx, t):
        p = o[idx] + t[:, None] * d[idx]
        return p[:, 2] - surf.h(p[:, 0], p[:, 1])

    active = np.nonzero(t_enter <= t_exit)[0]
    t = t_enter[active]
    f = f_at(active, t)
    # a ray that starts below the surface hits at once (t_enter)
    below = f <= 0
    t_hit[active[below]] = t[below]
    active, t, f = active[~below], t[~below], f[~below]
    step = surf.step_mm
    for _ in range(100000):
        if active.size == 0:
            break
        dt = np.maximum(f * inv_rate[active], step)
        t_new = t + dt
        over = t_new > t_exit[active]
        t_new = np.minimum(t_new, t_exit[active])
        f_new = f_at(active, t_new)
        crossed = f_new <= 0
        if np.any(crossed):
            idx = active[crossed]
            a, b = t[crossed], t_new[crossed]
            fa, fb = f[crossed], f_new[crossed]
            while np.max(b - a) > BISECT_TOL_MM:
                m = 0.5 * (a + b)
                fm = f_at(idx, m)
                lo = fm > 0
                a = np.where(lo, m, a)
                fa = np.where(lo, fm, fa)
                b = np.where(lo, b, m)
                fb = np.where(lo, fb, fm)
            # regula falsi inside the final bracket (exact for locally planar surfaces)
            with np.errstate(divide="ignore", invalid="ignore"):
                w = fa / (fa - fb)
            w = np.where(np.isfinite(w), np.clip(w, 0.0, 1.0), 0.5)
            t_hit[idx] = a + w * (b - a)
        keep = ~crossed & ~over
        active, t, f = active[keep], t_new[keep], f_new[keep]
    return t_hit


def cast_surface(surf: Surface, origins: np.ndarray, dirs: np.ndarray, t_min=0.0, t_max=np.inf) -> np.ndarray:
    """Distance along each ray (unit ``dirs``, mm) to the first crossing of the
    height field, ``inf`` where the ray misses within ``[t_min, t_max]``."""
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    n = d.shape[0]
    o = np.broadcast_to(o, (n, 3)) if o.shape[0] == 1 else o
    tmin = np.broadcast_to(np.asarray(t_min, dtype=np.float64), (n,))
    tmax = np.broadcast_to(np.asarray(t_max, dtype=np.float64), (n,))
    out = np.empty(n)
    for s in range(0, n, CHUNK):
        e = min(n, s + CHUNK)
        out[s:e] = _cast_chunk(surf, o[s:e], d[s:e], tmin[s:e], tmax[s:e])
    return out


def segment_blocked(surf: Surface, points: np.ndarray, target: np.ndarray, start_mm: float = 0.05) -> np.ndarray:
    """True where the segment from each surface point towards ``target`` (a device
    centre) passes below the surface, i.e. the point is hidden from the device."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(target, dtype=np.float64).reshape(1, 3) - p
    dist = np.linalg.norm(v, axis=1)
    d = v / dist[:, None]
    # start a little way along the ray and above the surface, so the point's own
    # surface is not counted as a blocker
    o = p + np.array([0.0, 0.0, start_mm])
    t = cast_surface(surf, o, d, t_min=start_mm, t_max=dist)
    return np.isfinite(t)


def cast_plane_rect(origins: np.ndarray, dirs: np.ndarray, T_world_obj: np.ndarray,
                    xlim: tuple[float, float], ylim: tuple[float, float]):
    """Ray / rectangle intersection; the rectangle lies in the z = 0 plane of the
    object frame, ``xlim`` x ``ylim`` (mm). Returns (t, x_obj, y_obj, cos) with
    ``t = inf`` where the ray misses; ``cos`` is |ray . normal|."""
    R, c = T_world_obj[:3, :3], T_world_obj[:3, 3]
    nrm = R[:, 2]
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    denom = d @ nrm
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((c - o) @ nrm) / denom
    p = o + t[:, None] * d - c
    x = p @ R[:, 0]
    y = p @ R[:, 1]
    ok = (np.abs(denom) > 1e-9) & (t > 1e-6) & (x >= xlim[0]) & (x <= xlim[1]) & (y >= ylim[0]) & (y <= ylim[1])
    return np.where(ok, t, np.inf), x, y, np.abs(denom)
