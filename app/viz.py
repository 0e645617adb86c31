"""Pictures for people: false-colour depth with a colour bar, test patterns."""

from __future__ import annotations

import cv2
import numpy as np


def depth_false_colour(depth_mm: np.ndarray, lo_mm: float | None = None, hi_mm: float | None = None,
                       bar: bool = True) -> np.ndarray:
    """BGR picture of a depth map (mm, 0 = invalid shown black), TURBO colour map over
    a fixed range (default: 1st to 99th percentile of valid depth), with a labelled bar."""
    d = np.asarray(depth_mm, dtype=np.float32)
    valid = d > 0
    if lo_mm is None or hi_mm is None:
        vals = d[valid]
        lo_mm, hi_mm = (float(np.percentile(vals, 1)), float(np.percentile(vals, 99))) if vals.size else (0.0, 1.0)
    if hi_mm <= lo_mm:
        hi_mm = lo_mm + 1.0
    x = np.clip((d - lo_mm) / (hi_mm - lo_mm), 0, 1)
    img = cv2.applyColorMap((255 * (1 - x)).astype(np.uint8), cv2.COLORMAP_TURBO)  # near = red
    img[~valid] = 0
    if not bar:
        return img
    h = img.shape[0]
    bw = max(60, h // 8)
    strip = np.zeros((h, bw, 3), np.uint8)
    top, bot = 20, h - 20
    ramp = np.linspace(255, 0, bot - top).astype(np.uint8)[:, None]  # near (lo, red) at the top
    strip[top:bot, 8:24] = cv2.applyColorMap(np.repeat(ramp, 16, axis=1), cv2.COLORMAP_TURBO)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(strip, f"{lo_mm:.0f}", (26, top + 10), font, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(strip, f"{hi_mm:.0f}", (26, bot), font, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(strip, "mm", (26, (top + bot) // 2), font, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return np.hstack([img, strip])


def depth_rgb(depth_mm: np.ndarray, lo_mm: float, hi_mm: float, lut: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 picture of a depth map through a colour table: ``lut`` is
    (n, 3) uint8 (n <= 256), entry ``i`` covering depths from ``lo + i (hi - lo) / n``
    on (nearer than ``lo``: entry 0; from ``hi`` on: entry n-1, as pyqtgraph maps
    levels onto a table); no depth (<= 0 or NaN) is black."""
    d = np.asarray(depth_mm, np.float32)
    lut = np.asarray(lut, np.uint8)
    n = len(lut)
    if not 1 <= n <= 256 or lut.ndim != 2 or lut.shape[1] != 3 or not hi_mm > lo_mm:
        raise ValueError(f"depth_rgb needs a (n <= 256, 3) table and hi > lo, got {lut.shape}, {lo_mm}..{hi_mm}")
    x = (d - np.float32(lo_mm)) * np.float32(n / (hi_mm - lo_mm))
    idx = np.clip(np.nan_to_num(x, nan=0.0), 0, n - 1).astype(np.uint8)   # truncation = floor on [0, n-1]
    out = lut[idx]
    out[~(d > 0)] = 0
    return out


def grid_pattern(size: tuple[int, int], step_px: int = 60, thickness: int = 3) -> np.ndarray:
    """A white grid on black with a circle in the middle: distortion shows at a glance."""
    w, h = size
    img = np.zeros((h, w, 3), np.uint8)
    for x in range(step_px // 2, w, step_px):
        cv2.line(img, (x, 0), (x, h - 1), (255, 255, 255), thickness)
    for y in range(step_px // 2, h, step_px):
        cv2.line(img, (0, y), (w - 1, y), (255, 255, 255), thickness)
    cv2.circle(img, (w // 2, h // 2), min(w, h) // 4, (60, 200, 255), thickness * 2)
    return img


def scaled_grid_pattern(size: tuple[int, int]) -> np.ndarray:
    """:func:`grid_pattern` with a 60 px step and 3 px lines at 1920 px wide, scaled with
    the projector's width (the headless commands' default projector image)."""
    w = size[0]
    return grid_pattern(size, step_px=max(8, round(60 * w / 1920)), thickness=max(1, round(3 * w / 1920)))


def fit_1to1(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` placed pixel for pixel at the top-left of a black (h, w) frame
    (cropped where larger): the projector window never resamples."""
    w, h = size
    if image.shape[1] == w and image.shape[0] == h:
        return image
    out = np.zeros((h, w) + image.shape[2:], np.uint8)
    hh, ww = min(h, image.shape[0]), min(w, image.shape[1])
    out[:hh, :ww] = image[:hh, :ww]
    return out


def grid_test_pattern(size: tuple[int, int]) -> np.ndarray:
    """The test pattern: one-pixel lines every 40 px, three-pixel lines every 200 px,
    a circle in the middle (distortion and pixel exactness show at a glance)."""
    w, h = size
    img = grid_pattern((w, h), step_px=200, thickness=3)
    img[:, ::40] = 255
    img[::40, :] = 255
    return img
