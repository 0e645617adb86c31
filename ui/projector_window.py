"""The projector window: frameless, black, fullscreen on the projector's screen,
pixel-exact.

A W x H frame maps 1:1 onto the screen's device pixels: the image is handed to
the painter with the window's device pixel ratio, so Qt's high-DPI scaling is
undone exactly and no resampling happens (no smoothing either); a frame
smaller than the screen sits at the top-left corner on black, a larger one is
cropped. A one-pixel grid therefore shows as one-pixel lines.

:class:`ProjectorWindow` is the Qt side of the
:class:`~app.devices.base.ProjectorOutput` seam (``size``, ``show(image)``).
It is a QObject that owns the widget (a QWidget has its own ``show()``), so the
seam's ``show(image)`` means "display this frame". With the virtual rig, a
``mirror`` (the rig's projector, or anything with ``show(image)``) receives every
frame too, so the simulated camera sees what the window shows.

Keys: Esc blanks and leaves fullscreen (and, when the projector window shares the
operator's screen, hides it: the screen is given back); B blanks. Both ask, through
``blank_requested``, for every projector to be blanked (the rig's too).
"""

from __future__ import annotations

import sys
import time
from collections import deque

import cv2
import numpy as np
from PySide6.QtCore import QObject, QPoint, Qt, Signal
from PySide6.QtGui import QGuiApplication, QImage, QKeyEvent, QPainter, QScreen
from PySide6.QtWidgets import QWidget

from app.devices.base import check_projector_frame


def native_size(screen: QScreen) -> tuple[int, int]:
    """(width, height) of a screen in device pixels."""
    g = screen.geometry()
    dpr = screen.devicePixelRatio()
    return round(g.width() * dpr), round(g.height() * dpr)


def screen_key(screen: QScreen) -> str:
    """How a screen is recognised when it comes back: its name (the connector, e.g.
    HDMI-1), or its geometry where the platform gives no name."""
    g = screen.geometry()
    return screen.name() or f"unnamed {g.width()}x{g.height()}+{g.x()}+{g.y()}"


def frame_to_qimage(image: np.ndarray) -> tuple[QImage, np.ndarray]:
    """``(qimage, pixels)``: a QImage over ``pixels``, its own copy of ``image``
    ((H, W) grey or (H, W, 3) BGR uint8) as 32-bit pixels in the raster backing
    store's own format (``Format_RGB32``), so that painting it is a plain copy with
    no conversion. Keep ``pixels`` alive as long as the QImage."""
    img = np.asarray(image)
    h, w = img.shape[:2]
    little = sys.byteorder == "little"   # RGB32 is 0xffRRGGBB: bytes B, G, R, ff on little-endian machines
    if img.ndim == 2:
        pixels = cv2.cvtColor(img, cv2.COLOR_GRAY2BGRA if little else cv2.COLOR_GRAY2RGBA)
    else:
        pixels = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2BGRA if little else cv2.COLOR_BGR2RGBA)
    fmt = QImage.Format.Format_RGB32 if little else QImage.Format.Format_RGBX8888
    return QImage(pixels.data, w, h, pixels.strides[0], fmt), pixels


