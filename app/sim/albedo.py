"""Textured albedo for the virtual rig's surfaces: wood grain, a printed poster,
coloured patches, or any image file (``--albedo NAME|FILE.png``).

An albedo is a vectorized ``a(x_mm, y_mm) -> (..., 3)`` BGR reflectance in [0, 1]
on the rig's ``world`` base plane (origin at the projector footprint's centre; the
default footprint is about 417 x 234 mm). Textures are deterministic (no seed): the
same name is the same print on every run, so before/after figures compare. They are
the rig's own code (the referee's), never the photometric model's.

The prints are muted (paper, card and oiled wood: no channel below 0.12 or above
0.9, most above 0.3): a projector cannot make a black print look white, nor, in a lit
room, a deep colour look like a pale one; :mod:`app.photometric` reports what it cannot
reach as clipped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.sim.surfaces import AlbedoFn, Surface, albedo_from_image

ALBEDO_NAMES = ("wood", "poster", "patches")
#: width (mm) an albedo image file is stretched to, centred on the footprint (its aspect kept)
DEFAULT_IMAGE_WIDTH_MM = 640.0


def _hash01(i: np.ndarray, salt: float) -> np.ndarray:
    """A deterministic pseudo-random value in [0, 1) per integer cell ``i``."""
    r = np.sin(i * 12.9898 + salt * 78.233) * 43758.5453
    return r - np.floor(r)


def wood(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Oak-like floor boards 95 mm wide along x: a tone per board (light to dark, a
    factor 1.7), growth rings bent by a slow wobble, a few knots, and 2 mm gaps that
    are dark but not black (filled joints)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    width = 95.0
    idx = np.floor(y / width)
    frac = y - idx * width
    tone = _hash01(idx, 1.0)
    shift = 400.0 * _hash01(idx, 2.0)            # boards are cut from different logs
    xs = x + shift
    wob = 6.0 * np.sin(2 * np.pi * xs / 310.0 + 7 * tone) + 3.0 * np.sin(2 * np.pi * xs / 97.0)
    ring = np.sin(2 * np.pi * (frac + wob) / (7.0 + 4.0 * tone))
    grain = 0.08 * np.sign(ring) * np.abs(ring) ** 0.6
    # knots: a dark ellipse every ~260 mm on some boards
    kx = np.floor(xs / 260.0)
    has = _hash01(kx + 31 * idx, 3.0) < 0.45
    cx = (kx + 0.5) * 260.0
    cy = (0.3 + 0.4 * _hash01(kx + 17 * idx, 4.0)) * width
    d = np.hypot((xs - cx) / 14.0, (frac - cy) / 8.0)
    knot = np.where(has, 0.25 * np.exp(-d * d), 0.0)
    base = np.clip(0.62 + 0.26 * (tone - 0.5) + grain - knot, 0.05, 1.0)
    out = np.stack([0.42 * base, 0.68 * base, 1.0 * base], axis=-1)
    gap = frac < 2.0
    out[gap] = (0.12, 0.16, 0.22)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def poster(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A printed poster: a diagonal sky-to-sand gradient, a large sun disc, two
    mountain silhouettes in muted colours and a title band of mid-dark blocks."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    t = np.clip(0.5 + (0.7 * x + 0.7 * y) / 500.0, 0.0, 1.0)[..., None]
    sky = np.array([0.85, 0.62, 0.35])      # BGR: light blue
    sand = np.array([0.45, 0.72, 0.88])     # BGR: warm sand
    out = sky * (1 - t) + sand * t
    sun = np.hypot(x - 90.0, y - 45.0) < 48.0
    out[sun] = (0.35, 0.75, 0.9)
    m1 = y < -30.0 + 70.0 * np.exp(-((x + 80.0) / 70.0) ** 2) - 0.15 * np.abs(x + 80.0)
    out[m1] = (0.4, 0.52, 0.36)             # green-grey hill
    m2 = y < -60.0 + 55.0 * np.exp(-((x - 60.0) / 55.0) ** 2)
    out[m2 & ~m1] = (0.58, 0.38, 0.42)      # violet hill
    # title band: blocks like letters in a muted red print
    band = (y > 70.0) & (y < 92.0) & (np.abs(x + 40.0) < 120.0)
    letter = (np.floor((x + 160.0) / 11.0) % 3 != 2)
    out[band & letter] = (0.3, 0.32, 0.62)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def patches(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Coloured clutter: a grey-brown table with a 7 x 5 grid of coloured sheets
    (46 x 36 mm, 54 x 44 mm apart), each a colour of its own (pastel paper and card:
    channels 0.3 to 0.85, a reflectance ratio up to 2.8 between them)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    out = np.empty(np.broadcast(x, y).shape + (3,), np.float64)
    out[...] = (0.42, 0.48, 0.52)
    px, py = 54.0, 44.0
    i = np.floor(x / px + 3.5)
    j = np.floor(y / py + 2.5)
    lx = x - (i - 3.5 + 0.5) * px
    ly = y - (j - 2.5 + 0.5) * py
    inside = (i >= 0) & (i < 7) & (j >= 0) & (j < 5) & (np.abs(lx) < 23.0) & (np.abs(ly) < 18.0)
    cell = i + 7 * j
    for c in range(3):
        v = 0.3 + 0.55 * _hash01(cell, 5.0 + c)
        out[..., c] = np.where(inside, v, out[..., c])
    return out.astype(np.float32)


_BUILTIN = {"wood": wood, "poster": poster, "patches": patches}


def load_albedo(spec: str, width_mm: float = DEFAULT_IMAGE_WIDTH_MM) -> AlbedoFn:
    """A built-in texture (``wood``, ``poster``, ``patches``) or an image file (PNG, JPEG:
    8-bit sRGB, taken as reflectance after linearizing) stretched to ``width_mm``
    across, centred on the footprint. Raises ``ValueError`` in one line."""
    if spec in _BUILTIN:
        return _BUILTIN[spec]
    path = Path(spec)
    if path.suffix.lower() not in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"):
        raise ValueError(f"unknown albedo {spec!r}: use one of {', '.join(ALBEDO_NAMES)} or an image file (.png)")
    if not path.is_file():
        raise ValueError(f"albedo image not found: {path}")
    if not (np.isfinite(width_mm) and width_mm > 0):
        raise ValueError(f"albedo image width must be positive, got {width_mm:g} mm")
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read albedo image {path}: not an image OpenCV can decode")
    if img.dtype != np.uint8:
        img = (img.astype(np.float64) / np.iinfo(img.dtype).max * 255.0 + 0.5).astype(np.uint8)
    if min(img.shape[:2]) < 2:
        raise ValueError(f"albedo image {path} is {img.shape[1]}x{img.shape[0]} px: at least 2x2")
    # row 0 of an image is its top: on the base plane y grows upwards (away from the devices' bottom edge)
    return albedo_from_image(img[::-1], width_mm / img.shape[1], outside=(0.5, 0.5, 0.5))


def with_albedo(surface: Surface, spec: str | None, width_mm: float = DEFAULT_IMAGE_WIDTH_MM) -> Surface:
    """``surface`` with the albedo ``spec`` (None: unchanged); its name gains ``+spec``."""
    if spec is None:
        return surface
    from dataclasses import replace

    name = spec if spec in _BUILTIN else Path(spec).stem
    return replace(surface, albedo=load_albedo(spec, width_mm), name=f"{surface.name}+{name}")
