"""The photometric model of a projector on a surface, learned from captures, and the
live compensation made from it.

Model (per projector pixel p and colour channel c, in the camera's linear light):

    lin(C) = a[p, c] + k[p, c] * f_c(L)

``C`` is the camera's 8-bit value where pixel p lands, ``L`` the projector level
shown, ``lin(C) = (C / 255) ** camera_gamma`` the camera's response undone (its
frames are encoded like sRGB: ``CAMERA_GAMMA``; pass another where a camera is known
to differ),
``a`` the light there with the projector black (room light plus the projector's
black level), ``k`` what the projector adds at full level (its brightness there
times the surface's reflectance as the camera sees it), ``f_c`` the projector's
response curve (0 at level 0, 1 at 255; one per channel, the same everywhere).

Everything is measured through a ``FrameSource`` and a ``ProjectorOutput``
(:func:`capture_levels`: full-frame grey levels) and the camera-to-projector pixel
mapping the calibration and the refined depth give (:func:`camera_map`); ``a`` and ``k``
are fitted per pixel over all levels (least squares), ``f_c`` is the median over the
pixels of the normalised response.

Compensation (:class:`Compensator`): content value ``x`` (0..255 per channel) should
look, in the camera, like ``T_c(x) = lo_c + (hi_c - lo_c) x / 255`` everywhere: the
content as drawn, on a surface of one colour (the mean tint of this one: a viewer's
eye, like a camera's white balance, adapts to it). The projector level that gives it
is ``L = f^-1((lin(T_c(x)) - a) / k)``.

Clipping rule, global brightness scaling (:func:`_targets`): one white ``hi_c`` and one
black ``lo_c`` for the whole area, per channel. A projector only adds light: a pixel
can show ``T`` only between its black ``a`` and its white ``a + k``. The white is the
one that leaves the fewest pixels out of reach (too dim to reach the white, or so
bright in the room light alone that content ``UNIFORM_FROM`` would look brighter
there), the brightest of those; the black is as low as keeps content ``UNIFORM_FROM``
and up above all but ``clip_pct`` % of the room light, and at most half the white.
Content from ``UNIFORM_FROM`` up thus looks the same everywhere but on the clipped
share; darker content is as dark as each pixel's room light lets it be (no projector
can take light away). The whole picture is as dim as its dimmest part needs; no
contrast is given up locally. ``clipped_pct`` counts the pixel-channels out of reach.
Where the surface is beyond the projector's reach (a bright room on a contrasty print)
the correction is made for a milder surface (``strength`` < 1, :func:`_shrunk`): by
default the strength under which the model predicts the most uniform grey.

Per live frame this is three 8-bit operations over the part of the projector frame
that can show content (:meth:`Compensator.apply`), after one table on the content
each time it changes (:meth:`Compensator.prepare`: ``u = LUT_in[x]``, the target in
linear light, which the pre-warp then resamples): ``u - A`` (the room light), ``x S``
(the gain; OpenCV saturates: that is the clipping), ``LUT_out`` (the projector's
response undone).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from app.devices.sync import exposure_locked, frame_change, projector_lag, read_until_changed, small_grey
from app.warp.geometry import project, transform

#: projector levels shown to learn the model (black and white and grey levels between)
LEVELS = (0, 40, 80, 120, 160, 208, 255)
#: camera values at or above this count as saturated (the model is blind there)
SATURATED = 250
#: a pixel whose white and black differ by fewer camera levels than this is not lit usefully
MIN_CONTRAST = 4.0
DEFAULT_CLIP_PCT = 2.0
#: content values from this one up look the same everywhere (below it, each pixel as dark as
#: its room light lets it: a projector cannot take light away)
UNIFORM_FROM = 96
#: the camera's response: its frames are gamma-encoded like sRGB (a D435's colour stream)
CAMERA_GAMMA = 2.2
#: strengths of the correction tried (1: full), and the content grey whose predicted
#: uniformity picks one
STRENGTHS = (1.0, 0.85, 0.7, 0.55, 0.4)
GREY_CHECK = 128
#: rows per strip of the live correction
STRIP_ROWS = 64


class PhotometricError(RuntimeError):
    """The model cannot be learned here (one line, what to do)."""


# --- the camera-to-projector mapping ------------------------------------------------------

def camera_map(cal, area, coarse_plane: np.ndarray, us: np.ndarray, vs: np.ndarray, size: tuple[int, int]
               ) -> tuple[np.ndarray, np.ndarray]:
    """Colour-camera pixel (x, y) of every pixel of a ``size`` (w, h) image laid over the
    projector frame (a model grid: the projector's size or a fraction of it), from the
    warp's surface points (``coarse_plane``: (ny, nx, 3) plane-frame mm on the projector
    pixels ``us`` x ``vs``, NaN where a ray missed) and the calibration's colour camera.
    Returns float32 maps for ``cv2.remap``; -1 where nothing is known."""
    ny, nx = coarse_plane.shape[:2]
    P = transform(area.T_color_plane, coarse_plane.reshape(-1, 3).astype(np.float64))
    ok = np.all(np.isfinite(P), axis=1)
    u = np.full(P.shape[0], np.nan)
    v = np.full(P.shape[0], np.nan)
    if ok.any():
        u[ok], v[ok] = project(cal.camera, P[ok])
    cu = u.reshape(ny, nx).astype(np.float32)
    cv_ = v.reshape(ny, nx).astype(np.float32)
    w, h = size
    pw, ph = cal.projector.size
    # model pixel centres in projector pixels, then as fractional indices of the coarse grid
    xs = (np.arange(w) + 0.5) * pw / w - 0.5
    ys = (np.arange(h) + 0.5) * ph / h - 0.5
    fx = np.interp(xs, us, np.arange(nx)).astype(np.float32)
    fy = np.interp(ys, vs, np.arange(ny)).astype(np.float32)
    FX, FY = np.meshgrid(fx, fy)
    mx = cv2.remap(cu, FX, FY, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    my = cv2.remap(cv_, FX, FY, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    bad = ~(np.isfinite(mx) & np.isfinite(my))
    mx[bad] = -1.0
    my[bad] = -1.0
    return mx, my


# --- captures ----------------------------------------------------------------------------

def capture_levels(source, projector, levels=LEVELS, frames: int = 2, settle_frames: int | None = None
                   ) -> list[np.ndarray]:
    """Show each full-frame grey ``level`` and return the camera's mean colour frame
    (float32, ``frames`` frames averaged) of each, the exposure locked throughout. The
    projector's lag is measured (once per camera, :func:`app.devices.sync.projector_lag`)
    and its settle frames are read and dropped after each show; the white, shown last,
    must differ from the black by half the measured contrast, else reading goes on
    (a projector slower than measured)."""
    lag = projector_lag(source, projector)
    settle = lag.settle_frames if settle_frames is None else settle_frames
    w, h = projector.size
    out = []
    black_small = None
    with exposure_locked(source):
        for level in levels:
            projector.show(np.full((h, w), int(level), np.uint8))
            for _ in range(settle):
                source.read()
            fs = source.read()
            if level == levels[0]:
                black_small = small_grey(fs.color)
            elif level == levels[-1] and frame_change(small_grey(fs.color), black_small) < 0.5 * lag.contrast_dn:
                fs, _ = read_until_changed(source, black_small, 0.5 * lag.contrast_dn)
            acc = fs.color.astype(np.float32)
            for _ in range(frames - 1):
                acc += source.read().color
            out.append(acc / np.float32(frames))
    return out


# --- the model ------------------------------------------------------------------------------

def _response_table(levels, f_levels: np.ndarray) -> np.ndarray:
    """(256,) response from its values at ``levels``: monotone, interpolated in the
    f ** (1 / 2.2) domain (nearly straight for a projector's power-law curve)."""
    f = np.maximum.accumulate(np.clip(np.asarray(f_levels, np.float64), 0.0, 1.0))
    f[0], f[-1] = 0.0, 1.0
    g = np.interp(np.arange(256), np.asarray(levels, np.float64), f ** (1 / 2.2))
    return g ** 2.2


@dataclass
class PhotometricModel:
    """See the module docstring. Arrays are on a model grid over the projector frame
    (``shape`` (h, w), a fraction of the projector's size; the compensation tables are
    made at the projector's size from it)."""

    projector_size: tuple[int, int]
    camera_gamma: float
    response: np.ndarray          # (3, 256) f_c(L)
    a: np.ndarray                 # (h, w, 3) float32, linear camera units
    k: np.ndarray                 # (h, w, 3) float32
    valid: np.ndarray             # (h, w) bool: seen by the camera, lit, not saturated
    report: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return self.valid.shape

    def compensator(self, area_mask: np.ndarray | None = None, clip_pct: float = DEFAULT_CLIP_PCT,
                    uniform_from: int = UNIFORM_FROM, strength: float | None = None) -> "Compensator":
        """The live compensation (:class:`Compensator`) under the clipping rule, with the
        targets chosen over ``area_mask`` (model grid, bool: the correction area;
        default: every valid pixel)."""
        return Compensator(self, area_mask, clip_pct, uniform_from, strength)


def fit_model(captures: list[np.ndarray], levels, maps: tuple[np.ndarray, np.ndarray],
              projector_size: tuple[int, int], camera_gamma: float = CAMERA_GAMMA) -> PhotometricModel:
    """Fit :class:`PhotometricModel` from the camera frames of full-frame ``levels``
    (:func:`capture_levels`) and the model grid's camera pixels (:func:`camera_map`)."""
    levels = tuple(int(v) for v in levels)
    if levels[0] != 0 or levels[-1] != 255 or len(levels) < 3 or list(levels) != sorted(set(levels)):
        raise ValueError(f"levels must rise from 0 to 255 with at least one between, got {levels}")
    mx, my = maps
    seen = mx >= 0
    S = np.stack([cv2.remap(np.ascontiguousarray(c, np.float32), mx, my, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE) for c in captures])   # (n, h, w, 3)
    black, white = S[0], S[-1]
    contrast = (white - black).min(axis=2)
    saturated = (white >= SATURATED).any(axis=2)
    valid = seen & (contrast >= MIN_CONTRAST) & ~saturated
    n_seen = int(seen.sum())
    if n_seen == 0:
        raise PhotometricError("no projector pixel lands in the camera's view: check the calibration and the area")
    if valid.sum() < 0.5 * n_seen:
        why = ("the camera saturates on white: lower its exposure" if saturated[seen].mean() > 0.25 else
               "the projector's light is barely visible: darken the room or raise the camera's exposure")
        raise PhotometricError(f"only {100 * valid.sum() / n_seen:.0f} % of the projector's pixels give a usable "
                               f"response: {why}")
    gamma = float(camera_gamma)
    lin = (np.clip(S, 0.0, 255.0) / np.float32(255.0)) ** np.float32(gamma)
    den = np.maximum(lin[-1] - lin[0], 1e-6)
    response = np.zeros((3, 256))
    for c in range(3):
        v = valid & ((white - black)[..., c] >= 3 * MIN_CONTRAST)
        use = v if v.sum() >= 100 else valid
        f_levels = [float(np.median(((lin[i] - lin[0]) / den)[..., c][use])) for i in range(len(levels))]
        response[c] = _response_table(levels, f_levels)
    # a and k per pixel: least squares over all levels with the known response
    x = response[:, list(levels)].T.astype(np.float32)          # (n, 3)
    xm = x.mean(axis=0)
    ym = lin.mean(axis=0)
    dx = x - xm
    k = np.einsum("nc,nhwc->hwc", dx, lin - ym) / (dx * dx).sum(axis=0)
    a = ym - k * xm
    k = np.maximum(k, 1e-6).astype(np.float32)
    a = np.maximum(a, 0.0).astype(np.float32)
    # where the model is blind, the median of what it saw (a mild correction, never a wild one)
    for arr in (a, k):
        arr[~valid] = np.median(arr[valid], axis=0)
    report = {"camera_gamma": round(gamma, 3), "levels": list(levels), "model_px": [int(mx.shape[1]), int(mx.shape[0])],
              "valid_pct": round(100.0 * float(valid.sum()) / max(n_seen, 1), 2),
              "saturated_pct": round(100.0 * float((saturated & seen).sum()) / max(n_seen, 1), 2)}
    return PhotometricModel(tuple(projector_size), gamma, response, a, k, valid, report)


def learn(source, projector, cal, area, coarse_plane, us, vs, model_scale: float = 0.5, levels=LEVELS,
          frames: int = 2) -> PhotometricModel:
    """Capture the levels on the devices and fit the model on a grid ``model_scale`` of
    the projector's size (the camera resolves no finer: a D435's colour pixel covers
    about 1.5 projector pixels at the default placement)."""
    t0 = time.perf_counter()
    pw, ph = cal.projector.size
    size = (max(2, round(pw * model_scale)), max(2, round(ph * model_scale)))
    maps = camera_map(cal, area, coarse_plane, us, vs, size)
    caps = capture_levels(source, projector, levels, frames)
    model = fit_model(caps, levels, maps, (pw, ph))
    model.report["learn_s"] = round(time.perf_counter() - t0, 2)
    return model


# --- the compensation -------------------------------------------------------------------------

def _targets(a: np.ndarray, k: np.ndarray, g: float, clip_pct: float, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Per channel, the target white and black (camera values) of the clipping rule: the
    white ``hi`` is the one that leaves the fewest pixels clipped (too dim to reach it, or
    so bright in the room light alone that content ``t`` would look brighter there),
    the brightest of those within ``clip_pct / 4`` % of that least; the black as low as
    keeps content ``t`` above all but ``clip_pct`` % of the room light, at most half the
    white (a contrast of 2:1 in camera values is kept whatever it clips)."""
    hi_out, lo_out = np.zeros(3), np.zeros(3)
    qs = np.r_[np.arange(0.25, 5.0, 0.25), np.arange(5.0, 60.0, 1.0)]
    for c in range(3):
        ac, wc = a[:, c], a[:, c] + k[:, c]
        a_min = (float(ac.min()) ** (1 / g)) * 255.0
        a_q = (float(np.percentile(ac, 100.0 - clip_pct)) ** (1 / g)) * 255.0
        code_a = (ac ** (1 / g)) * 255.0
        code_w = (wc ** (1 / g)) * 255.0
        his = np.percentile(code_w, qs)
        los = np.maximum(a_min, np.minimum(0.5 * his, (a_q - t * his) / (1.0 - t)))
        mids = los + t * (his - los)
        clipped = ((code_w[None, :] < his[:, None]) | (code_a[None, :] > mids[:, None])).mean(axis=1)
        ok = np.flatnonzero(clipped <= clipped.min() + clip_pct / 400.0)
        i = ok[np.argmax(his[ok])]
        hi_out[c], lo_out[c] = his[i], los[i]
    return hi_out, lo_out


def _shrunk(a: np.ndarray, k: np.ndarray, ma: np.ndarray, mk: np.ndarray, strength: float):
    """The model of a milder surface: room light drawn linearly, projector light in ratio,
    towards the medians ``ma``, ``mk`` by ``1 - strength``."""
    return ((ma + strength * (a - ma)).astype(np.float32),
            (mk * (np.maximum(k, 1e-6) / mk) ** strength).astype(np.float32))


class Compensator:
    """The projector frame's per-pixel correction (module docstring), as 8-bit tables at
    the projector's size. :meth:`apply` corrects a pre-warped frame in place."""

    def __init__(self, model: PhotometricModel, area_mask: np.ndarray | None = None,
                 clip_pct: float = DEFAULT_CLIP_PCT, uniform_from: int = UNIFORM_FROM,
                 strength: float | None = None) -> None:
        if not 0.0 <= clip_pct < 50.0:
            raise ValueError(f"clip_pct must be 0 to 50, got {clip_pct}")
        if not 0 <= uniform_from < 255:
            raise ValueError(f"uniform_from must be 0 to 254, got {uniform_from}")
        self.uniform_from = int(uniform_from)
        self.model = model
        self.clip_pct = float(clip_pct)
        g = model.camera_gamma
        sel = model.valid if area_mask is None else (model.valid & area_mask)
        if sel.sum() < 16:
            raise PhotometricError("the correction area has almost no pixel the model knows")
        if strength is not None and not 0.0 <= strength <= 1.0:
            raise ValueError(f"strength must be 0 to 1 (or None: chosen), got {strength}")
        t = self.uniform_from / 255.0
        # a partial correction corrects fully for a milder surface (:func:`_shrunk`); by default
        # the strength the model predicts gives the most uniform grey (a full one where the
        # surface is within the projector's reach; less in a bright room on a contrasty print,
        # where correcting fully would clip half the area)
        ma, mk = np.median(model.a[sel], axis=0), np.median(model.k[sel], axis=0)
        a_sel, k_sel = model.a[sel], model.k[sel]
        if strength is None:
            pick = np.random.default_rng(0).permutation(a_sel.shape[0])[:60000]
            a_p, k_p = a_sel[pick], k_sel[pick]
            scores = []
            for st in STRENGTHS:
                a_s, k_s = _shrunk(a_p, k_p, ma, mk, st)
                hi_c, lo_c = _targets(a_s, k_s, g, clip_pct, t)
                tau = ((lo_c + (hi_c - lo_c) * (GREY_CHECK / 255.0)) / 255.0) ** g
                light = (a_p + k_p * np.clip((tau - a_s) / k_s, 0.0, 1.0)).mean(axis=1)
                scores.append(float(light.std() / light.mean()))
            strength = STRENGTHS[int(np.argmin(scores))]
            self.predicted_cov = {f"{st:g}": round(v, 4) for st, v in zip(STRENGTHS, scores)}
        else:
            self.predicted_cov = None
        self.strength = float(strength)
        self._a_full, self._k_full = _shrunk(model.a, model.k, ma, mk, self.strength)
        a, k = self._a_full[sel], self._k_full[sel]          # (N, 3)
        hi_c, lo_c = _targets(a, k, g, clip_pct, t)
        lo = (lo_c / 255.0) ** g
        hi = (hi_c / 255.0) ** g
        self.lo_lin, self.hi_lin = lo, hi
        self.target_lo, self.target_hi = lo_c, hi_c
        x = np.arange(256, dtype=np.float64)
        tau = ((lo_c[:, None] + (hi_c - lo_c)[:, None] * x[None, :] / 255.0) / 255.0) ** g   # (3, 256)
        tau_max = float(tau.max())
        self.tau_max = tau_max
        self._lut_in = np.clip(np.round(255.0 * tau / tau_max), 0, 255).astype(np.uint8).T.reshape(1, 256, 3).copy()
        # per-pixel: A = 255 a / tau_max, S = tau_max / k, on the model grid, then at the projector's size
        S = tau_max / np.maximum(self._k_full, 1e-6)
        s_cap = float(np.percentile(S[sel], 100.0 - clip_pct / 2.0)) * 1.05
        self.s_scale = s_cap / 255.0
        A8 = np.clip(np.round(255.0 * self._a_full / tau_max), 0, 255).astype(np.uint8)
        S8 = np.clip(np.round(S / self.s_scale), 0, 255).astype(np.uint8)
        pw, ph = model.projector_size
        self._A = cv2.resize(A8, (pw, ph), interpolation=cv2.INTER_LINEAR)
        self._S = cv2.resize(S8, (pw, ph), interpolation=cv2.INTER_LINEAR)
        # y (0..255, the projector's linear level) -> projector level: f^-1 (one table for the
        # three channels, the median response: one 8-bit table over the frame is half the time
        # of three; a projector's channels share their curve to well within a level)
        y = np.arange(256) / 255.0
        f = np.median(model.response, axis=0)
        self._lut_out = np.clip(np.round(np.interp(y, f, np.arange(256))), 0, 255).astype(np.uint8)
        self._prep = (None, None)
        # what the rule gives up: pixels that cannot reach the black or the white target
        mid = ((lo_c + (hi_c - lo_c) * t) / 255.0) ** g
        reach = (a <= mid * 1.0001) & (a + k >= hi * 0.9999)
        # per pixel and channel (a blue channel out of reach on a yellow patch is a third of that pixel)
        self.clipped_pct = 100.0 * float(1.0 - reach.mean())
        self.black_clipped_pct = 100.0 * float(1.0 - (a <= lo * 1.0001).mean())

    def report(self) -> dict:
        return {"clip_rule": "global brightness scaling", "clip_pct_allowed": self.clip_pct,
                "clipped_pct": round(self.clipped_pct, 2), "black_clipped_pct": round(self.black_clipped_pct, 2),
                "uniform_from": self.uniform_from, "strength": self.strength,
                "predicted_cov": self.predicted_cov,
                "target_black": [round(float(v), 1) for v in self.target_lo[::-1]],   # RGB camera values
                "target_white": [round(float(v), 1) for v in self.target_hi[::-1]]}

    def predict_level(self, x: np.ndarray, pixel: tuple[int, int]) -> np.ndarray:
        """Float reference of :meth:`apply` at one projector pixel (u, v): the exact level
        per channel for content values ``x`` (..., 3), clipped to 0..255 (for tests)."""
        u, v = pixel
        h, w = self.model.shape
        pw, ph = self.model.projector_size
        j = min(w - 1, int((u + 0.5) * w / pw)), min(h - 1, int((v + 0.5) * h / ph))
        a, k = self._a_full[j[1], j[0]], self._k_full[j[1], j[0]]
        g = self.model.camera_gamma
        tau = ((self.target_lo + (self.target_hi - self.target_lo) * np.asarray(x, np.float64) / 255.0) / 255.0) ** g
        y = np.clip((tau - a) / k, 0.0, 1.0)
        f = np.median(self.model.response, axis=0)
        return np.stack([np.interp(y[..., c], f, np.arange(256)) for c in range(3)], axis=-1)

    def prepare(self, content: np.ndarray) -> np.ndarray:
        """The content in the compensation's working values (the target in linear light,
        ``LUT_in``): made once per content image (kept for the same object), then
        pre-warped instead of the content; :meth:`apply` finishes the frame."""
        src, out = self._prep
        if src is content:
            return out
        img = content if content.ndim == 3 else cv2.cvtColor(content, cv2.COLOR_GRAY2BGR)
        out = cv2.LUT(np.ascontiguousarray(img, np.uint8), self._lut_in)
        self._prep = (content, out)
        return out

    def apply(self, img: np.ndarray, crop: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """Finish a pre-warped frame of :meth:`prepare`'d content ((h, w, 3) uint8 at the
        projector's size) in place, inside ``crop`` (x0, x1, y0, y1; default all of it;
        the rest is left as it is): the room light off, the gain, the projector's curve."""
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"the compensation takes (h, w, 3) uint8 frames, got {img.dtype} {img.shape}")
        ph, pw = img.shape[:2]
        if (pw, ph) != tuple(self.model.projector_size):
            raise ValueError(f"frame is {pw}x{ph}, the model's projector {self.model.projector_size}")
        x0, x1, y0, y1 = crop if crop is not None else (0, pw, 0, ph)
        if x1 <= x0 or y1 <= y0:
            return img
        A, S, lut, scale = self._A, self._S, self._lut_out, self.s_scale
        # strips of STRIP_ROWS rows: a strip's frame and tables stay in the cache for the three
        # operations (a quarter less time than whole-frame passes)
        for r0 in range(y0, y1, STRIP_ROWS):
            r1 = min(y1, r0 + STRIP_ROWS)
            view = img[r0:r1, x0:x1]
            cv2.subtract(view, A[r0:r1, x0:x1], dst=view)
            cv2.multiply(view, S[r0:r1, x0:x1], dst=view, scale=scale)
            flat = view.reshape(r1 - r0, (x1 - x0) * 3)      # one table for all channels: a 1-channel view
            cv2.LUT(flat, lut, dst=flat)
        return img

    def correct(self, frame: np.ndarray, crop: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """:meth:`prepare` and :meth:`apply` on a frame already at the projector's size (a copy)."""
        out = cv2.LUT(np.ascontiguousarray(frame, np.uint8), self._lut_in)
        return self.apply(out, crop)
