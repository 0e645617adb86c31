"""Content rendering (see :mod:`app.content`).

Symbols come from ``assets/symbols/NAME.json`` (polygons in a unit box, drawn as
ordered fill / cut layers; ``docs`` in each file).

This module is the one symbol renderer: operator content (:class:`SymbolScene`, dots)
and the robot API (:mod:`app.api.scene`) both draw with :func:`draw_symbol`,
:func:`draw_layers`, :func:`draw_polygon`, :func:`draw_text` and :func:`draw_image`,
which blend through :func:`composite`. Every shape is rasterised only over its box
clipped to the content (geometry far outside is cut away exactly, never wrapped or
dropped), 4x4 supersampled and reduced with area averaging when that box is at most
``SS_MAX_PIXELS`` (edges anti-aliased, areas right to a fraction of a pixel) and with
OpenCV's anti-aliased fill beyond, so the cost of one shape is bounded by the content
size whatever its coordinates. An image content is scaled into the correction area
with ``INTER_AREA`` when it shrinks (anti-aliased) and ``INTER_CUBIC`` when it grows.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from assets import asset_path

SYMBOL_DIR = asset_path("symbols")
SS = 4                          # supersampling factor of shape rasterisation
SS_MAX_PIXELS = 512 * 512       # supersample shapes whose clipped box is at most this many content px
CLIP_MARGIN_PX = 4096.0         # geometry further than this outside a shape's clipped box is cut away
TEXT_CANVAS_CAP_PX = 96.0       # text glyphs are drawn with at least this many px per cap height ...
TEXT_CANVAS_PIXELS = 3_000_000  # ... on a canvas of at most this many px (smaller when that is too big)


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


# --- the one symbol renderer ------------------------------------------------------------------
# Operator content (SymbolScene, dots) and the robot API (app.api.scene) draw through these
# functions, so the same symbol gives the same pixels whoever placed it. One compositing rule
# (composite), one clipping rule (every shape is rasterised only over its box clipped to the
# content, and coordinates far outside are clipped geometrically, never wrapped or dropped),
# one supersampling rule (SS x SS when the clipped box is at most SS_MAX_PIXELS, OpenCV's
# anti-aliased fill beyond), one text drawer and one affine image placement.

def composite(img: np.ndarray, mask: np.ndarray, x0: int, y0: int, src) -> None:
    """Blend ``src`` (a BGR colour, or a BGR image of ``mask``'s size) into ``img`` through
    the float ``mask`` (0..1) placed with its top-left at (x0, y0); what falls outside
    ``img`` is left out."""
    h, w = mask.shape
    H, W = img.shape[:2]
    xa, ya, xb, yb = max(0, x0), max(0, y0), min(W, x0 + w), min(H, y0 + h)
    if xa >= xb or ya >= yb:
        return
    m = np.ascontiguousarray(mask[ya - y0:yb - y0, xa - x0:xb - x0], np.float32)
    roi = img[ya:yb, xa:xb]
    if isinstance(src, np.ndarray) and src.ndim == 3:
        top = np.ascontiguousarray(src[ya - y0:yb - y0, xa - x0:xb - x0])
    else:
        top = np.empty_like(roi)
        top[:] = src
    roi[:] = cv2.blendLinear(np.ascontiguousarray(roi), top, 1.0 - m, m)


def _clip_box(pts_px: np.ndarray, w: int, h: int, pad: float = 2.0):
    """The integer box around ``pts_px`` (content px) grown by ``pad``, clipped to the content."""
    x0 = max(0, int(math.floor(pts_px[:, 0].min() - pad)))
    y0 = max(0, int(math.floor(pts_px[:, 1].min() - pad)))
    x1 = min(w, int(math.ceil(pts_px[:, 0].max() + pad)) + 1)
    y1 = min(h, int(math.ceil(pts_px[:, 1].max() + pad)) + 1)
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


def _clip_polygon(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: the closed polygon ``p`` (n, 2) cut to the rectangle [lo, hi]."""
    for axis in (0, 1):
        for bound, inside in ((lo[axis], lambda v, b: v >= b), (hi[axis], lambda v, b: v <= b)):
            if len(p) == 0:
                return p
            out = []
            prev = p[-1]
            for cur in p:
                ci, pi = inside(cur[axis], bound), inside(prev[axis], bound)
                if ci != pi:
                    t = (bound - prev[axis]) / (cur[axis] - prev[axis])
                    out.append(prev + t * (cur - prev))
                if ci:
                    out.append(cur)
                prev = cur
            p = np.asarray(out, np.float64).reshape(-1, 2)
    return p


def _clip_segments(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    """Liang-Barsky: the open polyline ``p`` as its segments cut to the rectangle [lo, hi]."""
    out = []
    for a, b in zip(p[:-1], p[1:]):
        d = b - a
        t0, t1 = 0.0, 1.0
        for k in (0, 1):
            for q, r in ((-d[k], a[k] - lo[k]), (d[k], hi[k] - a[k])):
                if q == 0:
                    if r < 0:
                        t0, t1 = 1.0, 0.0
                elif q < 0:
                    t0 = max(t0, r / q)
                else:
                    t1 = min(t1, r / q)
        if t0 <= t1:
            out.append(np.array([a + t0 * d, a + t1 * d]))
    return out


def _coverage(box, polys, thickness_px: float | None = None, closed: bool = True) -> np.ndarray:
    """Float coverage (0..1) over ``box`` of ``polys`` [(op, (n, 2) content px)] drawn in
    order ('fill' sets, 'cut' clears): filled, or stroked ``thickness_px`` wide (a closed
    outline, or an open polyline). Supersampled SS x SS and area-averaged when the box is
    at most SS_MAX_PIXELS, drawn with OpenCV's anti-aliased fill beyond."""
    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    ss = SS if w * h <= SS_MAX_PIXELS else 1
    line = cv2.LINE_8 if ss > 1 else cv2.LINE_AA
    # geometry far outside the box is cut away exactly (not wrapped by the fixed-point
    # coordinates); what is cut lies a margin beyond the box, so strokes along it stay unseen
    margin = CLIP_MARGIN_PX + (thickness_px or 0.0)
    lo, hi = np.array([-margin, -margin]), np.array([w + margin, h + margin])
    m = np.zeros((h * ss, w * ss), np.uint8)
    for op, p in polys:
        q = np.asarray(p, np.float64) - [x0, y0]
        pieces = [q]
        if (q < lo).any() or (q > hi).any():
            open_line = thickness_px is not None and not closed
            pieces = _clip_segments(q, lo, hi) if open_line else [_clip_polygon(q, lo, hi)]
        pieces = [np.round((((c + 0.5) * ss) - 0.5) * 16).astype(np.int32) for c in pieces if len(c) >= 2]
        if not pieces:
            continue
        if thickness_px is None:
            cv2.fillPoly(m, pieces, 255 if op == "fill" else 0, line, shift=4)
        else:
            cv2.polylines(m, pieces, closed, 255 if op == "fill" else 0,
                          max(1, int(round(thickness_px * ss))), line, shift=4)
    if ss > 1:
        m = cv2.resize(m, (w, h), interpolation=cv2.INTER_AREA)
    return m.astype(np.float32) * (1.0 / 255.0)


def _rotation(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s], [s, c]])


