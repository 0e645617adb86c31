"""The virtual rig: a scene (surface + optional board) and the simulated D435 and
projector, with ground truth.

``VirtualRig.camera`` is a :class:`~app.devices.base.FrameSource` and
``VirtualRig.projector`` a :class:`~app.devices.base.ProjectorOutput`: what is
shown on the projector appears in the camera's next colour frame (after
``projector_latency_frames``). ``VirtualRig.truth`` answers ground-truth
questions. See ``docs/virtual-rig.md`` for the models.

Geometry that does not change from frame to frame (ray hits, normals, albedo,
projector coordinates of every colour sub-sample, shading factors, exact
depth) is computed once per scene state and cached; a frame then costs one
resample of the projector image plus noise.
"""

from __future__ import annotations

import functools
from collections import deque
from dataclasses import dataclass, replace

import cv2
import numpy as np

from app.devices.base import DeviceIdentity, FrameSet, check_projector_frame
from app.sim.board import SimBoard
from app.sim.config import RigConfig
from app.sim.geometry import apply_T, invert_T, make_T, rot_axis_angle, rot_xyz_deg
from app.sim.optics import pad_linear, upsample_bilinear
from app.sim.raycast import cast_surface, segment_blocked
from app.sim.realism import (COLOR_APERTURE_MM, LAG_RANGE_MS, PROJECTOR_F_NUMBER, PROJECTOR_FOCAL_MM, apply_device,
                             blur_sigma_px, draw_device, jitter_pose, radial_falloff)
from app.sim.surfaces import Surface, builtin, load_surface
from calibration.boards import BoardSpec

ROWS_PER_CHUNK = 96
# second difference of t (mm) above which a pixel's sub-samples are cast exactly
ROUGH_D2_MM = 0.04  # sub-sample rows processed at once when building colour geometry


@dataclass
class _Hits:
    """First hits of a bundle of rays (flattened)."""

    t: np.ndarray        # distance along the ray, inf = miss
    kind: np.ndarray     # 0 none, 1 surface, 2 board
    P: np.ndarray        # world points (N, 3), NaN on miss
    n: np.ndarray        # unit normals (N, 3) facing the ray origin side
    bx: np.ndarray       # board-frame x of board hits (mm)
    by: np.ndarray


