"""What the calibration steps' pages share: the page with its progress, cancel and
result (:class:`StepPage`), its layout, image views, and keeping pyqtgraph's
top-level menus and finished workers alive as long as they are needed."""

from __future__ import annotations


import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QTimer, Signal
from PySide6.QtWidgets import QHBoxLayout, QLabel, QProgressBar, QPushButton, QVBoxLayout, QWidget

from app.calibrate.jobs import exclusive_job
from app.live.output import LiveOutput
from app.session import Session
from calibration.errors import CalibrationError
from app.viz import fit_1to1
from ui.controller import DeviceController
from ui.workers import Worker


def adopt_new_toplevels(owner: QWidget, before: dict[int, QWidget]) -> None:
    """pyqtgraph's context menus are parentless top-level widgets held by its Python
    objects: parent the ones made since ``before`` to ``owner`` so they go with it."""
    from PySide6.QtWidgets import QApplication

    for w in QApplication.topLevelWidgets():
        if id(w) not in before and w is not owner and w.parent() is None:
            w.setParent(owner, w.windowFlags())


def toplevel_ids() -> dict[int, QWidget]:
    """The top-level widgets now, by ``id`` of their Python wrappers, holding the wrappers:
    a wrapper made only for the listing would otherwise be freed and its ``id`` reused by
    a new widget's wrapper, which would then pass for an old one (and not be adopted)."""
    from PySide6.QtWidgets import QApplication

    return {id(w): w for w in QApplication.topLevelWidgets()}


_RETIRED: list = []


def retire(worker) -> None:
    """Keep a finished worker alive a little longer: its ``finished`` signal arrives (queued)
    while the pool thread may still be returning from its ``run``; dropping the last
    reference then would delete the runnable under it."""
    _RETIRED.append(worker)
    del _RETIRED[:-16]


def closed_polyline(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.vstack([pts, pts[:1]])
    return p[:, 0], p[:, 1]


# --- the common page ---------------------------------------------------------------------------

def page_layout(page, buttons, body, legend=None) -> None:
    """The layout every calibration page shares: heading, note, a row of buttons,
    progress with cancel, the page's body (stretching), an optional legend, the result."""
    row = QHBoxLayout()
    for w in buttons:
        row.addWidget(w)
    row.addStretch(1)
    prow = QHBoxLayout()
    prow.addWidget(page.progress, 1)
    prow.addWidget(page.cancel_button)
    v = QVBoxLayout(page)
    v.addWidget(page.head)
    v.addWidget(page.note)
    v.addLayout(row)
    v.addLayout(prow)
    if isinstance(body, QWidget):
        v.addWidget(body, 1)
    else:
        v.addLayout(body, 1)
    if legend is not None:
        v.addWidget(legend)
    v.addWidget(page.result_label)


class StepPage(QWidget):
    status_message = Signal(str)
    job_finished = Signal(str)   # the job's name, after its result was shown

    def __init__(self, session: Session, controller: DeviceController, title: str, parent=None) -> None:
        self._toplevels_before = toplevel_ids()
        super().__init__(parent)
        self.session = session
        self.controller = controller
        self.job: Worker | None = None
        self._job_name = ""
        self._out: LiveOutput | None = None
        self.head = QLabel(f"<h2>{title}</h2>")
        self.note = QLabel()
        self.note.setWordWrap(True)
        self.progress = QProgressBar()
        self.progress.setRange(0, 1000)
        self.progress.setVisible(False)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setVisible(False)
        self.cancel_button.clicked.connect(self.cancel)
        self._proj_timer = QTimer(self)
        self._proj_timer.setInterval(10)
        self._proj_timer.timeout.connect(self._pull_projector)
        self.last_error = ""

    def _is_virtual(self) -> bool:
        dev = self.controller.device
        return dev is not None and dev.rig is not None and hasattr(dev.source, "place_board")

    def _busy(self) -> bool:
        return self.job is not None

    def _say(self, text: str) -> None:
        self.note.setText(text)
        self.status_message.emit(text)

    def start_job(self, name: str, func, *args, on_result, uses_devices: bool = True) -> Worker | None:
        if self.job is not None:
            self._say("wait for the running job to finish (or cancel it)")
            return None
        ctl = self.controller
        if uses_devices:
            if ctl.device is None:
                self._say("connect a camera in step 1 first")
                return None
            tee = ctl.output
            if tee.size == (0, 0):
                self._say("no projector: open the projector window on its screen (step 1)")
                return None
            self._out = LiveOutput(tee.size, tee.sink)
            # the job reads the camera itself: the preview's pump stops on the worker (a read in
            # flight, e.g. a virtual rig's first frame, can take seconds); resumed when it ends
            self._paused_pump, ctl.pump = ctl.pump, None
            w = Worker(exclusive_job, self._paused_pump, func, ctl.device.source, self._out, *args)
            self._proj_timer.start()
        else:
            w = Worker(func, *args)
        self._job_name, self._on_result, self._uses_devices = name, on_result, uses_devices
        w.signals.progress.connect(self._progress)
        w.signals.returned.connect(self._returned)
        w.signals.errored.connect(self._errored)
        w.signals.aborted.connect(self._aborted)
        w.signals.finished.connect(self._finished)
        self.job = w
        self.progress.setValue(0)
        self.progress.setVisible(True)
        self.cancel_button.setVisible(True)
        self._enable()
        return w.start()

    def cancel(self) -> None:
        if self.job is not None:
            self.job.cancel()

    def _progress(self, f: float, msg: str) -> None:
        self.progress.setValue(int(1000 * f))
        if msg:
            self.note.setText(msg)

    def _returned(self, value) -> None:
        try:
            self._on_result(value)
        except CalibrationError as exc:
            self._errored(exc)

    def _errored(self, exc) -> None:
        self.last_error = str(exc) if isinstance(exc, (CalibrationError, RuntimeError, ValueError)) else \
            f"{type(exc).__name__}: {exc}"
        self._say(f"{self._job_name} failed: {self.last_error}")

    def _aborted(self) -> None:
        self._say(f"{self._job_name} cancelled")

    def _finished(self) -> None:
        self._pull_projector()
        self._proj_timer.stop()
        if self._uses_devices:
            self._paused_pump = None
            self.controller.resume_preview()
        retire(self.job)
        self.job = None
        self.progress.setVisible(False)
        self.cancel_button.setVisible(False)
        self._enable()
        self.job_finished.emit(self._job_name)

    def _pull_projector(self) -> None:
        img = self._out.take() if self._out is not None else None
        win = self.controller.window
        if img is not None and win.is_open():
            win.show(fit_1to1(img, win.size))

    def _enable(self) -> None:  # per page
        pass

    def dispose(self) -> None:
        if self.job is not None:
            self.job.cancel()
            self.job.done.wait(60)
        self._proj_timer.stop()


def image_view(widget: pg.GraphicsLayoutWidget, row: int, col: int, title: str):
    vb = widget.addViewBox(row=row, col=col, lockAspect=True, invertY=True, enableMouse=False, enableMenu=False)
    item = pg.ImageItem()
    vb.addItem(item)
    return vb, item
