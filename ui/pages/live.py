"""Step 5, Live: runs :class:`app.live.pipeline.LivePipeline` on the connected camera with the
session's calibration (it must hold a projection area), and shows three live views:
the pre-warped projector frame, the refined depth (``pipeline.surface_mm``, a colour
map over the fixed range :data:`DEPTH_RANGE_MM` with a colour bar) and the camera's
colour frame (on the virtual rig the camera sees what the projector shows on the
simulated surface), with the pipeline's fps, latency and stage times.

Content (the picker): a metric grid (50 mm), symbols, an image file, or a grid of
calibration dots. Every content change, the picker's or anyone else's (a robot API
composed on top), goes through :meth:`LivePage.set_content`, which hands it to the
pipeline. In symbols mode a click in the projector-frame view places the chosen
symbol (kind, size, rotation, colour) at the clicked point; see
:meth:`LivePage.plane_at_view_point` for how the click becomes plane millimetres.

The symbol canvas (:class:`SymbolCanvas`) shows the content as it should land, in the
plane frame (mm): the correction area's outline, a mm ruler on both axes, the selected
symbol's outline and, in red, every symbol the area's edge clips (named, with how far
past which edge, beside the Undo / Redo / Delete buttons). There a click selects a
symbol or places the chosen one, a drag moves it, the wheel or R / Shift+R turns it,
the arrows nudge it, Delete deletes it, Ctrl+Z undoes, Ctrl+Shift+Z or Ctrl+Y redoes;
the symbol widgets change the selected symbol. The editing itself is Qt-free
(:class:`app.content.editor.SymbolEditor`, its undo stack a plain list of states). The
content (what is shown, the placed symbols, the image file) is kept in the session file
(:meth:`LivePage.use_session_file`; the main window's is ``omnisurface-session.json``
beside its settings file) and shown again at the next start.

Viewing model: orthographic (default) or perspective from an eye position in the
plane frame (mm); a change reaches the running pipeline's warper at its next frame
(:meth:`app.live.pipeline.LivePipeline.set_view`). Verify measures the accuracy: on the
virtual rig with its ground truth (:func:`app.accuracy.evaluate.evaluate`), on real hardware,
or on the rig when asked, with the camera (:func:`app.accuracy.verify_camera.verify_with_camera`).

Threads: the pipeline's work runs in a child process
(:class:`app.live.process.ProcessPipeline`; the camera stays in this process, its
reader sends the depth frames), so its threads never hold this process's GIL
while the GUI thread paints (``pipeline_in_child = False``: on threads of this
process, :class:`app.live.pipeline.LivePipeline`). Either way its ``show`` lands in
:class:`LiveOutput`, which hands the frame to the virtual rig's projector at once
(thread-safe) and keeps a copy, with the warp map that made it. Each new frame wakes
the GUI thread (a queued signal), which puts the newest frame on the projector window. The three views are made
ready on a thread of their own (:class:`app.live.views.ViewFeeder`: shrunk, RGB,
the depth in false colour, at most :data:`VIEWS_MAX_FPS` a second), so the GUI
thread only hands finished images to its three image items (one per view, shown
as they are). No widget is touched from any other thread. The camera frame is
the pipeline's own ``last_frameset`` (no second reader on the camera).
"""

from __future__ import annotations

import functools
import time

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QPointF, QRectF, Qt, QTimer, Signal
from PySide6.QtWidgets import (QCheckBox, QComboBox, QDoubleSpinBox, QFileDialog, QHBoxLayout, QLabel, QLineEdit,
                               QMessageBox, QPushButton, QVBoxLayout, QWidget)

from app.content.dots import DotsGrid, dots_lattice
from app.content.editor import (CONTENT_MODES, SymbolEditor, clip_report, clip_warnings, content_state_from_json,
                                content_state_json, symbol_label, symbol_outline_mm)
from app.live.output import LiveOutput
from app.live.seams import Pipeline, RefinerSpec
from app.live.views import CAMERA_VIEW_MAX_W, DEPTH_VIEW_MAX_W, PROJECTOR_VIEW_MAX_W
from app.session import Event, Session, StepStatus
from app.viz import DEPTH_RANGE_MM, depth_lut, fit_1to1
from ui.controller import DeviceController
from ui.pages.common import adopt_new_toplevels, retire, toplevel_ids
from ui.workers import Worker, favour_gui_thread

#: the content picker's choices (in the combo's order)
CONTENT_CHOICES = {"grid": "metric grid (50 mm)", "symbols": "symbols", "image": "image file ...",
                   "dots": "calibration grid (dots)"}
#: symbol colours offered (BGR)
COLOURS = {"white": (255, 255, 255), "red": (0, 0, 255), "green": (0, 255, 0), "blue": (255, 0, 0),
           "yellow": (0, 255, 255), "cyan": (255, 255, 0)}
#: the views are updated at most this often (the projector window gets every frame): their
#: CPU is the child pipeline's on 2 cores (10 instead of 30: more frames painted at 90 fps in
#: alternating runs, docs/gui-responsiveness.md)
VIEWS_MAX_FPS = 10.0
#: while no projector frame comes, the figures and the fault line are read this often (s)
STATS_IDLE_S = 0.2


def dots_scene_of(size_mm):
    """The "calibration grid" content's symbols for an area of ``size_mm``."""
    from app.content import dots_scene

    return dots_scene(dots_lattice(size_mm))


#: how many progress messages each Verify route's core function says (its stages)
VERIFY_STAGES = {"truth": 2, "camera": 4}


