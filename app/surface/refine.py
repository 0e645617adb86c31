"""Depth refinement: fill holes and smooth noise in a depth frame (mm).

Two modes behind one object (``docs/depth-refinement.md`` has the measurements):

``mode="paper"``
    The seed paper's section 3.1: "(i) replacing invalid null (practically zero)
    values with the median and (ii) performing the recursive Gaussian
    interpolation algorithm [18] to make a smoother surface". Read literally: every
    invalid pixel takes the median of the frame's valid depths, then the whole
    frame is smoothed with a recursive (IIR) Gaussian (Young & van Vliet 1995,
    :mod:`app.surface.iir_gauss`). The paper gives no sigma; ``sigma_px``
    (default 2.0) is ours. No temporal state.

``mode="default"``
    1. Optional decimation (``decimate``, default 4): the valid depths and the
       validity mask are block-averaged (``cv2.INTER_AREA``), i.e. a box
       normalized convolution, so the rest runs on a 16x smaller grid.
    2. Temporal filter per (coarse) pixel: a running mean over up to
       ``temporal_frames`` frames that persists across calls and restarts from
       the new measurement wherever it departs from the mean by more than
       ``change_mm + change_rel * z`` (a hand entering is followed in the very
       frame it appears). Pixels with no measurement keep their mean for
       ``persist_frames`` frames.
    3. Hole-aware, edge-preserving normalized convolution: the depth times its
       confidence and the confidence itself are smoothed with the same filter
       and divided, so holes are filled from their neighbours. The filter is
       the recursive-filter domain transform (Gastal & Oliveira 2011,
       ``cv2.ximgproc.dtFilter``, mode DTF_RF: an edge-aware first-order
       recursive filter, cost independent of sigma) guided by the depth itself
       with its holes pre-filled (a blend, ``far_weight`` 0.2, of a recursive-Gaussian
       normalized convolution and the farthest depth around), so depth steps
       larger than a few ``edge_mm`` stop the smoothing and step edges stay steps. ``edge_mm=None`` uses the recursive Gaussian instead
       (no edge preservation; for comparison).
    4. Upsampling back to the input size: bilinear, except that a valid input
       pixel whose bilinear value departs from its own measurement by more than
       the change threshold (a depth step) takes the nearest-valued of the 3x3
       coarse pixels around it, so steps stay steps.

Input: (h, w) float depth in mm, 0 (or NaN, or negative) = invalid. Output:
(h, w) float32 mm with every pixel filled, or all zeros when the frame has no
valid depth at all.
"""

from __future__ import annotations

import cv2
import numpy as np

from app.surface.iir_gauss import iir_gaussian

_MODES = ("default", "paper")

_DEFAULTS = {
    "paper": {"sigma_px": 2.0, "decimate": 1},
    "default": {"sigma_px": 3.0, "decimate": 4, "edge_mm": 8.0, "dt_iters": 2, "temporal_frames": 8,
                "change_mm": 2.5, "change_rel": 0.004, "persist_frames": 5, "guide_sigma_px": 12.0, "step_mm": 12.0,
                "far_weight": 0.2},
}


