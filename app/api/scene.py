"""The robot scene: symbols by id with owners, time-to-live, blinking, heartbeats, and
a background image; rendered to content pixels off the live loop.

Everything a request asks for is checked and prepared (decoded images, robot frame
to plane frame, colours) by :func:`prepare` *before* the scene changes, so a bad
symbol in a scene replacement leaves the old scene whole. The scene is thread-safe
(one lock) and bounded: at most ``LIMITS["symbols"]`` symbols, one background image
of at most ``LIMITS["image_pixels"]``.

Time is the caller's (``now``, seconds of a monotonic clock), so TTL, heartbeat and
blink logic are tested without sleeping.

Rendering (:meth:`RobotScene.render`): the background (image or black), the steady
symbols (cached per scene version), then the blinking symbols whose phase is on. The
pixels are drawn by the one symbol renderer of :mod:`app.content.render` (an arrow
placed here is a :class:`app.content.Symbol`, drawn exactly as the operator's); this
module keeps what is the robot's: validation, the robot frame, owners, time-to-live,
blink, the drawing budget (:func:`footprint_px`) and error isolation.
"""

from __future__ import annotations

import base64
import binascii
import math
import threading
from dataclasses import dataclass, field

import cv2
import numpy as np

from app.api.schema import LIMITS, RequestError
from app.content.render import ImageContent, Symbol, draw_image, draw_polygon, draw_symbol

#: a scene may cover the correction area at most this many times over (sum of the symbols'
#: clipped boxes): the bound on the time one scene takes to draw
DRAW_BUDGET_AREAS = 24.0


def footprint_px(p: "Prepared", grid) -> float:
    """Content pixels of the symbol's box clipped to the area: what drawing it costs."""
    sx, sy = grid.scale
    W, H = grid.size_px
    if p.kind == "polygon":
        lw = float(p.spec.get("line_mm", 3.0))
        lo, hi = p.points_mm.min(axis=0) - lw, p.points_mm.max(axis=0) + lw
    else:
        w, h = p.wh_mm
        if p.kind == "text":            # Hershey simplex: about 0.9 cap heights per character, 1.6 tall
            w, h = 0.9 * h * len(p.spec["text"]) + 2 * h, 1.6 * h
        r = 0.5 * math.hypot(w, h)
        lo, hi = p.center_mm - r, p.center_mm + r
    x0, x1 = np.clip([lo[0] * sx, hi[0] * sx], 0, W)
    y0, y1 = np.clip([lo[1] * sy, hi[1] * sy], 0, H)
    return float((x1 - x0) * (y1 - y0))


def hex_to_bgr(color: str | None, default=(255, 255, 255)) -> tuple[int, int, int]:
    if color is None:
        return default
    c = color.lstrip("#")
    r, g, b = int(c[0:2], 16), int(c[2:4], 16), int(c[4:6], 16)
    return (b, g, r)


def decode_image(b64: str, max_bytes: int, what: str = "image", max_pixels: int | None = None) -> np.ndarray:
    """A base64 PNG/JPEG as BGR uint8, refusing what is not an image or too large."""
    try:
        raw = base64.b64decode(b64, validate=True)
    except (binascii.Error, ValueError):
        raise RequestError(f"{what}: not valid base64", status=422) from None
    if len(raw) > max_bytes:
        raise RequestError(f"{what}: {len(raw)} bytes, more than the limit of {max_bytes}", status=413)
    if not (raw.startswith(b"\x89PNG\r\n\x1a\n") or raw.startswith(b"\xff\xd8\xff")):
        raise RequestError(f"{what}: not a PNG or JPEG file", status=422)
    buf = np.frombuffer(raw, np.uint8)
    # read the header first so a small file claiming a huge image is refused before decoding
    ok, w, h = _image_size(raw)
    max_pixels = max_pixels or LIMITS["image_pixels"]
    if not ok or w * h > max_pixels:
        raise RequestError(f"{what}: {w}x{h} px is more than the limit of {max_pixels} pixels"
                           if ok else f"{what}: cannot read its size", status=413 if ok else 422)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise RequestError(f"{what}: cannot decode the image", status=422)
    return img


def _image_size(raw: bytes) -> tuple[bool, int, int]:
    if raw[:8] == b"\x89PNG\r\n\x1a\n" and len(raw) >= 24 and raw[12:16] == b"IHDR":
        return True, int.from_bytes(raw[16:20], "big"), int.from_bytes(raw[20:24], "big")
    if raw[:3] == b"\xff\xd8\xff":
        i = 2
        while i + 9 < len(raw):
            if raw[i] != 0xFF:
                return False, 0, 0
            if raw[i + 1] == 0xFF:          # fill byte
                i += 1
                continue
            marker = raw[i + 1]
            seg = int.from_bytes(raw[i + 2:i + 4], "big")
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                return True, int.from_bytes(raw[i + 7:i + 9], "big"), int.from_bytes(raw[i + 5:i + 7], "big")
            i += 2 + seg
    return False, 0, 0


