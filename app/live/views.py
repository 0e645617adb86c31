"""The Live page's three views, made ready off the GUI thread.

:class:`ViewFeeder` runs on its own thread beside the pipeline: for each new
projector frame (at most ``max_fps`` a second) it shrinks the projector frame
and the camera's colour frame to their views' widths and turns them RGB, and
paints the refined depth in false colour over the fixed range (the colour bar's
map, :func:`app.viz.depth_rgb`). The GUI thread then only hands the finished
uint8 RGB images to its image items, which show them as they are (no levels, no
lookup table: pyqtgraph's fastest path). Every image it makes is new, never
written again, so the GUI may hold it as long as it likes.

The projector frame on view comes with its tag (the warp map that made it), so a
click in the view is mapped through the map of the frame the operator sees. Where the
safety masking cut someone out of that frame (``mask_of(tag)``: the mask and its cell
size), the view shows the cut cells tinted red (:func:`tint_mask`): on black content the
cut alone would not show.

No Qt here.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np

from app.viz import depth_rgb

#: largest widths the views are shown at (bigger frames are shrunk first)
PROJECTOR_VIEW_MAX_W = 960
CAMERA_VIEW_MAX_W = 640
DEPTH_VIEW_MAX_W = 424


def shrink(img: np.ndarray, max_w: int, interpolation: int, rgb: bool) -> np.ndarray:
    """A new image: ``img`` shrunk by the smallest integer factor that makes it at
    most ``max_w`` wide, BGR turned RGB when ``rgb`` (a grey or float image is only
    shrunk)."""
    h, w = img.shape[:2]
    f = -(-w // max_w)
    out = cv2.resize(img, (w // f, h // f), interpolation=interpolation) if f > 1 else img
    if rgb and out.ndim == 3:
        return cv2.cvtColor(out, cv2.COLOR_BGR2RGB)
    return out.copy() if out is img else out


#: the tint of masked cells in the projector view (RGB) and its weight
MASK_RGB = (255, 0, 0)
MASK_ALPHA = 0.5


def tint_mask(view_rgb: np.ndarray, mask: np.ndarray, cell: int, frame_size: tuple[int, int]) -> np.ndarray:
    """``view_rgb`` (the projector frame of ``frame_size`` (w, h) shrunk) with the cells of
    ``mask`` (a grid of ``cell`` x ``cell`` frame pixels, True = cut) tinted red, in place."""
    h, w = view_rgb.shape[:2]
    W, H = frame_size
    gh, gw = mask.shape
    # the grid onto the view's pixels: each view pixel takes the cell its centre falls in
    cols = np.minimum(((np.arange(w) + 0.5) * (W / w) // cell).astype(np.intp), gw - 1)
    rows = np.minimum(((np.arange(h) + 0.5) * (H / h) // cell).astype(np.intp), gh - 1)
    m = mask[rows[:, None], cols[None, :]]
    if m.any():
        red = np.asarray(MASK_RGB, np.float32)
        view_rgb[m] = np.round(MASK_ALPHA * red + (1.0 - MASK_ALPHA) * view_rgb[m]).astype(np.uint8)
    return view_rgb


def depth_view(depth_mm: np.ndarray, max_w: int, depth_range_mm: tuple[float, float], lut: np.ndarray) -> np.ndarray:
    """A depth map shrunk to at most ``max_w`` wide (nearest: no depth mixed into a
    neighbour's) in false colour (:func:`app.viz.depth_rgb`)."""
    return depth_rgb(shrink(depth_mm, max_w, cv2.INTER_NEAREST, rgb=False), *depth_range_mm, lut)


@dataclass
class Views:
    """What the views should show now; a field is None where nothing changed.
    Sizes are the full frames' (width, height), whatever the shrink."""

    frame: np.ndarray | None = None
    frame_size: tuple[int, int] | None = None
    tag: object = None
    camera: np.ndarray | None = None
    camera_size: tuple[int, int] | None = None
    depth: np.ndarray | None = None
    depth_size: tuple[int, int] | None = None

    def merged(self, newer: "Views") -> "Views":
        """This, with whatever ``newer`` has replacing it."""
        out = Views(**vars(self))
        for k, v in vars(newer).items():
            if v is not None:
                setattr(out, k, v)
        return out


class ViewFeeder:
    """Prepares :class:`Views` from ``output`` (a :class:`app.live.output.LiveOutput`:
    ``peek`` and ``fresh``) and ``pipeline`` (``last_frameset``, ``surface_mm``; None:
    the projector frame only).

    Args:
        widths: the views' largest widths (projector frame, camera, depth).
        depth_range_mm, lut: the depth colours (``lut`` (256, 3) uint8 RGB).
        max_fps: at most this many preparations a second.
    """

    def __init__(self, output, pipeline, widths: tuple[int, int, int], depth_range_mm: tuple[float, float],
                 lut: np.ndarray, max_fps: float = 30.0, mask_of=None) -> None:
        self.output, self.pipeline = output, pipeline
        self.mask_of = mask_of
        self.widths = widths
        self.depth_range_mm = depth_range_mm
        self.lut = np.asarray(lut, np.uint8)
        self.period_s = 1.0 / max_fps
        self._lock = threading.Lock()        # one preparation at a time (thread or flush)
        self._out_lock = threading.Lock()
        self._pending: Views | None = None
        self._seq_done = 0
        self._fs_done = None
        self._surface_done = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        #: why the last preparation failed ("" if none has)
        self.last_error = ""

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="live-views", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def _run(self) -> None:
        fresh = self.output.fresh
        while not self._stop.is_set():
            if not fresh.wait(0.1):
                continue
            fresh.clear()
            t0 = time.perf_counter()
            try:
                self.prepare()
            except Exception as exc:  # that frame is not shown; the next one may be fine
                self.last_error = f"views: {type(exc).__name__}: {exc}"
            rest = self.period_s - (time.perf_counter() - t0)
            if rest > 0:
                self._stop.wait(rest)

    def prepare(self) -> bool:
        """One preparation from the newest data, on the caller's thread (the feeder's,
        or the GUI's to flush the last frames after the pipeline stopped). True if
        something was new."""
        with self._lock:
            v = Views()
            seq, img, tag = self.output.peek()
            if img is not None and seq != self._seq_done:
                self._seq_done = seq
                v.frame = shrink(img, self.widths[0], cv2.INTER_AREA, rgb=True)
                v.frame_size, v.tag = img.shape[1::-1], tag
                masked = self.mask_of(tag) if self.mask_of is not None and tag is not None else None
                if masked is not None and masked[0] is not None:   # (shrink made v.frame: it is new)
                    tint_mask(v.frame, masked[0], masked[1], v.frame_size)
            p = self.pipeline
            fs = p.last_frameset if p is not None else None
            if fs is not None and fs is not self._fs_done:
                self._fs_done = fs
                v.camera = shrink(fs.color, self.widths[1], cv2.INTER_AREA, rgb=True)
                v.camera_size = fs.color.shape[1::-1]
            surf = p.surface_mm if p is not None else None
            if surf is not None and surf is not self._surface_done:
                self._surface_done = surf
                v.depth = depth_view(surf, self.widths[2], self.depth_range_mm, self.lut)
                v.depth_size = surf.shape[1::-1]
            if v.frame is None and v.camera is None and v.depth is None:
                return False
            with self._out_lock:
                self._pending = v if self._pending is None else self._pending.merged(v)
            return True

    def take(self) -> Views | None:
        """What changed since the last take (None if nothing)."""
        with self._out_lock:
            v, self._pending = self._pending, None
        return v
