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

from collections import deque
from dataclasses import dataclass, replace

import cv2
import numpy as np

from app.devices.base import DeviceIdentity, FrameSet, check_projector_frame
from app.sim.board import SimBoard
from app.sim.config import RigConfig
from app.sim.geometry import apply_T, invert_T
from app.sim.optics import pad_linear, upsample_bilinear
from app.sim.raycast import cast_plane_rect, cast_surface, segment_blocked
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
        self.config = config or RigConfig()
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

    # --- scene --------------------------------------------------------------------------
    def set_board(self, board: SimBoard | None) -> None:
        """Place (or remove) the calibration board; the next frames show it."""
        self.board = board
        self._color_geom = None
        self._depth_geom = None

    def place_board(self, spec: str | BoardSpec, T_world_board: np.ndarray) -> SimBoard:
        spec = BoardSpec.parse(spec) if isinstance(spec, str) else spec
        board = SimBoard(spec, np.asarray(T_world_board, dtype=np.float64))
        self.set_board(board)
        return board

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
            t_b, bx, by, _ = cast_plane_rect(o_full, d, self.board.T_world_board, self.board.xlim, self.board.ylim)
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
        t_b, *_ = cast_plane_rect(P, v / dist[:, None], self.board.T_world_board, self.board.xlim, self.board.ylim)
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
            tb, bx, by, _ = cast_plane_rect(np.broadcast_to(o, d.shape), d, b.T_world_board, b.xlim, b.ylim)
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
        ambient = cv2.resize(self._lens(albedo_img), (w, h), interpolation=cv2.INTER_AREA) * light.ambient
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
        # a scene of one tint (every albedo a multiple of one colour) needs one plane for grey images
        tint = None
        if g.size and np.all((g[0] > 0) == (g[1] > 0)) and np.all((g[0] > 0) == (g[2] > 0)):
            on = g[0] > 0
            k = np.array([1.0] + [float(np.median(g[c][on] / g[0][on])) if on.any() else 1.0 for c in (1, 2)])
            if all(np.allclose(g[c], k[c] * g[0], rtol=1e-5, atol=1e-9) for c in (1, 2)):
                tint = k.astype(np.float32)
        self._color_geom = {"map1": m1, "map2": m2, "gain": g, "crop": (r0, r1, c0, c1),
                            "ambient": ambient.astype(np.float32), "kind": kind_img, "tint": tint}
        return self._color_geom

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
            gain = np.where(lit, albedo * factor, 0.0).astype(np.float32)
            map_u = np.where(lit, u, -1e5).astype(np.float32).reshape(h, w)
            map_v = np.where(lit, v, -1e5).astype(np.float32).reshape(h, w)
            m1, m2 = cv2.convertMaps(map_u, map_v, cv2.CV_16SC2)
            self._depth_geom.update({"proj_map1": m1, "proj_map2": m2, "proj_gain": gain.reshape(h, w)})
        return self._depth_geom

    # --- rendering ------------------------------------------------------------------------
    def _linear_projector_image(self, img: np.ndarray) -> np.ndarray:
        light = self.config.lighting
        lut = (light.projector_black + (1 - light.projector_black)
               * (np.arange(256, dtype=np.float32) / 255.0) ** light.projector_gamma).astype(np.float32)
        lin = cv2.LUT(img, lut)
        return _blur(lin, light.projector_psf_px)

    def render_color(self, projector_image: np.ndarray | None = None) -> np.ndarray:
        """One colour frame (H, W, 3) uint8 BGR of the scene lit by ambient light and
        ``projector_image`` (default: what the projector shows now)."""
        cfg = self.config
        light, noise = cfg.lighting, cfg.camera_noise
        geom = self._color_geom or self.build_color_geometry()
        img = self._visible_projector_image() if projector_image is None else projector_image
        lin = self._linear_projector_image(img)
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
        if noise.enabled:
            e = signal * np.float32(noise.full_well_e)
            sd = np.sqrt(np.maximum(e, 0) + noise.read_noise_e ** 2)
            e += sd * self._gaussian_noise(e.shape)
            signal = e / np.float32(noise.full_well_e)
        np.clip(signal, 0.0, 1.0, out=signal)
        # gamma encode through a 4096-entry table
        q = (signal * 4095.0 + 0.5).astype(np.uint16)
        enc = (255.0 * (np.arange(4096) / 4095.0) ** (1.0 / light.camera_gamma) + 0.5).astype(np.uint8)
        return enc[q]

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
                z, valid = self._flying_pixels(z, valid, geom["z"], nz.flying_pixels)
        raw = np.where(valid, np.round(z / np.float32(cfg.depth_unit_mm)), 0)
        return np.clip(raw, 0, 65535).astype(np.uint16)

    def _flying_pixels(self, z, valid, z_true, prob):
        zp = np.pad(z_true, 1, mode="edge")
        neigh = np.stack([zp[:-2, 1:-1], zp[2:, 1:-1], zp[1:-1, :-2], zp[1:-1, 2:]])
        far = np.abs(neigh - z_true[None]).max(axis=0)
        edge = (far > 20.0) & valid
        pick = edge & (self._rng.random(z.shape, dtype=np.float32) < prob)
        other = neigh[np.abs(neigh - z_true[None]).argmax(axis=0), np.arange(z.shape[0])[:, None],
                      np.arange(z.shape[1])[None, :]]
        mix = self._rng.random(z.shape, dtype=np.float32)
        z = np.where(pick, z + mix * (other - z_true), z)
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
        self.color_model = cfg.color.model()
        self.depth_model = cfg.depth.model()
        self.T_color_depth = cfg.T_color_depth.copy()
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
        rig._shown.append((rig._frame + rig.config.projector_latency_frames, np.ascontiguousarray(img)))

    def blank(self) -> None:
        w, h = self.size
        self.show(np.zeros((h, w), np.uint8))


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
        }
        if r.board is not None:
            out["board"] = {"spec": str(r.board.spec), "T_world_board": r.board.T_world_board.tolist()}
        return out


def rig_config(scale: float = 1.0, seed: int = 0, *, noise_free: bool = False, config: RigConfig | None = None,
               **overrides) -> RigConfig:
    """The virtual rig's configuration: ``RigConfig(seed=seed, **overrides)`` (or ``config``
    with ``overrides`` replaced; its own seed then), every device's resolution times
    ``scale`` (exactly the full-resolution rig at 1), noise-free if asked."""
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
             noise_free: bool = False, config: RigConfig | None = None, **overrides) -> VirtualRig:
    """A virtual rig from a surface, a scale and a seed: the one way the commands, the
    GUI, the benchmarks, the tools and the tests build one. ``surface`` is a
    :class:`Surface`, a built-in name or a ``.npy`` height map (``spacing_mm``); the
    configuration is :func:`rig_config`'s (``overrides`` are :class:`RigConfig` fields)."""
    surf = surface if isinstance(surface, Surface) else load_surface(surface, spacing_mm)
    return VirtualRig(surf, rig_config(scale, seed, noise_free=noise_free, config=config, **overrides))
