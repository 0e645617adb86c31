"""Gray code structured light: patterns, vectorized decoding, and per-corner local
homographies (Moreno & Taubin 2012, "Simple, accurate, and robust
projector-camera calibration").

Pattern order is OpenCV's ``cv::structured_light::GrayCodePattern``: the column
code (ceil(log2(W / step)) bits, most significant first), then the row code,
each bit pattern followed by its inverse; this module appends white and black,
as OpenCV-based tools (kamino410/procam-calibration) capture them. So a
1024 x 768 projector has 20 + 20 + 2 = 42 images.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


def n_bits(n: int) -> int:
    return max(1, int(np.ceil(np.log2(n))))


@dataclass(frozen=True)
class GrayCodeLayout:
    """Projector size (w, h) and pattern step (projector px per code stripe)."""

    size: tuple[int, int]
    step: int = 1

    @property
    def code_size(self) -> tuple[int, int]:
        w, h = self.size
        return -(-w // self.step), -(-h // self.step)

    @property
    def col_bits(self) -> int:
        return n_bits(self.code_size[0])

    @property
    def row_bits(self) -> int:
        return n_bits(self.code_size[1])

    @property
    def n_images(self) -> int:
        return 2 * (self.col_bits + self.row_bits) + 2


def patterns(size: tuple[int, int], step: int = 1) -> list[np.ndarray]:
    """The full capture sequence: Gray code pairs (columns, then rows), then white,
    then black; each (h, w) uint8."""
    lay = GrayCodeLayout(tuple(size), step)
    w, h = lay.size
    cols = np.arange(w) // step
    rows = np.arange(h) // step
    gc, gr = cols ^ (cols >> 1), rows ^ (rows >> 1)
    out = []
    for nb, g, horizontal in ((lay.col_bits, gc, True), (lay.row_bits, gr, False)):
        for b in range(nb - 1, -1, -1):
            line = (((g >> b) & 1) * 255).astype(np.uint8)
            img = np.broadcast_to(line[None, :], (h, w)) if horizontal else np.broadcast_to(line[:, None], (h, w))
            out.append(np.ascontiguousarray(img))
            out.append(255 - out[-1])
    out.append(np.full((h, w), 255, np.uint8))
    out.append(np.zeros((h, w), np.uint8))
    return out


@dataclass
class Decoded:
    """Per-camera-pixel projector coordinates.

    Attributes:
        proj_x, proj_y: (H, W) float32 projector pixel coordinates (stripe centres), NaN where invalid.
        valid: (H, W) bool.
        lit: (H, W) bool, pixels the projector lights with enough contrast (shadow mask).
        bit_reliability: fraction of lit pixels whose pattern/inverse difference clears
            the threshold, per bit (columns MSB..LSB, then rows MSB..LSB).
        resolved_bits: (columns, rows) number of leading bits that are reliable at most lit pixels;
            finer bits are stripes the camera cannot resolve, decoded by sign only.
    """

    proj_x: np.ndarray
    proj_y: np.ndarray
    valid: np.ndarray
    lit: np.ndarray
    bit_reliability: list[float]
    resolved_bits: tuple[int, int]
    report: dict = field(default_factory=dict)


def decode(images: list[np.ndarray], layout: GrayCodeLayout, black_thr: float = 40.0, white_thr: float = 5.0,
           rel_thr: float = 0.1, min_reliability: float = 0.5, tolerate_fine: int = 1) -> Decoded:
    """Decode a captured sequence (the order of :func:`patterns`), vectorized.

    A pixel is *lit* when white - black > ``black_thr`` (the shadow/low-contrast
    mask). Bit i is reliable at a pixel when |pattern - inverse| exceeds
    ``max(white_thr, rel_thr * (white - black))``. Bits reliable at fewer than
    ``min_reliability`` of the lit pixels are finer than the camera resolves: they
    are decoded by sign (an error there moves the code by a stripe or three) and not
    required. A pixel is valid when it is lit and all resolved bits but the
    ``tolerate_fine`` finest are reliable (an error in the finest bit moves the code
    by one stripe; the local homographies fit through such noise).
    """
    if len(images) != layout.n_images:
        raise ValueError(f"expected {layout.n_images} images for a {layout.size[0]}x{layout.size[1]} projector "
                         f"with step {layout.step} (Gray code pairs, white, black), got {len(images)}")
    shape = images[0].shape[:2]
    for i, im in enumerate(images):
        if im.shape[:2] != shape:
            raise ValueError(f"image {i} is {im.shape[1]}x{im.shape[0]}, the first is {shape[1]}x{shape[0]}")

    def gray(im):
        im = np.asarray(im)
        return cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) if im.ndim == 3 else im

    white = gray(images[-2]).astype(np.int16)
    black = gray(images[-1]).astype(np.int16)
    contrast = white - black
    lit = contrast > black_thr
    thr = np.maximum(np.float32(white_thr), np.float32(rel_thr) * contrast).astype(np.int16)
    n_lit = max(int(lit.sum()), 1)
    results = []
    reliability = []
    k = 0
    for nb in (layout.col_bits, layout.row_bits):
        code = np.zeros(shape, np.int32)
        binary = np.zeros(shape, bool)
        rel_bits = []
        for _ in range(nb):
            d = gray(images[k]).astype(np.int16) - gray(images[k + 1]).astype(np.int16)
            k += 2
            bit = d > 0
            binary ^= bit  # Gray -> binary: running XOR from the most significant bit
            code = (code << 1) | binary
            rel = np.abs(d) > thr
            rel_bits.append(rel)
            reliability.append(float((rel & lit).sum()) / n_lit)
        resolved = 0
        for r in reliability[-nb:]:
            if r < min_reliability:
                break
            resolved += 1
        ok = np.ones(shape, bool)
        for rel in rel_bits[:max(resolved - tolerate_fine, 1)]:
            ok &= rel
        results.append((code, ok, resolved))
    (cx, okx, rx), (cy, oky, ry) = results
    cw, ch = layout.code_size
    valid = lit & okx & oky & (cx < cw) & (cy < ch)
    s = layout.step
    px = np.where(valid, cx * s + (s - 1) / 2.0, np.nan).astype(np.float32)
    py = np.where(valid, cy * s + (s - 1) / 2.0, np.nan).astype(np.float32)
    report = {"lit_fraction": float(lit.mean()), "valid_fraction": float(valid.mean()),
              "valid_of_lit": float(valid.sum()) / n_lit, "resolved_bits": [rx, ry],
              "bits": [layout.col_bits, layout.row_bits],
              "bit_reliability": [round(r, 4) for r in reliability]}
    return Decoded(px, py, valid, lit, reliability, (rx, ry), report)


@dataclass
class CornerProjection:
    """Projector coordinates of board corners from local homographies."""

    proj_px: np.ndarray        # (N, 2) float64, NaN for dropped corners
    kept: np.ndarray           # (N,) bool
    n_points: np.ndarray       # (N,) decoded pixels used per corner
    residual_px: np.ndarray    # (N,) RMS residual of the local homography (projector px), NaN if dropped
    reasons: list[str]         # why each dropped corner was dropped ("" if kept)


def corners_to_projector(decoded: Decoded, corners_px: np.ndarray, half_window: int = 24, min_points: int = 60,
                         ransac_px: float = 2.0) -> CornerProjection:
    """For each camera corner, fit a homography (RANSAC, then least squares on the
    inliers) from the decoded camera pixels in a (2 half_window + 1)^2 window to
    their projector coordinates, and map the corner through it."""
    c = np.asarray(corners_px, dtype=np.float64).reshape(-1, 2)
    h, w = decoded.valid.shape
    n = c.shape[0]
    out = np.full((n, 2), np.nan)
    kept = np.zeros(n, bool)
    npts = np.zeros(n, int)
    resid = np.full(n, np.nan)
    reasons = [""] * n
    for i, (x, y) in enumerate(c):
        x0, x1 = int(max(0, np.floor(x) - half_window)), int(min(w, np.floor(x) + half_window + 1))
        y0, y1 = int(max(0, np.floor(y) - half_window)), int(min(h, np.floor(y) + half_window + 1))
        v = decoded.valid[y0:y1, x0:x1]
        npts[i] = int(v.sum())
        if npts[i] < min_points:
            reasons[i] = f"only {npts[i]} decoded pixels around the corner (need {min_points})"
            continue
        yy, xx = np.nonzero(v)
        src = np.stack([xx + x0, yy + y0], axis=1).astype(np.float64)
        dst = np.stack([decoded.proj_x[y0:y1, x0:x1][v], decoded.proj_y[y0:y1, x0:x1][v]], axis=1).astype(np.float64)
        # centre the camera coordinates on the corner for conditioning
        H, inl = cv2.findHomography(src - (x, y), dst, cv2.RANSAC, ransac_px, maxIters=500, confidence=0.999)
        if H is None or inl is None or inl.sum() < min_points // 2:
            reasons[i] = "no consistent local homography (decoding too noisy around the corner)"
            continue
        inl = inl.ravel().astype(bool)
        H, _ = cv2.findHomography(src[inl] - (x, y), dst[inl], 0)
        if H is None:
            reasons[i] = "degenerate local homography"
            continue
        p = H @ np.array([0.0, 0.0, 1.0])
        out[i] = p[:2] / p[2]
        q = (src[inl] - (x, y)) @ H[:2, :2].T + H[:2, 2]
        qz = (src[inl] - (x, y)) @ H[2, :2] + H[2, 2]
        resid[i] = float(np.sqrt(np.mean(np.sum((q / qz[:, None] - dst[inl]) ** 2, axis=1))))
        kept[i] = True
    return CornerProjection(out, kept, npts, resid, reasons)