class LivePage(QWidget):
    status_message = Signal(str)
    verify_finished = Signal()
    content_changed = Signal(object)
    #: (x_mm, y_mm) of a symbol placed by a click
    symbol_placed = Signal(float, float)
    #: a new projector frame is in the Live output (emitted on the pipeline's thread, queued)
    frame_ready = Signal()

    def __init__(self, session: Session, controller: DeviceController, parent=None) -> None:
        from app.content import GridContent, symbol_names

        before = toplevel_ids()
        super().__init__(parent)
        self.session = session
        self.controller = controller
        self.pipeline: Pipeline | None = None
        #: the depth refinement Live runs with (:class:`app.live.seams.RefinerSpec`: kind, mode,
        #: parameters): each start builds a fresh refiner from it, and the pipeline refines
        #: with it in either mode (in the child process too)
        self.refiner_spec = RefinerSpec.default()
        #: the pipeline's work in a child process (:class:`app.live.process.ProcessPipeline`:
        #: its threads never hold the GUI process's GIL); False: on threads of this process
        self.pipeline_in_child = True
        self.output: LiveOutput | None = None
        #: set by :class:`app.api.bridge.ApiBridge`: content changes go through it (the robot's
        #: symbols are drawn over the operator's content), and each new LiveOutput is shown to it
        self.content_router = None
        self.live_output_created = None
        self.content = GridContent(spacing_mm=50.0)
        #: the operator's placed symbols, the selection, undo/redo (:class:`app.content.editor.SymbolEditor`)
        self.editor = SymbolEditor()
        self._dragging = False
        self._image_path = ""
        #: Live's content is kept in this session file (None: not kept); see :meth:`use_session_file`
        self.session_file = None
        self.head = QLabel("<h2>Live</h2>")
        self.note = QLabel()
        self.note.setWordWrap(True)
        # --- run ---
        self.start_button = QPushButton("Start live projection")
        self.stop_button = QPushButton("Stop")
        self.blank_button = QPushButton("Blank projector")
        self.freeze = QCheckBox("Freeze surface")
        self.method = QComboBox()
        self.method.addItems(["geometric", "paper"])
        self.verify_button = QPushButton("Verify")
        self.verify_button.setToolTip("accuracy: project dots, find where they land (virtual rig: its ground truth; "
                                      "real hardware: the colour camera), RMSE / mean / max in mm")
        self.predict_button = QPushButton("Predicted error")
        self.predict_button.setToolTip("the predicted 1-sigma landing error (mm) over the correction area, from the "
                                       "calibration's own uncertainty, the D435's depth noise and the incidence "
                                       "angle (docs/uncertainty.md)")
        self._predict_worker = None
        self.verify_camera = QCheckBox("with the camera")
        self.verify_camera.setToolTip("on the virtual rig: measure with its camera, as on real hardware "
                                      "(real hardware always does)")
        # --- content ---
        self.content_combo = QComboBox()
        for key, label in CONTENT_CHOICES.items():
            self.content_combo.addItem(label, key)
        self.symbol_kind = QComboBox()
        self.symbol_kind.addItems(symbol_names())
        self.symbol_size = QDoubleSpinBox()
        self.symbol_size.setRange(2.0, 2000.0)
        self.symbol_size.setValue(50.0)
        self.symbol_size.setSuffix(" mm")
        self.symbol_rotation = QDoubleSpinBox()
        self.symbol_rotation.setRange(-360.0, 360.0)
        self.symbol_rotation.setSuffix(" deg")
        self.symbol_colour = QComboBox()
        for name, bgr in COLOURS.items():
            self.symbol_colour.addItem(name, bgr)
        self.symbol_text = QLineEdit("A")
        self.symbol_text.setPlaceholderText("text")
        self.symbol_text.setMaximumWidth(90)
        self.clear_button = QPushButton("Clear symbols")
        self.symbol_size.setKeyboardTracking(False)
        self.symbol_rotation.setKeyboardTracking(False)
        self.undo_button = QPushButton("Undo")
        self.undo_button.setToolTip("undo the last symbol edit (Ctrl+Z in the canvas)")
        self.redo_button = QPushButton("Redo")
        self.redo_button.setToolTip("redo (Ctrl+Shift+Z or Ctrl+Y in the canvas)")
        self.delete_button = QPushButton("Delete symbol")
        self.delete_button.setToolTip("delete the selected symbol (Delete in the canvas)")
        #: the symbols the correction area's edge clips: which, and by how much
        self.clip_label = QLabel()
        self.clip_label.setWordWrap(True)
        self.clip_label.setStyleSheet("color: #d06000")
        self.canvas = SymbolCanvas(self)
        self.canvas.setMinimumWidth(240)
        self.canvas.setToolTip("the content on the plane (mm). Symbols: click to place or select, drag to move, "
                               "wheel or R / Shift+R to rotate, arrows to nudge, Delete, Ctrl+Z, Ctrl+Shift+Z")
        # --- viewing model ---
        self.view_combo = QComboBox()
        self.view_combo.addItem("orthographic", "orthographic")
        self.view_combo.addItem("perspective (eye)", "perspective")
        self.eye = []
        for name, value in (("x", 200.0), ("y", 125.0), ("z", 1000.0)):
            sb = QDoubleSpinBox()
            sb.setRange(1.0 if name == "z" else -10000.0, 10000.0)
            sb.setDecimals(0)
            sb.setValue(value)
            sb.setPrefix(f"{name} ")
            sb.setSuffix(" mm")
            sb.setKeyboardTracking(False)
            self.eye.append(sb)
        # --- figures ---
        self.verify_label = QLabel()
        self.verify_label.setWordWrap(True)
        self.verify_plot = pg.GraphicsLayoutWidget()
        self.verify_plot.setBackground("k")
        self.verify_item = self.verify_plot.addPlot(title="Verify (mm): o target, x landed")
        self.verify_item.setAspectLocked(True)
        self.verify_plot.setMinimumWidth(240)
        self.verify_result = None
        self._verify_worker = None
        self._verify_resume_live = False
        self._verify_route = ""
        self.stats = QLabel("not running")
        self.stats.setWordWrap(True)
        # safety masking (app/live/safety.py, docs/safety.md): its state, and the policy
        # (off only after a warning the operator confirms)
        self.safety_label = QLabel("safety: not running")
        self.safety_combo = QComboBox()
        self.safety_combo.addItems(["mask", "dim", "blank", "off"])
        self.safety_combo.setToolTip("people in the projector's light: mask them out (default), dim the rest too, "
                                     "blank everything while anyone is there, or off (no masking: asks first)")
        self.safety_combo.activated.connect(lambda i: self.choose_safety_policy(self.safety_combo.itemText(i)))
        self.safety_policy = "mask"
        self.safety_stale_s = 0.1       # the fail-closed limit (--safety-stale-ms)
        #: tests: a callable () -> bool answering the "turn masking off?" warning instead of the dialog
        self.confirm_safety_off = None
        # --- views: projector frame (click to place), camera and depth ---
        self.view = pg.GraphicsLayoutWidget()
        self.view.setBackground("k")
        self.vb = self.view.addViewBox(lockAspect=True, invertY=True, enableMouse=False, enableMenu=False)
        self.frame_item = pg.ImageItem()
        self.vb.addItem(self.frame_item)
        self.views = pg.GraphicsLayoutWidget()
        self.views.setBackground("k")
        self.camera_vb = self.views.addViewBox(row=0, col=0, lockAspect=True, invertY=True, enableMouse=False,
                                               enableMenu=False)
        self.camera_item = pg.ImageItem()
        self.camera_vb.addItem(self.camera_item)
        self.depth_vb = self.views.addViewBox(row=1, col=0, lockAspect=True, invertY=True, enableMouse=False,
                                              enableMenu=False)
        self.depth_item = pg.ImageItem()
        self.depth_vb.addItem(self.depth_item)
        cmap = pg.ColorMap(np.linspace(0.0, 1.0, 256), depth_lut())   # the one depth colouring (app.viz)
        # a legend only: the depth view's colours are painted off the GUI thread with the same map
        self.depth_bar = pg.ColorBarItem(values=DEPTH_RANGE_MM, colorMap=cmap, interactive=False,
                                         label="refined depth (mm)")
        self.views.addItem(self.depth_bar, row=1, col=1)
        #: the depth view's colour table: the bar's map in 256 steps over DEPTH_RANGE_MM
        self.depth_lut = cmap.getLookupTable(0.0, 1.0, 256, alpha=False, mode="byte")
        self.feeder = None            # app.live.views.ViewFeeder while frames come
        self._view_sizes: dict = {}   # image item -> the full frame's (w, h) its rect is set for
        self._click_map = None        # (coarse, us, vs, grid) of the frame on view
        #: projector frames handed to the projector window; updates of the views
        self.frames_shown = 0
        self._stats_at = 0.0          # monotonic: the figures were read last
        self._rate_ref = None         # (t, frames, dropped, blanks, judged) at the start of the window
        self.behind = ""              # "not keeping up with the camera: ..." (empty while it keeps up)
        self.views_shown = 0

        run = QHBoxLayout()
        for w in (self.start_button, self.stop_button, self.blank_button, QLabel("Method"), self.method, self.freeze,
                  self.verify_button, self.verify_camera, self.predict_button):
            run.addWidget(w)
        for w in (QLabel("Safety"), self.safety_combo, self.safety_label):
            run.addWidget(w)
        run.addStretch(1)
        content = QHBoxLayout()
        for w in (QLabel("Content"), self.content_combo, QLabel("symbol"), self.symbol_kind, self.symbol_size,
                  self.symbol_rotation, self.symbol_colour, self.symbol_text, self.clear_button):
            content.addWidget(w)
        content.addStretch(1)
        edit = QHBoxLayout()
        for w in (self.undo_button, self.redo_button, self.delete_button):
            edit.addWidget(w)
        edit.addWidget(self.clip_label, 1)
        viewing = QHBoxLayout()
        viewing.addWidget(QLabel("Viewing model"))
        viewing.addWidget(self.view_combo)
        for sb in self.eye:
            viewing.addWidget(sb)
        viewing.addStretch(1)
        v = QVBoxLayout(self)
        v.addWidget(self.head)
        v.addWidget(self.note)
        v.addLayout(run)
        v.addLayout(content)
        v.addLayout(edit)
        v.addLayout(viewing)
        v.addWidget(QLabel("Content on the plane (mm; symbols: click, drag, Delete, Ctrl+Z) | pre-warped projector "
                           "frame (symbols: click to place) | camera | refined depth:"))
        views = QHBoxLayout()
        views.addWidget(self.canvas, 3)
        views.addWidget(self.view, 3)
        right = QVBoxLayout()
        right.addWidget(self.views, 3)
        right.addWidget(self.verify_plot, 2)
        views.addLayout(right, 2)
        v.addLayout(views, 1)
        v.addWidget(self.stats)
        v.addWidget(self.verify_label)

        self.start_button.clicked.connect(self.start)
        self.stop_button.clicked.connect(self.stop)
        self.blank_button.clicked.connect(self.blank)
        self.freeze.toggled.connect(self._freeze)
        self.method.currentTextChanged.connect(lambda _: self._update())
        self.verify_button.clicked.connect(lambda: self.verify())  # not verify(checked)
        self.predict_button.clicked.connect(lambda: self.predict_error())
        self.content_combo.activated.connect(self._content_chosen)
        self.clear_button.clicked.connect(self.clear_symbols)
        self.undo_button.clicked.connect(self.undo)
        self.redo_button.clicked.connect(self.redo)
        self.delete_button.clicked.connect(self.delete_selected)
        self.symbol_size.valueChanged.connect(lambda _: self._props_changed("size"))
        self.symbol_rotation.valueChanged.connect(lambda _: self._props_changed("rotation"))
        self.symbol_colour.activated.connect(lambda _: self._props_changed("colour"))
        self.symbol_text.editingFinished.connect(lambda: self._props_changed("text"))
        self.view_combo.currentIndexChanged.connect(lambda _: self._view_changed())
        for sb in self.eye:
            sb.valueChanged.connect(lambda _: self._view_changed())
        self.view.scene().sigMouseClicked.connect(self._clicked)
        # each new frame wakes the GUI (frame_ready, queued from the pipeline's thread, at most
        # one waiting); the timer is for the figures and views while no frame comes
        self._wake_pending = False
        #: False: no wake-ups, the timer polls every 15 ms (the version before; bench --gui --poll)
        self.wake_on_frame = True
        self.frame_ready.connect(self.pull_frames, Qt.ConnectionType.QueuedConnection)
        self.timer = QTimer(self)        # (its interval is set at each start)
        self.timer.timeout.connect(self.pull_frames)
        self._unsubscribe = session.subscribe(self._model_changed)
        self._content_mode = "grid"
        self._update()
        self.refresh_canvas()
        # after the plots joined the layout: Qt deletes children in order, the menus last
        adopt_new_toplevels(self, before)

    def _model_changed(self, ev: Event) -> None:
        if ev.field == "calibration":
            self._centre_eye()
            self.refresh_canvas()
        if ev.field in ("calibration", "steps"):
            self._update()

    @property
    def verifying(self) -> bool:
        """A Verify run is in progress."""
        return self._verify_worker is not None

    def area_size(self):
        """(width, height) of the calibration's correction area in mm, or None without one."""
        cal = self.session.calibration
        if cal is None or cal.projection_area is None:
            return None
        return tuple(float(x) for x in cal.projection_area["size_mm"])

    def _centre_eye(self) -> None:
        """The eye's default: above the middle of the correction area, 1 m out."""
        size = self.area_size()
        if size is None:
            return
        for sb, value in zip(self.eye, (size[0] / 2, size[1] / 2, 1000.0)):
            sb.blockSignals(True)
            sb.setValue(value)
            sb.blockSignals(False)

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
        busy = self._verify_worker is not None
        self.start_button.setEnabled(not why and not running and not busy)
        self.verify_button.setEnabled(not why and not busy)
        cal = self.session.calibration
        self.predict_button.setEnabled(cal is not None and getattr(cal, "projection_area", None) is not None
                                       and getattr(cal, "projector", None) is not None
                                       and self._predict_worker is None)
        self.stop_button.setEnabled(running)
        symbols = self._content_mode == "symbols"
        for w in (self.symbol_kind, self.symbol_size, self.symbol_rotation, self.symbol_colour, self.symbol_text,
                  self.clear_button):
            w.setEnabled(symbols)
        self.undo_button.setEnabled(symbols and self.editor.can_undo)
        self.redo_button.setEnabled(symbols and self.editor.can_redo)
        self.delete_button.setEnabled(symbols and self.editor.selected is not None)
        paper = self.method.currentText() == "paper"
        self.view_combo.setEnabled(not paper)
        if paper and self.view_combo.currentIndex() != 0:
            self.view_combo.setCurrentIndex(0)
        for sb in self.eye:
            sb.setEnabled(not paper and self.view_combo.currentData() == "perspective")
        dev = self.controller.device
        self.verify_camera.setVisible(dev is not None and dev.rig is not None)
        if running:
            self.note.setText("running")
        else:
            self.note.setText(why or f"ready: {CONTENT_CHOICES[self._content_mode]} over the correction area")

    # --- running ------------------------------------------------------------------------------
    def start(self) -> bool:
        why = self.why_not()
        if why:
            self.note.setText(why)
            return False
        if self._verify_worker is not None:
            self.note.setText("wait for Verify to finish")
            return False
        from app.live.pipeline import LivePipeline
        from app.live.process import ProcessPipeline
        from app.live.safety import SafetyConfig

        tee = self.controller.output
        self.output = LiveOutput(tee.size, tee.sink)
        if self.live_output_created is not None:
            self.live_output_created(self.output)
        self.controller.pause_preview()  # the pipeline reads the camera now
        kind, extra = (ProcessPipeline, {"surface_max_w": DEPTH_VIEW_MAX_W}) if self.pipeline_in_child else (
            LivePipeline, {})
        try:
            pipe = kind(self.controller.device.source, self.output, self.session.calibration, self.content,
                        refiner=self.refiner_spec.build(), method=self.method.currentText(), view=self.view_model(),
                        freeze_surface=self.freeze.isChecked(),
                        safety=SafetyConfig(policy=self.safety_policy, blank_after_s=self.safety_stale_s),
                        **extra)
            warper, grid = pipe.warper, pipe.grid
            # the map that made each frame travels with it (read on the show thread, inside show)
            self.output.tag = lambda: (pipe.shown_coarse, warper.us, warper.vs, grid, pipe.shown_mask)
            # and its camera frame's capture time, to the projector window's paint (app/live/latency.py)
            self.output.stamp = lambda: pipe.shown_captured_s
            self.output.on_frame = self._wake if self.wake_on_frame else None
            win = self.controller.window
            if win.is_open():
                pipe.e2e.at = "paint"
                win.on_painted = pipe.e2e.record
            pipe.start()   # (the pipeline's process: RuntimeError, with nothing left behind, if it cannot)
        except (ValueError, RuntimeError) as exc:
            self.controller.resume_preview()
            self.note.setText(f"cannot start live: {exc}")
            return False
        self.pipeline = pipe
        self._start_feeder(self.pipeline)
        favour_gui_thread()   # the pipeline's and the views' threads yield the CPU to the GUI thread
        if self.content_router is not None:
            self.content_router(self.content)          # the robot API draws its symbols over it
        self.timer.setInterval(40 if self.wake_on_frame else 15)
        self.timer.start()
        self.session.set_step("live", StepStatus("active", "live projection running"))
        self._update()
        return True

    def _wake(self) -> None:
        """On the pipeline's thread: a frame came; the GUI pulls it (one wake-up waits at most)."""
        if not self._wake_pending:
            self._wake_pending = True
            self.frame_ready.emit()

    def stop(self) -> None:
        if self.pipeline is None:
            return
        self.timer.stop()
        if self.output is not None:
            self.output.on_frame = None
        self.controller.window.on_painted = None
        self.pipeline.stop()
        self.pipeline = None
        self._stop_feeder()
        self.controller.resume_preview()
        self.stats.setText("not running (stopped)")   # a running figure no longer true
        self._rate_ref, self.behind = None, ""
        self.show_safety(None)
        self.stats.setStyleSheet("")
        self.session.set_step("live", StepStatus("todo", "stopped"))
        self._update()

    def blank(self) -> None:
        self.stop()
        self.controller.blank_projector()

    def _freeze(self, on: bool) -> None:
        if self.pipeline is not None:
            self.pipeline.freeze_surface = bool(on)

    def _start_feeder(self, pipeline) -> None:
        from app.live.safety import SafetyConfig
        from app.live.views import ViewFeeder

        self._stop_feeder()
        cell = SafetyConfig().cell     # (the page's configurations keep the default grid)
        self.feeder = ViewFeeder(self.output, pipeline, (PROJECTOR_VIEW_MAX_W, CAMERA_VIEW_MAX_W, DEPTH_VIEW_MAX_W),
                                 DEPTH_RANGE_MM, self.depth_lut, max_fps=VIEWS_MAX_FPS,
                                 mask_of=lambda tag: (tag[4], cell) if len(tag) > 4 else None)
        self.feeder.start()

    def _stop_feeder(self) -> None:
        if self.feeder is not None:
            self.feeder.stop()
            self.feeder.prepare()   # the last frames stay on view
            self._show_views()
            self.feeder = None

    def pull_frames(self) -> None:
        """The GUI timer: the newest projector frame to the projector window; the views
        (prepared by the feeder's thread) to their image items, when they changed."""
        self._wake_pending = False
        img = self.output.take() if self.output is not None else None
        if img is not None:
            win = self.controller.window
            if win.is_open():
                win.show(fit_1to1(img, win.size), captured_s=self.output.taken_captured_s)
            self.frames_shown += 1
        self._show_views()
        p = self.pipeline
        # the figures every 5th frame; and, while no frame comes (the camera or the
        # pipeline's process gone, a stall, a fault), five times a second, so that the
        # operator reads why
        now = time.monotonic()
        if p is not None and (img is not None and self.frames_shown % 5 == 1
                              or img is None and now - self._stats_at >= STATS_IDLE_S):
            self._stats_at = now
            s = p.stats()
            fps = f"{s['fps']:.1f}" if s["fps"] else "-"
            lat = f"{s['latency_ms']:.0f}" if s["latency_ms"] is not None else "-"
            st = ", ".join(f"{k[:-3]} {v:.1f}" for k, v in s["stages_ms"].items() if v is not None)
            e = s.get("end_to_end") or {}
            e2e = ""
            if e.get("median_ms") is not None:
                where = "projector window" if e["at"] == "paint" else "projector"
                e2e = (f" (camera to {where}: median {e['median_ms']:.0f} ms, 95th percentile "
                       f"{e['p95_ms']:.0f} ms, {e['shown_fps'] or 0:.1f} fps)")
            fault = s.get("fault")
            err = (f"FAULT: {fault['message']}" if fault else s["last_error"]) or \
                (self.feeder.last_error if self.feeder is not None else "")
            behind = self.keeping_up(s, now)
            self.stats.setText(f"{fps} fps, latency {lat} ms{e2e}, {s['frames']} frames shown ({s['dropped']} stale "
                               f"camera frames skipped); stages (ms): {st}" + (f"; {behind}" if behind else "")
                               + (f"; {err}" if err else ""))
            self.stats.setStyleSheet("color: #c00000; font-weight: bold" if fault or not s["connected"] else
                                     "color: #b05000; font-weight: bold" if behind else "")
            self.show_safety(s.get("safety"))

    def keeping_up(self, s: dict, now: float, window_s: float = 2.0) -> str:
        """Whether the pipeline keeps up with the camera, from its figures ``s`` over the last
        ``window_s`` or more (the first such window of a pipeline, its warm-up while the child
        builds its warp, is not judged): "" if it showed at least 90 % of the camera's frames, else what
        share it showed and how many went out black for being too late (the fail-closed
        rule). It never queues frames: a frame not shown in time is skipped."""
        blanks = int((s.get("safety") or {}).get("blanks") or 0)
        cur = (now, int(s.get("frames") or 0), int(s.get("dropped") or 0), blanks, True)
        ref = self._rate_ref
        if ref is None or cur[1] < ref[1] or cur[2] < ref[2]:     # (a new pipeline: its first
            self._rate_ref = cur[:4] + (False,)                   # window is its warm-up, not judged)
            return self.behind
        if now - ref[0] < window_s:
            return self.behind
        shown, skipped, black = cur[1] - ref[1], cur[2] - ref[2], max(0, cur[3] - ref[3])
        self._rate_ref = cur
        if not ref[4]:
            return self.behind
        total = shown + skipped
        if total > 0 and shown < 0.9 * total:
            self.behind = (f"not keeping up with the camera: {100.0 * shown / total:.0f} % of its frames shown "
                           f"in the last {now - ref[0]:.0f} s" + (f", {black} black for being too late" if black else "")
                           + " (stale frames are skipped, never queued)")
        else:
            self.behind = ""
        return self.behind

    def show_safety(self, st) -> None:
        """The safety state line: ``masked``, ``blanked: no depth for N ms`` (red), ok; and
        a red warning while masking is off."""
        if not st:
            self.safety_label.setText("safety: not running")
            self.safety_label.setStyleSheet("")
            return
        state = st["state"]
        if state == "blanked":
            text = (f"blanked: no depth for {st['blank_ms']:.0f} ms" if st.get("blank_ms")
                    else f"blanked: {st.get('why') or 'no depth yet'}")
        elif state == "masked":
            text = f"masked ({st['masked_pct']:.1f} % of the projector)"
        else:
            text = "ok: no one in the light"
        if st.get("policy") == "off":
            text = "MASKING OFF: people are not masked; " + text
        self.safety_label.setText(text)
        self.safety_label.setStyleSheet("color: #c00000; font-weight: bold"
                                        if state in ("blanked", "masked") or st.get("policy") == "off" else "")

    def choose_safety_policy(self, policy: str) -> bool:
        """The operator's safety policy (mask, dim, blank, off), for the running pipeline and the
        next start. ``off`` asks first, with a warning; False (the policy unchanged) if declined."""
        if policy == "off" and policy != self.safety_policy:
            ask = self.confirm_safety_off
            ok = ask() if ask is not None else QMessageBox.warning(
                self, "Turn safety masking off?",
                "With masking off the projector shines on people in its light (hands, faces, eyes).\n"
                "The projector still goes black when the depth stops. Turn masking off?",
                QMessageBox.Yes | QMessageBox.No, QMessageBox.No) == QMessageBox.Yes
            if not ok:
                self.safety_combo.setCurrentText(self.safety_policy)
                return False
        self.safety_policy = policy
        self.safety_combo.setCurrentText(policy)
        p = self.pipeline
        if p is not None:
            p.safety.set_policy(policy)
            self.show_safety(p.safety.state())
        return True

    def _show_views(self) -> None:
        v = self.feeder.take() if self.feeder is not None else None
        if v is None:
            return
        if v.frame is not None:
            self._click_map = v.tag
        for image, size, item, vb in ((v.frame, v.frame_size, self.frame_item, self.vb),
                                      (v.camera, v.camera_size, self.camera_item, self.camera_vb),
                                      (v.depth, v.depth_size, self.depth_item, self.depth_vb)):
            if image is None:
                continue
            # uint8 RGB as it is: no levels, no lookup table (pyqtgraph's fastest path)
            item.setImage(image, autoLevels=False, levels=None)
            if self._view_sizes.get(item) != size:  # item coordinates: the full frame's pixels, whatever the shrink
                item.setRect(QRectF(0, 0, *size))
                vb.autoRange(padding=0)
                self._view_sizes[item] = size
        self.views_shown += 1

    # --- content ---------------------------------------------------------------------------
    def set_content(self, content) -> None:
        """Show ``content`` (anything with ``render(grid)``, :mod:`app.content`) from now on:
        the one door for content changes (the picker, clicks, an API on top). Hands it to
        the running pipeline; the picker follows (a :class:`~app.content.SymbolScene` that
        is not the dots grid becomes the symbols clicks add to). Call it on the GUI
        thread (it updates the picker); from another thread, through a queued signal."""
        from app.content import GridContent, ImageContent, SymbolScene

        if not callable(getattr(content, "render", None)):
            raise TypeError(f"content must have a render(grid) method, got {type(content).__name__}")
        if isinstance(content, GridContent):
            mode = "grid"
        elif isinstance(content, ImageContent):
            mode = "image"
        elif isinstance(content, DotsGrid):
            mode = "dots"
        elif isinstance(content, SymbolScene):
            mode = "symbols"
            self.editor.replace(content.symbols)
        else:
            mode = self._content_mode
        self.content = content
        self._content_mode = mode
        self.content_combo.setCurrentIndex(self.content_combo.findData(mode))
        if self.content_router is not None:
            self.content_router(content)
        elif self.pipeline is not None:
            self.pipeline.set_content(content)
        self._update()
        self.refresh_canvas()
        if not self._dragging:
            self.save_content()
        self.content_changed.emit(content)

    def ask_image_path(self) -> str:
        """The image file to project ("" = cancelled); a seam tests replace."""
        path, _ = QFileDialog.getOpenFileName(self, "Project an image", "",
                                              "Images (*.png *.jpg *.jpeg *.bmp *.tif *.tiff)")
        return path

    def _content_chosen(self, index: int) -> None:
        from app.content import GridContent, ImageContent, SymbolScene

        key = self.content_combo.itemData(index)
        if key == "grid":
            self.set_content(GridContent(spacing_mm=50.0))
        elif key == "symbols":
            self.set_content(SymbolScene(list(self.editor.symbols)))
        elif key == "image":
            path = self.ask_image_path()
            try:
                content = ImageContent.from_file(path) if path else None
            except ValueError as exc:
                self.note.setText(str(exc))
                content = None
            if content is None:
                self.content_combo.setCurrentIndex(self.content_combo.findData(self._content_mode))
                return
            self._image_path = path
            self.set_content(content)
        elif key == "dots":
            size = self.area_size()
            if size is None:
                self.note.setText("the dots grid needs a calibration with a projection area")
                self.content_combo.setCurrentIndex(self.content_combo.findData(self._content_mode))
                return
            self.set_content(DotsGrid(dots_scene_of(size).symbols))

    def clear_symbols(self) -> None:
        from app.content import SymbolScene

        self.editor.clear()
        self.set_content(SymbolScene([]))

    def plane_at_view_point(self, scene_pos: QPointF) -> tuple[float, float] | None:
        """The plane position (mm) shown at a point of the projector-frame view, or None.

        The view shows the pre-warped projector frame; its item coordinates are
        projector pixel edges (the item's rect is the projector's size, whatever the
        frame was shrunk to for display), so projector pixel u = X - 0.5 (OpenCV
        centres). That pixel's content coordinate comes from the warp map that made the
        frame on view, interpolated exactly as the warp upsamples it, and becomes plane
        mm through the content grid (:func:`app.live.pipeline.plane_at_projector_px`). This is
        exact, not an approximation through the surface: content drawn at the returned
        position is drawn at the clicked projector pixel (so it lands where the operator
        points on the real surface), under either viewing model. The map is the one
        that made the frame on view (``LivePipeline.shown_coarse``), also when the
        pipeline already works on the next frame."""
        from app.live.pipeline import plane_at_projector_px

        if self._click_map is None or self._click_map[0] is None:
            return None
        coarse, us, vs, grid = self._click_map[:4]
        p = self.vb.mapSceneToView(scene_pos)
        return plane_at_projector_px(coarse, us, vs, grid, p.x() - 0.5, p.y() - 0.5)

    def _clicked(self, ev) -> None:
        if ev.button() != Qt.MouseButton.LeftButton:
            return
        if self._content_mode != "symbols":
            self.note.setText("choose 'symbols' as the content to place symbols by clicking")
            return
        xy = self.plane_at_view_point(ev.scenePos())
        if xy is None:
            self.note.setText("that point shows no content (outside the correction area, or no warp yet)")
            return
        self.place_symbol(xy)

    def place_symbol(self, xy_mm) -> None:
        """Add the chosen symbol (kind, size, rotation, colour) at plane ``xy_mm``."""
        from app.content import Symbol, SymbolScene

        kind = self.symbol_kind.currentText()
        try:
            sym = Symbol(kind, (float(xy_mm[0]), float(xy_mm[1])), float(self.symbol_size.value()),
                         float(self.symbol_rotation.value()), tuple(self.symbol_colour.currentData()),
                         text=self.symbol_text.text() if kind == "text" else "")
        except ValueError as exc:
            self.note.setText(f"cannot place it: {exc}")
            return
        i = self.editor.place(sym)
        self.set_content(SymbolScene(list(self.editor.symbols)))
        size = self.area_size()
        clipped = clip_report(sym, size) if size is not None else {}
        self.note.setText(f"{symbol_label(i, sym)} placed at ({xy_mm[0]:.1f}, {xy_mm[1]:.1f}) mm"
                          + ("; the area's edge clips it (see below)" if clipped else ""))
        self.symbol_placed.emit(float(xy_mm[0]), float(xy_mm[1]))

    # --- editing the placed symbols (the canvas, the buttons, the keys) ----------------------------
    @property
    def symbols(self) -> list:
        """The operator's placed symbols (the editor's current state)."""
        return list(self.editor.symbols)

    def _symbols_edited(self, what: str = "") -> None:
        """The editor changed: show its symbols (the one door, :meth:`set_content`)."""
        from app.content import SymbolScene

        self.set_content(SymbolScene(list(self.editor.symbols)))
        self._selection_to_widgets()
        if what:
            self.note.setText(what)

    def _selection_to_widgets(self) -> None:
        """The selected symbol's size, rotation, colour and text into the symbol widgets."""
        i = self.editor.selected
        if i is None:
            return
        sym = self.editor.symbols[i]
        widgets = (self.symbol_size, self.symbol_rotation, self.symbol_colour, self.symbol_text)
        for w in widgets:
            w.blockSignals(True)
        self.symbol_size.setValue(sym.wh[1] if sym.kind == "text" else sym.wh[0])
        self.symbol_rotation.setValue(float(sym.rotation_deg))
        k = self.symbol_colour.findData(tuple(sym.color))
        if k >= 0:
            self.symbol_colour.setCurrentIndex(k)
        if sym.kind == "text":
            self.symbol_text.setText(sym.text)
        for w in widgets:
            w.blockSignals(False)

    def _props_changed(self, what: str) -> None:
        """A symbol widget changed: with a symbol selected, it changes that symbol (one undo step)."""
        i = self.editor.selected
        if self._content_mode != "symbols" or i is None:
            return
        sym = self.editor.symbols[i]
        if what == "size":
            v = float(self.symbol_size.value())
            changes = {"size_mm": v if np.isscalar(sym.size_mm) or sym.kind == "text" else
                       (v, v * sym.wh[1] / sym.wh[0])}
        elif what == "rotation":
            changes = {"rotation_deg": float(self.symbol_rotation.value())}
        elif what == "colour":
            changes = {"color": tuple(self.symbol_colour.currentData())}
        elif what == "text" and sym.kind == "text" and self.symbol_text.text():
            changes = {"text": self.symbol_text.text()}
        else:
            return
        if self.editor.update(i, **changes):
            self._symbols_edited(f"{symbol_label(i, sym)}: {what} changed")

    def select_symbol(self, index: int | None) -> None:
        self.editor.select(index)
        self._selection_to_widgets()
        self.refresh_canvas()
        self._update()

    def rotate_selected(self, ddeg: float) -> bool:
        if self._content_mode != "symbols" or not self.editor.rotate(ddeg):
            return False
        i = self.editor.selected
        self._symbols_edited(f"{symbol_label(i, self.editor.symbols[i])} turned to "
                             f"{self.editor.symbols[i].rotation_deg:.0f} deg")
        return True

    def move_selected(self, dx_mm: float, dy_mm: float) -> bool:
        if self._content_mode != "symbols" or not self.editor.move(dx_mm, dy_mm):
            return False
        i = self.editor.selected
        x, y = self.editor.symbols[i].position_mm
        self._symbols_edited(f"{symbol_label(i, self.editor.symbols[i])} moved to ({x:.1f}, {y:.1f}) mm")
        return True

    def delete_selected(self) -> bool:
        i = self.editor.selected
        if self._content_mode != "symbols" or i is None:
            return False
        label = symbol_label(i, self.editor.symbols[i])
        self.editor.delete(i)
        self._symbols_edited(f"{label} deleted (Undo brings it back)")
        return True

    def undo(self) -> bool:
        if self._content_mode != "symbols" or not self.editor.undo():
            self.note.setText("nothing to undo")
            return False
        self._symbols_edited(f"undone ({len(self.editor.symbols)} symbols)")
        return True

    def redo(self) -> bool:
        if self._content_mode != "symbols" or not self.editor.redo():
            self.note.setText("nothing to redo")
            return False
        self._symbols_edited(f"redone ({len(self.editor.symbols)} symbols)")
        return True

    def canvas_clicked(self, xy_mm) -> None:
        """A click in the canvas at plane ``xy_mm``: select the symbol there, else place the chosen one."""
        if self._content_mode != "symbols":
            self.note.setText("choose 'symbols' as the content to place and edit symbols")
            return
        i = self.editor.hit(xy_mm)
        if i is not None:
            self.select_symbol(i)
            s = self.editor.symbols[i]
            self.note.setText(f"{symbol_label(i, s)} selected at ({s.position_mm[0]:.1f}, {s.position_mm[1]:.1f}) "
                              f"mm: drag to move, wheel or R to rotate, Delete to delete")
            return
        size = self.area_size()
        if size is None or not (0 <= xy_mm[0] <= size[0] and 0 <= xy_mm[1] <= size[1]):
            self.note.setText("that point is outside the correction area")
            return
        self.place_symbol(xy_mm)

    def canvas_drag_started(self, xy_mm) -> None:
        i = self.editor.hit(xy_mm) if self._content_mode == "symbols" else None
        self._dragging = i is not None
        if i is not None:
            self.editor.begin_move(i)
            self._selection_to_widgets()

    def canvas_dragged(self, start_mm, now_mm) -> None:
        if self._dragging and self.editor.move_preview(now_mm[0] - start_mm[0], now_mm[1] - start_mm[1]):
            self._symbols_edited()

    def canvas_drag_finished(self) -> None:
        if not self._dragging:
            return
        self._dragging = False
        if self.editor.end_move():
            i = self.editor.selected
            x, y = self.editor.symbols[i].position_mm
            self._symbols_edited(f"{symbol_label(i, self.editor.symbols[i])} moved to ({x:.1f}, {y:.1f}) mm")
        else:
            self._symbols_edited()

    def canvas_key(self, key, modifiers) -> bool:
        """A key in the canvas; True when it was one of the editing keys."""
        K, M = Qt.Key, Qt.KeyboardModifier
        ctrl, shift = bool(modifiers & M.ControlModifier), bool(modifiers & M.ShiftModifier)
        if ctrl and (key == K.Key_Y or key == K.Key_Z and shift):
            self.redo()
        elif ctrl and key == K.Key_Z:
            self.undo()
        elif key in (K.Key_Delete, K.Key_Backspace):
            self.delete_selected()
        elif key == K.Key_R:
            self.rotate_selected(-CANVAS_ROTATE_DEG if shift else CANVAS_ROTATE_DEG)
        elif key == K.Key_Escape:
            self.select_symbol(None)
        elif key in (K.Key_Left, K.Key_Right, K.Key_Up, K.Key_Down):
            step = CANVAS_NUDGE_MM * (10 if shift else 1)
            dx = {K.Key_Left: -step, K.Key_Right: step}.get(key, 0.0)
            dy = {K.Key_Down: -step, K.Key_Up: step}.get(key, 0.0)
            self.move_selected(dx, dy)
        else:
            return False
        return True

    def refresh_canvas(self) -> None:
        """The canvas and the clip warnings after a change of content, selection or area."""
        size = self.area_size()
        symbols = self._content_mode == "symbols"
        syms = self.editor.symbols if symbols else ()
        sel = self.editor.selected if symbols else None
        clipped = [symbol_outline_mm(s) for s in syms if size is not None and clip_report(s, size)]
        self.canvas.show_content(size, self.content, None if sel is None else symbol_outline_mm(syms[sel]), clipped)
        warnings = clip_warnings(syms, size) if size is not None else []
        self.clip_label.setText("; ".join(warnings))
        self.clip_label.setToolTip("\n".join(warnings))

    # --- the session file: Live's content between runs ------------------------------------------
    def use_session_file(self, path) -> None:
        """Keep Live's content in the session file ``path`` from now on, and show what it
        holds (the symbols, and what was shown: grid, symbols, the image file, dots)."""
        from pathlib import Path

        from app.session import read_session_file

        self.session_file = Path(path)
        try:
            d = read_session_file(self.session_file).get("content")
            if d is None:
                return
            mode, syms, image = content_state_from_json(d)
        except ValueError as exc:
            self.session_file = None   # never overwrite a file this app cannot read
            self.note.setText(f"session not restored (and not saved): {exc}")
            return
        self.restore_content(mode, syms, image)

    def restore_content(self, mode: str, symbols, image_path: str = "") -> None:
        from app.content import GridContent, ImageContent, SymbolScene

        self.editor = SymbolEditor(symbols)
        self._image_path = image_path
        content, why = SymbolScene(list(symbols)), ""
        if mode == "grid":
            content = GridContent(spacing_mm=50.0)
        elif mode == "image":
            try:
                content = ImageContent.from_file(image_path)
            except ValueError as exc:
                why = f"; the image was not restored: {exc}"
        elif mode == "dots":
            size = self.area_size()
            if size is None:
                why = "; the dots grid needs a calibration with a projection area"
            else:
                content = DotsGrid(dots_scene_of(size).symbols)
        self.set_content(content)
        self.editor.undo_stack.clear()   # the restored state is where undo starts
        self._update()
        self.note.setText(f"content restored from the session: {CONTENT_CHOICES[self._content_mode]}, "
                          f"{len(symbols)} symbols{why}")

    def save_content(self) -> bool:
        """Write Live's content to the session file (atomically, other fields kept); False
        when there is none or it failed (said in the note)."""
        if self.session_file is None:
            return False
        from app.session import write_session_fields

        mode = self._content_mode if self._content_mode in CONTENT_MODES else "symbols"
        try:
            write_session_fields(self.session_file, content=content_state_json(
                mode, self.editor.symbols, self._image_path if mode == "image" else ""))
        except (OSError, ValueError) as exc:
            self.note.setText(f"content not saved in the session: {exc}")
            self.status_message.emit(f"content not saved in the session: {exc}")
            return False
        return True

    # --- viewing model ---------------------------------------------------------------------
    def view_model(self):
        """None (orthographic) or the :class:`~app.warp.Perspective` of the eye spin boxes."""
        from app.warp import Perspective

        if self.view_combo.currentData() != "perspective":
            return None
        return Perspective(tuple(float(sb.value()) for sb in self.eye))

    def _view_changed(self) -> None:
        self._update()
        if self.pipeline is None:
            return
        try:
            self.pipeline.set_view(self.view_model())
        except ValueError as exc:
            self.note.setText(str(exc))

    # --- Verify ---------------------------------------------------------------------------
    def verify(self, route: str = "auto"):
        """Measure the accuracy on a worker: dots in the correction area, RMSE / mean / max
        in mm of where they land. ``route``: ``truth`` (the virtual rig's ground truth,
        :func:`app.accuracy.evaluate.evaluate` with the session's calibration on a rig of the same
        surface and configuration), ``camera`` (the colour camera finds the dots,
        :func:`app.accuracy.verify_camera.verify_with_camera`; live stops for it and resumes
        after), or ``auto``: the camera on real hardware or when "with the camera" is
        ticked, else the truth."""
        if route not in ("auto", "truth", "camera"):
            raise ValueError(f"route must be auto, truth or camera, got {route!r}")
        why = self.why_not()
        if why:
            self.verify_label.setText(f"Verify: {why}")
            return None
        if self._verify_worker is not None:
            return None
        rig = self.controller.device.rig
        if route == "auto":
            route = "camera" if rig is None or self.verify_camera.isChecked() else "truth"
        if route == "truth" and rig is None:
            raise ValueError("the ground-truth route needs the virtual rig")

        view = self.view_model()
        method = self.method.currentText()
        if route == "truth":
            from app.accuracy.evaluate import evaluate

            w = Worker(evaluate, self.session.calibration, rig.surface, method=method, points=20, seed=0,
                       config=rig.config, view=view, progress=self._verify_stage_hook(VERIFY_STAGES["truth"]))
            self.verify_label.setText("Verify: running (dots on the virtual rig, landing points from its ground "
                                      "truth) ...")
        else:
            from app.accuracy.verify_camera import verify_with_camera
            from app.calibrate.jobs import exclusive_job

            self._verify_resume_live = self.pipeline is not None
            if self.pipeline is not None:
                self.timer.stop()
                self.pipeline.stop()
                self.pipeline = None
                self._stop_feeder()
            ctl = self.controller
            tee = ctl.output
            self.output = LiveOutput(tee.size, tee.sink)
            self._start_feeder(None)   # the dots frames on view
            paused, ctl.pump = ctl.pump, None  # stopped on the worker (a read in flight can take a while)
            job = functools.partial(verify_with_camera, method=method, points=20, seed=0, view=view,
                                    progress=self._verify_stage_hook(VERIFY_STAGES["camera"]))
            w = Worker(exclusive_job, paused, job, ctl.device.source, self.output, self.session.calibration)
            self._click_map = None
            self.timer.start()
            self.verify_label.setText("Verify: running (dots projected, found by the colour camera) ...")
        self._verify_hook_worker[0] = w
        w.signals.progress.connect(self._verify_progress)
        w.signals.returned.connect(self._verified)
        w.signals.errored.connect(self._verify_failed)
        w.signals.finished.connect(self._verify_done)  # a bound method: delivered on the GUI thread
        self._verify_worker = w
        self._verify_route = route
        self._update()
        return w.start()

    def _verify_stage_hook(self, stages: int):
        """The core's ``progress(message)`` hook for one Verify run: each message is stage
        n of ``stages``, sent (queued) to :meth:`_verify_progress` through the run's worker."""
        self._verify_hook_worker = box = [None]
        count = [0]

        def said(msg: str) -> None:   # on the worker's thread
            count[0] += 1
            if box[0] is not None:
                box[0].signals.progress.emit(min(1.0, count[0] / stages),
                                             f"step {min(count[0], stages)} of {stages}: {msg}")
        return said

    def _verify_progress(self, fraction: float, msg: str) -> None:
        self.verify_label.setText(f"Verify: {msg} ...")

    def predict_error(self):
        """Compute the predicted landing-error map (app.accuracy.uncertainty) off the GUI
        thread and draw it in the Verify plot (mm), its figures under it."""
        cal = self.session.calibration
        if cal is None or cal.projection_area is None or self._predict_worker is not None:
            return None
        from app.accuracy.uncertainty import uncertainty_map
        from app.surface.area import ProjectionArea

        area = ProjectionArea.from_json(cal.projection_area)
        w = Worker(uncertainty_map, cal, area, spacing_mm=max(5.0, max(area.size_mm) / 60.0))
        w.signals.returned.connect(self._predicted)
        w.signals.errored.connect(lambda exc: self.verify_label.setText(f"Predicted error: failed: {exc}"))
        w.signals.finished.connect(self._predict_done)
        self._predict_worker = w
        self.verify_label.setText("Predicted error: computing (the calibration's covariance) ...")
        self._update()
        return w.start()

    def _predict_done(self) -> None:
        retire(self._predict_worker)
        self._predict_worker = None
        self._update()

    def _predicted(self, umap) -> None:
        from app.accuracy.uncertainty import map_image

        s = umap.sigma_mm
        top = float(np.nanmax(s)) if np.isfinite(s).any() else 0.0
        rmse = umap.predicted_rmse_mm
        self.verify_label.setText(
            "Predicted error (1 sigma per axis, mm): "
            + (f"RMSE {rmse:.2f} mm, " if rmse is not None else "")
            + f"{float(np.nanmin(s)):.2f} to {top:.2f} mm over the area (dark: 0, yellow: {top:.2f} mm); "
            "from the calibration's covariance, the D435's depth noise and the incidence angle (docs/uncertainty.md)"
            + "".join(f". Note: {n}" for n in umap.notes))
        p = self.verify_item
        p.clear()
        img = map_image(umap, px_per_cell=1)[..., ::-1]          # RGB, rows from the top of the area
        item = pg.ImageItem(np.ascontiguousarray(np.transpose(img[::-1], (1, 0, 2))))
        W = float(umap.x_mm[-1] + umap.x_mm[0])
        H = float(umap.y_mm[0] + umap.y_mm[-1])
        item.setRect(0.0, 0.0, W, H)
        p.addItem(item)
        p.plot([0, W, W, 0, 0], [0, 0, H, H, 0], pen=pg.mkPen("#808080"))
        p.setTitle("Predicted error (mm, 1 sigma)")
        p.autoRange()

    def _verified(self, res) -> None:
        self.verify_result = res
        s = res.summary
        how = "camera" if s.get("route") == "camera" else "ground truth"
        if s["rmse_mm"] is None:
            self.verify_label.setText(f"Verify ({how}): none of the {s['n_requested']} dots was found")
            return
        self.verify_label.setText(
            f"Verify ({s['method']}, {how}, {s['n']} of {s['n_requested']} dots, {s['surface']}): RMSE "
            f"{s['rmse_mm']:.2f} mm, mean {s['mean_mm']:.2f} mm, max {s['max_mm']:.2f} mm ({s['error_pct']:.2f} % of "
            f"the area's diagonal)")
        p = self.verify_item
        p.clear()
        p.setTitle("Verify (mm): o target, x landed")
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
        retire(self._verify_worker)
        self._verify_worker = None
        if self._verify_route == "camera":
            self.timer.stop()
            self.pull_frames()  # the last frame it showed
            self._stop_feeder()
            self.controller.resume_preview()
            if self._verify_resume_live:
                self._verify_resume_live = False
                self.start()
        self._update()
        self.verify_finished.emit()

    def dispose(self) -> None:
        if self._verify_worker is not None:
            self._verify_worker.done.wait(120)
        self.stop()
        self._unsubscribe()
        # pyqtgraph's own teardown (clears each scene while every item is whole): left to
        # the window's deletion, the scenes are cleared mid-destruction and that crashed
        # now and then (a segfault in ~QGraphicsWidget, more likely with the colour bar)
        for v in (self.view, self.views, self.verify_plot, self.canvas):
            v.close()


