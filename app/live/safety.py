"""Safety masking: no projector light on people, and a projector that goes dark when it
cannot see (issue #17; docs/safety.md). Pure numpy / cv2, no Qt.

:class:`IntrusionDetector` works on the RAW depth frame (the part the live pipeline
refines, ``depth_roi``), never on the refined one (the refinement fills holes from the
surface behind). It holds a model of the static workspace (what the surface is expected
to be, per depth pixel, learned from the first frames and followed slowly) and marks a
depth pixel as an intrusion when

* its depth is nearer than the model by more than ``min_mm + k_sigma * sigma(Z)`` (8 mm +
  3 sigma), where sigma(Z) = Z^2 * subpixel / (fx * baseline) is Intel's RMS depth error
  formula for the D435 (50 mm baseline, 0.08 px subpixel by default; times 2.5 for the
  projector's light in the IR), after a 3 x 3 opening (isolated pixels: dropouts, flying
  pixels), or nearer by more than ``grow_min_mm + grow_k_sigma * sigma`` (4 mm + 1.5 sigma)
  and connected to such a pixel (hysteresis: the low edges of a hand on the table), or
* it was valid on the surface (valid in >= 90 % of the frames) and is missing now, inside
  the projector's light, in a hole of at least ``miss_area_mm2`` on the surface (black
  hair, a dark sleeve; the D435's own dropouts come in blobs up to ~1000 mm^2 on real
  frames, tests/live/test_safety.py). Where the intruder is along that ray is unknown, so
  every point of the ray from ``z_near_mm`` to the surface is taken as the intruder.

The intruding 3-D points go through the calibration into the projector (depth ->
colour -> projector and the projector's lens), onto a grid of ``cell`` x ``cell``
projector pixels. The mask shown must cover where the intruder will be while it is on
the projector: until the next frame's mask, plus the pipeline's and the projector's
latency (``horizon = frame interval + latency_s``). The intrusion's velocity on the
projector grid (the shift of its centroid from the frame before, and over the last
``VEL_WINDOW_S``: at 90 fps one frame's shift is mostly noise) predicts that: the mask
is swept along each velocity over 1.3 x the horizon and dilated by the margin
(``margin_mm`` at the intruder's distance from the projector) plus half the faster
predicted motion; an intrusion without a velocity yet (the frame it enters) is dilated by
``v_max_mps`` x the horizon in every direction. A cell is given back to the content only
when neither this frame's prediction nor the last one's covers it.

Settle: an intrusion that stays still for ``settle_s`` joins the surface model (a box put
down). Still: the running mean of each pixel's depth (weight ``STILL_ALPHA`` a frame) stays
within ``move_mm`` plus 3 x its noise, and the connected intrusion's centroid on the
surface moves less than ``drift_mm`` from where it was when its clock started. A component
in which pixels moved or whose centroid slid is reset as a whole (a hand that shifts a
little never settles; edge noise does not move a centroid), a pixel that joins a component
takes its clock, and one with more than 1 % (at least 3) of its inner pixels (the seeds
less their outline, where flying pixels live) higher than ``person_height_mm`` above the
model, or with missing depth over ``miss_area_mm2`` of the surface (a person-sized hole:
black hair; a smaller one at its edge is its occlusion shadow), never settles. Farther than the model (an object taken away) updates
the model at once (it only makes the detector stricter).

:class:`SafetyGate` is what a pipeline holds: the detector, the policy (``mask``: cut the
intruder; ``dim``: cut it and dim the rest to ``dim_level``; ``blank``: everything black
while anyone is in the light; ``off``: no masking, only by an explicit operator action),
and the fail-closed rule (:class:`FailClosed`): a projector frame whose depth frame is
older than ``blank_after_s`` (default 0.1 s) is never shown (black goes out instead,
once), and a fast check (every 10 ms, :class:`SafetyWatch`) blanks the projector when no
fresh frame was shown for that long; it comes back by itself with the next fresh frame.
A blank is not a frame shown (``state()["blanks"]`` counts them). ``state()`` is ``ok``,
``masked`` or ``blanked`` with the masked share and the time without depth. The rule wins
over a pipeline's ``on_disconnect="freeze"``. :class:`RemoteSafety` is the same rule in
the parent of a child-process pipeline (:mod:`app.live.process`), on what reaches the
projector there; :func:`cut_mask` is the cut itself.
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass, replace

import cv2
import numpy as np

POLICIES = ("mask", "dim", "blank", "off")
#: the still test's running mean of the depth: weight of each new frame
STILL_ALPHA = 0.5
#: the D435's stereo baseline (mm) and subpixel accuracy (px) of Intel's RMS error formula
D435_BASELINE_MM = 50.0
D435_SUBPIXEL = 0.08


#: the fail-closed limit an operator may set (ms): a frame shown later than this after its depth
#: frame is replaced by black. Above the default only on a machine too slow for it: a mask
#: that old can miss a moving hand by more than the margin (2 m/s x 0.1 s = 200 mm)
STALE_MS_RANGE = (20.0, 2000.0)
STALE_MS_HELP = ("fail-closed limit (default 100 ms): a projector frame later than this after its depth frame is "
                 "replaced by black; raise it only where the machine is too slow (docs/safety.md)")


@dataclass(frozen=True)
class SafetyConfig:
    """The safety masking's settings (see the module docstring; mm, s, px)."""

    policy: str = "mask"
    margin_mm: float = 25.0
    v_max_mps: float = 2.0              # ISO 13855's hand speed: for an intrusion without a velocity yet
    latency_s: float = 0.03             # depth frame -> light on the surface (pipeline + projector)
    settle_s: float = 3.0
    person_height_mm: float = 120.0     # higher above the surface than this: never settles
    move_mm: float = 6.0
    drift_mm: float = 2.0               # an intrusion whose centroid slides more than this is not still
    min_mm: float = 8.0
    k_sigma: float = 3.0
    grow_min_mm: float = 4.0            # hysteresis: pixels nearer than this + grow_k_sigma x sigma
    grow_k_sigma: float = 1.5           # join an intrusion they touch (its low edges: a resting hand)
    miss_area_mm2: float = 1500.0       # a hole in the depth smaller than this is a dropout, not a person
    bright_factor: float = 2.5          # the projector's light in the IR raises the depth noise
    subpixel: float = D435_SUBPIXEL
    baseline_mm: float = D435_BASELINE_MM
    z_near_mm: float = 250.0
    learn_frames: int = 1
    decimate: int = 2
    cell: int = 8
    blank_after_s: float | None = 0.1   # None: no fail-closed blank (tests of other things only)
    dim_level: float = 0.25

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"safety policy must be one of {', '.join(POLICIES)}, got {self.policy!r}")
        for name in ("margin_mm", "v_max_mps", "latency_s", "settle_s", "blank_after_s"):
            v = getattr(self, name)
            if v is None and name == "blank_after_s":
                continue
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"safety {name} must be a number >= 0, got {v!r}")

    def to_json(self) -> dict:
        return asdict(self)


