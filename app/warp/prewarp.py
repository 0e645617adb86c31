"""The pre-warp: from a refined depth frame and the calibration, the projector image
that makes content land undistorted on the real surface.

Geometric method (default), per depth frame:

1. for a coarse grid of projector pixels (every ``step`` px; their rays are fixed by
   the calibration and computed once), intersect the ray with the refined surface
   (:func:`app.warp.intersect.intersect_rays`: march + Illinois refinement, first
   crossing, misses and rays leaving the depth view give no content);
2. map each surface point to content coordinates with a viewing model:
   :class:`Orthographic` (along the plane normal: what someone facing the surface
   sees, and what the paper's mm error measures) or :class:`Perspective` (from an
   eye position in the plane frame);
3. upsample the coarse map to every projector pixel (``cv2.resize``, bilinear,
   aligned so coarse samples sit at the centres of ``step x step`` blocks), convert
   it to fixed-point maps (``cv2.convertMaps``) and resample the content with
   ``cv2.remap``, strip by strip (each strip's maps are remapped while still in the
   cache; see :class:`_MapBase`); outside the content (the correction area) the
   projector shows black.

The paper's method (``method="paper"``) is :class:`PaperWarper`.
"""

from __future__ import annotations


import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from app.warp.geometry import invert_T, pixel_rays, project, transform
from app.warp.intersect import DepthMapSurface, intersect_rays

OUTSIDE = -1.0e6   # map value of projector pixels that show nothing (far outside any content)

_POOL = None
_POOL_LOCK = threading.Lock()