# --- the symbol canvas: the content in the plane frame (mm), where symbols are edited ----------
#: the canvas renders the content at most this many pixels wide
CANVAS_MAX_PX = 800
#: a key or wheel notch turns the selected symbol by this much (deg); a wheel notch by CANVAS_WHEEL_DEG
CANVAS_ROTATE_DEG = 15.0
CANVAS_WHEEL_DEG = 5.0
#: the arrow keys move the selected symbol by this much (mm; with Shift 10 x)
CANVAS_NUDGE_MM = 1.0


def session_file_for(settings) -> "Path":
    """The session file beside a QSettings file (``omnisurface-session.json`` in its folder):
    Live's content is kept there between runs."""
    from pathlib import Path

    return Path(settings.fileName()).with_name("omnisurface-session.json")


class _CanvasViewBox(pg.ViewBox):
    """The canvas's view box: clicks, drags and the wheel go to the canvas's page, in plane mm."""

    def __init__(self, canvas) -> None:
        super().__init__(lockAspect=True, enableMouse=False, enableMenu=False)
        self._canvas = canvas

    def _mm(self, scene_pos) -> tuple[float, float]:
        p = self.mapSceneToView(scene_pos)
        return float(p.x()), float(p.y())

    def mouseClickEvent(self, ev) -> None:
        if ev.button() != Qt.MouseButton.LeftButton:
            ev.ignore()
            return
        ev.accept()
        self._canvas.setFocus()
        self._canvas.page.canvas_clicked(self._mm(ev.scenePos()))

    def mouseDragEvent(self, ev, axis=None) -> None:
        if ev.button() != Qt.MouseButton.LeftButton:
            ev.ignore()
            return
        ev.accept()
        self._canvas.setFocus()
        page, start, now = self._canvas.page, self._mm(ev.buttonDownScenePos()), self._mm(ev.scenePos())
        if ev.isStart():
            page.canvas_drag_started(start)
        page.canvas_dragged(start, now)
        if ev.isFinish():
            page.canvas_drag_finished()

    def wheelEvent(self, ev, axis=None) -> None:
        page = self._canvas.page
        if page.editor.selected is None:
            ev.ignore()
            return
        ev.accept()
        page.rotate_selected(CANVAS_WHEEL_DEG if ev.delta() > 0 else -CANVAS_WHEEL_DEG)


