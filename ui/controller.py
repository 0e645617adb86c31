"""The devices the session is connected to: the camera (with its frame pump) and the
projector output (the projector window, and with the virtual rig the rig's own
projector). Views talk to it through signals; it never touches their widgets."""

from __future__ import annotations

import threading

import numpy as np
from PySide6.QtCore import QObject, Signal
from PySide6.QtGui import QGuiApplication

from app.devices.base import check_projector_frame
from app.session import DeviceChoice, Session, StepStatus
from app.viz import grid_pattern
from app.rigs.choice import OpenDevice, open_device
from ui.projector_window import ProjectorWindow
from ui.workers import FramePump, Worker, favour_gui_thread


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


class ProjectorTee:
    """The session's :class:`~app.devices.base.ProjectorOutput`: frames go to the
    projector window (if open) and, with the virtual rig, to the rig's projector.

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

    def __init__(self, window: ProjectorWindow | None, rig=None, sink=None) -> None:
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


class DeviceController(QObject):
    """Connects the session's device choice; runs the frame pump; owns the projector window."""

    connected = Signal(str)        # description
    connect_failed = Signal(str)   # why
    disconnected = Signal(str)     # why
    projector_lost = Signal(str)   # screen name
    projector_back = Signal(str)

    def __init__(self, session: Session, sim_scale: float = 1.0, parent=None) -> None:
        super().__init__(parent)
        self.session = session
        self.sim_scale = sim_scale
        self.device: OpenDevice | None = None
        self.pump: FramePump | None = None
        self.window = ProjectorWindow(parent=self)
        self.window.screen_lost.connect(self.projector_lost)
        self.window.screen_back.connect(self.projector_back)
        self.output = ProjectorTee(self.window)
        self._worker: Worker | None = None
        #: made on the pump's thread from each frame set (the Devices preview's images)
        self.preview_prepare = None

    # --- camera -----------------------------------------------------------------------
    def connect_device(self, choice: DeviceChoice | None = None) -> Worker:
        """Open the device on a worker thread (a full-resolution virtual rig takes seconds)."""
        choice = choice or self.session.device
        self.disconnect_device()
        self.session.set_step("devices", StepStatus("active", f"connecting {choice.describe()} ..."))
        w = Worker(open_device, choice, self.sim_scale)
        w.signals.returned.connect(self._opened)
        w.signals.errored.connect(self._open_failed)
        self._worker = w
        return w.start()

    def _opened(self, dev: OpenDevice) -> None:
        if dev.choice != self.session.device:  # the operator chose another device meanwhile
            dev.close()
            return
        self.device = dev
        self.output = ProjectorTee(self.window, dev.rig, dev.projector_sink)
        self._start_pump()
        what = dev.choice.describe()
        self.session.set_step("devices", StepStatus("ok", f"{what} connected"))
        self.connected.emit(what)

    def _open_failed(self, exc: Exception) -> None:
        msg = f"cannot open {self.session.device.describe()}: {exc}"
        self.session.set_step("devices", StepStatus("failed", msg))
        self.connect_failed.emit(msg)

    def _pump_failed(self, why: str) -> None:
        self.session.set_step("devices", StepStatus("failed", why))
        self.disconnected.emit(why)

    def disconnect_device(self) -> None:
        if self.pump is not None:
            self.pump.stop()
            self.pump = None
        if self.device is not None:
            self.device.close()
            self.device = None
        self.output = ProjectorTee(self.window)

    def pause_preview(self) -> None:
        """Stop reading the camera (another reader, e.g. the live pipeline, takes over)."""
        if self.pump is not None:
            self.pump.stop()
            self.pump = None

    def resume_preview(self) -> None:
        if self.pump is None and self.device is not None:
            self._start_pump()

    def _start_pump(self) -> None:
        dev = self.device
        in_process_rig = dev.rig is not None and dev.projector_sink is None
        self.pump = FramePump(dev.source, before_read=self.output.apply_pending if in_process_rig else None,
                              prepare=self.preview_prepare)
        self.pump.failed.connect(self._pump_failed)
        self.pump.start()
        favour_gui_thread()   # the pump's thread yields the CPU to the GUI thread

    def wait_idle(self, timeout_s: float = 30.0) -> bool:
        """Wait for a pending connect worker (tests and shutdown)."""
        return self._worker is None or self._worker.done.wait(timeout_s)

    # --- projector ----------------------------------------------------------------------
    def screen_for(self, name: str):
        for s in QGuiApplication.screens():
            if s.name() == name:
                return s
        return None

    def open_projector(self) -> bool:
        scr = self.screen_for(self.session.projector_screen)
        if scr is None:
            return False
        self.window.open_on(scr)
        return True

    def show_test_pattern(self) -> tuple[int, int]:
        """A grid on the projector (window and rig); returns the frame size used."""
        size = self.output.size
        if size == (0, 0):
            raise RuntimeError("no projector: choose a projector screen or connect the virtual rig")
        self.output.show(grid_test_pattern(size))
        return size

    def blank_projector(self) -> None:
        w, h = self.output.size
        if w and h:
            self.output.show(np.zeros((h, w), np.uint8))

    def shutdown(self) -> None:
        self.wait_idle(30.0)
        self.disconnect_device()
        self.window.dispose()