class VirtualRig:
    """Scene + devices + ground truth. Deterministic from ``config.seed``."""

    def __init__(self, surface: Surface | str = "plane", config: RigConfig | None = None,
                 board: SimBoard | None = None) -> None:
        # the true devices: the configuration with the device's own errors (app/sim/realism.py)
        self.config = apply_device(config or RigConfig())
        self._sources = self.config.sources
        self._device = draw_device(self.config.device_seed)
        # frame-to-frame randomness of the realism sources, apart from the sensor noise's generator
        self._lag_rng = np.random.default_rng([self.config.seed, 0x1A6])
        self._jitter_rng = np.random.default_rng([self.config.seed, 0x717])
        self._jitter: tuple[int, np.ndarray] | None = None   # (frame, the held board's pose in it)
        self._last_visible = -1                               # shown images become visible in order
        self.surface = builtin(surface) if isinstance(surface, str) else surface
        self.board = board
        self._rng = np.random.default_rng(self.config.seed)
        self._frame = 0
        self._exposure = self.config.lighting.exposure
        self._auto_exposure = self.config.lighting.auto_exposure
        w, h = self.config.projector.size
        # (first frame it is visible in, image), oldest first
        self._shown: deque[tuple[int, np.ndarray]] = deque([(-1, np.zeros((h, w), np.uint8))])
        self._color_rays_world: np.ndarray | None = None   # sub-sample rays, cached per rig
        self._color_center_t: np.ndarray | None = None     # surface t at pixel centres
        self._color_geom = None                             # per scene state
        self._depth_geom = None
        self._noise_bank: np.ndarray | None = None
        self._color_base_geom: dict | None = None               # colour geometry without the board
        self._depth_surface_cache: dict | None = None           # depth rays' surface hits and shadows
        self.camera = VirtualCamera(self)
        self.projector = VirtualProjector(self)
        self.truth = GroundTruth(self)
        #: scripted intruders (app/sim/intruders.py) cast with the surface; empty: none (no cost)
        self.intruders: list = []
        self._intruder_t0 = 0
        self._proj_surface_t: np.ndarray | None = None     # surface t per projector pixel (NaN: not yet)

    # --- scene --------------------------------------------------------------------------
    def set_board(self, board: SimBoard | None) -> None:
        """Place (or remove) the calibration board; the next frames show it."""
        self.board = board
        self._color_geom = None
        self._depth_geom = None

    def place_board(self, spec: str | BoardSpec, T_world_board: np.ndarray) -> SimBoard:
        """Hold the board ``spec`` at ``T_world_board`` (this set-up's print of it: its
        print scale and bow where those sources are on)."""
        spec = BoardSpec.parse(spec) if isinstance(spec, str) else spec
        dev, src = self._device, self._sources
        board = SimBoard(spec, np.asarray(T_world_board, dtype=np.float64),
                         print_scale=dev.board_scale if "board_print" in src else (1.0, 1.0),
                         bow_mm=dev.board_bow_mm if "board_bow" in src else 0.0)
        self.set_board(board)
        return board

    # --- intruders (app/sim/intruders.py) ----------------------------------------------
    def set_intruders(self, intruders) -> None:
        """Put scripted intruders into the scene (an empty list: none); their script's time 0
        is the next frame rendered."""
        self.intruders = list(intruders or [])
        self._intruder_t0 = self._frame

    # --- the referee's knock (app/bench/bump.py) ------------------------------------------
    def bump_projector(self, T_delta: np.ndarray) -> None:
        """Move the projector by ``T_delta`` (4x4 rigid, in the projector's own frame:
        ``T_world_proj`` becomes ``T_world_proj @ T_delta``), as a knock would, from the
        next frame rendered on. The referee's handle: code under test sees the move only
        through the frames."""
        T = np.asarray(T_delta, dtype=np.float64)
        self.config = replace(self.config, T_world_proj=self.config.T_world_proj @ T)
        # every cache that depends on where the projector is
        self._proj_rays = None
        self._proj_surface_t = None
        self._color_center_t = None
        self._color_base_geom = None
        self._color_geom = None
        self._depth_geom = None

    def skip_frames(self, n: int) -> None:
        """Let ``n`` frame times pass without rendering them (a bench that needs only some
        frames keeps the rig's clock, and so its projector lag, in simulated time)."""
        self._frame += max(0, int(n))

    def intruder_time(self, frame: int | None = None) -> float:
        """Seconds of the intruders' script at ``frame`` (default: the frame rendered next)."""
        return ((self._frame if frame is None else frame) - self._intruder_t0) / float(self.config.fps)

    def projector_rays_world(self) -> np.ndarray:
        """(h, w, 3) float32 unit world rays of every projector pixel (cached per rig)."""
        if getattr(self, "_proj_rays", None) is None:
            cfg = self.config
            w, h = cfg.projector.size
            uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
            self._proj_rays = (cfg.projector.rays(uu, vv) @ cfg.T_world_proj[:3, :3].T).astype(np.float32)
        return self._proj_rays

    def projector_surface_t(self, u: np.ndarray, v: np.ndarray, d_world: np.ndarray) -> np.ndarray:
        """Distance to the surface (inf: a miss) along projector pixels (u, v) (integers) whose
        world rays are ``d_world``, cached per pixel."""
        w, h = self.config.projector.size
        if self._proj_surface_t is None:
            self._proj_surface_t = np.full((h, w), np.nan, np.float32)
        iu, iv = np.asarray(u).astype(np.intp), np.asarray(v).astype(np.intp)
        t = self._proj_surface_t[iv, iu]
        miss = np.isnan(t)
        if np.any(miss):
            o = np.broadcast_to(self.config.T_world_proj[:3, 3], (int(miss.sum()), 3))
            t_new = cast_surface(self.surface, o, d_world[miss])
            self._proj_surface_t[iv[miss], iu[miss]] = t_new
            t = t.copy()
            t[miss] = t_new
        return t

    def _intruders_depth(self, z: np.ndarray, valid: np.ndarray) -> None:
        """Cast the intruders into this depth frame (in place): their Z with the sensor's
        noise (no depth for a dark one), and no depth where they shadow the surface from
        the second imager or the emitter."""
        from app.sim.intruders import bound_rect, cast_all

        its, t_s = self.intruders, self.intruder_time()
        cfg = self.config
        T = cfg.T_world_depth
        bounds = [b for it in its for b in it.bounds(t_s)]
        rect = bound_rect(bounds, T, cfg.depth)
        if rect is None:
            return
        w, h = cfg.depth.size
        pad = int(np.ceil(max(cfg.baseline_mm, cfg.emitter_x_mm) * cfg.depth.K[0, 0] / 250.0))
        x0, y0, x1, y1 = max(0, rect[0] - pad), rect[1], min(w, rect[2] + pad), rect[3]
        surf = self._depth_surface()
        idx = (np.arange(y0, y1)[:, None] * w + np.arange(x0, x1)[None, :]).ravel()
        d = surf["d"][idx]
        o = T[:3, 3]
        t_i, which = cast_all(its, o, d, t_s)
        t_surf = surf["t"][idx]
        front = np.isfinite(t_i) & (t_i < t_surf)
        zs, vs = z[y0:y1, x0:x1].reshape(-1), valid[y0:y1, x0:x1].reshape(-1)
        if np.any(front):
            zi = (t_i[front] * (d[front] @ T[:3, 2])).astype(np.float32)
            nz = cfg.depth_noise
            if nz.enabled:
                sigma = zi * zi * np.float32(nz.subpixel / (cfg.depth.K[0, 0] * cfg.baseline_mm))
                zi = zi + sigma * self._rng.standard_normal(zi.shape, dtype=np.float32)
            dark = np.array([it.dark for it in its])[which[front]]
            zs[front] = zi
            vs[front] = ~dark
        # the intruders' shadows on the surface, towards the second imager and the emitter
        behind = np.nonzero(~front & np.isfinite(t_surf) & vs)[0]
        if behind.size:
            P = surf["P"][idx[behind]]
            for x_mm in (cfg.baseline_mm, cfg.emitter_x_mm):
                c = apply_T(T, np.array([x_mm, 0.0, 0.0]))
                to_c = c[None, :] - P
                dist = np.linalg.norm(to_c, axis=1)
                t_b, _ = cast_all(its, P + 0.5 * to_c / dist[:, None], to_c / dist[:, None], t_s)
                vs[behind[t_b < dist]] = False
        z[y0:y1, x0:x1] = zs.reshape(y1 - y0, x1 - x0)
        valid[y0:y1, x0:x1] = vs.reshape(y1 - y0, x1 - x0)

    def _intruders_color(self, img: np.ndarray) -> None:
        """Paint the intruders into a colour frame (in place): a flat colour under the ambient
        light (the projector's light on them is not rendered)."""
        from app.sim.intruders import bound_rect, cast_all

        its, t_s = self.intruders, self.intruder_time()
        cfg = self.config
        T = cfg.T_world_color
        rect = bound_rect([b for it in its for b in it.bounds(t_s)], T, cfg.color)
        if rect is None:
            return
        x0, y0, x1, y1 = rect
        uu, vv = np.meshgrid(np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
        d = cfg.color.rays(uu, vv).reshape(-1, 3) @ T[:3, :3].T
        t_i, which = cast_all(its, T[:3, 3], d, t_s)
        hit = np.isfinite(t_i)
        if not np.any(hit):
            return
        col = np.array([it.color_bgr for it in its], np.float32)[which[hit]]
        level = np.clip(col * np.float32(self._exposure * 0.5), 0, 1) ** (1.0 / cfg.lighting.camera_gamma)
        sub = img[y0:y1, x0:x1].reshape(-1, 3)
        sub[hit] = (255.0 * level + 0.5).astype(np.uint8)
        img[y0:y1, x0:x1] = sub.reshape(y1 - y0, x1 - x0, 3)

    # --- ray casting against the whole scene ------------------------------------------
    def _cast(self, o: np.ndarray, d: np.ndarray, t_surface: np.ndarray | None = None) -> _Hits:
        """First hits of rays (o: (3,) or (N,3); d: (N,3) unit) against surface and board."""
        d = d.reshape(-1, 3)
        n_rays = d.shape[0]
        o_full = np.broadcast_to(np.asarray(o, dtype=np.float64).reshape(-1, 3), (n_rays, 3))
        t_s = cast_surface(self.surface, o_full, d) if t_surface is None else t_surface
        t = t_s.copy()
        kind = np.where(np.isfinite(t_s), 1, 0).astype(np.uint8)
        bx = by = np.zeros(n_rays)
        if self.board is not None:
            t_b, bx, by = self.board.cast(o_full, d)
            on_board = t_b < t_s
            t = np.where(on_board, t_b, t)
            kind[on_board] = 2
        P = o_full + t[:, None] * d
        P[kind == 0] = np.nan
        n = np.zeros_like(P)
        s = kind == 1
        if np.any(s):
            n[s] = self.surface.normal(P[s, 0], P[s, 1])
        b = kind == 2
        if np.any(b):
            nb = self.board.T_world_board[:3, 2]
            sign = np.where(d[b] @ nb > 0, -1.0, 1.0)
            n[b] = sign[:, None] * nb[None, :]
        return _Hits(t, kind, P, n, bx, by)

    def _board_blocks(self, P: np.ndarray, target: np.ndarray) -> np.ndarray:
        """True where the board lies between points ``P`` and ``target``."""
        v = target[None, :] - P
        dist = np.linalg.norm(v, axis=1)
        t_b = self.board.cast(P, v / dist[:, None])[0]
        return t_b < dist

    # --- colour geometry (cached per scene state) ---------------------------------------
    def _color_rays(self) -> np.ndarray:
        if self._color_rays_world is None:
            R = self.config.T_world_color[:3, :3].astype(np.float32)
            self._color_rays_world = self.config.color.rays_grid(self.config.supersample) @ R.T
        return self._color_rays_world

    def surface_color(self) -> tuple[np.ndarray, np.ndarray]:
        """Surface-only geometry of every colour sub-sample ray (cached per rig):
        the hit distance ``t`` and whether the hit is in the surface's own shadow
        from the projector.

        Both are computed exactly at pixel centres. Sub-samples interpolate ``t``
        bilinearly where the pixel's 3x3 neighbourhood is smooth (second
        difference below ``ROUGH_D2_MM``, so the error is below 0.005 mm) and take
        the pixel's shadow flag where the neighbourhood agrees; everywhere else
        (edges, misses, shadow borders) they are cast exactly."""
        if self._color_center_t is not None:
            return self._color_center_t
        cam = self.config.color
        s = self.config.supersample
        w, h = cam.size
        o = self.config.T_world_color[:3, 3]
        c_proj = self.config.T_world_proj[:3, 3]
        R = self.config.T_world_color[:3, :3]
        uc, vc = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        dc = (cam.rays(uc, vc) @ R.T).reshape(-1, 3)
        tc = cast_surface(self.surface, o, dc)
        hit = np.isfinite(tc)
        shadow_c = np.zeros(tc.size, dtype=bool)
        shadow_c[hit] = segment_blocked(self.surface, o + tc[hit, None] * dc[hit], c_proj)
        tc, hit, shadow_c = tc.reshape(h, w), hit.reshape(h, w), shadow_c.reshape(h, w)
        if s == 1:
            self._color_center_t = (tc.reshape(-1), shadow_c.reshape(-1))
            return self._color_center_t
        rays = self._color_rays()
        # smoothness test over each pixel's 3x3 neighbourhood
        tp = np.pad(tc, 1, mode="edge")
        finite = np.isfinite(tp)
        tz = np.where(finite, tp, 0.0)
        d2x = np.abs(tz[1:-1, :-2] - 2 * tz[1:-1, 1:-1] + tz[1:-1, 2:])
        d2y = np.abs(tz[:-2, 1:-1] - 2 * tz[1:-1, 1:-1] + tz[2:, 1:-1])
        rough = (d2x > ROUGH_D2_MM) | (d2y > ROUGH_D2_MM) | ~finite[1:-1, 1:-1]
        rough |= ~(finite[:-2, 1:-1] & finite[2:, 1:-1] & finite[1:-1, :-2] & finite[1:-1, 2:])
        kernel = np.ones((3, 3), np.uint8)
        rough = cv2.dilate(rough.astype(np.uint8), kernel) > 0
        sh8 = shadow_c.astype(np.uint8)
        shadow_edge = (cv2.dilate(sh8, kernel) != cv2.erode(sh8, kernel)) | rough
        t_sub = upsample_bilinear(pad_linear(np.where(hit, tc, 0.0)), s)
        rough_sub = np.repeat(np.repeat(rough, s, axis=0), s, axis=1)
        t_sub[rough_sub] = cast_surface(self.surface, o, rays[rough_sub].astype(np.float64))
        shadow_sub = np.repeat(np.repeat(shadow_c, s, axis=0), s, axis=1)
        exact = np.repeat(np.repeat(shadow_edge, s, axis=0), s, axis=1) & np.isfinite(t_sub)
        P = o + t_sub[exact][:, None] * rays[exact].astype(np.float64)
        shadow_sub[exact] = segment_blocked(self.surface, P, c_proj)
        self._color_center_t = (t_sub.reshape(-1), shadow_sub.reshape(-1))
        return self._color_center_t

    def _board_rect_sub(self) -> tuple[int, int, int, int] | None:
        """Sub-sample rectangle (r0, r1, c0, c1) of the colour image that the board can
        change: where the camera sees it, and where its shadow from the projector can
        fall on the surface (between the surface's lowest and highest heights). None
        if that cannot be bounded (a point behind the camera)."""
        cfg = self.config
        b = self.board
        outline = np.array([[x, y, 0.0] for x in b.xlim for y in b.ylim])
        ow = apply_T(b.T_world_board, outline)
        c = cfg.T_world_proj[:3, 3]
        pts = [ow]
        for z in self.surface.z_range:
            d = ow - c
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (z - c[2]) / d[:, 2]
            if np.any(~np.isfinite(t)) or np.any(t <= 0):
                return None
            pts.append(c + t[:, None] * d)
        P = np.vstack(pts)
        u, v, front = cfg.color.project(apply_T(invert_T(cfg.T_world_color), P))
        if not front.all():
            return None
        s = cfg.supersample
        w, h = cfg.color.size
        m = 3  # px: lens blur, interpolation
        c0, c1 = int(np.clip(np.floor(u.min()) - m, 0, w)), int(np.clip(np.ceil(u.max()) + m + 1, 0, w))
        r0, r1 = int(np.clip(np.floor(v.min()) - m, 0, h)), int(np.clip(np.ceil(v.max()) + m + 1, 0, h))
        return r0 * s, r1 * s, c0 * s, c1 * s

    def _color_base(self) -> dict:
        """Colour geometry of the scene without the board (cached per rig)."""
        if getattr(self, "_color_base_geom", None) is None:
            board, self.board = self.board, None
            try:
                hs, ws = self._color_rays().shape[:2]
                base = {"map_u": np.full((hs, ws), -1e5, np.float32), "map_v": np.full((hs, ws), -1e5, np.float32),
                        "gain": np.zeros((3, hs, ws), np.float32), "albedo": np.zeros((hs, ws, 3), np.float32),
                        "kind": np.zeros((hs, ws), np.uint8)}
                if "camera_defocus" in self._sources:
                    base["zc"] = np.zeros((hs, ws), np.float32)   # camera-frame depth of each hit
                self._fill_color_geometry(base, (0, hs, 0, ws))
                self._color_base_geom = base
            finally:
                self.board = board
        return self._color_base_geom

    def _fill_color_geometry(self, g: dict, rect: tuple[int, int, int, int]) -> None:
        """Compute the colour geometry of the current scene inside a sub-sample rectangle."""
        cfg = self.config
        proj, light = cfg.projector, cfg.lighting
        R0, R1, C0, C1 = rect
        cw = C1 - C0
        o = cfg.T_world_color[:3, 3]
        hs, ws = self._color_rays().shape[:2]
        rays = self._color_rays()
        t_surf, shadow_surf = self.surface_color()
        t_surf, shadow_surf = t_surf.reshape(hs, ws), shadow_surf.reshape(hs, ws)
        T_proj_world = invert_T(cfg.T_world_proj)
        c_proj = cfg.T_world_proj[:3, 3]
        pw, ph = proj.size
        rows = max(1, ROWS_PER_CHUNK * ws // max(cw, 1))
        for r0 in range(R0, R1, rows):
            r1 = min(R1, r0 + rows)
            d = rays[r0:r1, C0:C1].reshape(-1, 3).astype(np.float64)
            hits = self._cast(o, d, t_surface=t_surf[r0:r1, C0:C1].reshape(-1))
            kind, P, n = hits.kind, hits.P, hits.n
            alb = np.zeros((kind.size, 3), np.float32)
            s_m = kind == 1
            if np.any(s_m):
                alb[s_m] = self.surface.albedo(P[s_m, 0], P[s_m, 1])
            b_m = kind == 2
            if np.any(b_m):
                tu, tv = self.board.texture_coords(hits.bx[b_m], hits.by[b_m])
                alb[b_m] = _sample(self.board.texture, tu, tv)[:, None]
            hit = kind > 0
            # projector: coordinates, irradiance factor, visibility
            Pp = apply_T(T_proj_world, np.where(hit[:, None], P, 0.0))
            u, v, front = proj.project(Pp)
            to_p = c_proj[None, :] - P
            dist_p = np.linalg.norm(to_p, axis=1)
            cos_i = np.einsum("ij,ij->i", n, to_p) / np.where(hit, dist_p, 1.0)
            in_img = front & (u > -1.5) & (u < pw + 0.5) & (v > -1.5) & (v < ph + 0.5)
            lit = hit & in_img & (cos_i > 0)
            with np.errstate(invalid="ignore", divide="ignore"):
                # uniform flux per projector pixel: E = E0 * z0^2 * cos_i / (z_proj * distance)
                factor = light.ref_distance_mm ** 2 * cos_i / (Pp[:, 2] * dist_p)
            if "projector_falloff" in self._sources:
                factor = factor * self._projector_falloff(u, v)
            # the surface's own shadows (cached) and the board's shadow on the surface
            lit &= ~((kind == 1) & shadow_surf[r0:r1, C0:C1].reshape(-1))
            if self.board is not None:
                idx = np.nonzero(lit & (kind == 1))[0]
                lit[idx[self._board_blocks(P[idx], c_proj)]] = False
            factor = np.where(lit, factor, 0.0).astype(np.float32)
            shape = (r1 - r0, cw)
            g["map_u"][r0:r1, C0:C1] = np.where(lit, u, -1e5).reshape(shape)
            g["map_v"][r0:r1, C0:C1] = np.where(lit, v, -1e5).reshape(shape)
            g["gain"][:, r0:r1, C0:C1] = (alb * factor[:, None]).T.reshape((3,) + shape)
            g["albedo"][r0:r1, C0:C1] = alb.reshape(shape + (3,))
            g["kind"][r0:r1, C0:C1] = kind.reshape(shape)
            if "zc" in g:
                zc = (np.where(hit[:, None], P, o) - o) @ cfg.T_world_color[:3, 2]
                g["zc"][r0:r1, C0:C1] = zc.reshape(shape)

    def _apply_board(self, g: dict, rect: tuple[int, int, int, int]) -> None:
        """Change board-free colour geometry ``g`` for the board, inside ``rect``: where a
        sub-sample ray hits the board first, it sees the board (fully recomputed);
        where the board hides its surface point from the projector, the point is in
        shadow; every other sub-sample is unchanged."""
        cfg = self.config
        proj, light = cfg.projector, cfg.lighting
        R0, R1, C0, C1 = rect
        o = cfg.T_world_color[:3, 3]
        hs, ws = self._color_rays().shape[:2]
        rays = self._color_rays()
        t_surf = self.surface_color()[0].reshape(hs, ws)
        b = self.board
        T_proj_world = invert_T(cfg.T_world_proj)
        c_proj = cfg.T_world_proj[:3, 3]
        pw, ph = proj.size
        nb = b.T_world_board[:3, 2]
        for r0 in range(R0, R1, ROWS_PER_CHUNK):
            r1 = min(R1, r0 + ROWS_PER_CHUNK)
            d = rays[r0:r1, C0:C1].reshape(-1, 3).astype(np.float64)
            ts = t_surf[r0:r1, C0:C1].reshape(-1)
            tb, bx, by = b.cast(np.broadcast_to(o, d.shape), d)
            on_board = tb < ts
            on_surf = np.isfinite(ts) & ~on_board
            shade = np.zeros(ts.size, bool)
            if np.any(on_surf):
                P = o + ts[on_surf, None] * d[on_surf]
                shade[np.nonzero(on_surf)[0][self._board_blocks(P, c_proj)]] = True
            sub = (slice(r0, r1), slice(C0, C1))
            mu, mv, kind = g["map_u"][sub].reshape(-1), g["map_v"][sub].reshape(-1), g["kind"][sub].reshape(-1)
            gain = g["gain"][(slice(None),) + sub].reshape(3, -1)
            alb_all = g["albedo"][sub].reshape(-1, 3)
            mu[shade], mv[shade], gain[:, shade] = -1e5, -1e5, 0.0
            idx = np.nonzero(on_board)[0]
            if idx.size:
                P = o + tb[idx, None] * d[idx]
                n = np.where((d[idx] @ nb > 0)[:, None], -nb, nb)
                tu, tv = b.texture_coords(bx[idx], by[idx])
                alb = _sample(b.texture, tu, tv)
                Pp = apply_T(T_proj_world, P)
                u, v, front = proj.project(Pp)
                to_p = c_proj[None, :] - P
                dist_p = np.linalg.norm(to_p, axis=1)
                cos_i = np.einsum("ij,ij->i", n, to_p) / dist_p
                lit = front & (u > -1.5) & (u < pw + 0.5) & (v > -1.5) & (v < ph + 0.5) & (cos_i > 0)
                with np.errstate(invalid="ignore", divide="ignore"):
                    factor = np.where(lit, light.ref_distance_mm ** 2 * cos_i / (Pp[:, 2] * dist_p), 0.0)
                if "projector_falloff" in self._sources:
                    factor = factor * self._projector_falloff(u, v)
                if "zc" in g:
                    zc = g["zc"][sub].reshape(-1)
                    zc[idx] = (P - o) @ cfg.T_world_color[:3, 2]
                    g["zc"][sub] = zc.reshape(r1 - r0, C1 - C0)
                if "board_jitter" in self._sources:   # where each board sub-sample is in the print
                    for key, val in (("tu", tu), ("tv", tv)):
                        if key not in g:
                            g[key] = np.zeros(g["kind"].shape, np.float32)
                        a = g[key][sub].reshape(-1)
                        a[idx] = val
                        g[key][sub] = a.reshape(r1 - r0, C1 - C0)
                mu[idx] = np.where(lit, u, -1e5)
                mv[idx] = np.where(lit, v, -1e5)
                gain[:, idx] = (alb * factor)[None, :]
                alb_all[idx] = alb[:, None]
                kind[idx] = 2
            g["map_u"][sub] = mu.reshape(r1 - r0, C1 - C0)
            g["map_v"][sub] = mv.reshape(r1 - r0, C1 - C0)
            g["kind"][sub] = kind.reshape(r1 - r0, C1 - C0)
            g["gain"][(slice(None),) + sub] = gain.reshape(3, r1 - r0, C1 - C0)
            g["albedo"][sub] = alb_all.reshape(r1 - r0, C1 - C0, 3)

    def build_color_geometry(self):
        cfg = self.config
        light = cfg.lighting
        s = cfg.supersample
        w, h = cfg.color.size
        hs, ws = h * s, w * s
        base = self._color_base()
        if self.board is None:
            g = base
        else:
            # the board changes only a part of the image: recompute that part
            rect = self._board_rect_sub() or (0, hs, 0, ws)
            g = {k: v.copy() for k, v in base.items()}
            self._apply_board(g, rect)
        map_u, map_v, gain, albedo_img, kind_img = g["map_u"], g["map_v"], g["gain"], g["albedo"], g["kind"]
        zc_sub = g.get("zc")
        g_tu, g_tv = g.get("tu"), g.get("tv")
        ambient = cv2.resize(self._lens(albedo_img), (w, h), interpolation=cv2.INTER_AREA) * light.ambient
        src = self._sources
        if "ambient" in src:
            ambient *= self._ambient_gradient()[..., None]
        if "vignetting" in src:
            ambient *= self._vignetting(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))[..., None]
        # per frame, only the part of the image the projector can light is resampled
        lit_any = gain.max(axis=0) > 0
        margin = 2 * max(1, round(2 * light.lens_blur_px * s)) + s
        if lit_any.any():
            rows, cols = np.nonzero(lit_any.any(axis=1))[0], np.nonzero(lit_any.any(axis=0))[0]
            r0, r1 = max(0, (rows[0] - margin) // s * s), min(hs, -(-(rows[-1] + 1 + margin) // s) * s)
            c0, c1 = max(0, (cols[0] - margin) // s * s), min(ws, -(-(cols[-1] + 1 + margin) // s) * s)
        else:
            r0 = r1 = c0 = c1 = 0
        m1, m2 = cv2.convertMaps(np.ascontiguousarray(map_u[r0:r1, c0:c1]), np.ascontiguousarray(map_v[r0:r1, c0:c1]),
                                 cv2.CV_16SC2) if r1 > r0 else (None, None)
        g = np.ascontiguousarray(gain[:, r0:r1, c0:c1])
        if "vignetting" in src and r1 > r0:
            def px(a0, a1):  # sub-sample index -> pixel coordinate
                return (np.arange(a0, a1, dtype=np.float64) + 0.5) / s - 0.5
            g = g * self._vignetting(px(c0, c1), px(r0, r1))[None]
        # a scene of one tint (every albedo a multiple of one colour) needs one plane for grey images
        tint = None
        if g.size and np.all((g[0] > 0) == (g[1] > 0)) and np.all((g[0] > 0) == (g[2] > 0)):
            on = g[0] > 0
            k = np.array([1.0] + [float(np.median(g[c][on] / g[0][on])) if on.any() else 1.0 for c in (1, 2)])
            if all(np.allclose(g[c], k[c] * g[0], rtol=1e-5, atol=1e-9) for c in (1, 2)):
                tint = k.astype(np.float32)
        self._color_geom = {"map1": m1, "map2": m2, "gain": g, "crop": (r0, r1, c0, c1),
                            "ambient": ambient.astype(np.float32), "kind": kind_img, "tint": tint}
        geom = self._color_geom
        if "camera_defocus" in src:
            geom["cam_levels"] = self._camera_defocus_levels(zc_sub, kind_img)
            geom["ambient"] = self._apply_levels(geom["ambient"], geom["cam_levels"])
        if "projector_defocus" in src:
            geom["proj_levels"] = self._projector_defocus_levels()
        if self.board is not None and "board_jitter" in src:
            geom["jitter"] = self._color_jitter_setup(geom, map_u, map_v, kind_img, albedo_img, (g_tu, g_tv))
        return geom

    # --- realism: the device's own errors (app/sim/realism.py) -----------------------------
    def _projector_falloff(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Relative illumination of projector pixels (u, v): 1 on the lens axis, the device's
        ``projector_falloff_corner`` at the image point farthest from it."""
        proj = self.config.projector
        K = proj.K
        w, h = proj.size
        cu, cv_ = (np.array([-0.5, w - 0.5]) - K[0, 2]) / K[0, 0], (np.array([-0.5, h - 0.5]) - K[1, 2]) / K[1, 1]
        r2c = float(np.max(cu[:, None] ** 2 + cv_[None, :] ** 2))
        r2 = ((u - K[0, 2]) / K[0, 0]) ** 2 + ((v - K[1, 2]) / K[1, 1]) ** 2
        return radial_falloff(r2, self._device.projector_falloff_corner, r2c)

    def _vignetting(self, us: np.ndarray, vs: np.ndarray) -> np.ndarray:
        """(len(vs), len(us)) relative illumination of the colour camera at pixel columns
        ``us`` and rows ``vs``: the device's ``vignetting_corner`` at the image corners."""
        cam = self.config.color
        K = cam.K
        w, h = cam.size
        cu, cv_ = (np.array([-0.5, w - 0.5]) - K[0, 2]) / K[0, 0], (np.array([-0.5, h - 0.5]) - K[1, 2]) / K[1, 1]
        r2c = float(np.max(cu[:, None] ** 2 + cv_[None, :] ** 2))
        x2 = (((us - K[0, 2]) / K[0, 0]) ** 2).astype(np.float32)
        y2 = (((vs - K[1, 2]) / K[1, 1]) ** 2).astype(np.float32)
        return radial_falloff(x2[None, :] + y2[:, None], self._device.vignetting_corner, r2c)

    def _ambient_gradient(self) -> np.ndarray:
        """(h, w) uneven room light: 1 + g (x cos a + y sin a), x and y in image half-widths."""
        w, h = self.config.color.size
        dev = self._device
        a = np.radians(dev.ambient_direction_deg)
        x = (np.arange(w) - (w - 1) / 2) / (w / 2)
        y = (np.arange(h) - (h - 1) / 2) / (w / 2)
        return (1.0 + dev.ambient_gradient * (np.cos(a) * x[None, :] + np.sin(a) * y[:, None])).astype(np.float32)

    @staticmethod
    def _levels(sigma: np.ndarray, step: float) -> dict:
        """A spatially varying Gaussian blur of per-pixel ``sigma`` as a blend of a few blur
        levels ``step`` apart: each pixel mixes its two neighbouring levels with weights
        linear in variance (so its blur has the asked-for second moment)."""
        lo, hi = float(np.min(sigma)), float(np.max(sigma))
        if hi - lo < 1e-3:
            return {"sigmas": [0.5 * (lo + hi)], "weights": [None], "boxes": [None]}
        n = int(np.ceil((hi - lo) / step)) + 1
        L = np.linspace(lo, hi, n)
        k = np.clip(np.searchsorted(L, sigma, side="right") - 1, 0, n - 2)
        L2 = L * L
        wh = np.clip((sigma * sigma - L2[k]) / (L2[k + 1] - L2[k]), 0.0, 1.0)
        out = {"sigmas": [], "weights": [], "boxes": []}
        for i in range(n):
            sel = (k == i) | (k == i - 1)
            rows, cols = np.nonzero(sel.any(axis=1))[0], np.nonzero(sel.any(axis=0))[0]
            if rows.size == 0:
                continue
            box = (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1)
            kb, whb = k[box[0]:box[1], box[2]:box[3]], wh[box[0]:box[1], box[2]:box[3]]
            wi = np.where(kb == i, 1.0 - whb, np.where(kb == i - 1, whb, 0.0)).astype(np.float32)
            out["sigmas"].append(float(L[i]))
            out["weights"].append(wi)
            out["boxes"].append(box)
        return out

    @staticmethod
    def _apply_levels(img: np.ndarray, lv: dict) -> np.ndarray:
        """``img`` (h, w[, c]) blurred as :meth:`_levels` describes."""
        if lv["weights"][0] is None:
            return _blur_exact(img, lv["sigmas"][0])
        if img.ndim == 3:
            return cv2.merge([VirtualRig._apply_levels(np.ascontiguousarray(p), lv) for p in cv2.split(img)])
        H, W = img.shape
        img = np.ascontiguousarray(img, dtype=np.float32)
        out = np.zeros((H, W), np.float32)
        for sigma, w, (r0, r1, c0, c1) in zip(lv["sigmas"], lv["weights"], lv["boxes"]):
            m = _exact_kernel(sigma).size // 2
            R0, R1, C0, C1 = max(0, r0 - m), min(H, r1 + m), max(0, c0 - m), min(W, c1 + m)
            b = _blur_exact(img[R0:R1, C0:C1], sigma)[r0 - R0:r1 - R0, c0 - C0:c1 - C0]
            cv2.accumulateProduct(b, w, out[r0:r1, c0:c1])
        return out

    def _camera_defocus_levels(self, zc_sub: np.ndarray, kind_img: np.ndarray) -> dict:
        """The colour camera's defocus (thin lens, fixed focus) per pixel, from the
        camera-frame depth of what each pixel sees."""
        cam = self.config.color
        w, h = cam.size
        hit = cv2.resize((kind_img > 0).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
        zsum = cv2.resize(zc_sub, (w, h), interpolation=cv2.INTER_AREA)
        focus = self._device.camera_focus_mm
        z = np.where(hit > 0, zsum / np.maximum(hit, 1e-6), focus)
        return self._levels(blur_sigma_px(COLOR_APERTURE_MM, cam.K[0, 0], z, focus).astype(np.float32), 0.3)

    def _projector_defocus_levels(self) -> dict:
        """The projector's blur per projector pixel: its optics (``projector_psf_px``) and
        thin-lens defocus at the distance (along its axis) of what each pixel lights,
        cast on a grid of pixels 16 px apart (at full resolution) and interpolated."""
        cfg = self.config
        proj = cfg.projector
        pw, ph = proj.size
        step = max(4, round(16 * pw / 1920))
        us = np.unique(np.r_[np.arange(0, pw, step), pw - 1]).astype(np.float64)
        vs = np.unique(np.r_[np.arange(0, ph, step), ph - 1]).astype(np.float64)
        U, V = np.meshgrid(us, vs)
        T = cfg.T_world_proj
        d = proj.rays(U.ravel(), V.ravel()) @ T[:3, :3].T
        hits = self._cast(T[:3, 3], d)
        z = (np.nan_to_num(hits.P) - T[:3, 3]) @ T[:3, 2]
        hit = hits.kind > 0
        focus = self._device.projector_focus_mm
        z = np.where(hit, z, np.median(z[hit]) if hit.any() else focus).reshape(U.shape)
        sd = blur_sigma_px(PROJECTOR_FOCAL_MM / PROJECTOR_F_NUMBER, proj.K[0, 0], z, focus)
        sigma = np.sqrt(cfg.lighting.projector_psf_px ** 2 + sd ** 2)
        full = _interp_matrix(np.arange(ph), vs) @ sigma @ _interp_matrix(np.arange(pw), us).T
        return self._levels(full.astype(np.float32), 0.4)

    def _board_pose_now(self) -> np.ndarray:
        """The held board's pose in the current frame: its placed pose moved by one draw
        of hand tremor about its centre (the same for the frame's colour and depth)."""
        if self._jitter is None or self._jitter[0] != self._frame:
            b = self.board
            rvec, t = jitter_pose(self._jitter_rng)
            ang = float(np.linalg.norm(rvec))
            R = rot_axis_angle(rvec, ang) if ang > 0 else np.eye(3)
            c = np.array([0.5 * (b.xlim[0] + b.xlim[1]), 0.5 * (b.ylim[0] + b.ylim[1]), 0.0])
            T = b.T_world_board @ make_T(R, c + t - R @ c)
            self._jitter = (self._frame, T)
        return self._jitter[1]

    def _grid_rays(self, box: tuple[int, int, int, int], unit: float, n: int = 4) -> tuple[np.ndarray, tuple]:
        """World rays of the colour camera at an n x n grid over ``box`` (rows r0:r1, columns
        c0:c1 of an image of ``unit`` sub-samples per pixel: 1 = pixels, s = sub-samples),
        placed where ``cv2.resize`` (INTER_LINEAR) puts an n x n image's samples when it
        stretches it over the box, so that it interpolates values at them exactly."""
        r0, r1, c0, c1 = box
        ys = r0 + (np.arange(n) + 0.5) * (r1 - r0) / n - 0.5
        xs = c0 + (np.arange(n) + 0.5) * (c1 - c0) / n - 0.5
        U, V = np.meshgrid((xs + 0.5) / unit - 0.5, (ys + 0.5) / unit - 0.5)
        cfg = self.config
        return cfg.color.rays(U.ravel(), V.ravel()) @ cfg.T_world_color[:3, :3].T, (n, n)

    def _color_jitter_setup(self, geom: dict, map_u, map_v, kind_img, albedo_img, tex) -> dict | None:
        """What a frame needs to show the held board moved by the hand's tremor, on the
        board's part of the image only: the projector coordinates and texture
        coordinates of its sub-samples (where the projector can light) change by smooth
        fields (exact at a 4 x 4 grid of rays, bilinear between), and its room-lit image
        moves with the board's points."""
        cfg = self.config
        s = cfg.supersample
        w, h = cfg.color.size
        full = kind_img == 2
        if not full.any():
            return None
        o = cfg.T_world_color[:3, 3]
        board = self.board
        T0 = board.T_world_board
        rows, cols = np.nonzero(full.any(axis=1))[0], np.nonzero(full.any(axis=0))[0]
        pbox = (max(0, int(rows[0]) // s - 2), min(h, -(-(int(rows[-1]) + 1) // s) + 2),
                max(0, int(cols[0]) // s - 2), min(w, -(-(int(cols[-1]) + 1) // s) + 2))
        px_rays, n = self._grid_rays(pbox, 1)
        on_board = cv2.resize(full.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.5
        jit = {"n": n, "px_rays": px_rays, "pbox": pbox, "sub_rays": None,
               "ambient": geom["ambient"][pbox[0]:pbox[1], pbox[2]:pbox[3]].copy(),
               "on_board": on_board[pbox[0]:pbox[1], pbox[2]:pbox[3]]}
        t, _, _ = board.hit_unbounded(o, px_rays, T0)
        jit["X0"] = o + t[:, None] * px_rays      # the board points the pixel grid sees at the nominal pose
        r0, r1, c0, c1 = geom["crop"]
        kb = full[r0:r1, c0:c1]
        if kb.any() and tex[0] is not None:       # the part the projector can light
            rows, cols = np.nonzero(kb.any(axis=1))[0], np.nonzero(kb.any(axis=0))[0]
            b0, b1, a0, a1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
            R0, R1, C0, C1 = r0 + b0, r0 + b1, c0 + a0, c0 + a1
            mask = kb[b0:b1, a0:a1]
            alb0 = albedo_img[R0:R1, C0:C1, 0]
            gain = geom["gain"][:, b0:b1, a0:a1].copy()
            jit.update({"box": (b0, b1, a0, a1), "mask": mask, "map_u": map_u[R0:R1, C0:C1].copy(),
                        "map_v": map_v[R0:R1, C0:C1].copy(), "tu": tex[0][R0:R1, C0:C1].copy(),
                        "tv": tex[1][R0:R1, C0:C1].copy(), "gain": gain,
                        "gf": np.where(mask & (alb0 > 0), gain[0] / np.maximum(alb0, 1e-9), 0.0).astype(np.float32),
                        "sub_rays": self._grid_rays((R0, R1, C0, C1), s)[0]})
        jit["nodes"] = self._jitter_nodes(jit, T0)
        return jit

    def _jitter_nodes(self, jit: dict, T: np.ndarray) -> np.ndarray:
        """(6, n*n) with the board at ``T``: projector (u, v) and texture (tu, tv) of the
        hits of the sub-sample grid's rays, and the colour pixel (x, y) that the board
        points seen by the pixel grid at the nominal pose have moved to."""
        cfg = self.config
        board = self.board
        o = cfg.T_world_color[:3, 3]
        X = apply_T(T @ invert_T(board.T_world_board), jit["X0"])
        cx, cy, _ = cfg.color.project(apply_T(invert_T(cfg.T_world_color), X))
        d = jit["sub_rays"]
        if d is None:
            return np.stack([np.zeros_like(cx)] * 4 + [cx, cy])
        t, bx, by = board.hit_unbounded(o, d, T)
        u, v, _ = cfg.projector.project(apply_T(invert_T(cfg.T_world_proj), o + t[:, None] * d))
        tu, tv = board.texture_coords(bx, by)
        return np.stack([u, v, tu.astype(np.float64), tv.astype(np.float64), cx, cy])

    def _color_jitter_apply(self, geom: dict) -> None:
        """Move the board in the cached colour geometry to this frame's pose (in place)."""
        J = geom.get("jitter")
        if J is None:
            return
        delta = (self._jitter_nodes(J, self._board_pose_now()) - J["nodes"]).astype(np.float32)
        pr0, pr1, pc0, pc1 = J["pbox"]

        def field(k, shape):  # the bilinear field through the grid's values
            return cv2.resize(delta[k].reshape(J["n"]), (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)

        if J["sub_rays"] is not None:
            b0, b1, a0, a1 = J["box"]
            mask = J["mask"]
            sub = mask.shape
            mu = np.where(mask, J["map_u"] + field(0, sub), J["map_u"])
            mv = np.where(mask, J["map_v"] + field(1, sub), J["map_v"])
            m1, m2 = cv2.convertMaps(mu, mv, cv2.CV_16SC2)
            geom["map1"][b0:b1, a0:a1] = m1
            geom["map2"][b0:b1, a0:a1] = m2
            alb = cv2.remap(self.board.texture, J["tu"] + field(2, sub), J["tv"] + field(3, sub), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
            gb = alb * J["gf"]
            for c in range(3):
                geom["gain"][c, b0:b1, a0:a1] = np.where(mask, gb, J["gain"][c])
        # the room-lit board: what a pixel shows now was at (pixel - displacement) before
        shape = (pr1 - pr0, pc1 - pc0)
        mx = np.arange(shape[1], dtype=np.float32)[None, :] - field(4, shape)
        my = np.arange(shape[0], dtype=np.float32)[:, None] - field(5, shape)
        moved = cv2.remap(J["ambient"], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        geom["ambient"][pr0:pr1, pc0:pc1] = np.where(J["on_board"][..., None], moved, J["ambient"])

    def _disparity_pattern(self) -> np.ndarray:
        """(h, w) the D435's smooth fixed disparity error (px), cached per rig."""
        if getattr(self, "_pattern_cache", None) is None:
            w, h = self.config.depth.size
            x = (np.arange(w) + 0.5) / w
            y = (np.arange(h) + 0.5) / h
            p = np.zeros((h, w))
            for fx, fy, ph, a in self._device.pattern_terms:
                p += a * np.cos(2 * np.pi * (fx * x[None, :] + fy * y[:, None]) + ph)
            self._pattern_cache = p.astype(np.float32)
        return self._pattern_cache

    def _device_depth(self, z_true: np.ndarray, pattern: np.ndarray) -> np.ndarray:
        """The depth the D435 reports for true depth ``z_true`` before frame noise: its
        scale bias and its fixed disparity error (the ripple periodic in disparity,
        which biases the sub-pixel estimate towards whole pixels, plus ``pattern``)."""
        cfg = self.config
        z = z_true.astype(np.float32, copy=True)
        if "depth_scale" in self._sources:
            z *= np.float32(1.0 + self._device.depth_scale)
        if "depth_ripple" in self._sources:
            fB = np.float32(cfg.depth.K[0, 0] * cfg.baseline_mm)
            with np.errstate(divide="ignore", invalid="ignore"):
                disp = np.where(z_true > 0, fB / z_true, 0.0).astype(np.float32)
            e = pattern - np.float32(self._device.ripple_px) * np.sin(np.float32(2 * np.pi) * disp)
            z -= np.where(z_true > 0, z_true * z_true / fB * e, 0.0).astype(np.float32)
        return z

    def _depth_jitter_setup(self, board_px: np.ndarray) -> dict | None:
        """The depth image's board pixels and a 4 x 4 grid of their rays, for the
        hand's tremor (the board's depth changes by a smooth field)."""
        if not board_px.any():
            return None
        cfg = self.config
        h, w = board_px.shape
        rows, cols = np.nonzero(board_px.any(axis=1))[0], np.nonzero(board_px.any(axis=0))[0]
        r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        ri = np.unique(np.round(np.linspace(r0, r1 - 1, 4)).astype(int))
        ci = np.unique(np.round(np.linspace(c0, c1 - 1, 4)).astype(int))
        d = self._depth_surface()["d"].reshape(h, w, 3)[ri][:, ci].reshape(-1, 3)
        return {"box": (r0, r1, c0, c1), "mask": board_px[r0:r1, c0:c1], "rays": d,
                "z0": self._depth_nodes(d, self.board.T_world_board), "shape": (ri.size, ci.size),
                "Wr": _interp_matrix(np.arange(r0, r1), ri), "Wc": _interp_matrix(np.arange(c0, c1), ci)}

    def _depth_nodes(self, d: np.ndarray, T: np.ndarray) -> np.ndarray:
        Td = self.config.T_world_depth
        t, _, _ = self.board.hit_unbounded(Td[:3, 3], d, T)
        return t * (d @ Td[:3, 2])  # Z in the depth frame

    # --- depth geometry (cached per scene state) ----------------------------------------
    def _depth_surface(self) -> dict:
        """Depth rays and their surface-only hits (cached per rig); shadows of the
        surface itself towards each device are filled in on first use."""
        if getattr(self, "_depth_surface_cache", None) is None:
            cfg = self.config
            w, h = cfg.depth.size
            T = cfg.T_world_depth
            uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
            d = cfg.depth.rays(uu, vv).reshape(-1, 3) @ T[:3, :3].T
            t = cast_surface(self.surface, T[:3, 3], d)
            self._depth_surface_cache = {"d": d, "t": t, "P": T[:3, 3] + np.where(np.isfinite(t), t, 0.0)[:, None] * d,
                                         "shadow": {}}
        return self._depth_surface_cache

    def _depth_blocked(self, idx: np.ndarray, P: np.ndarray, kind: np.ndarray, target: np.ndarray) -> np.ndarray:
        """:meth:`_blocked` for depth pixels ``idx``: the surface's own shadow towards
        ``target`` comes from a per-rig cache (surface hits do not move with the board)."""
        cache = self._depth_surface()
        key = tuple(np.round(target, 9))
        if key not in cache["shadow"]:
            hit = np.isfinite(cache["t"])
            sh = np.zeros(hit.size, bool)
            sh[hit] = segment_blocked(self.surface, cache["P"][hit], target)
            cache["shadow"][key] = sh
        blocked = np.zeros(idx.size, dtype=bool)
        s = kind == 1
        blocked[s] = cache["shadow"][key][idx[s]]
        if self.board is not None and np.any(s):
            blocked[s] |= self._board_blocks(P[s], target)
        return blocked

    def build_depth_geometry(self):
        cfg = self.config
        cam = cfg.depth
        w, h = cam.size
        T = cfg.T_world_depth
        o = T[:3, 3]
        surf = self._depth_surface()
        d = surf["d"]
        hits = self._cast(o, d, t_surface=surf["t"])
        P_depth = apply_T(invert_T(T), np.where(hits.kind[:, None] > 0, hits.P, 0.0))
        z = np.where(hits.kind > 0, P_depth[:, 2], 0.0)
        valid = hits.kind > 0
        nz = cfg.depth_noise
        cos_view = -np.einsum("ij,ij->i", d, hits.n)
        valid &= cos_view > np.cos(np.radians(nz.grazing_deg))
        valid &= (z >= nz.min_z_mm) & (z <= nz.max_z_mm)
        # the second imager and the emitter must also see the point (occlusion shadows)
        for x_mm in (cfg.baseline_mm, cfg.emitter_x_mm):
            c = apply_T(T, np.array([x_mm, 0.0, 0.0]))
            idx = np.nonzero(valid)[0]
            valid[idx[self._depth_blocked(idx, hits.P[idx], hits.kind[idx], c)]] = False
        self._depth_geom = {"z": z.reshape(h, w).astype(np.float32), "valid": valid.reshape(h, w),
                            "hit": (hits.kind > 0).reshape(h, w)}
        src = self._sources
        if "depth_scale" in src or "depth_ripple" in src:
            self._depth_geom["z_dev"] = self._device_depth(self._depth_geom["z"], self._disparity_pattern())
        if self.board is not None and "board_jitter" in src:
            self._depth_geom["jitter"] = self._depth_jitter_setup((hits.kind == 2).reshape(h, w))
        if nz.projector_light:
            # where each depth pixel's point is in the projector image and how strongly the
            # projector lights it (albedo x irradiance factor; 1 = white albedo, head-on, at the
            # reference distance), for the projector light that pollutes the depth
            proj = cfg.projector
            pw, ph = proj.size
            c_proj = cfg.T_world_proj[:3, 3]
            P = np.where(valid[:, None], hits.P, 0.0)
            Pp = apply_T(invert_T(cfg.T_world_proj), P)
            u, v, front = proj.project(Pp)
            to_p = c_proj[None, :] - P
            dist_p = np.linalg.norm(to_p, axis=1)
            cos_i = np.einsum("ij,ij->i", hits.n, to_p) / np.where(valid, dist_p, 1.0)
            lit = valid & front & (u > -0.5) & (u < pw - 0.5) & (v > -0.5) & (v < ph - 0.5) & (cos_i > 0)
            idx = np.nonzero(lit)[0]
            lit[idx[self._depth_blocked(idx, hits.P[idx], hits.kind[idx], c_proj)]] = False
            albedo = np.zeros(lit.size, np.float32)
            on_s = lit & (hits.kind == 1)
            if np.any(on_s):
                albedo[on_s] = self.surface.albedo(hits.P[on_s, 0], hits.P[on_s, 1]).mean(axis=1)
            on_b = lit & (hits.kind == 2)
            if np.any(on_b):
                tu, tv = self.board.texture_coords(hits.bx[on_b], hits.by[on_b])
                albedo[on_b] = _sample(self.board.texture, tu, tv)
            with np.errstate(invalid="ignore", divide="ignore"):
                factor = cfg.lighting.ref_distance_mm ** 2 * cos_i / (Pp[:, 2] * dist_p)
            if "projector_falloff" in src:
                factor = factor * self._projector_falloff(u, v)
            gain = np.where(lit, albedo * factor, 0.0).astype(np.float32)
            map_u = np.where(lit, u, -1e5).astype(np.float32).reshape(h, w)
            map_v = np.where(lit, v, -1e5).astype(np.float32).reshape(h, w)
            m1, m2 = cv2.convertMaps(map_u, map_v, cv2.CV_16SC2)
            self._depth_geom.update({"proj_map1": m1, "proj_map2": m2, "proj_gain": gain.reshape(h, w)})
        return self._depth_geom

    # --- rendering ------------------------------------------------------------------------
    def _linear_projector_image(self, img: np.ndarray, geom: dict | None = None) -> np.ndarray:
        light = self.config.lighting
        lut = (light.projector_black + (1 - light.projector_black)
               * (np.arange(256, dtype=np.float32) / 255.0) ** light.projector_gamma).astype(np.float32)
        lin = cv2.LUT(img, lut)
        if geom is not None and "proj_levels" in geom:   # optics and defocus, varying over the image
            return self._apply_levels(lin, geom["proj_levels"])
        return _blur(lin, light.projector_psf_px)

    def render_color(self, projector_image: np.ndarray | None = None) -> np.ndarray:
        """One colour frame (H, W, 3) uint8 BGR of the scene lit by ambient light and
        ``projector_image`` (default: what the projector shows now)."""
        cfg = self.config
        light, noise = cfg.lighting, cfg.camera_noise
        geom = self._color_geom or self.build_color_geometry()
        if "jitter" in geom:
            self._color_jitter_apply(geom)
        img = self._visible_projector_image() if projector_image is None else projector_image
        lin = self._linear_projector_image(img, geom)
        w, h = cfg.color.size
        radiance = np.zeros((h, w, 3), np.float32)
        r0, r1, c0, c1 = geom["crop"]
        if r1 > r0:
            s = cfg.supersample
            # one remap per colour plane of the (small) projector image; a grey image on a
            # scene of one tint needs only one
            planes = [lin] if lin.ndim == 2 else cv2.split(lin)
            n_planes = 1 if (len(planes) == 1 and geom["tint"] is not None) else 3
            buf = geom.setdefault("buf", np.empty(geom["gain"].shape[1:], np.float32))
            samp = geom.setdefault("samp", np.empty(geom["gain"].shape[1:], np.float32))
            down = []
            for c in range(n_planes):
                if c < len(planes):
                    cv2.remap(planes[c], geom["map1"], geom["map2"], cv2.INTER_LINEAR, dst=samp,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                cv2.multiply(geom["gain"][c], samp, dst=buf)
                # optics blur first, then each pixel integrates its area (box over its sub-samples)
                down.append(cv2.resize(self._lens(buf), ((c1 - c0) // s, (r1 - r0) // s),
                                       interpolation=cv2.INTER_AREA))
                if "cam_levels" in geom:  # the defocus varies with depth: applied per pixel
                    lv = geom["cam_levels"]
                    if lv["weights"][0] is not None:
                        lv = geom.setdefault("cam_levels_crop", _crop_levels(lv, (r0 // s, r1 // s, c0 // s, c1 // s)))
                    down[-1] = self._apply_levels(down[-1], lv)
            if n_planes == 1:
                down = [down[0] * k for k in geom["tint"]]
            radiance[r0 // s:r1 // s, c0 // s:c1 // s] = cv2.merge(down)
        radiance *= np.float32(light.projector_irradiance)
        radiance += geom["ambient"]
        if self._auto_exposure:
            mean = float(radiance.mean()) * self._exposure
            if mean > 1e-6:
                self._exposure *= float(np.clip((light.ae_target / mean) ** 0.6, 0.5, 2.0))
        signal = radiance * np.float32(self._exposure)
        bayer = "bayer" in self._sources
        if bayer:
            # each photosite sees one colour of an RGGB mosaic (R at even rows and columns)
            signal = _mosaic_rggb(signal)
        if noise.enabled:
            e = signal * np.float32(noise.full_well_e)
            sd = np.sqrt(np.maximum(e, 0) + noise.read_noise_e ** 2)
            e += sd * self._gaussian_noise(e.shape)
            signal = e / np.float32(noise.full_well_e)
        np.clip(signal, 0.0, 1.0, out=signal)
        # gamma encode through a 4096-entry table
        q = (signal * 4095.0 + 0.5).astype(np.uint16)
        if bayer:  # the camera's ISP demosaics the linear raw frame (edge-aware), then encodes it
            q = np.minimum(cv2.demosaicing(q, cv2.COLOR_BayerRGGB2BGR_EA), 4095)
        enc = (255.0 * (np.arange(4096) / 4095.0) ** (1.0 / light.camera_gamma) + 0.5).astype(np.uint8)
        out = enc[q]
        if self.intruders:
            self._intruders_color(out)
        return out

    def _lens(self, img: np.ndarray) -> np.ndarray:
        """Camera optics blur at sub-sample resolution (before pixel integration)."""
        return _blur(img, self.config.lighting.lens_blur_px * self.config.supersample)

    def _gaussian_noise(self, shape: tuple[int, ...]) -> np.ndarray:
        """Standard normal samples for one colour frame: a slice at a random offset of a
        bank four frames long, drawn once from the rig's seed (iid within a frame,
        a fresh slice every frame; drawing 2.7 M normals per frame would cost 25 ms)."""
        n = int(np.prod(shape))
        if getattr(self, "_noise_bank", None) is None or self._noise_bank.size < 4 * n:
            self._noise_bank = self._rng.standard_normal(4 * n, dtype=np.float32)
        off = int(self._rng.integers(0, self._noise_bank.size - n + 1))
        return self._noise_bank[off:off + n].reshape(shape)

    def render_depth(self) -> np.ndarray:
        """One depth frame (h, w) uint16 in device units (0 = invalid)."""
        cfg = self.config
        nz = cfg.depth_noise
        geom = self._depth_geom or self.build_depth_geometry()
        z = geom["z"].copy()
        z_true = geom["z"]
        if "z_dev" in geom or geom.get("jitter") is not None:
            z, z_true = self._depth_this_frame(geom)
        valid = geom["valid"].copy()
        if nz.enabled:
            fx = cfg.depth.K[0, 0]
            sigma = z * z * np.float32(nz.subpixel / (fx * cfg.baseline_mm))
            # bright projector light on a point washes out the emitter's pattern in the IR
            # images: more matching noise and more dropouts, growing with the light above a
            # threshold (DepthNoise.projector_*)
            excess = None
            if nz.projector_light and "proj_gain" in geom:
                img = self._visible_projector_image()
                grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
                if int(grey.max()) > 0:
                    light = cfg.lighting
                    lut = (light.projector_black + (1 - light.projector_black)
                           * (np.arange(256, dtype=np.float32) / 255.0) ** light.projector_gamma).astype(np.float32)
                    sampled = cv2.remap(grey, geom["proj_map1"], geom["proj_map2"], cv2.INTER_LINEAR,
                                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                    excess = np.clip((lut[sampled] * geom["proj_gain"] - np.float32(nz.projector_threshold))
                                     / np.float32(1.0 - nz.projector_threshold), 0.0, 1.0)
                    if not excess.any():
                        excess = None
            if excess is not None:
                sigma *= 1.0 + np.float32(nz.projector_noise_gain) * excess
            z += sigma * self._rng.standard_normal(z.shape, dtype=np.float32)
            if nz.dropout > 0 or excess is not None:
                p_drop = np.float32(nz.dropout) if excess is None else (
                    np.float32(nz.dropout) + np.float32(nz.projector_dropout) * excess)
                valid &= self._rng.random(z.shape, dtype=np.float32) >= p_drop
            if nz.holes > 0:
                field = cv2.GaussianBlur(self._rng.standard_normal(z.shape, dtype=np.float32), (0, 0), 8.0)
                valid &= field < np.quantile(field, 1.0 - nz.holes)
            if nz.flying_pixels > 0:
                z, valid = self._flying_pixels(z, valid, z_true, nz.flying_pixels, geom)
        if self.intruders:
            self._intruders_depth(z, valid)
        raw = np.where(valid, np.round(z / np.float32(cfg.depth_unit_mm)), 0)
        return np.clip(raw, 0, 65535).astype(np.uint16)

    def _depth_this_frame(self, geom: dict) -> tuple[np.ndarray, np.ndarray]:
        """(the device's depth before noise, the true depth) in this frame: the held
        board moved by the hand's tremor, the D435's fixed errors."""
        z_true = geom["z"]
        z = geom["z_dev"].copy() if "z_dev" in geom else z_true.copy()
        J = geom.get("jitter")
        if J is not None:
            T = self._board_pose_now()
            n = J["shape"]
            dz = (J["Wr"] @ (self._depth_nodes(J["rays"], T) - J["z0"]).reshape(n) @ J["Wc"].T).astype(np.float32)
            r0, r1, c0, c1 = J["box"]
            z_true = z_true.copy()
            z_true[r0:r1, c0:c1] += np.where(J["mask"], dz, np.float32(0))
            block = z_true[r0:r1, c0:c1]
            if "z_dev" in geom:
                dev = self._device_depth(block, self._disparity_pattern()[r0:r1, c0:c1])
            else:
                dev = block
            z[r0:r1, c0:c1] = np.where(J["mask"], dev, z[r0:r1, c0:c1])
        return z, z_true

    def _flying_pixels(self, z, valid, z_true, prob, geom: dict | None = None):
        """Depth-edge pixels (a 4-neighbour more than 20 mm away) take, with probability
        ``prob``, a random mix of their depth and that neighbour's. Where the edges are
        is cached per scene state (from the depth geometry's true depth)."""
        cached = geom.get("flying") if geom is not None else None
        if cached is None:
            zp = np.pad(z_true, 1, mode="edge")
            neigh = np.stack([zp[:-2, 1:-1], zp[2:, 1:-1], zp[1:-1, :-2], zp[1:-1, 2:]])
            far = np.abs(neigh - z_true[None]).max(axis=0)
            other = neigh[np.abs(neigh - z_true[None]).argmax(axis=0), np.arange(z.shape[0])[:, None],
                          np.arange(z.shape[1])[None, :]]
            cached = (far > 20.0, other - z_true)
            if geom is not None:
                geom["flying"] = cached
        edge_px, jump = cached
        edge = edge_px & valid
        pick = edge & (self._rng.random(z.shape, dtype=np.float32) < prob)
        mix = self._rng.random(z.shape, dtype=np.float32)
        z = np.where(pick, z + mix * jump, z)
        return z, valid

    def _visible_projector_image(self) -> np.ndarray:
        shown = self._shown
        while len(shown) > 1 and shown[1][0] <= self._frame:
            shown.popleft()
        return shown[0][1]

    def _advance(self) -> None:
        self._frame += 1

    def read_depth(self) -> np.ndarray:
        """One raw depth frame (device units), then the next frame: a camera read without
        the colour frame (for figures and benches that need only depth)."""
        depth = self.render_depth()
        self._advance()
        return depth


def _interp_matrix(x: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """(len(x), len(nodes)) weights of linear interpolation at ``x`` between values at
    increasing ``nodes`` (constant beyond the ends; one node: constant)."""
    x = np.asarray(x, np.float64)
    nodes = np.asarray(nodes, np.float64)
    if nodes.size == 1:
        return np.ones((x.size, 1))
    eye = np.eye(nodes.size)
    return np.stack([np.interp(x, nodes, eye[k]) for k in range(nodes.size)], axis=1)


def _crop_levels(lv: dict, box: tuple[int, int, int, int]) -> dict:
    """Blur levels (:meth:`VirtualRig._levels`) of a whole image restricted to ``box``."""
    R0, R1, C0, C1 = box
    out = {"sigmas": [], "weights": [], "boxes": []}
    for sigma, w, (r0, r1, c0, c1) in zip(lv["sigmas"], lv["weights"], lv["boxes"]):
        a0, a1, b0, b1 = max(r0, R0), min(r1, R1), max(c0, C0), min(c1, C1)
        if a1 <= a0 or b1 <= b0:
            continue
        out["sigmas"].append(sigma)
        out["weights"].append(np.ascontiguousarray(w[a0 - r0:a1 - r0, b0 - c0:b1 - c0]))
        out["boxes"].append((a0 - R0, a1 - R0, b0 - C0, b1 - C0))
    return out


def _mosaic_rggb(img: np.ndarray) -> np.ndarray:
    """(h, w) RGGB Bayer mosaic of a BGR image (R at even rows and columns, B at odd ones)."""
    out = np.empty(img.shape[:2], np.float32)
    out[0::2, 0::2] = img[0::2, 0::2, 2]
    out[0::2, 1::2] = img[0::2, 1::2, 1]
    out[1::2, 0::2] = img[1::2, 0::2, 1]
    out[1::2, 1::2] = img[1::2, 1::2, 0]
    return out


@functools.lru_cache(maxsize=512)
def _exact_kernel_cached(key: int) -> np.ndarray:
    sigma = key / 1e4
    if sigma <= 0:
        return np.ones(1, np.float32)
    v = sigma * sigma
    if v <= 2.0 / 3.0:  # three taps of variance exactly sigma^2
        return np.array([v / 2, 1 - v, v / 2], np.float32)
    r = int(np.ceil(3 * sigma))
    i = np.arange(-r, r + 1, dtype=np.float64)
    s = sigma
    for _ in range(20):  # the sampled, truncated Gaussian's width that gives variance sigma^2
        k = np.exp(-i * i / (2 * s * s))
        k /= k.sum()
        s *= np.sqrt(v / float((k * i * i).sum()))
    return k.astype(np.float32)


def _exact_kernel(sigma: float) -> np.ndarray:
    """A symmetric 1-D blur kernel whose variance is exactly ``sigma``^2 (px^2)."""
    return _exact_kernel_cached(int(round(sigma * 1e4)))


def _blur_exact(img: np.ndarray, sigma: float) -> np.ndarray:
    """Separable blur of variance ``sigma``^2 per axis exactly (the spatially varying
    blurs mix levels by variance, so each level's variance must be its sigma^2)."""
    k = _exact_kernel(sigma)
    if k.size == 1:
        return img
    return cv2.sepFilter2D(np.ascontiguousarray(img), -1, k, k, borderType=cv2.BORDER_REFLECT_101)


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur truncated at about 2 sigma (symmetric, so it moves no centroid; and cheap)."""
    if sigma <= 0:
        return img
    k = 2 * max(1, round(2 * sigma)) + 1
    return cv2.GaussianBlur(img, (k, k), sigma)


def _sample(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of a single-channel image at float pixel coordinates (1-D)."""
    n = u.size
    cols = 4096
    rows = -(-n // cols)
    pu = np.zeros(rows * cols, np.float32)
    pv = np.zeros(rows * cols, np.float32)
    pu[:n], pv[:n] = u, v
    out = cv2.remap(image, pu.reshape(rows, cols), pv.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1)[:n]


class VirtualCamera:
    """The rig's simulated D435: a :class:`~app.devices.base.FrameSource`."""

    def __init__(self, rig: VirtualRig) -> None:
        self._rig = rig
        cfg = rig.config
        self.identity = DeviceIdentity(kind="virtual", name="Omnisurface virtual D435", serial="virtual")
        # what the device reports: its factory calibration (the truth only on the ideal rig)
        self.color_model = cfg.color.model()
        self.depth_model = cfg.depth.model()
        self.T_color_depth = cfg.T_color_depth.copy()
        if "factory_calibration" in rig._sources:
            dev = rig._device
            self.color_model = _factory_model(self.color_model, dev.color_f_rel, dev.color_c_rel)
            self.depth_model = _factory_model(self.depth_model, dev.depth_f_rel, dev.depth_c_rel)
            R = rot_xyz_deg(*dev.T_color_depth_deg) @ cfg.T_color_depth[:3, :3]
            self.T_color_depth = make_T(R, cfg.T_color_depth[:3, 3] + np.asarray(dev.T_color_depth_mm))
        self.depth_unit_mm = cfg.depth_unit_mm
        self.closed = False

    def read(self, timeout_s: float = 1.0) -> FrameSet:
        if self.closed:
            raise RuntimeError("virtual camera is closed")
        rig = self._rig
        color = rig.render_color()
        depth = rig.render_depth()
        n = rig._frame
        t_ms = 1000.0 * n / rig.config.fps
        rig._advance()
        return FrameSet(color=color, depth_raw=depth, depth_unit_mm=self.depth_unit_mm, color_timestamp_ms=t_ms,
                        depth_timestamp_ms=t_ms, color_frame_number=n, depth_frame_number=n)

    def set_auto_exposure(self, enabled: bool, exposure: float | None = None) -> None:
        """Lock (False) or free (True) the auto-exposure; optionally set the exposure."""
        self._rig._auto_exposure = bool(enabled)
        if exposure is not None:
            self._rig._exposure = float(exposure)

    @property
    def exposure(self) -> float:
        return self._rig._exposure

    @property
    def auto_exposure(self) -> bool:
        return self._rig._auto_exposure

    def close(self) -> None:
        self.closed = True


class VirtualProjector:
    """The rig's simulated projector: a :class:`~app.devices.base.ProjectorOutput`."""

    def __init__(self, rig: VirtualRig) -> None:
        self._rig = rig
        self.size = rig.config.projector.size

    def show(self, image: np.ndarray) -> None:
        img = check_projector_frame(image, self.size)
        rig = self._rig
        # visible from frame `now + latency` on (real projectors lag behind the request)
        first = rig._frame + rig.config.projector_latency_frames
        if "projector_lag" in rig._sources:
            # the image is sent just after the last frame read (captured at (frame - 1) / fps) and
            # shows after this show's lag; frame n is captured at n / fps; images show in order
            dev = rig._device
            lag_ms = float(np.clip(rig._lag_rng.normal(dev.projector_lag_ms, dev.projector_lag_jitter_ms),
                                   *LAG_RANGE_MS))
            first += int(np.ceil(lag_ms * rig.config.fps / 1000.0 - 1e-9)) - 1
            first = max(first, rig._last_visible)
            rig._last_visible = first
        rig._shown.append((first, np.ascontiguousarray(img)))

    def blank(self) -> None:
        w, h = self.size
        self.show(np.zeros((h, w), np.uint8))


def _factory_model(model, f_rel, c_rel):
    """``model`` as a factory calibration reports it: focal lengths off by ``f_rel``,
    the principal point off by ``c_rel`` focal lengths."""
    K = model.K.copy()
    fx, fy = K[0, 0], K[1, 1]
    K[0, 0], K[1, 1] = fx * (1 + f_rel[0]), fy * (1 + f_rel[1])
    K[0, 2], K[1, 2] = K[0, 2] + c_rel[0] * fx, K[1, 2] + c_rel[1] * fy
    return type(model)(K=K, dist=model.dist.copy(), size=model.size, name=model.name)


class GroundTruth:
    """Exact answers about the rig's scene and devices."""

    def __init__(self, rig: VirtualRig) -> None:
        self._rig = rig

    def depth_mm(self) -> np.ndarray:
        """Exact depth (Z in the depth frame, mm) for every depth pixel that sees the
        scene, 0 where it sees nothing; no noise, no dropouts."""
        g = self._rig._depth_geom or self._rig.build_depth_geometry()
        return np.where(g["hit"], g["z"], 0.0).astype(np.float32)

    def depth_valid(self) -> np.ndarray:
        """Where the simulated sensor can measure depth (seen by both imagers and the
        emitter, not grazing, within range), before random dropouts."""
        g = self._rig._depth_geom or self._rig.build_depth_geometry()
        return g["valid"].copy()

    def device_errors(self) -> dict:
        """The realism of this rig and the errors its device drew (JSON-ready): the
        truth behind what the device reports."""
        r = self._rig
        return {"realism": r.config.realism, "sources": [s for s in r._sources],
                "errors": r._device.to_json(r._sources)}

    def board_pose(self) -> np.ndarray | None:
        """The held board's pose in the last frame rendered (its placed pose moved by the
        hand's tremor where ``board_jitter`` is on), None without a board."""
        r = self._rig
        if r.board is None:
            return None
        if r._jitter is not None and "board_jitter" in r._sources:
            return r._jitter[1].copy()
        return r.board.T_world_board.copy()

    def projector_lit_depth(self) -> np.ndarray:
        """(h, w) bool: the depth pixels whose surface point the projector lights."""
        g = self._rig._depth_geom or self._rig.build_depth_geometry()
        return g["proj_gain"] > 0

    def projector_points(self, u, v) -> np.ndarray:
        """World points (N, 3) where projector pixels (u, v) land first; NaN on a miss."""
        cfg = self._rig.config
        d = cfg.projector.rays(np.asarray(u, np.float64).ravel(), np.asarray(v, np.float64).ravel())
        T = cfg.T_world_proj
        return self._rig._cast(T[:3, 3], d @ T[:3, :3].T).P

    def color_pixels(self, P_world: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of world points in the colour camera (true optics)."""
        cfg = self._rig.config
        u, v, _ = cfg.color.project(apply_T(invert_T(cfg.T_world_color), np.asarray(P_world).reshape(-1, 3)))
        return np.stack([u, v], axis=1)

    def board_corners_px(self) -> np.ndarray:
        """(N, 2) true colour-pixel positions of the board's chessboard corners."""
        return self.color_pixels(self._rig.board.corners_world())

    def calibration(self):
        """The exact calibration of this rig (what a perfect calibration would find)."""
        from calibration.calfile import Calibration

        cfg = self._rig.config
        return Calibration(camera=cfg.color.model(), projector=cfg.projector.model(), T_proj_color=cfg.T_proj_color,
                           depth=cfg.depth.model(), T_color_depth=cfg.T_color_depth.copy(),
                           depth_unit_mm=cfg.depth_unit_mm, device={"kind": "virtual", "name": "ground truth",
                                                                    "serial": "virtual"})

    def models(self) -> dict:
        """The true device models and transforms, JSON-ready (mm, px)."""
        r = self._rig
        cfg = r.config
        out = {
            "frames": "world = base plane, origin at footprint centre, z towards the devices (mm)",
            "surface": r.surface.name,
            "color": cfg.color.model().to_json(),
            "depth": cfg.depth.model().to_json(),
            "projector": cfg.projector.model().to_json(),
            "T_world_color": cfg.T_world_color.tolist(),
            "T_world_depth": cfg.T_world_depth.tolist(),
            "T_world_proj": cfg.T_world_proj.tolist(),
            "T_color_depth": cfg.T_color_depth.tolist(),
            "T_proj_color": cfg.T_proj_color.tolist(),
            "depth_unit_mm": cfg.depth_unit_mm,
            "baseline_mm": cfg.baseline_mm,
            "seed": cfg.seed,
            "realism": cfg.realism,
            "device_seed": cfg.device_seed,
        }
        if r._sources:
            out["device_errors"] = r._device.to_json(r._sources)
        if "factory_calibration" in r._sources:   # what the device tells the app instead
            cam = r.camera
            out["reported"] = {"color": cam.color_model.to_json(), "depth": cam.depth_model.to_json(),
                               "T_color_depth": cam.T_color_depth.tolist()}
        if r.board is not None:
            out["board"] = {"spec": str(r.board.spec), "T_world_board": r.board.T_world_board.tolist()}
        return out


def rig_config(scale: float = 1.0, seed: int = 0, *, noise_free: bool = False, config: RigConfig | None = None,
               realism: str | None = None, device_seed: int | None = None, **overrides) -> RigConfig:
    """The virtual rig's configuration: ``RigConfig(seed=seed, **overrides)`` (or ``config``
    with ``overrides`` replaced; its own seed then), every device's resolution times
    ``scale`` (exactly the full-resolution rig at 1), noise-free if asked. ``realism``
    (``"ideal"``, the default; ``"realistic"``; or ``"src1,src2"``, app/sim/realism.py)
    and ``device_seed`` (which simulated device) go into the configuration."""
    if realism is not None:
        overrides["realism"] = realism
    if device_seed is not None:
        overrides["device_seed"] = int(device_seed)
    if config is None:
        cfg = RigConfig(seed=seed, **overrides)
    else:
        cfg = replace(config, **overrides) if overrides else config
    if scale != 1.0:
        cfg = cfg.scaled(scale)
    if noise_free:
        cfg = cfg.noise_free()
    return cfg


def make_rig(surface: Surface | str = "wavy", scale: float = 1.0, seed: int = 0, *, spacing_mm: float | None = None,
             noise_free: bool = False, config: RigConfig | None = None, realism: str | None = None,
             device_seed: int | None = None, **overrides) -> VirtualRig:
    """A virtual rig from a surface, a scale and a seed: the one way the commands, the
    GUI, the benchmarks, the tools and the tests build one. ``surface`` is a
    :class:`Surface`, a built-in name or a ``.npy`` height map (``spacing_mm``); the
    configuration is :func:`rig_config`'s (``overrides`` are :class:`RigConfig` fields;
    ``realism`` and ``device_seed`` as there: the library's default is the ideal rig)."""
    surf = surface if isinstance(surface, Surface) else load_surface(surface, spacing_mm)
    return VirtualRig(surf, rig_config(scale, seed, noise_free=noise_free, config=config, realism=realism,
                                       device_seed=device_seed, **overrides))