class SymbolCanvas(pg.GraphicsLayoutWidget):
    """The content as it should land on the surface, in the plane frame (mm, y up): the
    correction area's outline (yellow, dashed), a mm ruler on both axes, the selected
    symbol's outline (cyan) and the outline of every symbol the area's edge clips (red).
    Click: select a symbol (or place the chosen one on empty space); drag: move it;
    wheel, R / Shift+R: rotate it; arrows: move it 1 mm (Shift: 10 mm); Delete: delete it;
    Ctrl+Z: undo; Ctrl+Shift+Z or Ctrl+Y: redo; Esc: select none."""

    def __init__(self, page, parent=None) -> None:
        super().__init__(parent)
        self.page = page
        self.setBackground("k")
        self.setFocusPolicy(Qt.FocusPolicy.StrongFocus)
        self.plot = self.addPlot(viewBox=_CanvasViewBox(self))
        self.plot.hideButtons()
        self.plot.setMenuEnabled(False)
        self.plot.setLabel("bottom", "x (mm)")
        self.plot.setLabel("left", "y (mm)")
        self.plot.showGrid(x=True, y=True, alpha=0.18)
        self.plot.setTitle("no correction area yet", size="9pt")
        self.image = pg.ImageItem()
        self.plot.addItem(self.image)
        self.outline = pg.PlotDataItem(pen=pg.mkPen("#ffd000", width=2, style=Qt.PenStyle.DashLine))
        self.clipped = pg.PlotDataItem(pen=pg.mkPen("#ff3030", width=2), connect="finite")
        self.selection = pg.PlotDataItem(pen=pg.mkPen("#00e0ff", width=2))
        for item in (self.outline, self.clipped, self.selection):
            self.plot.addItem(item)
        self.size_mm = None
        self.renders = 0

    def show_content(self, size_mm, content, selected_outline, clipped_outlines) -> None:
        """Draw ``content`` over the area ``size_mm`` (None: no area, nothing drawn), with
        the outlines ((n, 2) plane mm) of the selected symbol and of the clipped ones."""
        from app.warp import ContentGrid

        if size_mm is None:
            self.image.clear()
            for item in (self.outline, self.clipped, self.selection):
                item.setData([], [])
            self.size_mm = None
            self.plot.setTitle("no correction area yet", size="9pt")
            return
        W, H = size_mm
        grid = ContentGrid.for_area((W, H), px_per_mm=min(4.0, CANVAS_MAX_PX / max(W, H)))
        img = content.render(grid) if content is not None else np.zeros((grid.size_px[1], grid.size_px[0], 3),
                                                                          np.uint8)
        # content rows go down, plane y up: the first row is drawn at the top of the area
        self.image.setImage(np.ascontiguousarray(img[::-1, :, ::-1]), autoLevels=False, levels=None)
        self.image.setRect(QRectF(0, 0, W, H))
        self.renders += 1
        self.outline.setData([0, W, W, 0, 0], [0, 0, H, H, 0])

        def closed(p):
            p = np.asarray(p, np.float64)
            return np.vstack([p, p[:1]])

        if selected_outline is not None:
            s = closed(selected_outline)
            self.selection.setData(s[:, 0], s[:, 1])
        else:
            self.selection.setData([], [])
        if clipped_outlines:
            c = np.vstack([np.vstack([closed(p), [[np.nan, np.nan]]]) for p in clipped_outlines])
            self.clipped.setData(c[:, 0], c[:, 1])
        else:
            self.clipped.setData([], [])
        if self.size_mm != (W, H):
            m = 0.06 * max(W, H)
            self.plot.setRange(xRange=(-m, W + m), yRange=(-m, H + m), padding=0)
            self.size_mm = (W, H)
            self.plot.setTitle(f"correction area {W:.0f} x {H:.0f} mm", size="9pt")

    def keyPressEvent(self, ev) -> None:
        if not self.page.canvas_key(ev.key(), ev.modifiers()):
            super().keyPressEvent(ev)