def draw_layers(img: np.ndarray, grid, layers, center_mm, wh_mm, rotation_deg: float, color) -> None:
    """Symbol layers (``op`` fill/cut, ``polygon`` in the unit box, as in assets/symbols)
    scaled to ``wh_mm``, rotated counter-clockwise, centred on ``center_mm`` (plane frame)."""
    H, W = img.shape[:2]
    R = _rotation(rotation_deg)
    centre = np.asarray(center_mm, np.float64)
    polys = [(layer["op"], grid.plane_to_px(np.asarray(layer["polygon"], np.float64) * np.asarray(wh_mm) @ R.T
                                            + centre))
             for layer in layers]
    box = _clip_box(np.concatenate([q for _, q in polys]), W, H)
    if box is not None:
        composite(img, _coverage(box, polys), box[0], box[1], color)


def draw_polygon(img: np.ndarray, grid, points_mm, color, line_mm: float | None = None,
                 closed: bool = True) -> None:
    """A polygon through ``points_mm`` (plane frame): filled (``line_mm`` None), or its
    outline (``closed``) or polyline ``line_mm`` wide."""
    H, W = img.shape[:2]
    q = grid.plane_to_px(np.asarray(points_mm, np.float64))
    lw = None if line_mm is None else float(line_mm) * grid.scale[0]
    box = _clip_box(q, W, H, pad=2.0 + (lw or 0.0))
    if box is not None:
        composite(img, _coverage(box, [("fill", q)], lw, closed), box[0], box[1], color)