class _Canvas(QWidget):
    def __init__(self, owner: "ProjectorWindow") -> None:
        super().__init__(None, Qt.WindowType.FramelessWindowHint | Qt.WindowType.Window)
        self._owner = owner
        self.setWindowTitle("Omnisurface projector")
        self.setAttribute(Qt.WidgetAttribute.WA_OpaquePaintEvent, True)
        self.setAttribute(Qt.WidgetAttribute.WA_NoSystemBackground, True)
        self.setStyleSheet("background: black;")
        self.setCursor(Qt.CursorShape.BlankCursor)
        self.setFocusPolicy(Qt.FocusPolicy.StrongFocus)
        self.image: QImage | None = None
        self.pixels: np.ndarray | None = None   # the memory ``image`` shows (BGRA)
        self._unpainted = False                 # a new frame waits for its paint
        self._captured_s: float | None = None   # its capture time (app/live/latency.py)

    def set_frame(self, frame: np.ndarray | None, captured_s: float | None = None) -> None:
        if frame is None:
            self.image = self.pixels = None
        else:
            self.image, self.pixels = frame_to_qimage(frame)
        self._unpainted = True
        self._captured_s = captured_s
        self.update()

    def paintEvent(self, event) -> None:
        t0 = time.perf_counter()
        p = QPainter(self)
        p.setRenderHint(QPainter.RenderHint.SmoothPixmapTransform, False)
        img = self.image
        dpr = self.devicePixelRatioF()
        covered = img is not None and img.width() >= round(self.width() * dpr) and \
            img.height() >= round(self.height() * dpr)
        if not covered:
            p.fillRect(self.rect(), Qt.GlobalColor.black)
        if img is not None:
            # device pixels -> logical units: drawn at the window's own dpr, one image
            # pixel covers exactly one device pixel
            img.setDevicePixelRatio(dpr)
            p.drawImage(QPoint(0, 0), img)
        p.end()
        if self._unpainted:         # (a frame replaced before its paint was never painted)
            self._unpainted = False
            self._owner.paint_ms.append(1000.0 * (time.perf_counter() - t0))
            cb = self._owner.on_painted
            if cb is not None:
                cb(self._captured_s)

    def keyPressEvent(self, event: QKeyEvent) -> None:
        if event.key() == Qt.Key.Key_Escape:
            self._owner.blank()
            self._owner.blank_requested.emit()
            shared = self._owner.shares_screen()
            self._owner.leave_fullscreen()
            if shared:
                self.hide()   # the operator's screen back
        elif event.key() == Qt.Key.Key_B:
            self._owner.blank()
            self._owner.blank_requested.emit()
        else:
            super().keyPressEvent(event)

    def closeEvent(self, event) -> None:
        self._owner._on_closed()
        super().closeEvent(event)