def _strip_pool(n: int) -> ThreadPoolExecutor:
    """Helper threads for the strips of :meth:`_MapBase.apply` (``n - 1`` of them, shared)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None or _POOL._max_workers < n - 1:
            _POOL = ThreadPoolExecutor(max_workers=max(1, n - 1), thread_name_prefix="warp-strips")
        return _POOL


@dataclass(frozen=True)
class Orthographic:
    """View along the plane normal: a surface point shows the content at its (x, y)."""

    def to_plane(self, P: np.ndarray) -> np.ndarray:
        return P[:, :2]


@dataclass(frozen=True)
class Perspective:
    """A viewer's eye at ``eye_mm`` (plane frame, z > 0): a surface point shows the
    content the eye would see there if the surface were the plane z = 0."""

    eye_mm: tuple[float, float, float]

    def __post_init__(self) -> None:
        if not (len(self.eye_mm) == 3 and self.eye_mm[2] > 0):
            raise ValueError(f"the eye must be in front of the plane (z > 0 mm), got {self.eye_mm}")

    def to_plane(self, P: np.ndarray) -> np.ndarray:
        E = np.asarray(self.eye_mm, np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = E[2] / (E[2] - P[:, 2])
        s = np.where(s > 0, s, np.nan)
        return E[:2] + s[:, None] * (P[:, :2] - E[:2])


@dataclass(frozen=True)
class ContentGrid:
    """Content pixels over the correction area: ``size_px`` (w, h) over ``size_mm``
    (w, h); pixel (col, row) centre is at plane ``x = (col + 0.5) / sx``,
    ``y = height_mm - (row + 0.5) / sy`` (content rows go down, plane y goes up)."""

    size_mm: tuple[float, float]
    size_px: tuple[int, int]

    @classmethod
    def for_area(cls, size_mm, px_per_mm: float = 5.0) -> "ContentGrid":
        w, h = float(size_mm[0]), float(size_mm[1])
        return cls((w, h), (max(1, int(round(w * px_per_mm))), max(1, int(round(h * px_per_mm)))))

    @property
    def scale(self) -> tuple[float, float]:
        return self.size_px[0] / self.size_mm[0], self.size_px[1] / self.size_mm[1]

    def plane_to_px(self, xy: np.ndarray) -> np.ndarray:
        sx, sy = self.scale
        return np.stack([xy[..., 0] * sx - 0.5, (self.size_mm[1] - xy[..., 1]) * sy - 0.5], axis=-1)

    def px_to_plane(self, uv: np.ndarray) -> np.ndarray:
        sx, sy = self.scale
        return np.stack([(uv[..., 0] + 0.5) / sx, self.size_mm[1] - (uv[..., 1] + 0.5) / sy], axis=-1)


def _coarse_grid(size: tuple[int, int], step: int):
    """Coarse projector sample positions at the centres of step x step blocks, plus one
    ring outside the image so that every pixel is interpolated, never extrapolated.
    ``aligned``: the size is a multiple of step (upsampling by ``cv2.resize``)."""
    w, h = size
    nx, ny = -(-w // step), -(-h // step)
    us = (np.arange(-1, nx + 1) + 0.5) * step - 0.5
    vs = (np.arange(-1, ny + 1) + 0.5) * step - 0.5
    return us, vs, (w % step == 0 and h % step == 0)


class _Warp:
    """One frame's warp as :meth:`_MapBase.update` leaves it (never modified after):
    the padded coarse crop ``sub`` and the projector pixels ``crop`` = (x0, x1, y0, y1)
    it covers (empty when no content can show); ``coarse`` is that frame's whole
    coarse map (the warper's ``coarse`` then)."""

    __slots__ = ("sub", "crop", "coarse")

    def __init__(self, sub, crop, coarse=None) -> None:
        self.sub = sub
        self.crop = crop
        self.coarse = coarse


class _StripJob:
    """The strips of one :meth:`_MapBase.apply`, taken one by one by the threads that
    work on it (``next`` on a shared iterator: each strip is done exactly once)."""

    def __init__(self, warper: "_MapBase", warp: _Warp, strips: list, m1, m2, content, dst) -> None:
        self.warper, self.warp, self.strips = warper, warp, strips
        self.m1, self.m2, self.content, self.dst = m1, m2, content, dst
        self._next = iter(range(len(strips)))
        self._left = len(strips)
        self._lock = threading.Lock()
        self._done = threading.Event()
        self.error: BaseException | None = None
        if not strips:
            self._done.set()

    def wait(self) -> None:
        self._done.wait()
        if self.error is not None:
            raise self.error

    def run(self) -> tuple[float, float]:
        """Make (and remap) strips until none is left; this thread's time (s) making maps
        and remapping."""
        w, warp = self.warper, self.warp
        s = w.step
        x0, x1 = warp.crop[:2]
        wc = x1 - x0
        width = warp.sub.shape[1] * s
        buf = w._scratch((max(1, int(w.strip_cells)) + 2) * s, width)
        try:
            t_up, t_remap = self._run(buf, width, wc)
        except BaseException as exc:          # a strip failed: the waiting apply raises it
            self.error = exc
            self._done.set()
            raise
        return t_up, t_remap

    def _run(self, buf, width: int, wc: int) -> tuple[float, float]:
        pc = time.perf_counter
        warp, s = self.warp, self.warper.step
        m1, m2, content, dst = self.m1, self.m2, self.content, self.dst
        t_up = t_remap = 0.0
        for i in self._next:
            if self.error is not None:
                break
            r0, r1, j0, j1 = self.strips[i]
            t0 = pc()
            n = (j1 - j0 + 1) * s
            up = buf[:n]
            cv2.resize(warp.sub[j0:j1 + 1], (width, n), dst=up, interpolation=cv2.INTER_LINEAR)
            a = s + r0 - j0 * s
            cv2.convertMaps(up[a:a + r1 - r0, s:s + wc], None, cv2.CV_16SC2, dstmap1=m1[r0:r1], dstmap2=m2[r0:r1])
            t1 = pc()
            if content is not None:
                cv2.remap(content, m1[r0:r1], m2[r0:r1], cv2.INTER_LINEAR, dst=dst[r0:r1],
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            t_up += t1 - t0
            t_remap += pc() - t1
            with self._lock:
                self._left -= 1
                if self._left == 0:
                    self._done.set()
        return t_up, t_remap


class _MapBase:
    """Shared machinery: the coarse map -> fixed-point full-resolution maps -> remap.

    :meth:`update` (per subclass) computes the coarse map; the fixed-point maps of
    the projector pixels that can show content are made from it by the next
    :meth:`apply`, strip by strip, each strip resampled (``cv2.remap``) right after
    its maps are made, while they are still in the cache (``cv2.resize`` of the strip's
    coarse rows, ``cv2.convertMaps`` into the kept maps); a later :meth:`apply` with
    the same map only remaps. The float map of the whole frame is never built on this
    path (:meth:`full_map` makes it on demand). The strips go one at a time to the
    calling thread, ``threads - 1`` helper threads and any thread that calls
    :meth:`help` meanwhile. ``update`` and ``apply`` may run on two threads (one
    updating, the other applying): ``apply`` uses the warp of the last finished
    ``update``, or the one it is given (:meth:`current_warp`).
    """

    #: coarse cells per strip of the fused upsample + remap (48 projector rows at step 24)
    strip_cells = 2

    def __init__(self, cal, area, grid: ContentGrid, step: int = 8) -> None:
        if cal.depth is None:
            raise ValueError("the calibration has no depth camera model: the warp needs it")
        self.cal = cal
        self.area = area
        self.grid = grid
        self.step = int(step)
        if self.step < 1:
            raise ValueError(f"step must be >= 1 px, got {step}")
        self.proj_size = tuple(cal.projector.size)
        self.us, self.vs, self._aligned = _coarse_grid(self.proj_size, self.step)
        w, h = self.proj_size
        if not self._aligned:
            xs = (np.arange(w, dtype=np.float32) + 0.5) / self.step + 0.5     # index in the padded grid
            ys = (np.arange(h, dtype=np.float32) + 0.5) / self.step + 0.5
            self._up_x, self._up_y = np.meshgrid(xs, ys)
        self.T_plane_depth = invert_T(area.T_color_plane) @ cal.T_color_depth
        self.T_depth_proj = invert_T(cal.T_color_depth) @ invert_T(cal.T_proj_color)
        self.coarse = None          # (ny, nx, 2) float32 content px, OUTSIDE where nothing
        self.coarse_plane = None    # (ny, nx, 3) surface points in the plane frame (NaN on a miss)
        self._warp: _Warp | None = None    # the last update's warp
        self._maps_of: _Warp | None = None  # the warp the kept fixed-point maps belong to
        self._map1 = self._map2 = None      # fixed-point maps of the warp's crop
        self._tls = threading.local()      # each strip thread's scratch buffer
        self._job = None                   # the strips of the apply in progress (see help())
        #: threads that share the strips (None: 2, or 1 where OpenCV runs on one thread)
        self.threads: int | None = None
        self._full_cache = None            # (warp, full float map)
        #: time of the last update's and apply's stages (ms): ``intersect_ms`` (surface ->
        #: coarse map, in update), ``upsample_ms`` (coarse -> fixed-point maps) and
        #: ``remap_ms`` (the resample), both in the apply that makes the maps
        self.timings: dict[str, float] = {}

    @property
    def _crop(self) -> tuple[int, int, int, int]:
        """Projector pixels x0:x1, y0:y1 that can show content (the last update's)."""
        return self._warp.crop if self._warp is not None else (0, 0, 0, 0)

    def _finish(self, content_px: np.ndarray) -> None:
        ny, nx = len(self.vs), len(self.us)
        c = np.where(np.isfinite(content_px), content_px, OUTSIDE).astype(np.float32).reshape(ny, nx, 2)
        self.coarse = c
        w, h = self.proj_size
        if not self._aligned:
            self._warp = _Warp(c, (0, w, 0, h), c)
            return
        # only the projector pixels whose coarse neighbours can see the content are
        # resampled (the rest is black): nodes two beyond the last one inside the
        # content, one of them as a margin so the values equal the full upsampling
        s = self.step
        gw, gh = self.grid.size_px
        inside = (c[..., 0] > -2) & (c[..., 0] < gw + 1) & (c[..., 1] > -2) & (c[..., 1] < gh + 1)
        if not inside.any():
            self._warp = _Warp(c[:0, :0], (0, 0, 0, 0), c)
            return
        rows, cols = np.nonzero(inside.any(axis=1))[0], np.nonzero(inside.any(axis=0))[0]
        a, b = max(cols[0] - 2, 0), min(cols[-1] + 3, nx)
        ia, ib = max(rows[0] - 2, 0), min(rows[-1] + 3, ny)
        x0, x1 = int(a * s), int(min((b - 2) * s, w))
        y0, y1 = int(ia * s), int(min((ib - 2) * s, h))
        self._warp = _Warp(np.ascontiguousarray(c[ia:ib, a:b]), (x0, x1, y0, y1), c)

    # --- fixed-point maps ----------------------------------------------------------------------
    def _strips(self, warp: _Warp):
        """Row ranges [r0, r1) of the crop, each with the coarse rows j0..j1 of ``warp.sub``
        whose bilinear upsampling gives those rows exactly (cell boundaries of the
        padded upsampling ``cv2.resize(sub)``, whose row R lies between coarse rows
        floor((R + 0.5) / s - 0.5) and the next)."""
        s = self.step
        x0, x1, y0, y1 = warp.crop
        hc = y1 - y0
        m = max(1, int(self.strip_cells))
        # padded row R = s + crop row; the cell between coarse rows j and j + 1 starts at R = j s + s // 2
        bounds = [0] + [j * s + s // 2 - s for j in range(1 + m, warp.sub.shape[0], m)
                        if 0 < j * s + s // 2 - s < hc] + [hc]
        for r0, r1 in zip(bounds[:-1], bounds[1:]):
            R0, R1 = s + r0, s + r1
            j0 = max((2 * R0 + 1 - s) // (2 * s), 0)
            j1 = min((2 * R1 - 1 - s) // (2 * s) + 1, warp.sub.shape[0] - 1)
            yield r0, r1, j0, j1

    def _map_buffers(self, warp: _Warp):
        x0, x1, y0, y1 = warp.crop
        shape = (y1 - y0, x1 - x0)
        if self._map1 is None or self._map1.shape[:2] != shape:
            self._map1 = np.empty(shape + (2,), np.int16)
            self._map2 = np.empty(shape, np.uint16)
        return self._map1, self._map2

    def _make_maps(self, warp: _Warp, content=None, dst=None, threads: int | None = None) -> None:
        """The fixed-point maps of ``warp`` into the kept buffers; with ``content``, each
        strip is also resampled into ``dst`` (the crop of the projector image) at once.
        The strips are handed out one at a time to whoever works on them: the caller,
        ``threads - 1`` helper threads, and any thread that calls :meth:`help` meanwhile
        (OpenCV releases the GIL); each thread has its own scratch buffer."""
        m1, m2 = self._map_buffers(warp)
        x0, x1, y0, y1 = warp.crop
        t_up = t_remap = 0.0
        if x1 <= x0 or y1 <= y0:
            pass
        elif self._aligned:
            job = _StripJob(self, warp, list(self._strips(warp)), m1, m2, content, dst)
            self._job = job
            try:
                n = max(1, min(self._n_threads() if threads is None else int(threads), len(job.strips)))
                for _ in range(n - 1):
                    _strip_pool(n).submit(job.run)
                t_up, t_remap = job.run()
                job.wait()
            finally:
                self._job = None
        else:
            pc = time.perf_counter
            t0 = pc()
            full = cv2.remap(warp.sub, self._up_x, self._up_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            cv2.convertMaps(full, None, cv2.CV_16SC2, dstmap1=m1, dstmap2=m2)
            t1 = pc()
            if content is not None:
                cv2.remap(content, m1, m2, cv2.INTER_LINEAR, dst=dst, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            t_up, t_remap = t1 - t0, pc() - t1
        self._maps_of = warp
        # the calling thread's share (the helpers work at the same time)
        self.timings["upsample_ms"] = 1000.0 * t_up
        if content is not None:
            self.timings["remap_ms"] = 1000.0 * t_remap

    def help(self) -> bool:
        """Work on the strips of an :meth:`apply` running on another thread, if there is
        one, until none is left (the live pipeline's surface thread does this once its
        own frame is done); False when there was nothing to do."""
        job = self._job
        if job is None:
            return False
        job.run()
        return True

    def _n_threads(self) -> int:
        n = self.threads if self.threads is not None else min(2, cv2.getNumThreads())
        return max(1, int(n))

    def _scratch(self, rows: int, width: int) -> np.ndarray:
        buf = getattr(self._tls, "buf", None)
        if buf is None or buf.shape[0] < rows or buf.shape[1] != width:
            buf = self._tls.buf = np.empty((rows, width, 2), np.float32)
        return buf


    @property
    def map1(self):
        """Fixed-point maps (``cv2.convertMaps`` ``CV_16SC2``: integer part, then the
        interpolation table index) of the crop; None before the first update."""
        return self._maps()[0]

    @property
    def map2(self):
        return self._maps()[1]

    def _maps(self):
        warp = self._warp
        if warp is None:
            return None, None
        if self._maps_of is not warp:
            self._make_maps(warp)
        return self._map1, self._map2

    def current_warp(self) -> _Warp | None:
        """The last update's warp (opaque): hand it to :meth:`apply` on another thread
        to show exactly that frame's warp while this one is already updating."""
        return self._warp

    def apply(self, content: np.ndarray, dst: np.ndarray | None = None, warp: _Warp | None = None,
              threads: int | None = None) -> np.ndarray:
        """The projector image: ``content`` (the grid's size) resampled through the map
        (``warp``: one from :meth:`current_warp`; default the last update's); black
        outside the part of the projector image that can show content. ``threads``:
        threads that make a new warp's strips (default :attr:`threads`; other threads
        may join through :meth:`help`)."""
        warp = self._warp if warp is None else warp
        if warp is None:
            raise RuntimeError("no warp yet: call update() with a surface first")
        gw, gh = self.grid.size_px
        if content.shape[:2] != (gh, gw):
            raise ValueError(f"content must be {gw}x{gh} px (the content grid), got {content.shape[1]}x"
                             f"{content.shape[0]}")
        w, h = self.proj_size
        shape = (h, w) + content.shape[2:]
        if dst is None or dst.shape != shape or dst.dtype != content.dtype:
            dst = np.zeros(shape, content.dtype)
        x0, x1, y0, y1 = warp.crop
        dst[:y0] = 0
        dst[y1:] = 0
        dst[y0:y1, :x0] = 0
        dst[y0:y1, x1:] = 0
        if x1 > x0 and y1 > y0:
            if self._maps_of is not warp:
                self._make_maps(warp, content, dst[y0:y1, x0:x1], threads)
            else:
                t0 = time.perf_counter()
                cv2.remap(content, self._map1, self._map2, cv2.INTER_LINEAR, dst=dst[y0:y1, x0:x1],
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                self.timings["upsample_ms"] = 0.0
                self.timings["remap_ms"] = 1000.0 * (time.perf_counter() - t0)
        return dst

    def full_map(self) -> np.ndarray:
        """(H, W, 2) float32 content pixel coordinates of every projector pixel (the last
        update's; made on demand: one ``cv2.resize`` of the padded coarse crop)."""
        warp = self._warp
        if self._full_cache is None or self._full_cache[0] is not warp:
            w, h = self.proj_size
            full = np.full((h, w, 2), OUTSIDE, np.float32)
            x0, x1, y0, y1 = warp.crop if warp is not None else (0, 0, 0, 0)
            if x1 > x0 and y1 > y0:
                if self._aligned:
                    s = self.step
                    sub = warp.sub
                    up = cv2.resize(sub, (sub.shape[1] * s, sub.shape[0] * s), interpolation=cv2.INTER_LINEAR)
                    full[y0:y1, x0:x1] = up[s:s + (y1 - y0), s:s + (x1 - x0)]
                else:
                    full[:] = cv2.remap(warp.sub, self._up_x, self._up_y, cv2.INTER_LINEAR,
                                        borderMode=cv2.BORDER_REPLICATE)
            self._full_cache = (warp, full)
        return self._full_cache[1]


class GeometricWarper(_MapBase):
    """Ray-surface intersection pre-warp (see the module docstring).

    Args:
        cal: the calibration (projector, camera, depth models and transforms).
        area: the :class:`~app.surface.area.ProjectionArea` (plane frame, correction area).
        grid: content pixels over the correction area.
        view: :class:`Orthographic` (default) or :class:`Perspective`.
        step: coarse grid spacing in projector px.
    """

    method = "geometric"

    def __init__(self, cal, area, grid: ContentGrid, view=None, step: int = 8) -> None:
        super().__init__(cal, area, grid, step)
        self.view = view or Orthographic()
        uu, vv = np.meshgrid(self.us, self.vs)
        d_proj = pixel_rays(cal.projector, uu, vv).reshape(-1, 3)
        self.ray_o = self.T_depth_proj[:3, 3].copy()
        self.ray_d = d_proj @ self.T_depth_proj[:3, :3].T

    def depth_roi(self, z_near_mm: float = 250.0, z_far_mm: float = 2000.0, margin_px: int = 16, align: int = 1
                  ) -> tuple[int, int, int, int]:
        """The part of the depth image that any projector ray can cross between
        ``z_near_mm`` and ``z_far_mm`` (depth-frame Z), as ``(x0, y0, x1, y1)``
        (exclusive ends): refining only this crop gives the same warp for every
        surface in that range (the paper, too, works on "the depth array of this
        specific area"). ``align``: the corners are moved outwards to multiples of it
        (within the image), e.g. the refiner's decimation, so the crop's blocks are
        the whole frame's and need no padding."""
        w, h = self.cal.depth.size
        if self.cal.depth.dist is not None and np.any(self.cal.depth.dist != 0):
            return 0, 0, w, h
        ny, nx = len(self.vs), len(self.us)
        d = self.ray_d.reshape(ny, nx, 3)
        border = np.concatenate([d[0], d[-1], d[:, 0], d[:, -1]])
        K = self.cal.depth.K
        us, vs = [], []
        o = self.ray_o
        for Z in np.linspace(z_near_mm, z_far_mm, 8):
            t = (Z - o[2]) / border[:, 2]
            P = o + t[:, None] * border
            us.append(K[0, 0] * P[:, 0] / P[:, 2] + K[0, 1] * P[:, 1] / P[:, 2] + K[0, 2])
            vs.append(K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2])
        u, v = np.concatenate(us), np.concatenate(vs)
        x0 = int(np.clip(np.floor(u.min()) - margin_px, 0, w))
        x1 = int(np.clip(np.ceil(u.max()) + margin_px + 1, 0, w))
        y0 = int(np.clip(np.floor(v.min()) - margin_px, 0, h))
        y1 = int(np.clip(np.ceil(v.max()) + margin_px + 1, 0, h))
        if x1 - x0 < 2 or y1 - y0 < 2:
            return 0, 0, w, h
        a = max(1, int(align))
        x0, y0 = x0 // a * a, y0 // a * a
        x1, y1 = min(-(-x1 // a) * a, w), min(-(-y1 // a) * a, h)
        return x0, y0, x1, y1

    def update(self, surface_mm: np.ndarray, offset: tuple[int, int] = (0, 0)) -> None:
        """Recompute the map for a refined depth frame (h, w) float32 mm, or a crop of
        one whose top-left pixel is ``offset`` (x, y) of the full frame (see
        :meth:`depth_roi`)."""
        t0 = time.perf_counter()
        K = self.cal.depth.K
        if offset != (0, 0):
            K = K.copy()
            K[0, 2] -= offset[0]
            K[1, 2] -= offset[1]
        surf = DepthMapSurface(surface_mm, K, self.cal.depth.dist)
        P = intersect_rays(surf, self.ray_o, self.ray_d)
        Pp = transform(self.T_plane_depth, P)
        self.coarse_plane = Pp.reshape(len(self.vs), len(self.us), 3)
        xy = self.view.to_plane(Pp)
        px = self.grid.plane_to_px(xy)
        self._finish(px)
        self.timings["intersect_ms"] = 1000.0 * (time.perf_counter() - t0)


class PaperWarper(_MapBase):
    """The paper's pre-warp (Omnisurface, sec. 3.3, eq. 2), as we read it.

    The paper: "the proposed system needs to produce an equivalent opposite surface
    D'' of the given depth data D' ... calculated the minimum depth Dmin and maximum
    depth Dmax for each of the depth values greater than zero ...
    D''[i, j] = Dmax - (D[i, j] - Dmin) ... the opposite surface D'' is considered as
    coordinate depth data P_w and generates a 3D point-cloud using the pinhole camera
    model. The 2D view of this point-cloud is our expected pre-warped image P'_i".

    Our reading, step by step:

    * ``D`` is the refined depth frame (Z along the depth camera's axis), restricted to
      the projection area (sec. 4.3: "used the depth array of this specific area"):
      depth pixels whose ray meets the reference plane inside the correction area.
      ``Dmin``, ``Dmax`` are taken over those pixels with ``D > 0``.
    * Each such depth pixel carries the content pixel the original image puts there:
      the paper fits the image to the correction area as the depth camera sees it; we
      use the metric equivalent, the content at the point where the pixel's ray meets
      the reference plane (on a flat surface facing the camera both are the same).
    * "Coordinate depth": the pixel is back-projected through the depth camera's
      pinhole model at depth ``D''`` instead of ``D``, giving the opposite point cloud.
    * "The 2D view of this point-cloud": the cloud is projected into the projector
      with its pinhole model (eq. 1: K [R|t], here the calibration's projector
      intrinsics, distortion and pose), so each projector pixel shows the content
      carried by the cloud point that lands on it. We resample that scattered map
      onto the coarse projector grid by linear interpolation over a Delaunay
      triangulation (instead of splatting points), then use the same upsampling and
      single remap as the geometric method.

    On a surface perpendicular to the camera's axis ``D'' = D`` and this is exact;
    where depth varies (relief, or a plane seen at an angle, since ``D`` is measured
    along the camera axis and not the normal) it is an approximation: see
    ``docs/accuracy.md`` for what it costs.
    """

    method = "paper"

    def __init__(self, cal, area, grid: ContentGrid, step: int = 8, subsample: int = 2) -> None:
        super().__init__(cal, area, grid, step)
        self.subsample = int(subsample)
        w, h = cal.depth.size
        uu, vv = np.meshgrid(np.arange(0, w, self.subsample, dtype=np.float64),
                             np.arange(0, h, self.subsample, dtype=np.float64))
        self._pix = (vv.astype(int), uu.astype(int))
        rays = pixel_rays(cal.depth, uu, vv).reshape(-1, 3)          # (x, y, 1), depth frame
        # where each depth ray meets the reference plane (plane frame z = 0)
        T = self.T_plane_depth
        o = T[:3, 3]
        d = rays @ T[:3, :3].T
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -o[2] / d[:, 2]
        xy = o[:2] + s[:, None] * d[:, :2]
        W, H = area.size_mm
        self._inside = (s > 0) & (xy[:, 0] >= 0) & (xy[:, 0] <= W) & (xy[:, 1] >= 0) & (xy[:, 1] <= H)
        self._rays = rays[self._inside]
        self._content_px = grid.plane_to_px(xy[self._inside])
        self._T_proj_depth = cal.T_proj_color @ cal.T_color_depth
        uu, vv = np.meshgrid(self.us, self.vs)
        self._query = np.stack([uu.ravel(), vv.ravel()], axis=1)
        self.d_min = self.d_max = float("nan")

    def depth_roi(self, *args, **kwargs) -> tuple[int, int, int, int]:
        w, h = self.cal.depth.size
        return 0, 0, w, h

    def update(self, surface_mm: np.ndarray, offset: tuple[int, int] = (0, 0)) -> None:
        from scipy.interpolate import LinearNDInterpolator

        t0 = time.perf_counter()
        if offset != (0, 0) or surface_mm.shape != (self.cal.depth.size[1], self.cal.depth.size[0]):
            full = np.zeros((self.cal.depth.size[1], self.cal.depth.size[0]), np.float32)
            h, w = surface_mm.shape
            full[offset[1]:offset[1] + h, offset[0]:offset[0] + w] = surface_mm
            surface_mm = full
        D = np.asarray(surface_mm, np.float64)[self._pix].reshape(-1)[self._inside]
        ok = D > 0
        if ok.sum() < 3:
            self._finish(np.full((self._query.shape[0], 2), np.nan))
            self.timings["intersect_ms"] = 1000.0 * (time.perf_counter() - t0)
            return
        self.d_min, self.d_max = float(D[ok].min()), float(D[ok].max())
        D2 = self.d_max - (D[ok] - self.d_min)                      # eq. 2
        P = self._rays[ok] * D2[:, None]                              # coordinate depth -> point cloud
        u, v = project(self.cal.projector, transform(self._T_proj_depth, P))
        good = np.isfinite(u) & np.isfinite(v)
        pts = np.stack([u[good], v[good]], axis=1)
        interp = LinearNDInterpolator(pts, self._content_px[ok][good], fill_value=np.nan)
        px = interp(self._query)
        self._finish(px)
        self.timings["intersect_ms"] = 1000.0 * (time.perf_counter() - t0)


def make_warper(cal, area, grid: ContentGrid, method: str = "geometric", view=None, step: int = 8):
    if method == "geometric":
        return GeometricWarper(cal, area, grid, view=view, step=step)
    if method == "paper":
        if view is not None and not isinstance(view, Orthographic):
            raise ValueError("the paper's method has no viewing model (it is orthographic by construction)")
        return PaperWarper(cal, area, grid, step=step)
    raise ValueError(f"unknown warp method {method!r} (geometric or paper)")


def pick_step(size: tuple[int, int], target: int = 8) -> int:
    """A coarse-grid step near ``target`` that divides both sides (for the aligned resize)."""
    w, h = size
    for s in sorted(range(2, 4 * target + 1), key=lambda s: abs(s - target)):
        if w % s == 0 and h % s == 0:
            return s
    return target