def _affine_into(img, grid, src: np.ndarray, center_mm, wh_mm, rotation_deg: float, color=None,
                 anchor_px=None) -> None:
    """Warp ``src`` (its whole box, ``wh_mm`` in the plane, rotated, with its point
    ``anchor_px`` (default: its centre) on ``center_mm``) into the part of the content it
    covers, and composite it: as a coverage mask in ``color``, or (``color`` None) as a
    BGR image."""
    H, W = img.shape[:2]
    sx, sy = grid.scale
    bh, bw = src.shape[:2]
    # content px of source px: scale to mm, rotate (plane y up = content rows down), translate
    a = math.radians(rotation_deg)
    kx, ky = wh_mm[0] * sx / bw, wh_mm[1] * sy / bh
    c, s = math.cos(a), math.sin(a)
    A = np.array([[c * kx, s * ky], [-s * kx, c * ky]])
    centre = grid.plane_to_px(np.asarray(center_mm, np.float64))
    half = np.array([(bw - 1) / 2.0, (bh - 1) / 2.0]) if anchor_px is None else np.asarray(anchor_px, np.float64)
    corners = (np.array([[0, 0], [bw, 0], [bw, bh], [0, bh]], np.float64) - half) @ A.T + centre
    box = _clip_box(corners, W, H)
    if box is None:
        return
    x0, y0, x1, y1 = box
    M = np.hstack([A, (centre - [x0, y0] - A @ half)[:, None]])
    size = (x1 - x0, y1 - y0)
    if color is not None:         # src is a coverage mask
        mask = cv2.warpAffine(src, M, size, flags=cv2.INTER_LINEAR).astype(np.float32) * (1.0 / 255.0)
        composite(img, mask, x0, y0, color)
        return
    warped = cv2.warpAffine(src, M, size, flags=cv2.INTER_LINEAR)
    cover = cv2.warpAffine(np.full(src.shape[:2], 255, np.uint8), M, size, flags=cv2.INTER_LINEAR)
    composite(img, cover.astype(np.float32) * (1.0 / 255.0), x0, y0, warped)


