"""Calibration health while live: how far the projected content now lands from where the
calibration puts it, from what the colour camera sees, continuously and cheaply.

The live pipeline knows, for every projector pixel of its coarse warp grid, the content
coordinate it shows (the warp's coarse map) and the point of the refined surface its ray
meets (``coarse_plane``, plane frame). Through the calibration's colour camera, that point
has a predicted camera pixel. So, on a working grid of projector pixels (about 480 across):

* expected(p) = the content at p (the content image, resampled through the coarse map):
  what the projector shows there;
* observed(p) = the colour frame at p's predicted camera pixel: what the camera sees there.

Where the calibration still holds, observed(p) is expected(p) seen through ambient light,
albedo, exposure and blur. Where the projector (or the camera) moved, the content that
pixel p shows lands elsewhere on the surface, and observed(p) = expected(p - d): the
content is displaced by d projector pixels. Both images are band-passed (a difference of
Gaussians: the ambient light, the albedo's slow changes, the exposure and the black level
go away, edges stay) and d is found by phase correlation (``cv2.phaseCorrelate``, gain
invariant) over the whole working window (the quadrants' own shifts are reported too, for a
turn about the projector's axis, which moves the quadrants apart but not the whole). The
displacement in mm on the surface is J d, with J the plane-frame (x, y) change per projector
pixel of the refined surface over the window (finite differences of ``coarse_plane``): the
same (x, y) measure as the landing error of :mod:`app.accuracy.evaluate`.

A freshly calibrated rig already shows a small offset (the calibration's own error and the
estimator's bias: blur, defocus); the first :data:`REFERENCE_CHECKS` good checks after a
start are its *reference*, and the *shift* is the change since then. Robust in time: the
shift is the length of the per-component median of the last three checks' shift vectors (one
odd check, a hand passing, moves nothing). A bump is flagged when that shift exceeds
``threshold_mm`` (1 mm) in ``persist`` (2) consecutive checks, so a step is flagged at the
third check after it (0.75 s at 4 Hz); the flag clears when ``persist`` consecutive checks are
below half the threshold (or on :meth:`HealthMonitor.reset_reference`, after a
re-registration). A check is skipped (not counted either way) while the content changed in
the last ``settle_s`` (the camera still sees the previous image), when the content has too
little structure to align (a blank or uniform image), or when the correlation is weak (a hand
over the content, the projector blanked).

Cost: on the live path, :meth:`HealthMonitor.offer` keeps references to what the pipeline
already made (no copy, no work); the check runs on the monitor's own thread at ``rate_hz``
(default 4 Hz), a few ms each at full resolution. Qt-free: :meth:`status` is a JSON-ready
dict, ``on_event`` is called with each change (``bump`` / ``cleared``).
"""

from __future__ import annotations

import math
import threading
import time
import warnings
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from app.warp.geometry import project, transform

#: good checks averaged into the reference offset after a start
REFERENCE_CHECKS = 5
#: working grid width in samples (projector pixels are sampled every ``w / WORK_WIDTH``)
WORK_WIDTH = 480
#: the band-pass: blur of the working images (samples) and of their local mean
SIGMA_FINE = 1.0
SIGMA_COARSE = 6.0
#: a phase correlation response below this is no measurement (a uniform or covered area)
MIN_RESPONSE = 0.05
#: the monitor's thread uses at most this share of one core (it checks less often where a check is slow)
MAX_DUTY = 0.1


@dataclass
class Check:
    """One check's result. ``shift_px`` (projector px) and ``shift_xy_mm`` (plane frame) of
    the whole window; ``tile_mm`` the quadrants' shift magnitudes (mm, NaN where none);
    ``offset_mm``: the robust displacement magnitude before the reference is subtracted."""

    t_s: float
    shift_px: tuple[float, float]
    shift_xy_mm: tuple[float, float]
    response: float
    offset_mm: float
    tile_mm: list
    elapsed_ms: float


