"""Where projector frames go: :class:`ProjectorTee`, the session's output outside Live
(test pattern, blank, the calibration steps), and :class:`LiveOutput`, the live pipeline's: a
:class:`~app.live.seams.BlankableOutput` (a :class:`~app.devices.base.ProjectorOutput`
that can go black) that keeps the newest frame for the projector window and the
views, and hands every frame to a sink (the virtual rig's projector, or the headless
service's projector: :func:`app.api.service.gated_output`); :class:`HeadlessProjector`,
the headless service's projector where there is no screen, and :class:`PreviewFileSink`,
which keeps its newest frame in a PNG file."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from app.devices.base import check_projector_frame
from app.viz import fit_1to1


class LiveOutput:
    """The pipeline's :class:`~app.devices.base.ProjectorOutput` (called from its worker thread).

    The pipeline renders every frame into the same buffer, so ``show`` copies the
    frame into one of a few buffers of its own: the frame handed out by
    :meth:`take` (and by :meth:`peek`) stays as it was until the next take
    (peek), however many frames come meanwhile (no torn frame on the projector).

    ``tag`` (optional, called on the caller's thread with each frame) returns what
    belongs with the frame (the warp map that made it); :meth:`peek` gives both.

    ``stamp`` (optional, called like ``tag``) returns the frame's capture time
    (:mod:`app.live.latency`; the pipeline's ``shown_captured_s``): :meth:`take` leaves the
    taken frame's in ``taken_captured_s``, for whoever paints it to measure the latency to
    its paint. ``on_frame`` (optional, called on the caller's thread after each frame is
    kept) wakes a reader (the GUI: a queued signal) instead of its polling.

    ``sink`` (optional, ``sink(image)`` on the caller's thread) gets every frame as it
    goes out (black while blank). ``keep=False``: nothing is kept (no copy; ``take``
    and ``peek`` give nothing), the output only gates frames on to ``sink``."""

    def __init__(self, size: tuple[int, int], sink=None, tag=None, keep: bool = True) -> None:
        self.size = tuple(size)
        self.sink = sink
        self.tag = tag
        self.stamp = None
        self.on_frame = None
        self._latest_stamp = None
        #: the capture time of the frame :meth:`take` handed out last (None: unknown)
        self.taken_captured_s: float | None = None
        self.keep = bool(keep)
        self._lock = threading.Lock()
        self._latest: np.ndarray | None = None
        self._latest_tag = None
        self._given: np.ndarray | None = None    # the frame take handed out last
        self._peeked: np.ndarray | None = None   # the frame peek handed out last
        self._pool: list[np.ndarray] = []
        self._seq = 0
        self._taken = 0
        #: set on every new frame (a reader may wait on it and clear it)
        self.fresh = threading.Event()
        #: True: every frame goes out black (the robot API's blank; the operator's Blank stops Live)
        self.blank = False
        self._black = None
        self._show_lock = threading.Lock()

    def _buffer(self, img: np.ndarray) -> np.ndarray:
        """A buffer of ``img``'s shape that nobody holds (under ``_lock``)."""
        busy = (self._latest, self._given, self._peeked)
        self._pool = [b for b in self._pool if b.shape == img.shape or any(b is x for x in busy)]
        for b in self._pool:
            if b.shape == img.shape and not any(b is x for x in busy):
                return b
        b = np.empty_like(img)
        self._pool.append(b)
        return b

    def show(self, image: np.ndarray) -> None:
        img = check_projector_frame(image, self.size)
        with self._show_lock:         # set_blank's black frame is never followed by an older one
            if self.blank:
                if self._black is None or self._black.shape != img.shape:
                    self._black = np.zeros_like(img)
                img = self._black     # never written again: no copy needed
            elif self.keep:
                with self._lock:
                    buf = self._buffer(img)
                np.copyto(buf, img)
                img = buf
            if self.sink is not None:
                self.sink(img)
            if not self.keep:
                return
            tag = self.tag() if self.tag is not None else None
            stamp = self.stamp() if self.stamp is not None and img is not self._black else None
            with self._lock:
                self._latest = img
                self._latest_tag = tag
                self._latest_stamp = stamp
                self._seq += 1
            self.fresh.set()
            wake = self.on_frame
            if wake is not None:
                wake()

    def set_blank(self, on: bool) -> None:
        """Blank (or not) from now on; blanking shows black at once (a frozen output too)."""
        with self._show_lock:
            self.blank = bool(on)
        if on:
            w, h = self.size
            self.show(np.zeros((h, w, 3), np.uint8))

    def take(self) -> np.ndarray | None:
        """The newest frame if one arrived since the last take, else None. The frame is
        not written again until the next take."""
        with self._lock:
            if self._seq == self._taken:
                return None
            self._taken = self._seq
            self._given = self._latest
            self.taken_captured_s = self._latest_stamp
            return self._latest

    def peek(self):
        """(seq, frame, tag) of the newest frame, taken or not ((0, None, None) before
        the first): for a second reader (the Live page's views) beside :meth:`take`.
        The frame is not written again until the next peek."""
        with self._lock:
            self._peeked = self._latest
            return self._seq, self._latest, self._latest_tag


class ProjectorTee:
    """The session's :class:`~app.devices.base.ProjectorOutput`: frames go to the
    projector window (``window``: ``size``, ``is_open()``, ``show(frame)``; the GUI's
    :class:`~ui.projector_window.ProjectorWindow`, if open) and, with the virtual rig,
    to the rig's projector.

    ``size`` is the projector's resolution: the rig's with the virtual rig, else the
    window's. The window shows a frame of another size 1:1 at its top-left.
    The rig's projector is fed through ``sink`` (the rig process takes the frame
    with its next read) or, for a rig in this process, on the frame pump's thread
    (the rig is not shared between threads) via :meth:`apply_pending`.

    Its own job, beside :class:`app.live.output.LiveOutput` (which Live shows to, and
    which feeds the same ``sink``): the one output of the session's devices outside
    Live (test pattern, blank, the calibration steps), fanned out to both projectors,
    with the projector's size.
    """

    def __init__(self, window=None, rig=None, sink=None) -> None:
        self.window = window
        self.rig = rig
        self.sink = sink
        self._pending: np.ndarray | None = None
        self._lock = threading.Lock()

    @property
    def size(self) -> tuple[int, int]:
        if self.rig is not None:
            return tuple(self.rig.projector.size)
        if self.window is not None and self.window.size != (0, 0):
            return self.window.size
        return (0, 0)

    def show(self, image: np.ndarray) -> None:
        img = check_projector_frame(image, self.size)
        if self.window is not None and self.window.is_open():
            self.window.show(fit_1to1(img, self.window.size))
        if self.sink is not None:
            self.sink(img)
        elif self.rig is not None:
            with self._lock:
                self._pending = img.copy()

    def apply_pending(self) -> None:
        with self._lock:
            img, self._pending = self._pending, None
        if img is not None:
            self.rig.projector.show(img)


class HeadlessProjector:
    """A :class:`~app.devices.base.ProjectorOutput` with no screen, for the headless
    service with a real camera or a recording (and, teed, with the virtual rig): every
    frame is checked against ``size`` and handed to each of ``sinks`` (``sink(image)``,
    on the caller's thread); with none it goes nowhere. ``frames`` counts them."""

    def __init__(self, size: tuple[int, int], sinks=()) -> None:
        self.size = tuple(size)
        self.sinks = list(sinks)
        self.frames = 0

    def show(self, image: np.ndarray) -> None:
        img = check_projector_frame(image, self.size)
        self.frames += 1
        for sink in self.sinks:
            sink(img)


class PreviewFileSink:
    """A projector sink that keeps the newest frame in a PNG file, for looking at what a
    headless projector shows: at most every ``every_s`` seconds the frame is copied and
    written atomically (:func:`app.io.atomic_write_png`) on a thread of its own, so the
    caller (the live pipeline's worker) never waits for the encoding. :meth:`close`
    writes the last frame (call it after the frames stopped) and ends the thread.

    ``written`` counts the files written; ``error`` is the last write's failure (None)."""

    def __init__(self, path, every_s: float = 1.0) -> None:
        if not every_s > 0:
            raise ValueError(f"the preview interval must be positive, got {every_s:g} s")
        self.path = Path(path)
        self.every_s = float(every_s)
        self.written = 0
        self.error: str | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._pending: np.ndarray | None = None
        self._last: np.ndarray | None = None
        self._next_t = 0.0
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="projector-preview", daemon=True)
        self._thread.start()

    def __call__(self, image: np.ndarray) -> None:
        now = time.monotonic()
        with self._lock:
            self._last = image
            if now >= self._next_t:
                self._pending = np.array(image, copy=True)
                self._next_t = now + self.every_s
                self._wake.set()

    def write_now(self, image: np.ndarray) -> None:
        """Write ``image`` at once on the caller's thread (``OSError`` if it cannot)."""
        from app.io import atomic_write_png

        atomic_write_png(self.path, image)
        self.written += 1

    def _run(self) -> None:
        while True:
            self._wake.wait()
            with self._lock:
                self._wake.clear()
                img, self._pending = self._pending, None
                stop = self._stop
            if img is not None:
                try:
                    self.write_now(img)
                except OSError as exc:
                    self.error = str(exc)
            if stop:
                return

    def close(self, timeout_s: float = 10.0) -> None:
        with self._lock:
            if self._last is not None:
                self._pending = np.array(self._last, copy=True)
            self._stop = True
            self._wake.set()
        self._thread.join(timeout_s)
