"""Surfaces of the virtual rig: a base plane with a height field, and its albedo.

Frame: the rig's ``world`` frame is the base plane, origin at the centre of the
projector's footprint, z along the normal towards the devices; heights in mm.
A surface is ``z = h(x, y)`` plus what the ray caster needs to be robust: the
height range, a bound on the slope where one exists, and a march step that no
feature of the surface is thinner than.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

HeightFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
AlbedoFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

BUILTIN_NAMES = ("plane", "wavy", "corner", "floor", "boxes")

#: what a height map may be (another is refused before any work, in one line): its
#: heights (mm, either side of the base plane; the devices are 0.5 m above it), its grid
#: spacing (mm), its samples, and the march steps per ray its slopes and height range
#: take (:func:`march_steps`; 800 steps took 18 s for one frame at --scale 0.25)
MAX_HEIGHT_MM = 1e4
SPACING_RANGE_MM = (0.01, 1000.0)
MAX_SAMPLES = 8192 * 8192
MAX_MARCH_STEPS = 2000


def march_steps(span_mm: float, max_slope: float, step_mm: float) -> float:
    """About how many steps a ray caster's march (:mod:`app.sim.raycast`) takes through a
    height field ``span_mm`` tall: a step is the height above the surface over
    ``1 + slope x 0.5`` (rays up to 30 degrees off the normal), never shorter than
    ``step_mm``; so about ``(1 + slope / 2) ln(span / step)`` steps, at most ``span / step``."""
    n = span_mm / step_mm
    return float(min(n, (1.0 + 0.5 * max_slope) * np.log1p(n)))


def constant_albedo(bgr=(0.8, 0.8, 0.8)) -> AlbedoFn:
    c = np.asarray(bgr, dtype=np.float32)

    def albedo(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.broadcast_to(c, x.shape + (3,)).astype(np.float32)

    return albedo


@dataclass
class Surface:
    """A height field ``z = h(x, y)`` (mm) over the base plane, with its albedo.

    Attributes:
        name: label used in reports.
        height: vectorized ``h(x_mm, y_mm) -> z_mm``.
        albedo: vectorized ``a(x_mm, y_mm) -> (..., 3)`` BGR reflectance in [0, 1].
        z_range: (zmin, zmax) bound on h over the whole plane (mm).
        max_slope: bound on |grad h| where h is Lipschitz, or None (step edges).
        step_mm: march step of the ray caster; features thinner than this may be missed.
    """

    name: str
    height: HeightFn
    albedo: AlbedoFn
    z_range: tuple[float, float]
    max_slope: float | None = None
    step_mm: float = 0.5

    def h(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.asarray(self.height(x, y), dtype=np.float64)

    def normal(self, x: np.ndarray, y: np.ndarray, eps: float = 0.02) -> np.ndarray:
        """Unit normals (..., 3) by central differences. At a step edge the difference
        spans the jump, which gives the (horizontal) normal of the vertical wall."""
        hx = (self.h(x + eps, y) - self.h(x - eps, y)) / (2 * eps)
        hy = (self.h(x, y + eps) - self.h(x, y - eps)) / (2 * eps)
        n = np.stack([-hx, -hy, np.ones_like(hx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


# --- built-in surfaces -------------------------------------------------------------

def _wavy_height(x, y):
    # The paper's wavy wall: smooth waves of a few cm.
    return 20.0 * np.sin(2 * np.pi * x / 170.0 + 0.4) + 7.0 * np.sin(2 * np.pi * y / 230.0 + 1.1)


def _corner_height(x, y):
    # Room corner: two planes at +-45 deg to the base meet at 90 deg along x = 25 mm.
    return np.abs(x - 25.0) + 0.0 * y


def _floor_height(x, y):
    # Nearly planar, tilted by about 1.5 and 0.7 degrees, with a 0.3 mm unevenness.
    return np.tan(np.radians(1.5)) * x + np.tan(np.radians(0.7)) * y + 0.3 * np.sin(2 * np.pi * (x + 0.3 * y) / 90.0)


def _floor_albedo(x, y):
    """Planks 110 mm wide along x, 3 mm dark gaps, per-plank colour and grain."""
    width, gap = 110.0, 3.0
    idx = np.floor(y / width)
    frac = y - idx * width
    rng_tone = np.sin(idx * 12.9898 + 78.233) * 43758.5453
    tone = rng_tone - np.floor(rng_tone)  # deterministic per plank, in [0, 1)
    grain = 0.06 * np.sin(2 * np.pi * x / 23.0 + 5 * tone + 0.8 * np.sin(2 * np.pi * x / 190.0 + idx))
    base = 0.45 + 0.2 * tone + grain
    b = 0.45 * base
    g = 0.72 * base
    r = 1.0 * base
    in_gap = frac < gap
    out = np.stack([b, g, r], axis=-1)
    out[in_gap] = (0.04, 0.05, 0.06)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


_BOXES = (
    # (cx, cy, half_w, half_h, angle_deg, height_mm)
    (-95.0, 25.0, 60.0, 45.0, 0.0, 60.0),
    (95.0, -35.0, 40.0, 40.0, 20.0, 35.0),
)


def _boxes_masks(x, y):
    for cx, cy, hw, hh, ang, height in _BOXES:
        c, s = np.cos(np.radians(ang)), np.sin(np.radians(ang))
        dx, dy = x - cx, y - cy
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        yield (np.abs(lx) <= hw) & (np.abs(ly) <= hh), height


def _boxes_height(x, y):
    h = np.zeros(np.broadcast(x, y).shape)
    for mask, height in _boxes_masks(x, y):
        h = np.where(mask, np.maximum(h, height), h)
    return h


def _boxes_albedo(x, y):
    out = np.empty(np.broadcast(x, y).shape + (3,), dtype=np.float32)
    out[...] = (0.35, 0.42, 0.5)  # table, brownish grey (BGR)
    colours = ((0.15, 0.35, 0.8), (0.7, 0.55, 0.2))
    for (mask, _), col in zip(_boxes_masks(x, y), colours):
        out[mask] = col
    return out


def builtin(name: str) -> Surface:
    """One of the built-in surfaces: ``plane``, ``wavy``, ``corner``, ``floor``, ``boxes``."""
    if name == "plane":
        return Surface("plane", lambda x, y: np.zeros(np.broadcast(x, y).shape), constant_albedo((0.8, 0.8, 0.8)), (0.0, 0.0), 0.0)
    if name == "wavy":
        return Surface("wavy", _wavy_height, constant_albedo((0.74, 0.76, 0.78)), (-27.0, 27.0), 2 * np.pi * (20 / 170 + 7 / 230))
    if name == "corner":
        return Surface("corner", _corner_height, constant_albedo((0.72, 0.78, 0.8)), (0.0, 400.0), 1.0)
    if name == "floor":
        return Surface("floor", _floor_height, _floor_albedo, (-12.0, 12.0), 0.05)
    if name == "boxes":
        return Surface("boxes", _boxes_height, _boxes_albedo, (0.0, 60.0), None, 1.0)
    raise ValueError(f"unknown surface {name!r}; built-in surfaces are {', '.join(BUILTIN_NAMES)}")


def from_callable(fn: HeightFn, name: str = "callable", albedo: AlbedoFn | None = None,
                  z_range: tuple[float, float] | None = None, max_slope: float | None = None,
                  step_mm: float = 0.5, probe_extent_mm: float = 600.0) -> Surface:
    """A surface from any vectorized ``h(x_mm, y_mm) -> z_mm``.

    Without ``z_range`` the range is probed on a 0.5 mm grid over
    ``+-probe_extent_mm`` and widened by 1 mm; pass it when the function has
    features the probe could miss.
    """
    if z_range is None:
        g = np.arange(-probe_extent_mm, probe_extent_mm + 0.25, 0.5)
        X, Y = np.meshgrid(g, g[::4])
        z = np.asarray(fn(X, Y), dtype=np.float64)
        if not np.all(np.isfinite(z)):
            raise ValueError(f"surface {name!r}: the height function returned NaN or inf")
        z_range = (float(z.min()) - 1.0, float(z.max()) + 1.0)
    return Surface(name, fn, albedo or constant_albedo(), z_range, max_slope, step_mm)


def from_heightmap(heights: np.ndarray, spacing_mm: float, name: str = "heightmap",
                   albedo: AlbedoFn | None = None) -> Surface:
    """A surface from a 2-D height map (mm) on a regular grid of ``spacing_mm``.

    Rows run along y and columns along x; the map's centre sits at the world
    origin (the footprint's centre); heights are interpolated bilinearly and the
    base plane continues at height 0 beyond the map's edge.
    """
    raw = heights if isinstance(heights, np.ndarray) else np.asarray(heights)
    if raw.dtype.kind not in "iuf":
        raise ValueError(f"height map {name}: dtype {raw.dtype} is not real numbers; give heights in mm as a "
                         "float or integer array")
    if raw.ndim != 2 or min(raw.shape) < 2:
        raise ValueError(f"height map must be a 2-D array of at least 2x2, got shape {raw.shape}")
    if raw.size > MAX_SAMPLES:
        raise ValueError(f"height map {name}: {raw.shape[0]}x{raw.shape[1]} samples, at most {MAX_SAMPLES} "
                         "are taken (resample it at a coarser spacing)")
    lo, hi = SPACING_RANGE_MM
    if not (np.isfinite(spacing_mm) and lo <= spacing_mm <= hi):
        raise ValueError(f"height map spacing must be {lo:g} to {hi:g} mm, got {spacing_mm:g}")
    H = np.asarray(raw, dtype=np.float64)
    if not np.all(np.isfinite(H)):
        raise ValueError("height map contains NaN or inf")
    peak = float(np.abs(H).max())
    if peak > MAX_HEIGHT_MM:
        raise ValueError(f"height map {name}: heights reach {peak:.4g} mm, at most {MAX_HEIGHT_MM:g} mm "
                         "either side of the base plane (are they in mm?)")
    step_mm = min(0.5, spacing_mm / 2)
    rows, cols = H.shape
    x0 = -(cols - 1) / 2 * spacing_mm
    y0 = -(rows - 1) / 2 * spacing_mm
    Hp = np.pad(H, 1)  # zero border: the base plane beyond the edge

    def height(x, y):
        fx = (np.asarray(x) - x0) / spacing_mm + 1.0
        fy = (np.asarray(y) - y0) / spacing_mm + 1.0
        inside = (fx >= 0) & (fx <= cols + 1) & (fy >= 0) & (fy <= rows + 1)
        fxc = np.clip(fx, 0, cols + 1 - 1e-9)
        fyc = np.clip(fy, 0, rows + 1 - 1e-9)
        i, j = np.floor(fyc).astype(np.intp), np.floor(fxc).astype(np.intp)
        i1, j1 = np.minimum(i + 1, rows + 1), np.minimum(j + 1, cols + 1)
        ty, tx = fyc - i, fxc - j
        z = (Hp[i, j] * (1 - tx) * (1 - ty) + Hp[i, j1] * tx * (1 - ty)
             + Hp[i1, j] * (1 - tx) * ty + Hp[i1, j1] * tx * ty)
        return np.where(inside, z, 0.0)

    # slope bound of the map's interior; the step down to the base plane at the map's
    # edge is found by the march (a ray skimming that edge by less than step_mm may miss it)
    gy = np.abs(np.diff(H, axis=0)).max() / spacing_mm
    gx = np.abs(np.diff(H, axis=1)).max() / spacing_mm
    z_range = (min(0.0, float(H.min())) - 0.5, max(0.0, float(H.max())) + 0.5)
    steps = march_steps(z_range[1] - z_range[0], float(np.hypot(gx, gy)), step_mm)
    if steps > MAX_MARCH_STEPS:
        raise ValueError(f"height map {name}: slopes up to {np.hypot(gx, gy):.3g} over a {peak:.4g} mm height at "
                         f"{spacing_mm:g} mm spacing take about {steps:.0f} ray-march steps per pixel, at most "
                         f"{MAX_MARCH_STEPS} are taken (a smoother map, or is the spacing right?)")
    return Surface(name, height, albedo or constant_albedo(), z_range, float(np.hypot(gx, gy)),
                   step_mm=step_mm)


def albedo_from_image(image: np.ndarray, spacing_mm: float, outside=(0.8, 0.8, 0.8)) -> AlbedoFn:
    """An albedo map from an image (grey (H, W) or BGR (H, W, 3), uint8 or float in
    [0, 1]) laid on the base plane like a height map: rows along y, columns along x,
    ``spacing_mm`` per pixel, centred on the footprint; bilinear; ``outside`` beyond
    its edge. 8-bit values are taken as sRGB-like (gamma 2.2) and linearized."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] != 3 or min(img.shape[:2]) < 2:
        raise ValueError(f"albedo image must be (H, W) or (H, W, 3), got shape {img.shape}")
    if not spacing_mm > 0:
        raise ValueError(f"albedo image spacing must be positive, got {spacing_mm}")
    lin = (img.astype(np.float64) / 255.0) ** 2.2 if img.dtype == np.uint8 else img.astype(np.float64)
    if not np.all(np.isfinite(lin)) or lin.min() < 0 or lin.max() > 1:
        raise ValueError("albedo values must lie in [0, 1]")
    rows, cols = lin.shape[:2]
    x0 = -(cols - 1) / 2 * spacing_mm
    y0 = -(rows - 1) / 2 * spacing_mm
    out_c = np.asarray(outside, dtype=np.float32)

    def albedo(x, y):
        fx = (np.asarray(x, dtype=np.float64) - x0) / spacing_mm
        fy = (np.asarray(y, dtype=np.float64) - y0) / spacing_mm
        inside = (fx >= 0) & (fx <= cols - 1) & (fy >= 0) & (fy <= rows - 1)
        fxc, fyc = np.clip(fx, 0, cols - 1 - 1e-9), np.clip(fy, 0, rows - 1 - 1e-9)
        i, j = np.floor(fyc).astype(np.intp), np.floor(fxc).astype(np.intp)
        ty, tx = (fyc - i)[..., None], (fxc - j)[..., None]
        a = (lin[i, j] * (1 - tx) * (1 - ty) + lin[i, j + 1] * tx * (1 - ty)
             + lin[i + 1, j] * (1 - tx) * ty + lin[i + 1, j + 1] * tx * ty)
        return np.where(inside[..., None], a, out_c).astype(np.float32)

    return albedo


def load_surface(spec: str, spacing_mm: float | None = None) -> Surface:
    """A built-in name, or a ``.npy`` height-map file (needs ``spacing_mm``)."""
    if spec in BUILTIN_NAMES:
        return builtin(spec)
    path = Path(spec)
    if path.suffix.lower() == ".npy":
        if not path.is_file():
            raise ValueError(f"height map file not found: {path}")
        if spacing_mm is None:
            raise ValueError(f"height map {path.name}: give its grid spacing in mm (--spacing MM)")
        try:
            H = np.load(path, allow_pickle=False, mmap_mode="r")   # its dtype and shape checked before reading
        except Exception as exc:  # noqa: BLE001 - any unreadable file gets one clear message
            raise ValueError(f"cannot read height map {path}: {exc}") from None
        return from_heightmap(H, spacing_mm, name=path.stem)
    raise ValueError(f"unknown surface {spec!r}: use one of {', '.join(BUILTIN_NAMES)} or a .npy height map")