class HealthMonitor:
    """See the module docstring.

    Args:
        cal: the calibration (its colour camera model); area: the projection area
            (``T_color_plane``); grid: the pipeline's content grid; us, vs: the warp's
            coarse projector sample positions (``warper.us``, ``warper.vs``).
        rate_hz: checks per second of the monitor's thread.
        threshold_mm: the shift that is a bump; persist: consecutive checks over it.
        settle_s: checks wait this long after the content changed.
        on_event: called (any thread) with a dict on each change: ``{"event": "bump", ...}``
            or ``{"event": "cleared", ...}``.
    """

    def __init__(self, cal, area, grid, us, vs, rate_hz: float = 4.0, threshold_mm: float = 1.0,
                 persist: int = 2, settle_s: float = 0.3, on_event=None) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
        if not threshold_mm > 0:
            raise ValueError(f"threshold_mm must be positive, got {threshold_mm!r}")
        self.cal = cal
        self.camera = cal.camera
        self.T_color_plane = np.asarray(area.T_color_plane, np.float64)
        self.grid = grid
        self.us = np.asarray(us, np.float64)
        self.vs = np.asarray(vs, np.float64)
        self.rate_hz = float(rate_hz)
        self.threshold_mm = float(threshold_mm)
        self.persist = max(1, int(persist))
        self.settle_s = float(settle_s)
        self.on_event = on_event
        pw, ph = cal.projector.size
        self.spacing = max(1.0, pw / WORK_WIDTH)
        nw, nh = max(8, int(round(pw / self.spacing))), max(8, int(round(ph / self.spacing)))
        # working sample j sits at projector px (j + 0.5) * spacing - 0.5; as a fractional
        # index into the coarse grid (for cv2.remap of the coarse arrays)
        u = (np.arange(nw) + 0.5) * self.spacing - 0.5
        v = (np.arange(nh) + 0.5) * self.spacing - 0.5
        step_u = self.us[1] - self.us[0]
        step_v = self.vs[1] - self.vs[0]
        iu, iv = np.meshgrid(((u - self.us[0]) / step_u).astype(np.float32),
                             ((v - self.vs[0]) / step_v).astype(np.float32))
        self._iu, self._iv = iu, iv
        self._lock = threading.Lock()
        self._pending = None          # (frameset, content, coarse, coarse_plane, t_offer)
        self._content_ref = None      # the content image the checks compare with
        self._content_since: float | None = None
        self._content_small = None    # (id, blurred grey content)
        self.reference_xy_mm: np.ndarray | None = None
        self._ref_samples: list = []
        self._ref_tiles: list = []
        self._over = 0
        self._under = 0
        self.flagged = False
        self.flagged_at_s: float | None = None
        self.checks = 0
        self.skipped = 0
        self.alarms = 0
        self.last: Check | None = None
        #: the last check's robust shift since the reference (mm), None while learning
        self.last_shift_mm: float | None = None
        self.last_reason: str | None = None
        self._history: deque = deque(maxlen=8)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()

    @classmethod
    def for_pipeline(cls, pipeline, **kwargs) -> "HealthMonitor":
        """A monitor for a :class:`~app.live.pipeline.LivePipeline`'s calibration, area,
        content grid and warp grid (attach it with ``pipeline.attach_health``)."""
        w = pipeline.warper
        return cls(pipeline.cal, pipeline.area, pipeline.grid, w.us, w.vs, **kwargs)

    # --- the live path's side: keep references, nothing more ---------------------------------
    def offer(self, frameset, content, coarse, coarse_plane) -> None:
        """What the pipeline just showed (its frame set, the content image, the frame's
        coarse map and refined surface points): references only, the newest kept."""
        if frameset is None or content is None or coarse is None or coarse_plane is None:
            return
        with self._lock:
            self._pending = (frameset, content, coarse, coarse_plane)

    # --- the monitor's side ------------------------------------------------------------------
    def check_pending(self) -> Check | None:
        """Check the newest offered frame (None when none came since, or it was skipped)."""
        with self._lock:
            item, self._pending = self._pending, None
        if item is None:
            return None
        return self.check(*item)

    def check(self, frameset, content, coarse, coarse_plane) -> Check | None:
        """One check (see the module docstring); updates the flag. None when skipped
        (``last_reason`` says why)."""
        t0 = time.perf_counter()
        t_s = _frame_time_s(frameset)
        if content is not self._content_ref:     # held, so its id is never another's
            self._content_ref = content
            self._content_since = t_s
            self._content_small = None
        if self._content_since is not None and t_s - self._content_since < self.settle_s:
            return self._skip("the content changed just now")
        color = getattr(frameset, "color", None)
        if color is None or getattr(color, "ndim", 0) < 2:
            return self._skip("no colour frame")
        m = self._measure(color, content, coarse, coarse_plane)
        if isinstance(m, str):
            return self._skip(m)
        d_px, d_xy, response, tiles_xy = m
        self.checks += 1
        # the reference: the first good checks after a start
        if self.reference_xy_mm is None:
            self._ref_samples.append(d_xy)
            self._ref_tiles.append(tiles_xy)
            if len(self._ref_samples) >= REFERENCE_CHECKS:
                self.reference_xy_mm = np.median(np.array(self._ref_samples), axis=0)
                with warnings.catch_warnings():       # a quadrant never measured stays NaN
                    warnings.simplefilter("ignore", RuntimeWarning)
                    self._ref_tile_xy = np.nanmedian(np.array(self._ref_tiles), axis=0)
        ref = self.reference_xy_mm
        ref_t = getattr(self, "_ref_tile_xy", None)
        offset = float(np.linalg.norm(d_xy))
        tile_mm = [None] * len(tiles_xy)
        if ref is not None:
            rel_t = np.linalg.norm(tiles_xy - ref_t, axis=1)
            tile_mm = [None if not np.isfinite(x) else round(float(x), 3) for x in rel_t]
        check = Check(t_s=t_s, shift_px=(float(d_px[0]), float(d_px[1])),
                      shift_xy_mm=(float(d_xy[0]), float(d_xy[1])), response=float(response), offset_mm=offset,
                      tile_mm=tile_mm, elapsed_ms=1000.0 * (time.perf_counter() - t0))
        self.last = check
        self.last_reason = None
        if ref is not None:
            # robust in time: the median (per component) of the last three shift vectors
            self._history.append(d_xy - ref)
            med = np.median(np.array(list(self._history)[-3:]), axis=0)
            shift = float(np.linalg.norm(med))
            self.last_shift_mm = shift
            self._update_flag(shift, t_s)
        return check

    def _skip(self, why: str) -> None:
        self.skipped += 1
        self.last_reason = why
        return None

    def _update_flag(self, shift: float, t_s: float) -> None:
        if shift > self.threshold_mm:
            self._over += 1
            self._under = 0
        elif shift < 0.5 * self.threshold_mm:
            self._under += 1
            self._over = 0
        else:
            self._over = self._under = 0
        if not self.flagged and self._over >= self.persist:
            self.flagged = True
            self.flagged_at_s = t_s
            self.alarms += 1
            self._emit({"event": "bump", "shift_mm": round(shift, 3), "t_s": t_s})
        elif self.flagged and self._under >= self.persist:
            self.flagged = False
            self._emit({"event": "cleared", "shift_mm": round(shift, 3), "t_s": t_s})

    def _emit(self, ev: dict) -> None:
        cb = self.on_event
        if cb is not None:
            try:
                cb(ev)
            except Exception:  # a listener's failure is not the monitor's
                pass

    @property
    def shift_mm(self) -> float | None:
        """The robust shift since the reference (mm): the length of the per-component median of
        the last three checks' shift vectors (None while learning)."""
        return self.last_shift_mm

    def reset_reference(self) -> None:
        """Take a new reference from the next checks (after a re-registration or a
        deliberate move); clears the flag."""
        self.reference_xy_mm = None
        self._ref_samples, self._ref_tiles = [], []
        self._history.clear()
        self.last_shift_mm = None
        self._over = self._under = 0
        was = self.flagged
        self.flagged = False
        self.flagged_at_s = None
        if was:
            self._emit({"event": "cleared", "shift_mm": None, "t_s": None, "why": "new reference"})

    def status(self) -> dict:
        """JSON-ready: ``state`` (``learning``: taking its reference; ``ok``; ``bumped``),
        ``shift_mm`` (since the reference), ``offset_mm`` (absolute, last check),
        ``threshold_mm``, counts and the last skip's reason."""
        last = self.last
        state = "bumped" if self.flagged else ("learning" if self.reference_xy_mm is None else "ok")
        s = self.shift_mm
        return {"state": state, "bumped": self.flagged,
                "shift_mm": None if s is None else round(s, 3),
                "offset_mm": None if last is None else round(last.offset_mm, 3),
                "shift_xy_mm": None if last is None or self.reference_xy_mm is None else
                [round(float(last.shift_xy_mm[i] - self.reference_xy_mm[i]), 3) for i in (0, 1)],
                "threshold_mm": self.threshold_mm, "checks": self.checks, "skipped": self.skipped,
                "alarms": self.alarms, "flagged_at_s": self.flagged_at_s,
                "check_ms": None if last is None else round(last.elapsed_ms, 2), "skip_reason": self.last_reason,
                "rate_hz": self.rate_hz}

    # --- the thread ------------------------------------------------------------------------
    def start(self) -> "HealthMonitor":
        """Check the newest offered frame ``rate_hz`` times a second, on a thread of its own."""
        if self._thread is not None:
            return self
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="health-monitor", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        th, self._thread = self._thread, None
        if th is not None:
            th.join(timeout_s)

    def _loop(self) -> None:
        from app.system.threads import lower_thread

        lower_thread()          # below the live threads and the GUI (nice 10 where the OS allows)
        period = 1.0 / self.rate_hz
        wait = period
        while not self._stop.wait(wait):
            t0 = time.perf_counter()
            try:
                self.check_pending()
            except Exception as exc:  # a check that fails is skipped, never the thread's end
                self._skip(f"check failed: {type(exc).__name__}: {exc}")
            dt = time.perf_counter() - t0
            # at most MAX_DUTY of one core: a slow machine checks less often, Live keeps its speed
            wait = max(period - dt, dt / MAX_DUTY - dt, 0.0)

    # --- the measurement -------------------------------------------------------------------
    def _measure(self, color, content, coarse, coarse_plane):
        coarse = np.asarray(coarse, np.float32)
        cp = np.asarray(coarse_plane, np.float64)
        if coarse.shape[:2] != (len(self.vs), len(self.us)) or cp.shape[:2] != coarse.shape[:2]:
            return "the warp grid does not match the monitor's"
        iu, iv = self._iu, self._iv
        # content coordinates and camera pixels at the working samples
        inside = (coarse[..., 0] > -1.0e5).astype(np.float32)
        cx = cv2.remap(np.ascontiguousarray(coarse[..., 0]), iu, iv, cv2.INTER_LINEAR)
        cy = cv2.remap(np.ascontiguousarray(coarse[..., 1]), iu, iv, cv2.INTER_LINEAR)
        ins = cv2.remap(inside, iu, iv, cv2.INTER_LINEAR) > 0.999
        finite = np.all(np.isfinite(cp), axis=2)
        Pc = transform(self.T_color_plane, np.where(finite[..., None], cp, 0.0).reshape(-1, 3))
        ucam, vcam = project(self.camera, Pc)
        ucam = ucam.reshape(finite.shape).astype(np.float32)
        vcam = vcam.reshape(finite.shape).astype(np.float32)
        ok = finite & np.isfinite(ucam) & np.isfinite(vcam)
        ucam[~ok] = -1e4
        vcam[~ok] = -1e4
        mu = cv2.remap(ucam, iu, iv, cv2.INTER_LINEAR)
        mv = cv2.remap(vcam, iu, iv, cv2.INTER_LINEAR)
        okw = cv2.remap(ok.astype(np.float32), iu, iv, cv2.INTER_LINEAR) > 0.999
        h, w = color.shape[:2]
        okw &= (mu > 2) & (mu < w - 3) & (mv > 2) & (mv < h - 3)
        if ins.sum() < 400:
            return "too little of the content is shown"
        # the working window: the content's samples and a margin of black around them
        rows, cols = np.nonzero(ins.any(axis=1))[0], np.nonzero(ins.any(axis=0))[0]
        m = int(3 * SIGMA_COARSE)
        r0, r1 = max(0, rows[0] - m), min(ins.shape[0], rows[-1] + 1 + m)
        c0, c1 = max(0, cols[0] - m), min(ins.shape[1], cols[-1] + 1 + m)
        sl = (slice(r0, r1), slice(c0, c1))
        valid = okw[sl]
        if valid.mean() < 0.8:
            return "the camera does not see enough of the content"
        # expected: the content (grey, blurred to the working sampling) at the samples
        if self._content_small is None or self._content_small[0] is not content:
            g = cv2.cvtColor(content, cv2.COLOR_BGR2GRAY) if content.ndim == 3 else content
            sx = self.grid.scale[0]
            blur_mm = max(self._mm_per_sample(cp), self._camera_mm_per_px(cp))   # the coarser of the two
            sig = max(0.5, 0.5 * blur_mm * sx)
            self._content_small = (content, cv2.GaussianBlur(g.astype(np.float32), (0, 0), sig))
        gcont = self._content_small[1]
        exp = cv2.remap(gcont, cx[sl], cy[sl], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        exp[~ins[sl]] = 0.0
        # observed: the colour frame (grey, linearised roughly, blurred) at the predicted pixels
        cam_mm_px = self._camera_mm_per_px(cp)
        sig_c = max(0.5, 0.5 * max(self._mm_per_sample(cp), cam_mm_px) / max(cam_mm_px, 1e-6))
        # only the part of the colour frame the window's samples look at
        um, vm = mu[sl][valid], mv[sl][valid]
        pad = int(np.ceil(3 * sig_c)) + 2
        x0, x1 = max(0, int(um.min()) - pad), min(w, int(np.ceil(um.max())) + pad + 1)
        y0, y1 = max(0, int(vm.min()) - pad), min(h, int(np.ceil(vm.max())) + pad + 1)
        crop = color[y0:y1, x0:x1]
        gc = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY) if crop.ndim == 3 else crop
        gcf = cv2.GaussianBlur(gc.astype(np.float32), (0, 0), sig_c)
        obs = cv2.remap(gcf, mu[sl] - np.float32(x0), mv[sl] - np.float32(y0), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        a, b = _bandpass(exp, valid), _bandpass(obs, valid)
        if float(a.std()) < 1e-3 or float(b.std()) < 1e-3:
            return "the content has too little structure to align"
        win = cv2.createHanningWindow((a.shape[1], a.shape[0]), cv2.CV_32F)
        (dx, dy), resp = cv2.phaseCorrelate(a, b, win)
        if not resp >= MIN_RESPONSE:
            return f"weak correlation ({resp:.3f})"
        J = self._jacobian(cp, r0, r1, c0, c1)
        d_px = np.array([dx, dy]) * self.spacing
        d_xy = J @ d_px
        # the quadrants: the same, robustly combined by the caller
        tiles = []
        hh, ww = a.shape
        for (ra, rb) in ((0, hh // 2), (hh // 2, hh)):
            for (ca, cb) in ((0, ww // 2), (ww // 2, ww)):
                ta, tb = a[ra:rb, ca:cb], b[ra:rb, ca:cb]
                if ta.shape[0] < 32 or ta.shape[1] < 32 or float(ta.std()) < 1e-3:
                    tiles.append((np.nan, np.nan))
                    continue
                tw = cv2.createHanningWindow((ta.shape[1], ta.shape[0]), cv2.CV_32F)
                (tx, ty), tr = cv2.phaseCorrelate(np.ascontiguousarray(ta), np.ascontiguousarray(tb), tw)
                if not tr >= max(MIN_RESPONSE, 0.5 * resp) or max(abs(tx), abs(ty)) > 0.1 * min(ta.shape):
                    tiles.append((np.nan, np.nan))      # a weak or implausible peak (a periodic content)
                    continue
                Jt = self._jacobian(cp, r0 + ra, r0 + rb, c0 + ca, c0 + cb)
                tiles.append(tuple(Jt @ (np.array([tx, ty]) * self.spacing)))
        return d_px, d_xy, resp, np.array(tiles, np.float64)

    def _mm_per_sample(self, cp: np.ndarray) -> float:
        """Median plane distance (mm) between neighbouring working samples."""
        d = np.linalg.norm(np.diff(cp[..., :2], axis=1), axis=2)
        d = d[np.isfinite(d)]
        step = float(self.us[1] - self.us[0])
        return float(np.median(d)) / step * self.spacing if d.size else 1.0

    def _camera_mm_per_px(self, cp: np.ndarray) -> float:
        """Roughly how many mm of the surface a colour pixel covers (at the surface's median distance)."""
        finite = np.all(np.isfinite(cp), axis=2)
        if not finite.any():
            return 1.0
        Pc = transform(self.T_color_plane, cp[finite])
        return float(np.median(Pc[:, 2])) / float(self.camera.K[0, 0])

    def _jacobian(self, cp: np.ndarray, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        """d(plane x, y) / d(projector u, v) (mm per px), median over the coarse cells of the
        working window rows r0:r1, columns c0:c1."""
        step_u = float(self.us[1] - self.us[0])
        step_v = float(self.vs[1] - self.vs[0])
        # the window's projector pixels -> coarse indices
        def idx(a, b, pos, step, n):
            lo = int(np.clip(math.floor(((a + 0.5) * self.spacing - 0.5 - pos[0]) / step), 0, n - 2))
            hi = int(np.clip(math.ceil(((b + 0.5) * self.spacing - 0.5 - pos[0]) / step), lo + 1, n - 1))
            return lo, hi
        j0, j1 = idx(r0, r1, self.vs, step_v, len(self.vs))
        i0, i1 = idx(c0, c1, self.us, step_u, len(self.us))
        sub = cp[j0:j1 + 1, i0:i1 + 1, :2]
        du = (sub[:, 1:] - sub[:, :-1]) / step_u
        dv = (sub[1:] - sub[:-1]) / step_v
        Ju = np.nanmedian(du.reshape(-1, 2), axis=0)
        Jv = np.nanmedian(dv.reshape(-1, 2), axis=0)
        J = np.stack([Ju, Jv], axis=1)
        return np.where(np.isfinite(J), J, 0.0)


def _bandpass(img: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Difference of Gaussians, normalised by its spread; invalid samples are 0."""
    f = cv2.GaussianBlur(img, (0, 0), SIGMA_FINE)
    c = cv2.GaussianBlur(img, (0, 0), SIGMA_COARSE)
    d = (f - c).astype(np.float32)
    d[~valid] = 0.0
    s = float(d[valid].std()) if valid.any() else 0.0
    if s > 0:
        d /= s
    return np.ascontiguousarray(d)


def _frame_time_s(frameset) -> float:
    t = getattr(frameset, "color_timestamp_ms", None)
    if t is None:
        return time.monotonic()
    return float(t) / 1000.0