def depth_rms_mm(z_mm, fx_px: float, baseline_mm: float = D435_BASELINE_MM, subpixel: float = D435_SUBPIXEL):
    """Intel's RMS depth error of a stereo depth camera at ``z_mm``: Z^2 * subpixel / (fx * baseline)."""
    return np.asarray(z_mm, np.float32) ** 2 * np.float32(subpixel / (fx_px * baseline_mm))


def _shift_or(dst: np.ndarray, src: np.ndarray, dx: int, dy: int) -> None:
    """dst |= src shifted by (dx, dy) cells (zeros come in)."""
    h, w = src.shape
    if abs(dx) >= w or abs(dy) >= h:
        return
    ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
    xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
    np.bitwise_or(dst[yd, xd], src[ys, xs], out=dst[yd, xd])


VEL_WINDOW_S = 0.03   # the longer of the two velocity baselines (one frame at 30 fps)


class IntrusionDetector:
    """See the module docstring. ``cal``: the calibration (depth model, ``T_color_depth``,
    ``T_proj_color``, projector model); ``depth_roi``: (x0, y0, x1, y1) of the depth frames
    given to :meth:`update`."""

    def __init__(self, cal, depth_roi, config: SafetyConfig | None = None) -> None:
        self.cfg = config or SafetyConfig()
        self.cal = cal
        x0, y0, x1, y1 = (int(v) for v in depth_roi)
        self.roi = (x0, y0, x1, y1)
        k = max(1, int(self.cfg.decimate))
        self.k = k
        K = np.asarray(cal.depth.K, np.float64)
        us = np.arange(x0, x1, k, dtype=np.float64)
        vs = np.arange(y0, y1, k, dtype=np.float64)
        from app.warp.geometry import invert_T, pixel_rays

        uu, vv = np.meshgrid(us, vs)
        self.rays = pixel_rays(cal.depth, uu, vv).astype(np.float32)       # (h, w, 3), z = 1
        self.shape = uu.shape
        self.fx = float(K[0, 0])
        T_proj_depth = np.asarray(cal.T_proj_color, np.float64) @ np.asarray(cal.T_color_depth, np.float64)
        self.R = T_proj_depth[:3, :3].astype(np.float32)
        self.t = T_proj_depth[:3, 3].astype(np.float32)
        self._T_depth_proj = invert_T(T_proj_depth)
        self.proj = cal.projector
        pw, ph = (int(v) for v in cal.projector.size)
        self.proj_size = (pw, ph)
        c = max(1, int(self.cfg.cell))
        self.cell = c
        self.grid_shape = (-(-ph // c), -(-pw // c))
        self.fp = float(np.asarray(cal.projector.K)[0, 0])
        self.pad = max(self.grid_shape) // 2
        self._padded = (self.grid_shape[0] + 2 * self.pad, self.grid_shape[1] + 2 * self.pad)
        self.reset()

    def reset(self) -> None:
        """Forget the workspace: the next ``learn_frames`` frames learn it again."""
        self._learn: list[np.ndarray] = []
        self.ref: np.ndarray | None = None
        self.valid_frac = None
        self.thr = None
        self._sigma = None
        self.lit = None
        self._still_ref = None
        self._still_since = None
        self._z_avg = None
        self._c_ref = None
        self._prev_int = None
        self._track: list = []                      # (t_s, centroid) of the intrusion's last frames
        self._prev_t = None
        self.mask: np.ndarray | None = None        # (gh, gw) bool, the last frame's projector mask
        self._fresh: np.ndarray | None = None      # the last frame's own mask (before the hold)
        self.masked_pct = 0.0
        self.intrusion_px = 0

    @property
    def learned(self) -> bool:
        return self.ref is not None

    def _thr(self, ref):
        """(the seed threshold, the growth threshold) per depth pixel (mm)."""
        cfg = self.cfg
        sigma = depth_rms_mm(ref, self.fx, cfg.baseline_mm, cfg.subpixel) * np.float32(cfg.bright_factor)
        self._sigma = sigma                        # (the still test's noise, kept with the thresholds)
        return (np.float32(cfg.min_mm) + np.float32(cfg.k_sigma) * sigma,
                np.float32(cfg.grow_min_mm) + np.float32(cfg.grow_k_sigma) * sigma)

    def _to_proj_cells(self, P: np.ndarray):
        """Grid cells (row, col) and Z of depth-frame points ``P`` (N, 3) in the projector."""
        Q = P @ self.R.T + self.t
        z = Q[:, 2]
        front = z > 1.0
        Q, z = Q[front], z[front]
        from app.warp.geometry import project

        u, v = project(self.proj, Q.astype(np.float64))
        # on the grid padded by ``pad`` cells each side: an intruder just outside the light
        # (seen by the depth camera, not yet by the projector) is swept into it by its motion
        ph, pw = self._padded
        p = self.pad
        ok = np.isfinite(u) & np.isfinite(v)
        col = np.floor((u[ok] + 0.5) / self.cell).astype(np.intp) + p
        row = np.floor((v[ok] + 0.5) / self.cell).astype(np.intp) + p
        z = z[ok]
        ok = (col >= 0) & (col < pw) & (row >= 0) & (row < ph)
        return row[ok], col[ok], z[ok]

    def _learn_lit(self) -> np.ndarray:
        """Depth pixels whose surface point the projector lights (from the model)."""
        P = (self.rays * self.ref[..., None]).reshape(-1, 3)
        lit = np.zeros(P.shape[0], bool)
        ok = self.ref.reshape(-1) > 0
        Q = P[ok] @ self.R.T + self.t
        from app.warp.geometry import project

        u, v = project(self.proj, Q.astype(np.float64))
        pw, ph = self.proj_size
        lit[np.nonzero(ok)[0]] = (u > -0.5) & (u < pw - 0.5) & (v > -0.5) & (v < ph - 0.5)
        return lit.reshape(self.shape)

    def update(self, depth_mm: np.ndarray, t_s: float) -> np.ndarray | None:
        """One raw depth frame (the ``depth_roi`` crop, mm, 0 = invalid) at ``t_s`` seconds:
        the projector mask (``grid_shape`` bool, True = cut), or None while the workspace
        is being learned (the caller shows nothing then: fail-closed)."""
        cfg = self.cfg
        k = self.k
        z = np.ascontiguousarray(depth_mm[::k, ::k], dtype=np.float32)
        valid = z > 0
        if self.ref is None:
            self._learn.append(z)
            if len(self._learn) < cfg.learn_frames:
                return None
            stack = np.stack(self._learn)
            vs = stack > 0
            self.valid_frac = vs.mean(axis=0).astype(np.float32)
            # the nearest of the frames' values (flying pixels and noise are learned as surface)
            near = np.where(vs, stack, np.inf).min(axis=0)
            self.ref = np.where(np.isfinite(near), near, 0).astype(np.float32)
            self.thr = self._thr(self.ref)
            self.lit = self._learn_lit()
            self._still_ref = self.ref.copy()
            self._still_since = np.full(self.shape, t_s, np.float32)
            self._z_avg = self.ref.copy()
            self._prev_int = np.zeros(self.shape, bool)
            self._c_ref = np.full((2,) + self.shape, np.nan, np.float32)
            self._learn = []
        ref, (thr, thr_grow) = self.ref, self.thr
        has_ref = ref > 0
        near = valid & has_ref & (z < ref - thr)
        missing = ~valid & (self.valid_frac >= 0.9) & self.lit
        k3 = np.ones((3, 3), np.uint8)
        near_u8 = cv2.morphologyEx(near.view(np.uint8), cv2.MORPH_OPEN, k3)
        miss_u8 = cv2.morphologyEx(missing.view(np.uint8), cv2.MORPH_OPEN, k3)
        near = near_u8.view(bool)
        missing = miss_u8.view(bool)
        seed = near
        if near.any():
            near = self._grow(near, valid & has_ref & (z < ref - thr_grow))
        if missing.any():
            # a hole is a person if it is large, or if it touches what is nearer (a dark sleeve
            # on a seen arm, the projector's light washing out the depth on a hand)
            touching = self._grow(near, missing) & missing if near.any() else False
            missing = self._large_holes(missing) | touching
        intr = near | missing
        # the model follows the static workspace: slowly where it agrees, at once where it is farther
        calm = valid & ~intr
        agree = calm & (np.abs(z - ref) < thr)
        np.copyto(ref, ref + np.float32(0.05) * (z - ref), where=agree)
        farther = calm & has_ref & (z > ref + thr)
        changed = farther.any()
        if changed:
            ref[farther] = z[farther]
        self.valid_frac += np.float32(0.02) * (valid.astype(np.float32) - self.valid_frac) * ~intr
        # the still test looks at a short running mean of the depth (noise / 3), restarted
        # where a pixel becomes an intrusion
        np.copyto(self._z_avg, self._z_avg + np.float32(STILL_ALPHA) * (z - self._z_avg), where=valid)
        new = intr & ~self._prev_int
        np.copyto(self._z_avg, z, where=new)
        self._prev_int = intr
        if intr.any():
            changed |= self._settle(z, seed, near, missing, intr, new, t_s)
        else:
            self._still_since.fill(t_s)
            np.copyto(self._still_ref, ref)
        if changed:
            self.thr = self._thr(ref)
        self.intrusion_px = int(np.count_nonzero(intr))
        return self._project(z, near, missing, intr, t_s)

    def _large_holes(self, missing: np.ndarray) -> np.ndarray:
        """The connected parts of ``missing`` whose area on the surface (mm^2, from the
        model's depth) is at least ``miss_area_mm2``: a D435 drops depth in blobs up to
        ~30 mm across on a textured table (docs/safety.md), a dark head is ~150 mm."""
        n, labels = cv2.connectedComponents(missing.view(np.uint8), connectivity=8)
        px_mm = self.ref * np.float32(self.k / self.fx)
        area = np.bincount(labels.ravel(), weights=(px_mm * px_mm).ravel(), minlength=n)
        keep = area >= self.cfg.miss_area_mm2
        keep[0] = False
        return keep[labels]

    @staticmethod
    def _grow(seed: np.ndarray, weak: np.ndarray) -> np.ndarray:
        """Hysteresis: the connected parts of ``weak | seed`` that hold a seed pixel."""
        both = (weak | seed).view(np.uint8)
        n, labels = cv2.connectedComponents(both, connectivity=8)
        keep = np.zeros(n, bool)
        keep[labels[seed]] = True
        keep[0] = False
        return keep[labels]

    def _settle(self, z, seed, near, missing, intr, new, t_s) -> bool:
        """The still test (module docstring) on the seed pixels (``seed``: the grown edges
        are noise-bound, under bright light a third of them flicker); True if the model changed."""
        cfg = self.cfg
        # moved: the running mean left the still reference by more than move_mm plus its noise
        lim = np.float32(cfg.move_mm) + np.float32(3.0 * np.sqrt(STILL_ALPHA / (2.0 - STILL_ALPHA))) * self._sigma
        zs = self._z_avg
        # (inside the seeds: their outline is where flying pixels and edge noise live)
        inner = cv2.erode(seed.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
        moved = inner & ~(np.abs(zs - self._still_ref) <= lim)
        np.copyto(self._still_ref, zs, where=moved)
        n, labels = cv2.connectedComponents(intr.view(np.uint8), connectivity=8)
        lab = labels.ravel()
        size = np.bincount(lab, minlength=n)
        n_moved = np.bincount(lab, weights=moved.ravel(), minlength=n)
        tall = np.bincount(lab, weights=(inner & (self.ref - z > cfg.person_height_mm)).ravel(), minlength=n)
        # a person-sized hole (black hair) keeps its component from settling; a smaller one at
        # its edge is its occlusion shadow (a box 60 mm tall leaves ~400 mm^2 without depth beside it)
        px_mm = self.ref * np.float32(self.k / self.fx)
        miss_mm2 = np.bincount(lab, weights=(missing * px_mm * px_mm).ravel(), minlength=n)
        # slid: the component's centroid on the surface (mm) left the one it had when its clock
        # started by more than drift_mm (a resting hand's drift; stable under edge flicker)
        n_seed = np.bincount(labels[seed], minlength=n)
        xy = self.rays[seed][:, :2] * z[seed][:, None]
        li = labels[seed]
        cx = np.bincount(li, weights=xy[:, 0], minlength=n) / np.maximum(n_seed, 1)
        cy = np.bincount(li, weights=xy[:, 1], minlength=n) / np.maximum(n_seed, 1)
        ref_x, ref_y = self._c_ref[0][seed], self._c_ref[1][seed]
        has = np.isfinite(ref_x)
        n_has = np.bincount(li, weights=has, minlength=n)
        rx = np.bincount(li[has], weights=ref_x[has], minlength=n) / np.maximum(n_has, 1)
        ry = np.bincount(li[has], weights=ref_y[has], minlength=n) / np.maximum(n_has, 1)
        slid = (n_has < 0.5 * n_seed) | (np.hypot(cx - rx, cy - ry) > cfg.drift_mm)
        reset = (n_moved > np.maximum(3, 0.01 * n_seed)) | (tall > np.maximum(2, 0.01 * n_seed)) | (miss_mm2 >= cfg.miss_area_mm2) | slid
        reset[0] = True
        self._still_since[reset[labels]] = t_s
        # the centroid a component had when its clock started, on its pixels (none elsewhere)
        self._c_ref[:, ~intr] = np.nan
        r_px = reset[labels] & intr
        self._c_ref[0][r_px] = cx[labels[r_px]]
        self._c_ref[1][r_px] = cy[labels[r_px]]
        # a pixel that just joined a component takes the component's clock
        if new.any():
            youngest = np.full(n, -np.inf, np.float32)
            np.maximum.at(youngest, labels[intr], self._still_since[intr])
            self._still_since[new] = youngest[labels[new]]
            nr = new & ~r_px
            self._c_ref[0][nr] = rx[labels[nr]]
            self._c_ref[1][nr] = ry[labels[nr]]
        settled = near & (t_s - self._still_since >= cfg.settle_s)
        if not settled.any():
            return False
        self.ref[settled] = z[settled]
        self.valid_frac[settled] = 1.0
        return True

    def _project(self, z, near, missing, intr, t_s) -> np.ndarray:
        cfg = self.cfg
        gh, gw = self.grid_shape
        marked = np.zeros(self._padded, np.uint8)
        zp_min = np.inf
        if near.any():
            P = self.rays[near] * z[near][:, None]
            r, c, zp = self._to_proj_cells(P)
            marked[r, c] = 1
            if zp.size:
                zp_min = min(zp_min, float(zp.min()))
        if missing.any():
            rays = self.rays[missing]
            zs = self.ref[missing]
            # along each ray from the surface to z_near, evenly in inverse depth
            n_s = 24
            inv = np.linspace(0.0, 1.0, n_s, dtype=np.float32)
            inv_far = 1.0 / np.maximum(zs, cfg.z_near_mm + 1.0)
            inv_z = inv_far[None, :] + inv[:, None] * (np.float32(1.0 / cfg.z_near_mm) - inv_far[None, :])
            P = (rays[None, :, :] / inv_z[:, :, None]).reshape(-1, 3)
            r, c, zp = self._to_proj_cells(P)
            marked[r, c] = 1
            if zp.size:
                zp_min = min(zp_min, float(zp.min()))
        if not marked.any():
            self._track = []
            self._prev_t = t_s
            return self._hold(np.zeros((gh, gw), bool), None)
        rows, cols = np.nonzero(marked)
        centroid = np.array([cols.mean(), rows.mean()])
        px_per_mm = self.fp / max(zp_min, 1.0)              # at the nearest intruding point
        cells_per_mm = px_per_mm / self.cell
        dt = (t_s - self._prev_t) if self._prev_t is not None else None
        dt = dt if dt is not None and 1e-4 < dt < 0.5 else None
        horizon = (dt if dt is not None else 1.0 / 30.0) + cfg.latency_s
        margin = cfg.margin_mm * cells_per_mm + 1.0
        out = marked.copy()
        vels = self._velocities(centroid, t_s, dt)
        for vel in vels:
            shift = 1.3 * vel * horizon
            n = int(np.ceil(np.abs(shift).max())) + 1
            for f in np.linspace(0.0, 1.0, n + 1)[1:]:
                _shift_or(out, marked, int(round(f * shift[0])), int(round(f * shift[1])))
        if vels:
            radius = margin + 0.5 * max(float(np.hypot(*v)) for v in vels) * horizon
        else:
            radius = margin + 1000.0 * cfg.v_max_mps * horizon * cells_per_mm
        self._prev_t = t_s
        dist = cv2.distanceTransform((out == 0).view(np.uint8), cv2.DIST_L2, 3)
        p = self.pad
        fresh = dist[p:p + gh, p:p + gw] <= radius
        return self._hold(fresh, fresh if vels else None)

    def _velocities(self, centroid: np.ndarray, t_s: float, dt: float | None) -> list:
        """The intrusion's velocities on the grid (cells per second) that the mask is swept
        along: from the frame before, and over the last ``VEL_WINDOW_S`` (at 90 fps one
        frame's centroid shift is mostly cell noise, and a growing intruder's can fall
        short; the sweep covers both). None known: an intrusion seen for the first time."""
        track = self._track
        vels = []
        if dt is not None and track:
            vels.append((centroid - track[-1][1]) / dt)
            for t_old, c_old in reversed(track[:-1]):
                span = t_s - t_old
                if span >= VEL_WINDOW_S:
                    if span < 0.5:
                        vels.append((centroid - c_old) / span)
                    break
        else:
            track.clear()
        track.append((t_s, centroid))
        del track[:-8]
        return vels

    def _hold(self, fresh: np.ndarray, keep: np.ndarray | None) -> np.ndarray:
        """The mask shown: this frame's and the last frame's prediction (a cell is given back
        to the content only after two depth frames without an intruder predicted in it: at a
        growing intruder's edge this frame's prediction can fall short of the last one's, and
        one frame's lost seed is covered). ``keep``: this frame's prediction for the next
        one (None for a first sighting's 2 m/s blanket, which the next frame's velocity
        replaces, and when no one is there)."""
        self.mask = fresh if self._fresh is None else fresh | self._fresh
        self._fresh = keep
        self.masked_pct = 100.0 * float(np.count_nonzero(self.mask)) / self.mask.size
        return self.mask


def cut_mask(image: np.ndarray, mask: np.ndarray, cell: int, policy: str = "mask", dim_level: float = 0.25) -> None:
    """Cut ``mask`` (a grid of ``cell`` x ``cell`` projector pixels, True = cut) from the
    projector frame ``image`` (in place) by the policy: ``mask`` black there; ``dim`` black
    there and the rest at ``dim_level``; ``blank`` all black (anyone in the light);
    ``off`` nothing."""
    if policy == "off" or not mask.any():
        return
    if policy == "blank":
        image[...] = 0
        return
    c = int(cell)
    h, w = image.shape[:2]
    rows = np.nonzero(mask.any(axis=1))[0]
    cols = np.nonzero(mask.any(axis=0))[0]
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    sub = mask[r0:r1, c0:c1]
    keep = cv2.resize((~sub).view(np.uint8), ((c1 - c0) * c, (r1 - r0) * c), interpolation=cv2.INTER_NEAREST)
    y0, x0 = r0 * c, c0 * c
    y1, x1 = min(h, r1 * c), min(w, c1 * c)
    keep = keep[:y1 - y0, :x1 - x0]
    region = image[y0:y1, x0:x1]
    if region.ndim == 3:
        np.multiply(region, keep[..., None], out=region)
    else:
        np.multiply(region, keep, out=region)
    if policy == "dim":
        cv2.convertScaleAbs(image, dst=image, alpha=float(dim_level))


class FailClosed:
    """The fail-closed rule and the reported state, shared by :class:`SafetyGate` (in the
    pipeline that shows) and :class:`RemoteSafety` (the parent of a child-process pipeline).

    ``fresh(t_read)``: a frame made from the depth frame read at ``t_read`` (perf_counter)
    goes to the projector now. ``stale(t_read)``: that frame is too old to be shown.
    ``check(projector)`` (every 10 ms, :class:`SafetyWatch`): black when no fresh frame
    went out for ``blank_after_s``. ``blank(projector, why)``: black now (once: while
    blanked nothing more is sent). A blank is not a frame shown: a pipeline's ``frames``
    counts only its pictures; ``state()["blanks"]`` counts the blanks. The next fresh
    frame brings the picture back. ``blank_after_s=None`` turns the rule off (tests of
    other things only)."""

    def __init__(self, config: "SafetyConfig | None" = None, on_event=None) -> None:
        self.config = config or SafetyConfig()
        self.on_event = on_event
        self._lock = threading.Lock()
        self._state = "blanked"
        self._why = "no depth yet"
        self._last_fresh: float | None = None      # perf_counter of the depth frame shown last
        self._blanked_at: float | None = None
        self.blanks = 0
        self.last_blank_ms: float | None = None    # depth frame read -> the black sent, last time

    @property
    def policy(self) -> str:
        return self.config.policy

    def _event(self, kind: str, message: str) -> None:
        if self.on_event is not None:
            try:
                self.on_event({"t": time.monotonic(), "kind": f"safety_{kind}", "message": message,
                               "safety": self.state()})
            except Exception:  # noqa: BLE001 - a listener must never stop the projection
                pass

    def stale(self, t_read: float | None, now: float | None = None) -> bool:
        """A frame from the depth frame read at ``t_read`` is too old to be shown (None: its
        age is unknown, so it is)."""
        limit = self.config.blank_after_s
        if limit is None:
            return False
        now = time.perf_counter() if now is None else now
        return t_read is None or now - t_read > limit

    def fresh(self, t_read: float) -> None:
        """A frame from the depth frame read at ``t_read`` (perf_counter) goes out now."""
        with self._lock:
            self._last_fresh = t_read
            self._blanked_at = None

    def blank(self, projector, why: str, now: float | None = None, force: bool = False) -> bool:
        """Black on ``projector`` now, unless it is black already (``force``: sent again, for a
        blank asked for on purpose, which a frame may have overtaken); True when it was sent."""
        now = time.perf_counter() if now is None else now
        with self._lock:
            if self._blanked_at is not None and not force:
                return False
            self._blanked_at = now
            last = self._last_fresh
        from app.live.watchdog import show_black

        self._set_state("blanked", why)
        show_black(projector)
        with self._lock:
            self.blanks += 1
            if last is not None:
                self.last_blank_ms = 1000.0 * (time.perf_counter() - last)
        return True

    def check(self, projector, now: float | None = None) -> bool:
        """Fail-closed: black on ``projector`` when no frame from a depth frame younger than
        ``blank_after_s`` went out; True when it blanked now. Called every 10 ms, it blanks
        12 ms early, so the black is sent within the limit."""
        limit = self.config.blank_after_s
        if limit is None:
            return False
        now = time.perf_counter() if now is None else now
        with self._lock:
            last = self._last_fresh
            if last is None or self._blanked_at is not None or now - last < limit - 0.012:
                return False
        return self.blank(projector, f"no depth for {1000 * (now - last):.0f} ms", now)

    def _set_state(self, state: str, why: str) -> None:
        with self._lock:
            old = self._state
            self._state, self._why = state, why
        if old != state:
            self._event(state, f"safety: {state}" + (f" ({why})" if why else ""))

    def _masked_pct(self) -> float:
        return 0.0

    def state(self) -> dict:
        """``{state: ok|masked|blanked, masked_pct, blank_ms, policy, why, blanks}`` (blank_ms:
        ms since the depth frame of the last picture shown, while blanked; else 0)."""
        with self._lock:
            state, why, last, blanks = self._state, self._why, self._last_fresh, self.blanks
        blank_ms = 0.0
        if state == "blanked" and last is not None:
            blank_ms = 1000.0 * (time.perf_counter() - last)
        return {"state": state, "masked_pct": round(float(self._masked_pct()), 3) if state == "masked" else 0.0,
                "blank_ms": round(blank_ms, 1), "policy": self.config.policy, "why": why, "blanks": blanks}


class SafetyGate(FailClosed):
    """The safety of one live pipeline (see the module docstring): ``process(depth_crop, t_s)``
    in the surface stage gives the frame's mask; ``apply(image, mask)`` cuts it from the
    projector frame after the remap; the fail-closed rule is :class:`FailClosed`'s.
    Thread-safe where the stages meet."""

    def __init__(self, cal, depth_roi, config: SafetyConfig | None = None, on_event=None) -> None:
        super().__init__(config, on_event)
        self.detector = IntrusionDetector(cal, depth_roi, self.config)
        self.why_refused = ""       # why apply() refused the last frame it refused

    def set_policy(self, policy: str) -> None:
        """``mask`` (default), ``dim``, ``blank`` or ``off`` (no masking: the operator's explicit
        choice; the fail-closed blank stays on)."""
        self.config = replace(self.config, policy=policy)      # ValueError for an unknown one
        self.detector.cfg = self.config
        self._event("policy", f"safety policy: {policy}" + (" (masking OFF)" if policy == "off" else ""))

    def _masked_pct(self) -> float:
        return self.detector.masked_pct

    # --- the surface stage ------------------------------------------------------------------------
    def process(self, depth_crop: np.ndarray, t_s: float):
        """The mask for this depth frame (``grid_shape`` bool; None: nothing may be shown yet;
        False: masking is off)."""
        if self.config.policy == "off":
            return False
        return self.detector.update(depth_crop, t_s)

    # --- the show stage ----------------------------------------------------------------------------
    def apply(self, image: np.ndarray, mask, t_read: float | None = None) -> bool:
        """Cut ``mask`` from ``image`` (in place) by the policy; False when nothing may be
        shown (the frame is older than the limit, or the workspace not learned yet): the
        caller sends :meth:`blank` instead. ``t_read`` None: no age limit (``step()``)."""
        if t_read is not None and self.stale(t_read):
            self.why_refused = f"depth frame {1000 * (time.perf_counter() - t_read):.0f} ms old"
            return False
        if mask is None:
            self.why_refused = "learning the workspace"
            return False
        if mask is False:
            self._set_state("ok", "masking off")
            return True
        if not mask.any():
            self._set_state("ok", "")
            return True
        policy = self.config.policy
        cut_mask(image, mask, self.detector.cell, policy, self.config.dim_level)
        self._set_state("masked", "someone is in the light: all black" if policy == "blank" else "")
        return True


class RemoteSafety(FailClosed):
    """The parent's side of a pipeline in a child process (:class:`app.live.process.ProcessPipeline`):
    the child masks (its own :class:`SafetyGate`, whose state it reports with each frame:
    :meth:`report`); here the fail-closed rule runs again on what reaches the projector
    (the camera read here to the frame shown here), so a child that dies or stalls goes
    black within ``blank_after_s``. ``send(policy)`` tells the child a new policy."""

    def __init__(self, config: SafetyConfig | None = None, send=None, on_event=None) -> None:
        super().__init__(config, on_event)
        self._send = send
        self._child: dict = {}

    def set_policy(self, policy: str) -> None:
        self.config = replace(self.config, policy=policy)      # ValueError for an unknown one
        if self._send is not None:
            self._send(policy)
        self._event("policy", f"safety policy: {policy}" + (" (masking OFF)" if policy == "off" else ""))

    def report(self, child_state: dict | None) -> None:
        """The child's safety state, with a frame shown here (its masking: ok or masked)."""
        if not child_state:
            return
        self._child = dict(child_state)
        st = child_state.get("state")
        if st in ("ok", "masked"):
            self._set_state(st, child_state.get("why", ""))

    def _masked_pct(self) -> float:
        return float(self._child.get("masked_pct", 0.0))


class SafetyWatch:
    """The fast fail-closed check: a daemon thread calling ``gate.check(projector)`` every
    ``period_s`` (10 ms; the pipeline's fault watchdog, 50 ms and 0.75 s, is too slow)."""

    def __init__(self, gate: FailClosed, projector, period_s: float = 0.01) -> None:
        from app.live.watchdog import Watchdog

        self._dog = Watchdog(lambda: gate.check(projector), period_s=period_s, name="live-safety")

    def start(self) -> "SafetyWatch":
        self._dog.start()
        return self

    def stop(self) -> None:
        self._dog.stop()