class DepthRefiner:
    """Refine depth frames; keeps temporal state between :meth:`refine` calls
    (``mode="default"``) until :meth:`reset`.

    Parameters (keyword, all optional; see the module docstring):
    ``sigma_px`` spatial smoothing scale in input pixels; ``decimate`` integer
    factor of the working grid (1 = full resolution); default mode only:
    ``edge_mm`` (range scale of the edge-preserving filter, None = plain recursive
    Gaussian), ``dt_iters``, ``temporal_frames`` (1 = no temporal filter),
    ``change_mm`` and ``change_rel`` (reset threshold ``change_mm + change_rel * z``),
    ``persist_frames`` (how long a pixel without measurement keeps its state),
    ``guide_sigma_px`` (scale of the hole pre-fill of the guide), ``step_mm``
    (smallest depth step the decimated upsampling keeps sharp), ``far_weight``
    (0-1: how much the guide's hole fill leans to the farthest depth around).
    """

    def __init__(self, mode: str = "default", **params) -> None:
        if mode not in _MODES:
            raise ValueError(f"unknown refinement mode {mode!r}; choose one of {', '.join(_MODES)}")
        unknown = sorted(set(params) - set(_DEFAULTS[mode]))
        if unknown:
            raise ValueError(f"unknown parameter(s) for mode {mode!r}: {', '.join(unknown)}; "
                             f"known: {', '.join(sorted(_DEFAULTS[mode]))}")
        p = dict(_DEFAULTS[mode])
        p.update(params)
        d = p["decimate"]
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 1:
            raise ValueError(f"decimate must be an integer >= 1, got {d!r}")
        numeric = ["sigma_px"] + (["change_mm", "guide_sigma_px", "step_mm"] if mode == "default" else [])
        if mode == "default" and p["edge_mm"] is not None:
            numeric.append("edge_mm")
        for name in numeric:
            v = p[name]
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if mode == "default":
            fw = p["far_weight"]
            if isinstance(fw, bool) or not isinstance(fw, (int, float, np.number)) or not 0 <= fw <= 1:
                raise ValueError(f"far_weight must be a number from 0 to 1, got {fw!r}")
            if int(p["temporal_frames"]) < 1:
                raise ValueError(f"temporal_frames must be >= 1, got {p['temporal_frames']!r}")
        self.mode = mode
        self.params = p
        #: the last refined surface on the working grid (``mode="default"``), before
        #: upsampling: (ceil(h / f), ceil(w / f)) float32 mm, f = ``decimate``; coarse
        #: pixel (i, j) covers input pixels [f i, f i + f) x [f j, f j + f), its
        #: centre at input pixel (x, y) = (f j + (f - 1) / 2, f i + (f - 1) / 2)
        self.coarse_mm: np.ndarray | None = None
        self._state: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # mean, count, age
        self._shape: tuple[int, int] | None = None

    def reset(self) -> None:
        """Forget the temporal state (the next frame starts afresh)."""
        self.coarse_mm = None
        self._state = None
        self._shape = None

    # ------------------------------------------------------------------------------------
    def refine(self, depth_mm: np.ndarray) -> np.ndarray:
        """(h, w) depth in mm, 0 = invalid -> (h, w) float32 mm, holes filled."""
        z = np.asarray(depth_mm)
        if z.ndim != 2 or z.shape[0] < 2 or z.shape[1] < 2:
            raise ValueError(f"depth frame must be a 2-D (h, w) array of at least 2x2, got shape {z.shape}")
        if not (np.issubdtype(z.dtype, np.floating) or np.issubdtype(z.dtype, np.integer)):
            raise ValueError(f"depth frame must be numeric (mm), got dtype {z.dtype}")
        if z.dtype != np.float32:
            z = z.astype(np.float32)
        z = np.fmax(z, np.float32(0))          # NaN and negative depths -> 0 (invalid)
        mask = cv2.compare(z, 0.0, cv2.CMP_GT)  # uint8 0/255, faster than a boolean array
        if not cv2.countNonZero(mask):
            return np.zeros(z.shape, np.float32)
        if self.mode == "paper":
            return self._paper(z, mask > 0)
        return self._default(z, mask)

    # --- the paper ----------------------------------------------------------------------
    def _paper(self, z: np.ndarray, valid: np.ndarray) -> np.ndarray:
        p = self.params
        filled = np.where(valid, z, np.float32(np.median(z[valid])))
        f = int(p["decimate"])
        if f == 1:
            return iir_gaussian(filled, p["sigma_px"]).astype(np.float32)
        h, w = z.shape
        small = _decimate(filled, f, pad="edge")
        out = iir_gaussian(small, max(p["sigma_px"] / f, 0.5)).astype(np.float32)
        return _upsample(out, f, (h, w))

    # --- ours ---------------------------------------------------------------------------
    def _default(self, z: np.ndarray, mask: np.ndarray) -> np.ndarray:
        p = self.params
        f = int(p["decimate"])
        h, w = z.shape
        if f > 1:
            # block means of z * valid (z is 0 where invalid) and of the 0/255 mask,
            # whose rounded mean still gives the exact count of valid pixels (f*f < 255)
            zs = _decimate(z, f)
            if f * f < 255:
                cnt = np.rint(_decimate(mask, f).astype(np.float32) * np.float32(f * f / 255.0))
                frac = cnt * np.float32(1 / (f * f))
            else:
                frac = _decimate((mask > 0).astype(np.float32), f)
            m = np.divide(zs, frac, out=np.zeros_like(zs), where=frac > 1e-6)
        else:
            m, frac = z, (mask > 0).astype(np.float32)
        mv = frac > 1e-6
        mean, count = self._temporal(m, mv)
        conf = (count * np.maximum(frac, np.float32(0.25) * (count > 0))).astype(np.float32)
        sig = max(p["sigma_px"] / f, 0.5)
        out = self._normalized_smooth(mean, conf, sig, max(p["guide_sigma_px"] / f, 0.5))
        self.coarse_mm = out
        if f > 1:
            out = _upsample_edges(out, f, z, np.float32(p["change_mm"]), np.float32(p["change_rel"]),
                                  np.float32(p["step_mm"]))
        return out

    def _temporal(self, m: np.ndarray, mv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = self.params
        nmax = np.float32(int(p["temporal_frames"]))
        if self._state is None or self._shape != m.shape:
            mean = np.where(mv, m, 0).astype(np.float32)
            count = mv.astype(np.float32)
            age = np.zeros(m.shape, np.float32)
        else:
            mean0, count0, age0 = self._state
            thr = np.float32(p["change_mm"]) + np.float32(p["change_rel"]) * m
            same = mv & (count0 > 0) & (np.abs(m - mean0) <= thr)
            count = np.where(same, np.minimum(count0 + 1, nmax), np.where(mv, 1, count0)).astype(np.float32)
            mean = np.where(same, mean0 + (m - mean0) / np.maximum(count, 1), np.where(mv, m, mean0))
            mean = mean.astype(np.float32)
            age = np.where(mv, 0, age0 + 1).astype(np.float32)
            stale = age > p["persist_frames"]
            count[stale] = 0
            mean[stale] = 0
        self._state = (mean, count, age)
        self._shape = m.shape
        return mean, count

    def _fill_guide(self, z, conf, have, guide_sigma) -> np.ndarray:
        """The guide of the edge-preserving filter, with its holes filled by a blend
        of a recursive-Gaussian normalized convolution (the median where even that
        does not reach) and the farthest depth around (occlusion shadows lie on the
        background side of a step): ``far_weight`` 0 = all smooth, 1 = all far; the
        default 0.2 is the best compromise measured on the rig's surfaces (see
        docs/depth-refinement.md)."""
        wf = np.float32(self.params["far_weight"])
        smooth = _nc_fill(z, conf, guide_sigma)
        smooth[smooth <= 0] = np.median(z[have])
        if wf == 0:
            return np.where(have, z, smooth).astype(np.float32)
        far = _far_fill(z, have)
        far = np.where(far > 0, far, smooth)
        return np.where(have, z, wf * far + (1 - wf) * smooth).astype(np.float32)

    def _normalized_smooth(self, z: np.ndarray, conf: np.ndarray, sigma: float, guide_sigma: float) -> np.ndarray:
        have = conf > 0
        guide = z.astype(np.float32, copy=True)
        if not have.all():
            guide = self._fill_guide(z, conf, have, guide_sigma)
        edge = self.params["edge_mm"]
        if edge is None:
            nd = iir_gaussian(np.stack([z * conf, conf]), sigma)
            n2, d2 = nd[0], nd[1]
        else:
            src = np.dstack([z * conf, conf]).astype(np.float32)
            res = cv2.ximgproc.dtFilter(guide, src, float(sigma), float(edge), mode=cv2.ximgproc.DTF_RF,
                                        numIters=int(self.params["dt_iters"]))
            n2, d2 = res[..., 0], res[..., 1]
        ok = d2 > 1e-4
        return np.where(ok, np.divide(n2, d2, out=np.zeros_like(n2), where=ok), guide).astype(np.float32)


def _far_fill(z: np.ndarray, have: np.ndarray, iters: int = 4) -> np.ndarray:
    """Holes (up to ``iters`` pixels from valid depth) take the farthest depth around them."""
    gz = np.where(have, z, 0).astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    for _ in range(iters):
        miss = gz <= 0
        if not miss.any():
            break
        gz = np.where(miss, cv2.dilate(gz, kernel), gz)
    return gz


def _decimate(img: np.ndarray, f: int, pad: str = "constant") -> np.ndarray:
    """Block mean over f x f blocks of an (h, w[, c]) image; the frame is padded to a
    multiple of f (with zeros, i.e. invalid, by default)."""
    h, w = img.shape[:2]
    H, W = -(-h // f) * f, -(-w // f) * f
    if (H, W) != (h, w):
        if pad not in ("constant", "edge"):
            raise ValueError(f"pad must be 'constant' or 'edge', got {pad!r}")
        img = cv2.copyMakeBorder(img, 0, H - h, 0, W - w,
                                 cv2.BORDER_CONSTANT if pad == "constant" else cv2.BORDER_REPLICATE, value=0)
    return cv2.resize(img, (W // f, H // f), interpolation=cv2.INTER_AREA)


def _upsample(img: np.ndarray, f: int, shape: tuple[int, int]) -> np.ndarray:
    h, w = shape
    H, W = img.shape[0] * f, img.shape[1] * f
    out = cv2.resize(img, (W, H), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(out[:h, :w], dtype=np.float32)


def _nc_fill(z: np.ndarray, conf: np.ndarray, sigma: float) -> np.ndarray:
    """Recursive-Gaussian normalized convolution of z with confidence conf (0 where
    it does not reach). A rough fill for the guide: computed on a grid half as fine
    (sigma halved) when the grid is large enough, then upsampled."""
    h, w = z.shape
    if min(h, w) >= 48 and sigma >= 2.0:
        zc = _decimate(z * conf, 2)
        cc = _decimate(conf, 2)
        nd = iir_gaussian(np.stack([zc, cc]), sigma / 2)
        small = np.divide(nd[0], nd[1], out=np.zeros_like(nd[0]), where=nd[1] > 1e-6)
        return _upsample(small, 2, (h, w))
    nd = iir_gaussian(np.stack([z * conf, conf]), sigma)
    return np.divide(nd[0], nd[1], out=np.zeros_like(nd[0]), where=nd[1] > 1e-6).astype(np.float32)


def _upsample_edges(coarse: np.ndarray, f: int, z: np.ndarray, thr_mm, thr_rel, step_mm) -> np.ndarray:
    """Bilinear upsampling, except at depth steps: a valid input pixel (z > 0) whose
    bilinear value is more than ``thr_mm + thr_rel * z`` from its own measurement,
    in a coarse pixel whose 3x3 neighbourhood spans more than ``step_mm`` (a step,
    not noise), takes whichever of the bilinear value and those 3x3 coarse depths is
    closest to its measurement, so a step stays a step instead of a ramp f pixels
    wide. Only the input pixels of the
    coarse pixels next to a step are looked at."""
    h, w = z.shape
    out = _upsample(coarse, f, (h, w))
    kernel = np.ones((3, 3), np.uint8)
    by, bx = np.nonzero(cv2.dilate(coarse, kernel) - cv2.erode(coarse, kernel) > step_mm)
    if by.size == 0:
        return out
    oy, ox = np.divmod(np.arange(f * f), f)
    ys = (by[:, None] * f + oy[None]).ravel()
    xs = (bx[:, None] * f + ox[None]).ravel()
    inside = (ys < h) & (xs < w)
    ys, xs = ys[inside], xs[inside]
    zr = z[ys, xs]
    cur = out[ys, xs]
    bad = (zr > 0) & (np.abs(cur - zr) > thr_mm + thr_rel * zr)
    ys, xs, zr = ys[bad], xs[bad], zr[bad]
    if ys.size == 0:
        return out
    ch, cw = coarse.shape
    cy, cx = ys // f, xs // f
    d = np.array([-1, 0, 1])
    ry = np.clip(cy[None, :] + np.repeat(d, 3)[:, None], 0, ch - 1)
    rx = np.clip(cx[None, :] + np.tile(d, 3)[:, None], 0, cw - 1)
    cand = np.concatenate([coarse[ry, rx], out[ys, xs][None]])     # 9 neighbours + the bilinear value
    pick = np.argmin(np.abs(cand - zr[None]), axis=0)
    out[ys, xs] = cand[pick, np.arange(ys.size)]
    return out
