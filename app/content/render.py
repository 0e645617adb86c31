"""Content rendering (see :mod:`app.content`).

Symbols come from ``assets/symbols/NAME.json`` (polygons in a unit box, drawn as
ordered fill / cut layers; ``docs`` in each file). Shapes are rasterised 4x
supersampled over their bounding box and reduced with area averaging, so edges are
anti-aliased; an image is scaled into the correction area with ``INTER_AREA`` when
it shrinks (anti-aliased) and ``INTER_CUBIC`` when it grows.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

SYMBOL_DIR = Path(__file__).resolve().parents[2] / "assets" / "symbols"
SS = 4   # supersampling factor of shape rasterisation


def symbol_names() -> list[str]:
    return sorted(p.stem for p in SYMBOL_DIR.glob("*.json")) + ["text"]


@functools.lru_cache(maxsize=None)
def load_symbol(name: str) -> dict:
    """The symbol definition ``assets/symbols/NAME.json`` (checked)."""
    path = SYMBOL_DIR / f"{name}.json"
    if not path.is_file():
        raise ValueError(f"unknown symbol {name!r}: choose one of {', '.join(symbol_names())}")
    d = json.loads(path.read_text())
    if d.get("format") != "omnisurface-symbol":
        raise ValueError(f"{path}: not an Omnisurface symbol file")
    for i, layer in enumerate(d.get("layers", [])):
        if layer.get("op") not in ("fill", "cut"):
            raise ValueError(f"{path}: layers[{i}].op must be 'fill' or 'cut'")
        poly = np.asarray(layer.get("polygon"), np.float64)
        if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3:
            raise ValueError(f"{path}: layers[{i}].polygon must be a list of at least 3 [x, y] points")
    return d


def _bgr(color) -> tuple[int, int, int]:
    c = tuple(int(v) for v in color)
    if len(c) != 3 or not all(0 <= v <= 255 for v in c):
        raise ValueError(f"colour must be three 0-255 values (B, G, R), got {color!r}")
    return c


@dataclass
class Symbol:
    """A symbol in the plane frame.

    Attributes:
        kind: a symbol in ``assets/symbols`` (arrow, stop, target, outline) or ``text``.
        position_mm: (x, y) of its centre in the plane frame.
        size_mm: its width, or (width, height); for ``text`` the cap height.
        rotation_deg: counter-clockwise, seen from the devices (plane frame x towards y).
        color: BGR 0-255.
        text: the string for ``kind == "text"``.
    """

    kind: str
    position_mm: tuple[float, float]
    size_mm: float | tuple[float, float] = 50.0
    rotation_deg: float = 0.0
    color: tuple[int, int, int] = (255, 255, 255)
    text: str = ""

    def __post_init__(self) -> None:
        if self.kind != "text":
            load_symbol(self.kind)
        elif not self.text:
            raise ValueError("a text symbol needs its text")
        s = self.size_mm
        sizes = (s, s) if np.isscalar(s) else tuple(s)
        if len(sizes) != 2 or not all(float(v) > 0 for v in sizes):
            raise ValueError(f"symbol size must be positive mm (one value or width, height), got {s!r}")
        self.color = _bgr(self.color)

    @property
    def wh(self) -> tuple[float, float]:
        s = self.size_mm
        return (float(s), float(s)) if np.isscalar(s) else (float(s[0]), float(s[1]))

    def to_json(self) -> dict:
        d = {"kind": self.kind, "position_mm": list(map(float, self.position_mm)),
             "size_mm": self.size_mm if np.isscalar(self.size_mm) else list(self.size_mm),
             "rotation_deg": float(self.rotation_deg), "color": list(self.color)}
        if self.kind == "text":
            d["text"] = self.text
        return d


def _composite(img: np.ndarray, mask: np.ndarray, x0: int, y0: int, color) -> None:
    """Blend ``color`` into ``img`` through float ``mask`` (0..1) placed at (x0, y0), clipped."""
    h, w = mask.shape
    H, W = img.shape[:2]
    xa, ya, xb, yb = max(0, x0), max(0, y0), min(W, x0 + w), min(H, y0 + h)
    if xa >= xb or ya >= yb:
        return
    m = mask[ya - y0:yb - y0, xa - x0:xb - x0]
    roi = img[ya:yb, xa:xb]
    on = m > 0                      # shapes cover little of their box (a frame, text): blend only there
    a = m[on][:, None]
    roi[on] = (roi[on].astype(np.float32) * (1 - a) + np.asarray(color, np.float32) * a + 0.5).astype(np.uint8)


def _draw_layers(img, grid, layers, center_mm, wh_mm, rot_deg, color) -> None:
    c, s = math.cos(math.radians(rot_deg)), math.sin(math.radians(rot_deg))
    R = np.array([[c, -s], [s, c]])
    polys = []
    for layer in layers:
        p = np.asarray(layer["polygon"], np.float64) * np.asarray(wh_mm)
        p = p @ R.T + np.asarray(center_mm, np.float64)
        polys.append((layer["op"], grid.plane_to_px(p)))
    allp = np.concatenate([p for _, p in polys])
    x0, y0 = (np.floor(allp.min(axis=0)) - 1).astype(int)
    x1, y1 = (np.ceil(allp.max(axis=0)) + 2).astype(int)
    w, h = x1 - x0, y1 - y0
    if w <= 0 or h <= 0 or w * h > 64e6:
        return
    # 4x4 supersampling; large shapes (a frame around the whole area would otherwise
    # rasterise tens of megapixels) use OpenCV's anti-aliased fill instead
    ss = SS if w * h <= 1_000_000 else 1
    line = cv2.LINE_8 if ss > 1 else cv2.LINE_AA
    m = np.zeros((h * ss, w * ss), np.uint8)
    for op, p in polys:
        q = ((p - [x0, y0]) + 0.5) * ss - 0.5
        cv2.fillPoly(m, [np.round(q * 16).astype(np.int32)], 255 if op == "fill" else 0, line, shift=4)
    if ss > 1:
        m = cv2.resize(m, (w, h), interpolation=cv2.INTER_AREA)
    mask = m.astype(np.float32) / 255.0
    _composite(img, mask, x0, y0, color)


def _draw_text(img, grid, sym: Symbol) -> None:
    sx, sy = grid.scale
    cap_px = sym.wh[1] * sy * SS
    font = cv2.FONT_HERSHEY_SIMPLEX
    scale = cap_px / 22.0               # Hershey simplex cap height is about 22 px at scale 1
    thick = max(1, int(round(scale * 2.2)))
    (tw, th), base = cv2.getTextSize(sym.text, font, scale, thick)
    pad = thick + 2
    canvas = np.zeros((th + base + 2 * pad, tw + 2 * pad), np.uint8)
    cv2.putText(canvas, sym.text, (pad, pad + th), font, scale, 255, thick, cv2.LINE_8)
    # local canvas (supersampled px) -> content px: rotate about the text centre
    ch, cw = canvas.shape
    centre_px = grid.plane_to_px(np.asarray(sym.position_mm, np.float64))
    a = math.radians(sym.rotation_deg)
    # content rows go down: a counter-clockwise rotation in the plane is clockwise in rows
    c, s = math.cos(a) / SS, math.sin(a) / SS
    A = np.array([[c, s], [-s, c]])
    # centred on the box from the top of the ink to the baseline (descenders hang below)
    ink = np.nonzero(canvas[:pad + th].any(axis=1))[0]
    top = float(ink[0]) if ink.size else float(pad)
    half = np.array([(cw - 1) / 2, (top + pad + th - 1) / 2])
    corners = (np.array([[0, 0], [cw, 0], [cw, ch], [0, ch]]) - half) @ A.T + centre_px
    x0, y0 = (np.floor(corners.min(axis=0)) - 1).astype(int)
    x1, y1 = (np.ceil(corners.max(axis=0)) + 2).astype(int)
    # warp at SS x the content resolution, then reduce with area averaging (anti-aliased)
    w, h = x1 - x0, y1 - y0
    A_ss = A * SS
    off = ((centre_px - [x0, y0]) + 0.5) * SS - 0.5
    M = np.hstack([A_ss, (off - A_ss @ half)[:, None]])
    big = cv2.warpAffine(canvas, M, (w * SS, h * SS), flags=cv2.INTER_LINEAR)
    mask = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    _composite(img, np.clip(mask, 0, 1), x0, y0, sym.color)


@dataclass
class SymbolScene:
    """Symbols over a background colour (default black: the projector adds no light)."""

    symbols: list[Symbol] = field(default_factory=list)
    background: tuple[int, int, int] = (0, 0, 0)

    def render(self, grid) -> np.ndarray:
        w, h = grid.size_px
        img = np.empty((h, w, 3), np.uint8)
        img[:] = _bgr(self.background)
        for sym in self.symbols:
            if sym.kind == "text":
                _draw_text(img, grid, sym)
            else:
                _draw_layers(img, grid, load_symbol(sym.kind)["layers"], sym.position_mm, sym.wh,
                             sym.rotation_deg, sym.color)
        return img

    def to_json(self) -> dict:
        return {"type": "symbols", "background": list(self.background), "symbols": [s.to_json() for s in self.symbols]}


@dataclass
class GridContent:
    """A metric grid: lines every ``spacing_mm`` from the plane origin, ``line_mm`` wide,
    with a border around the correction area."""

    spacing_mm: float = 50.0
    line_mm: float = 1.5
    color: tuple[int, int, int] = (255, 255, 255)
    background: tuple[int, int, int] = (0, 0, 0)

    def __post_init__(self) -> None:
        if not self.spacing_mm > 0 or not self.line_mm > 0:
            raise ValueError("grid spacing and line width must be positive mm")

    def render(self, grid) -> np.ndarray:
        w, h = grid.size_px
        W, H = grid.size_mm
        sx, sy = grid.scale
        # coverage of each pixel column/row by lines, computed exactly (box filter)
        def coverage(n, scale, extent):
            edges = np.arange(n + 1) / scale            # pixel edges in mm
            cov = np.zeros(n)
            positions = list(np.arange(0, extent + 1e-9, self.spacing_mm))
            if abs(positions[-1] - extent) > 1e-6:
                positions.append(extent)
            for p in positions:
                a = min(max(p - self.line_mm / 2, 0), extent - self.line_mm) if p in (0, extent) else p - self.line_mm / 2
                b = a + self.line_mm
                cov += np.clip(np.minimum(edges[1:], b) - np.maximum(edges[:-1], a), 0, None) * scale
            return np.clip(cov, 0, 1)
        cx = coverage(w, sx, W)
        # rows: plane y = H - row/sy, so lines at y = k*spacing sit at row (H - y) * sy
        cy_rows = coverage(h, sy, H)[::-1]
        m = 1 - (1 - cx[None, :]) * (1 - cy_rows[:, None])
        img = np.empty((h, w, 3), np.uint8)
        img[:] = _bgr(self.background)
        _composite(img, m.astype(np.float32), 0, 0, _bgr(self.color))
        return img

    def to_json(self) -> dict:
        return {"type": "grid", "spacing_mm": self.spacing_mm, "line_mm": self.line_mm, "color": list(self.color)}


@dataclass
class ImageContent:
    """An image fitted into the correction area, aspect kept (``fit="contain"``, black
    bars) or filling it (``fit="cover"``, cropped)."""

    image: np.ndarray
    fit: str = "contain"

    def __post_init__(self) -> None:
        im = np.asarray(self.image)
        if im.dtype != np.uint8 or im.ndim not in (2, 3) or min(im.shape[:2]) < 1:
            raise ValueError(f"content image must be uint8 (H, W) or (H, W, 3), got {im.dtype} {im.shape}")
        if im.ndim == 2:
            im = cv2.cvtColor(im, cv2.COLOR_GRAY2BGR)
        elif im.shape[2] == 4:
            im = cv2.cvtColor(im, cv2.COLOR_BGRA2BGR)
        self.image = im
        if self.fit not in ("contain", "cover"):
            raise ValueError(f"fit must be 'contain' or 'cover', got {self.fit!r}")

    @classmethod
    def from_file(cls, path, fit: str = "contain") -> "ImageContent":
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"cannot read image {path}")
        return cls(img, fit)

    def render(self, grid) -> np.ndarray:
        w, h = grid.size_px
        ih, iw = self.image.shape[:2]
        s = min(w / iw, h / ih) if self.fit == "contain" else max(w / iw, h / ih)
        nw, nh = max(1, int(round(iw * s))), max(1, int(round(ih * s)))
        interp = cv2.INTER_AREA if s < 1 else cv2.INTER_CUBIC
        scaled = cv2.resize(self.image, (nw, nh), interpolation=interp)
        out = np.zeros((h, w, 3), np.uint8)
        x0, y0 = (w - nw) // 2, (h - nh) // 2
        xa, ya = max(0, x0), max(0, y0)
        xb, yb = min(w, x0 + nw), min(h, y0 + nh)
        out[ya:yb, xa:xb] = scaled[ya - y0:yb - y0, xa - x0:xb - x0]
        return out

    def to_json(self) -> dict:
        return {"type": "image", "size_px": [self.image.shape[1], self.image.shape[0]], "fit": self.fit}


def dots_scene(points_mm, radius_mm: float = 3.0, color=(255, 255, 255)) -> SymbolScene:
    """Target dots (filled discs, ``target`` layers' outer disc) at plane positions."""
    return SymbolScene([Symbol("target", tuple(p), 2 * radius_mm, 0.0, color) for p in points_mm])


def content_from_json(d: dict):
    """A content from its JSON description (``type``: grid, symbols)."""
    t = d.get("type") if isinstance(d, dict) else None
    if t == "grid":
        return GridContent(spacing_mm=float(d.get("spacing_mm", 50.0)), line_mm=float(d.get("line_mm", 1.5)),
                           color=tuple(d.get("color", (255, 255, 255))))
    if t == "symbols":
        syms = []
        for i, s in enumerate(d.get("symbols", [])):
            try:
                syms.append(Symbol(kind=s["kind"], position_mm=tuple(s["position_mm"]),
                                   size_mm=s.get("size_mm", 50.0), rotation_deg=float(s.get("rotation_deg", 0.0)),
                                   color=tuple(s.get("color", (255, 255, 255))), text=s.get("text", "")))
            except (KeyError, TypeError) as exc:
                raise ValueError(f"symbols[{i}]: {exc}") from None
        return SymbolScene(syms, tuple(d.get("background", (0, 0, 0))))
    raise ValueError(f"unknown content type {t!r} (grid or symbols; images load with ImageContent.from_file)")