def draw_text(img: np.ndarray, grid, text: str, center_mm, cap_mm: float, rotation_deg: float, color) -> None:
    """``text`` (Hershey simplex) with a cap height of ``cap_mm``, centred on ``center_mm``,
    rotated counter-clockwise (the centre of the box from the top of the ink to the
    baseline is on ``center_mm``; descenders hang below). The glyphs are drawn
    anti-aliased on a canvas at SS x the content resolution, at most
    max(TEXT_CANVAS_CAP_PX, 1.5 x the content resolution) per cap height and at most
    TEXT_CANVAS_PIXELS in all (so the cost is bounded whatever the size), reduced by area
    averaging when that is over 1.5 x the content resolution, and warped into the clipped
    content."""
    cap_px = cap_mm * grid.scale[1]
    font = cv2.FONT_HERSHEY_SIMPLEX

    def layout(cap):
        scale = cap / 22.0             # Hershey simplex cap height is about 22 px at scale 1
        thick = max(1, int(round(scale * 2.2)))
        (tw, th), base = cv2.getTextSize(text, font, scale, thick)
        return scale, thick, tw, th, base, thick + 2

    canvas_cap = float(max(8.0, min(cap_px * SS, max(TEXT_CANVAS_CAP_PX, 1.5 * cap_px))))
    # the canvas grows with the square of the cap height (laid out at a small one first:
    # measuring text costs what drawing it does)
    _, _, tw, th, base, pad = layout(TEXT_CANVAS_CAP_PX)
    area = float(th + base + 2 * pad) * (tw + 2 * pad) * (canvas_cap / TEXT_CANVAS_CAP_PX) ** 2
    if area > TEXT_CANVAS_PIXELS:
        canvas_cap = max(8.0, canvas_cap * math.sqrt(TEXT_CANVAS_PIXELS / area))
    scale, thick, tw, th, base, pad = layout(canvas_cap)
    canvas = np.zeros((th + base + 2 * pad, tw + 2 * pad), np.uint8)
    cv2.putText(canvas, text, (pad, pad + th), font, scale, 255, thick, cv2.LINE_AA)
    # centred on the box from the top of the ink to the baseline (descenders hang below)
    ink = np.nonzero(canvas[:pad + th].any(axis=1))[0]
    top = float(ink[0]) if ink.size else float(pad)
    anchor = np.array([(canvas.shape[1] - 1) / 2.0, (top + pad + th - 1) / 2.0])
    if canvas_cap > 1.5 * cap_px:      # shrinking: pre-reduce with area averaging (anti-aliased)
        k = cap_px / canvas_cap * 1.5
        nw, nh = max(1, int(round(canvas.shape[1] * k))), max(1, int(round(canvas.shape[0] * k)))
        kx, k = nw / canvas.shape[1], nh / canvas.shape[0]
        canvas = cv2.resize(canvas, (nw, nh), interpolation=cv2.INTER_AREA)
        anchor = (anchor + 0.5) * [kx, k] - 0.5
        canvas_cap *= k
    ch, cw = canvas.shape
    mm_per_canvas_px = cap_mm / canvas_cap
    _affine_into(img, grid, canvas, center_mm, (cw * mm_per_canvas_px, ch * mm_per_canvas_px), rotation_deg,
                 color=color, anchor_px=anchor)


def draw_image(img: np.ndarray, grid, image: np.ndarray, center_mm, wh_mm, rotation_deg: float = 0.0) -> None:
    """A BGR image spanning ``wh_mm``, centred on ``center_mm``, rotated counter-clockwise
    (area-averaged first when it shrinks, then warped bilinearly, edges anti-aliased)."""
    sx, sy = grid.scale
    w_px, h_px = wh_mm[0] * sx, wh_mm[1] * sy
    ih, iw = image.shape[:2]
    if w_px < iw or h_px < ih:         # shrinking: area-average first, then a near-1:1 warp
        image = cv2.resize(image, (max(1, int(round(min(iw, w_px)))), max(1, int(round(min(ih, h_px))))),
                           interpolation=cv2.INTER_AREA)
    _affine_into(img, grid, image, center_mm, wh_mm, rotation_deg)


def draw_symbol(img: np.ndarray, grid, sym: Symbol) -> None:
    """One :class:`Symbol` onto the content image (BGR uint8, ``grid``'s size)."""
    if sym.kind == "text":
        draw_text(img, grid, sym.text, sym.position_mm, sym.wh[1], sym.rotation_deg, sym.color)
    else:
        draw_layers(img, grid, load_symbol(sym.kind)["layers"], sym.position_mm, sym.wh, sym.rotation_deg,
                    sym.color)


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
            draw_symbol(img, grid, sym)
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
        composite(img, m.astype(np.float32), 0, 0, _bgr(self.color))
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
