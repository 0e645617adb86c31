"""Step 5, Live (first cut): runs :class:`app.live.LivePipeline` on the connected camera
with the session's calibration (it must hold a projection area) and a metric grid,
shows the pre-warped projector frame and the pipeline's fps, latency and stage
times, and can blank the projector or freeze the surface.

The pipeline runs on its own threads. Its ``show`` lands in :class:`LiveOutput`,
which hands the frame to the virtual rig's projector at once (thread-safe) and
keeps it for the GUI thread, whose timer puts it on the projector window; no widget
is touched from the pipeline's threads.

Not in this cut (the issue's second half): content picker, viewing model choice,
Verify with the accuracy scatter, the live depth and camera views.
"""

from __future__ import annotations

import threading

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QTimer, Signal
from PySide6.QtWidgets import (QCheckBox, QComboBox, QHBoxLayout, QLabel, QPushButton, QVBoxLayout, QWidget)

from app.session import Event, Session, StepStatus
from ui.controller import DeviceController, fit_1to1


class LiveOutput:
    """The pipeline's :class:`~app.devices.base.ProjectorOutput` (called from its worker thread)."""

    def __init__(self, size: tuple[int, int], sink=None) -> None:
        self.size = tuple(size)
        self.sink = sink
        self._lock = threading.Lock()
        self._latest: np.ndarray | None = None
        self._seq = 0
        self._taken = 0

    def show(self, image: np.ndarray) -> None:
        img = np.asarray(image)
        w, h = self.size
        if img.dtype != np.uint8 or img.shape[:2] != (h, w):
            raise ValueError(f"projector frame must be uint8 ({h}, {w}[, 3]), got {img.dtype} {img.shape}")
        if self.sink is not None:
            self.sink(img)
        with self._lock:
            self._latest = img
            self._seq += 1

    def take(self) -> np.ndarray | None:
        with self._lock:
            if self._seq == self._taken:
                return None
            self._taken = self._seq
            return self._latest