# --- prepared symbols -----------------------------------------------------------------------

@dataclass
class Prepared:
    """A checked symbol in plane-frame terms, ready to draw."""

    kind: str
    spec: dict                             # the request's symbol, as given (echoed back by GET)
    center_mm: np.ndarray                  # (2,) plane frame
    wh_mm: tuple[float, float]
    rotation_deg: float
    bgr: tuple[int, int, int]
    points_mm: np.ndarray | None = None    # polygon, plane frame
    image: np.ndarray | None = None
    blink_hz: float = 0.0
    ttl_s: float | None = None
    symbol: Symbol | None = None           # arrow, stop, target, outline, text: the content symbol drawn

    @property
    def tip_mm(self) -> np.ndarray:
        """For an arrow: its tip (the box's +x edge centre) in the plane frame."""
        a = math.radians(self.rotation_deg)
        return self.center_mm + 0.5 * self.wh_mm[0] * np.array([math.cos(a), math.sin(a)])


def prepare(spec: dict, T_plane_robot: np.ndarray | None = None) -> Prepared:
    """Check and convert one schema-valid symbol (see :data:`app.api.schema.SYMBOL`)."""
    kind = spec["kind"]
    frame = spec.get("frame", "plane")
    if frame == "robot" and T_plane_robot is None:
        raise RequestError("frame 'robot' needs a registered robot frame (PUT /api/v1/robot-frame or register one)",
                           status=409)
    rot = float(spec.get("rotation_deg", 0.0))

    def to_plane(pts):
        # (x, y) or (x, y, z) each; a missing z is 0
        P3 = np.array([list(p) + [0.0] * (3 - len(p)) for p in pts], np.float64)
        if frame == "plane":
            return P3[:, :2]         # a plane z (height) does not move what is drawn along the normal
        return (P3 @ T_plane_robot[:3, :3].T + T_plane_robot[:3, 3])[:, :2]

    if frame == "robot":
        d = T_plane_robot[:3, :3] @ np.array([math.cos(math.radians(rot)), math.sin(math.radians(rot)), 0.0])
        if math.hypot(d[0], d[1]) < 1e-6:
            raise RequestError("rotation_deg: in the robot frame this direction is along the plane normal", status=422)
        rot = math.degrees(math.atan2(d[1], d[0]))
    s = spec.get("size_mm", 50.0 if kind != "text" else 20.0)
    wh = (float(s), float(s)) if not isinstance(s, list) else (float(s[0]), float(s[1]))
    points = None
    if kind == "polygon":
        points = to_plane(spec["points_mm"])
        center = points.mean(axis=0)
        span = points.max(axis=0) - points.min(axis=0)
        wh = (float(span[0]), float(span[1]))
    else:
        center = to_plane([spec["position_mm"]])[0]
    image = None
    if kind == "image":
        image = decode_image(spec["image_base64"], LIMITS["symbol_image_bytes"], "image_base64",
                             max_pixels=LIMITS["symbol_image_pixels"])
        k = 1024.0 / max(image.shape[:2])
        if k < 1:                           # kept small: a symbol never needs more on the content grid
            image = cv2.resize(image, (max(1, round(image.shape[1] * k)), max(1, round(image.shape[0] * k))),
                               interpolation=cv2.INTER_AREA)
        if not isinstance(s, list):          # width given: keep the image's aspect
            wh = (wh[0], wh[0] * image.shape[0] / image.shape[1])
    ttl = spec.get("ttl_s")
    center = np.asarray(center, np.float64)
    bgr = hex_to_bgr(spec.get("color"))
    symbol = None
    if kind == "text":
        check_drawable(spec["text"])
    if kind not in ("polygon", "image"):
        try:
            symbol = Symbol(kind, (float(center[0]), float(center[1])), wh, rot, bgr, spec.get("text", ""))
        except ValueError as exc:
            raise RequestError(str(exc), status=422) from None
    return Prepared(kind=kind, spec=spec, center_mm=center, wh_mm=wh, rotation_deg=rot, bgr=bgr, points_mm=points,
                    image=image, blink_hz=float(spec.get("blink_hz", 0.0)),
                    ttl_s=float(ttl) if ttl is not None else None, symbol=symbol)


def check_drawable(text: str, where: str = "text") -> None:
    """Refuse (400, naming it) the first character the projector's font cannot draw: the
    text is drawn with OpenCV's Hershey simplex font, which has printable ASCII only
    (space to ``~``); anything else (CJK, accents, emoji, tabs, newlines) would come out
    as ``?``."""
    for i, ch in enumerate(text):
        if not " " <= ch <= "~":
            raise RequestError(f"{where}: character {ch!r} (U+{ord(ch):04X}) at {i} cannot be drawn: the projector's "
                               "font has printable ASCII only (space to ~)", where=where)