class ProjectorWindow(QObject):
    """Fullscreen output on one screen; a :class:`~app.devices.base.ProjectorOutput`.

    Signals:
        screen_lost(name): the window's screen went away; the window closed.
        screen_back(name): that screen is connected again (call :meth:`put_back`).
        shown(): a new frame is on screen.
        blank_requested(): the operator pressed B or Esc on the window (blank every projector).
    """

    screen_lost = Signal(str)
    screen_back = Signal(str)
    shown = Signal()
    blank_requested = Signal()

    def __init__(self, size: tuple[int, int] | None = None, mirror=None, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self._fixed_size = tuple(size) if size is not None else None
        self.mirror = mirror
        self.widget = _Canvas(self)
        self.screen_name = ""
        self._screen_key = ""
        self.lost = False
        self._grey = False
        self._disposed = False
        #: called on the GUI thread after each new frame's paint, with its capture time
        #: (``show(..., captured_s=)``; None: not known): the Live page's end-to-end latency
        self.on_painted = None
        #: how long each new frame's paint took (ms), the last 300
        self.paint_ms: deque = deque(maxlen=300)
        app = QGuiApplication.instance()
        app.screenRemoved.connect(self._on_screen_removed)
        app.screenAdded.connect(self._on_screen_added)

    # --- ProjectorOutput --------------------------------------------------------------
    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the frames it takes: fixed at construction, else the
        device-pixel size of its screen."""
        if self._fixed_size is not None:
            return self._fixed_size
        w = self.widget
        if w.isVisible() and w.windowHandle() is not None:
            # what the platform really renders: logical size x the window's own dpr (some
            # platforms, offscreen among them, give windows another dpr than the screen reports)
            dpr = w.windowHandle().devicePixelRatio()
            return round(w.width() * dpr), round(w.height() * dpr)
        scr = self.screen()
        return native_size(scr) if scr is not None else (0, 0)

    def show(self, image: np.ndarray, captured_s: float | None = None) -> None:
        """Display ``image`` ((H, W) grey or (H, W, 3) BGR at :attr:`size`); ``captured_s``:
        its camera frame's capture time (perf_counter s), handed to ``on_painted``."""
        img = check_projector_frame(image, self.size)
        self._grey = img.ndim == 2
        self.widget.set_frame(img, captured_s)   # its own copy: the caller may reuse ``image`` at once
        if self.mirror is not None:
            self.mirror.show(self.frame)
        self.shown.emit()

    def blank(self) -> None:
        w, h = self.size
        if w and h:
            self.show(np.zeros((h, w), np.uint8))
        else:
            self.widget.set_frame(None)

    @property
    def frame(self) -> np.ndarray | None:
        """A copy of the frame last sent (what should be on screen), as sent: (H, W)
        grey or (H, W, 3) BGR."""
        px = self.widget.pixels
        if px is None:
            return None
        if self._grey:
            return px[..., 0].copy()
        bgr = px[..., :3] if sys.byteorder == "little" else px[..., 2::-1]   # BGRA or RGBA memory
        return np.ascontiguousarray(bgr)

    # --- placement --------------------------------------------------------------------
    def screen(self) -> QScreen | None:
        for s in QGuiApplication.screens():
            if self._screen_key and screen_key(s) == self._screen_key:
                return s
        return None

    def open_on(self, screen: QScreen) -> None:
        """Go fullscreen on ``screen``."""
        self.screen_name = screen.name()
        self._screen_key = screen_key(screen)
        self.lost = False
        w = self.widget
        if w.isVisible():
            w.hide()
        w.setScreen(screen)
        w.setGeometry(screen.geometry())
        w.showFullScreen()
        handle = w.windowHandle()
        if handle is not None:
            handle.setScreen(screen)
        w.setGeometry(screen.geometry())
        if QGuiApplication.platformName() != "offscreen":  # offscreen has no stacking order
            w.raise_()
            w.activateWindow()

    def put_back(self) -> bool:
        """Reopen on the remembered screen after it came back; False if it is not there."""
        scr = self.screen()
        if scr is None:
            return False
        self.open_on(scr)
        return True

    def shares_screen(self) -> bool:
        """Another visible window of this app (the operator's) is on the projector
        window's screen."""
        from PySide6.QtWidgets import QApplication

        w = self.widget
        mine = w.screen()
        for other in QApplication.topLevelWidgets():
            if other is w or not other.isVisible() or not other.isWindow():
                continue
            if other.windowType() in (Qt.WindowType.Window, Qt.WindowType.Dialog) and other.screen() is mine:
                return True
        return False

    def leave_fullscreen(self) -> None:
        if self.widget.isFullScreen():
            self.widget.showNormal()

    def close(self) -> None:
        self.widget.close()

    def is_open(self) -> bool:
        return self.widget.isVisible()

    def grab_frame(self) -> np.ndarray:
        """What the window paints, in device pixels, as (H, W, 3) BGR uint8."""
        img = self.widget.grab().toImage().convertToFormat(QImage.Format.Format_BGR888)
        h, w = img.height(), img.width()
        arr = np.frombuffer(img.constBits(), np.uint8, count=img.bytesPerLine() * h).reshape(h, img.bytesPerLine())
        return arr[:, : 3 * w].reshape(h, w, 3).copy()

    # --- screens coming and going -------------------------------------------------------
    def _on_screen_removed(self, screen: QScreen) -> None:
        if self._screen_key and screen_key(screen) == self._screen_key and not self.lost:
            self.lost = True
            self.widget.hide()
            self.screen_lost.emit(self.screen_name)

    def _on_screen_added(self, screen: QScreen) -> None:
        if self.lost and screen_key(screen) == self._screen_key:
            self.screen_back.emit(self.screen_name)

    def _on_closed(self) -> None:
        pass

    def dispose(self) -> None:
        """Close the window and let it go (disconnects the screen signals)."""
        if self._disposed:
            return
        self._disposed = True
        app = QGuiApplication.instance()
        app.screenRemoved.disconnect(self._on_screen_removed)
        app.screenAdded.disconnect(self._on_screen_added)
        self.widget.close()
        self.widget.deleteLater()