class LivePage(QWidget):
    status_message = Signal(str)
    verify_finished = Signal()

    def __init__(self, session: Session, controller: DeviceController, parent=None) -> None:
        from ui.calibration_pages import adopt_new_toplevels, toplevel_ids

        before = toplevel_ids()
        super().__init__(parent)
        self.session = session
        self.controller = controller
        self.pipeline = None
        self.output: LiveOutput | None = None
        self.head = QLabel("<h2>Live</h2>")
        self.note = QLabel()
        self.note.setWordWrap(True)
        self.start_button = QPushButton("Start live projection")
        self.stop_button = QPushButton("Stop")
        self.blank_button = QPushButton("Blank projector")
        self.freeze = QCheckBox("Freeze surface")
        self.method = QComboBox()
        self.method.addItems(["geometric", "paper"])
        self.verify_button = QPushButton("Verify")
        self.verify_button.setToolTip("accuracy: project dots, find where they land (virtual rig: its ground truth), "
                                      "RMSE / mean / max in mm")
        self.verify_label = QLabel()
        self.verify_label.setWordWrap(True)
        self.verify_plot = pg.GraphicsLayoutWidget()
        self.verify_plot.setBackground("k")
        self.verify_item = self.verify_plot.addPlot(title="Verify, plane frame (mm): o target, x landed")
        self.verify_item.setAspectLocked(True)
        self.verify_plot.setFixedWidth(380)
        self.verify_result = None
        self._verify_worker = None
        self.stats = QLabel("not running")
        self.stats.setWordWrap(True)
        self.view = pg.GraphicsLayoutWidget()
        self.view.setBackground("k")
        self.vb = self.view.addViewBox(lockAspect=True, invertY=True, enableMouse=False, enableMenu=False)
        self.frame_item = pg.ImageItem()
        self.vb.addItem(self.frame_item)
        row = QHBoxLayout()
        for w in (self.start_button, self.stop_button, self.blank_button, QLabel("Method"), self.method, self.freeze,
                  self.verify_button):
            row.addWidget(w)
        row.addStretch(1)
        v = QVBoxLayout(self)
        v.addWidget(self.head)
        v.addWidget(self.note)
        v.addLayout(row)
        v.addWidget(QLabel("Pre-warped projector frame:"))
        views = QHBoxLayout()
        views.addWidget(self.view, 1)
        views.addWidget(self.verify_plot)
        v.addLayout(views, 1)
        v.addWidget(self.stats)
        v.addWidget(self.verify_label)
        self.start_button.clicked.connect(self.start)
        self.stop_button.clicked.connect(self.stop)
        self.blank_button.clicked.connect(self.blank)
        self.freeze.toggled.connect(self._freeze)
        self.verify_button.clicked.connect(self.verify)
        self.timer = QTimer(self)
        self.timer.setInterval(15)
        self.timer.timeout.connect(self._pull)
        self._unsubscribe = session.subscribe(self._model_changed)
        self.frames_shown = 0
        self._update()
        # after the plots joined the layout: Qt deletes children in order, the menus last
        adopt_new_toplevels(self, before)

    def _model_changed(self, ev: Event) -> None:
        if ev.field in ("calibration", "steps"):
            self._update()

    def why_not(self) -> str:
        """Why live cannot start now ("" when it can)."""
        if self.controller.device is None:
            return "connect a camera in step 1 first"
        cal = self.session.calibration
        if cal is None:
            return "no calibration: open one (File > Open calibration)"
        if cal.projection_area is None:
            return "the calibration has no projection area yet (step 4)"
        if self.controller.output.size == (0, 0):
            return "no projector: open the projector window on its screen (step 1)"
        return ""

    def _update(self) -> None:
        why = self.why_not()
        running = self.pipeline is not None
        self.start_button.setEnabled(not why and not running)
        self.verify_button.setEnabled(not why and self._verify_worker is None)
        self.stop_button.setEnabled(running)
        self.note.setText(why or ("running" if running else "ready: a 50 mm grid over the correction area"))

    def start(self) -> bool:
        why = self.why_not()
        if why:
            self.note.setText(why)
            return False
        from app.content import GridContent
        from app.live import LivePipeline

        tee = self.controller.output
        self.output = LiveOutput(tee.size, tee.sink)
        self.controller.pause_preview()  # the pipeline reads the camera now
        try:
            self.pipeline = LivePipeline(self.controller.device.source, self.output, self.session.calibration,
                                         GridContent(spacing_mm=50.0), method=self.method.currentText(),
                                         freeze_surface=self.freeze.isChecked())
        except (ValueError, RuntimeError) as exc:
            self.controller.resume_preview()
            self.note.setText(f"cannot start live: {exc}")
            return False
        self.pipeline.start()
        self.timer.start()
        self.session.set_step("live", StepStatus("active", "live projection running"))
        self._update()
        return True

    def stop(self) -> None:
        if self.pipeline is None:
            return
        self.timer.stop()
        self.pipeline.stop()
        self.pipeline = None
        self.controller.resume_preview()
        self.session.set_step("live", StepStatus("todo", "stopped"))
        self._update()

    def blank(self) -> None:
        self.stop()
        self.controller.blank_projector()

    def _freeze(self, on: bool) -> None:
        if self.pipeline is not None:
            self.pipeline.freeze_surface = bool(on)

    def _pull(self) -> None:
        img = self.output.take() if self.output is not None else None
        if img is None:
            return
        win = self.controller.window
        if win.is_open():
            win.show(fit_1to1(img, win.size))
        self.frame_item.setImage(img[..., ::-1] if img.ndim == 3 else img, autoLevels=False, levels=(0, 255))
        self.frames_shown += 1
        s = self.pipeline.stats() if self.pipeline is not None else None
        if s is not None and self.frames_shown % 5 == 1:
            fps = f"{s['fps']:.1f}" if s["fps"] else "-"
            lat = f"{s['latency_ms']:.0f}" if s["latency_ms"] is not None else "-"
            st = ", ".join(f"{k[:-3]} {v:.1f}" for k, v in s["stages_ms"].items() if v is not None)
            self.stats.setText(f"{fps} fps, latency {lat} ms, {s['frames']} frames ({s['dropped']} dropped); "
                               f"stages (ms): {st}" + (f"; {s['last_error']}" if s["last_error"] else ""))

    # --- Verify ---------------------------------------------------------------------------
    def verify(self):
        """Run :func:`app.evaluate.evaluate` with the session's calibration on a worker. On the
        virtual rig the dots' landing points come from its ground truth (a rig of the same
        surface and configuration); on real hardware this is not built yet (says so)."""
        why = self.why_not()
        if why:
            self.verify_label.setText(f"Verify: {why}")
            return None
        rig = self.controller.device.rig
        if rig is None:
            self.verify_label.setText("Verify on real hardware (detecting projected dots in the colour frame) is not "
                                      "built yet; it runs on the virtual rig")
            return None
        from app.evaluate import evaluate
        from ui.workers import Worker

        w = Worker(evaluate, self.session.calibration, rig.surface, method=self.method.currentText(), points=20,
                   seed=0, config=rig.config)
        w.signals.returned.connect(self._verified)
        w.signals.errored.connect(self._verify_failed)
        w.signals.finished.connect(self._verify_done)
        self._verify_worker = w
        self.verify_label.setText("Verify: running (dots on the virtual rig, landing points from its ground truth) ...")
        self._update()
        return w.start()

    def _verified(self, res) -> None:
        self.verify_result = res
        s = res.summary
        if s["rmse_mm"] is None:
            self.verify_label.setText(f"Verify: none of the {s['n_requested']} dots was found")
            return
        self.verify_label.setText(
            f"Verify ({s['method']}, {s['n']} of {s['n_requested']} dots, {s['surface']}): RMSE {s['rmse_mm']:.2f} mm, "
            f"mean {s['mean_mm']:.2f} mm, max {s['max_mm']:.2f} mm ({s['error_pct']:.2f} % of the area's diagonal)")
        p = self.verify_item
        p.clear()
        W, H = res.size_mm
        p.plot([0, W, W, 0, 0], [0, 0, H, H, 0], pen=pg.mkPen("#808080"))
        t, l = res.targets_mm, res.landed_mm
        ok = np.all(np.isfinite(l), axis=1)
        p.plot(t[:, 0], t[:, 1], pen=None, symbol="o", symbolBrush=None, symbolPen="#40c0ff", symbolSize=8)
        p.plot(l[ok, 0], l[ok, 1], pen=None, symbol="x", symbolBrush="#ff6040", symbolPen="#ff6040", symbolSize=8)
        p.autoRange()

    def _verify_failed(self, exc) -> None:
        self.verify_label.setText(f"Verify failed: {exc}")

    def _verify_done(self) -> None:
        from ui.calibration_pages import retire

        retire(self._verify_worker)
        self._verify_worker = None
        self._update()
        self.verify_finished.emit()

    def dispose(self) -> None:
        if self._verify_worker is not None:
            self._verify_worker.done.wait(120)
        self.stop()
        self._unsubscribe()