# --- drawing (by the content renderer) ------------------------------------------------------

def draw(img: np.ndarray, grid, p: Prepared) -> None:
    """Draw one prepared symbol onto the content image (BGR uint8, ``grid``'s size)."""
    if p.symbol is not None:
        draw_symbol(img, grid, p.symbol)
    elif p.kind == "polygon":
        line_mm = None if p.spec.get("filled", False) else float(p.spec.get("line_mm", 3.0))
        draw_polygon(img, grid, p.points_mm, p.bgr, line_mm)
    elif p.kind == "image":
        draw_image(img, grid, p.image, p.center_mm, p.wh_mm, p.rotation_deg)


# --- the scene -----------------------------------------------------------------------------

@dataclass
class Entry:
    prepared: Prepared
    owner: str
    expires_at: float | None


@dataclass
class RobotScene:
    """See the module docstring. Events returned by :meth:`tick` are dicts ready to
    send (``type`` plus details)."""

    symbols: dict = field(default_factory=dict)           # id -> Entry
    version: int = 0
    image: ImageContent | None = None
    heartbeats: dict = field(default_factory=dict)        # owner -> [timeout_s, last_seen]
    T_plane_robot: np.ndarray | None = None
    grid: object | None = None                             # the content grid, for the drawing budget

    def __post_init__(self) -> None:
        self._lock = threading.RLock()
        self._steady_cache = None                            # (version, size, image)
        self.draw_errors: list[str] = []

    # --- changes ---------------------------------------------------------------------------
    def _bump(self) -> int:
        self.version += 1
        return self.version

    def _check_budget(self, entries) -> None:
        if self.grid is None:
            return
        W, H = self.grid.size_px
        cost = sum(footprint_px(p, self.grid) for p in entries) / float(W * H)
        if cost > DRAW_BUDGET_AREAS:
            raise RequestError(f"the scene would cover the correction area {cost:.1f} times over (limit "
                               f"{DRAW_BUDGET_AREAS:g}): use fewer or smaller symbols", status=409)

    def _check_images(self, entries) -> None:
        n = sum(1 for p in entries if p.kind == "image")
        if n > LIMITS["image_symbols"]:
            raise RequestError(f"at most {LIMITS['image_symbols']} image symbols in a scene", status=409)

    def put(self, sid: str, spec: dict, owner: str, now: float) -> int:
        p = prepare(spec, self.T_plane_robot)
        with self._lock:
            if sid not in self.symbols and len(self.symbols) >= LIMITS["symbols"]:
                raise RequestError(f"the scene holds {LIMITS['symbols']} symbols already (the limit)", status=409)
            self._check_images([e.prepared for k, e in self.symbols.items() if k != sid] + [p])
            self._check_budget([e.prepared for k, e in self.symbols.items() if k != sid] + [p])
            self.symbols[sid] = Entry(p, owner, now + p.ttl_s if p.ttl_s is not None else None)
            return self._bump()

    def replace(self, specs: dict, owner: str, now: float) -> int:
        """Replace every symbol at once; nothing changes unless all are valid."""
        prepared = {}
        for sid, spec in specs.items():
            try:
                prepared[sid] = prepare(spec, self.T_plane_robot)
            except RequestError as exc:
                raise RequestError(f"symbols.{sid}: {exc}", status=exc.status) from None
        self._check_budget(list(prepared.values()))
        self._check_images(list(prepared.values()))
        with self._lock:
            self.symbols = {sid: Entry(p, owner, now + p.ttl_s if p.ttl_s is not None else None)
                            for sid, p in prepared.items()}
            return self._bump()

    def put_many(self, specs: dict, owner: str, now: float, prefix: str = "") -> int:
        """Add or replace these symbols (all checked first) and keep every other one as
        it is; with ``prefix``, symbols whose id starts with it and are not in ``specs``
        are removed (the registration marks)."""
        prepared = {sid: prepare(spec, self.T_plane_robot) for sid, spec in specs.items()}
        with self._lock:
            kept = {sid: e for sid, e in self.symbols.items()
                    if sid not in prepared and not (prefix and sid.startswith(prefix))}
            if len(kept) + len(prepared) > LIMITS["symbols"]:
                raise RequestError(f"the scene would hold more than {LIMITS['symbols']} symbols", status=409)
            self._check_budget([e.prepared for e in kept.values()] + list(prepared.values()))
            kept.update({sid: Entry(p, owner, now + p.ttl_s if p.ttl_s is not None else None)
                         for sid, p in prepared.items()})
            self.symbols = kept
            return self._bump()

    def remove_prefix(self, prefix: str) -> int:
        with self._lock:
            gone = [sid for sid in self.symbols if sid.startswith(prefix)]
            for sid in gone:
                del self.symbols[sid]
            return self._bump() if gone else self.version

    def invalidate(self) -> None:
        """Draw everything again on the next render (the base content changed)."""
        self._steady_cache = None

    def delete(self, sid: str) -> int:
        with self._lock:
            if sid not in self.symbols:
                raise RequestError(f"no symbol {sid!r}", status=404)
            del self.symbols[sid]
            return self._bump()

    def clear(self) -> tuple[int, int]:
        with self._lock:
            n = len(self.symbols)
            self.symbols = {}
            self.image = None
            return self._bump(), n

    def set_image(self, image: np.ndarray | None, fit: str = "contain") -> int:
        with self._lock:
            self.image = ImageContent(image, fit) if image is not None else None
            return self._bump()

    def heartbeat(self, owner: str, now: float, timeout_s: float | None = None) -> None:
        with self._lock:
            if timeout_s is not None:
                if timeout_s <= 0:
                    self.heartbeats.pop(owner, None)
                    return
                if owner not in self.heartbeats and len(self.heartbeats) >= LIMITS["heartbeat_clients"]:
                    raise RequestError(f"at most {LIMITS['heartbeat_clients']} clients with a heartbeat", status=409)
                self.heartbeats[owner] = [float(timeout_s), now]
            elif owner in self.heartbeats:
                self.heartbeats[owner][1] = now

    def tick(self, now: float) -> list[dict]:
        """Expire symbols past their TTL and clients past their heartbeat; the events."""
        events = []
        with self._lock:
            gone = [sid for sid, e in self.symbols.items() if e.expires_at is not None and now >= e.expires_at]
            for sid in gone:
                events.append({"type": "symbol_expired", "id": sid, "owner": self.symbols[sid].owner,
                               "reason": "ttl"})
                del self.symbols[sid]
            for owner, (timeout, seen) in list(self.heartbeats.items()):
                if now - seen > timeout:
                    del self.heartbeats[owner]
                    ids = [sid for sid, e in self.symbols.items() if e.owner == owner]
                    for sid in ids:
                        del self.symbols[sid]
                    events.append({"type": "client_lost", "client": owner, "removed": ids,
                                   "reason": f"no heartbeat for {timeout:g} s"})
            if gone or any(e["type"] == "client_lost" and e["removed"] for e in events):
                self._bump()
        return events

    # --- reading -------------------------------------------------------------------------------
    def specs(self) -> dict:
        with self._lock:
            return {sid: e.prepared.spec for sid, e in self.symbols.items()}

    def get(self, sid: str) -> dict:
        with self._lock:
            if sid not in self.symbols:
                raise RequestError(f"no symbol {sid!r}", status=404)
            return self.symbols[sid].prepared.spec

    def __len__(self) -> int:
        return len(self.symbols)

    def blink_key(self, now: float) -> tuple:
        """Which blinking symbols are on at ``now`` (the render changes when this does)."""
        with self._lock:
            return tuple(sid for sid, e in self.symbols.items()
                         if e.prepared.blink_hz > 0 and (now * e.prepared.blink_hz) % 1.0 < 0.5)

    def has_blink(self) -> bool:
        with self._lock:
            return any(e.prepared.blink_hz > 0 for e in self.symbols.values())

    def render(self, grid, now: float, base=None) -> np.ndarray:
        """The content image: ``base`` content (or this scene's image, or black), the
        steady symbols, then the blinking ones that are on at ``now``."""
        with self._lock:
            version = self.version
            entries = list(self.symbols.items())
            image = self.image
        cache = self._steady_cache
        if cache is not None and cache[0] == (version, grid.size_px) and cache[2] is base:
            steady = cache[1]
        else:
            if image is not None:
                steady = image.render(grid)
            elif base is not None:
                steady = np.ascontiguousarray(base.render(grid))
            else:
                w, h = grid.size_px
                steady = np.zeros((h, w, 3), np.uint8)
            for sid, e in entries:
                if e.prepared.blink_hz == 0:
                    self._draw_safe(steady, grid, sid, e)
            self._steady_cache = ((version, grid.size_px), steady, base)
        blinking = [(sid, e) for sid, e in entries if e.prepared.blink_hz > 0
                    and (now * e.prepared.blink_hz) % 1.0 < 0.5]
        if not blinking:
            return steady
        out = steady.copy()
        for sid, e in blinking:
            self._draw_safe(out, grid, sid, e)
        return out

    def _draw_safe(self, img, grid, sid, e) -> None:
        try:
            draw(img, grid, e.prepared)
        except Exception as exc:          # noqa: BLE001 - one bad symbol must not take the scene down
            self.draw_errors.append(f"symbol {sid!r} could not be drawn: {type(exc).__name__}: {exc}")
            del self.draw_errors[:-20]
