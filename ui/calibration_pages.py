"""Steps 2-4: camera calibration, projector calibration (Gray code through the
projector window) and the projection area, over the Qt-free engine
(:mod:`calibration`, :mod:`app.capture`, :mod:`app.sim_calibrate`, :mod:`app.surface.area`).

Every capture, decode and solve runs on a :class:`~ui.workers.Worker`. A job that
uses the devices pauses the live preview (the job reads the camera itself) and
shows projector frames through a :class:`~ui.live_page.LiveOutput`: the frame goes
to the virtual rig at once (thread-safe) and the GUI thread's timer puts it on the
projector window. No widget is touched from a worker.

On the virtual rig there is no hand to hold the board: a "Virtual board" button
places the rig's board at the next generated pose (:func:`app.sim_calibrate.board_poses`).
"""

from __future__ import annotations

import copy
import inspect
from functools import partial

import cv2
import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import Qt, QTimer, Signal
from PySide6.QtWidgets import (QCheckBox, QHBoxLayout, QLabel, QLineEdit, QListWidget, QProgressBar, QPushButton,
                               QVBoxLayout, QWidget)

from app import __version__
from app.session import Event, Session, StepStatus
from calibration.boards import BoardSpec
from calibration.calfile import Calibration
from calibration.errors import CalibrationError
from ui.controller import DeviceController, fit_1to1
from ui.live_page import LiveOutput
from ui.workers import Progress, Worker

DEFAULT_BOARD = "chess:9x6:18"
#: camera step quality gate: reprojection RMS and the share of image cells with corners
CAMERA_GATE_RMS_PX = 0.5
CAMERA_GATE_COVERAGE = 0.5
#: projector step quality gate: stereo RMS (px)
PROJECTOR_GATE_STEREO_RMS_PX = 1.0
#: poses generated for the virtual board
VIRTUAL_CAMERA_POSES = 12
VIRTUAL_PROJECTOR_POSES = 8


# --- device jobs (run on a worker; no Qt) ------------------------------------------------------
def _settle(controller) -> int:
    """Frames to discard after showing a pattern: the virtual rig shows it after exactly its
    ``projector_latency_frames``; a real projector and camera lag a few frames."""
    dev = controller.device
    return int(dev.rig.config.projector_latency_frames) if dev is not None and dev.rig is not None else 3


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


def capture_view_job(source, out, spec: BoardSpec, name: str, settle: int):
    """Blank the projector (room light only), read a fresh colour frame, detect the board."""
    w, h = out.size
    if w and h:
        out.show(np.zeros((h, w), np.uint8))
    fs = None
    for _ in range(settle + 1):
        fs = source.read()
    from calibration.detect import detect_board

    return fs.color, detect_board(fs.color, spec, name=name)


def place_virtual_board_job(source, out, rig, spec: BoardSpec, poses, k: int, n: int, seed: int,
                            in_projector: bool):
    """Put the virtual rig's board at generated pose ``k`` (the poses are generated on the
    first call: :func:`app.sim_calibrate.board_poses`); returns the poses."""
    if poses is None:
        from app.sim_calibrate import board_poses

        poses = board_poses(rig, spec, n, seed=seed, in_projector=in_projector)
    source.place_board(spec, poses[k % len(poses)])
    return poses


def gray_code_job(source, out, spec: BoardSpec, name: str, settle: int):
    """The Gray code sequence for one board pose, then detection, decoding and the
    corner correspondences (a generator: progress, cancel between frames)."""
    from app.capture import capture_sequence
    from app.sim_calibrate import procam_pose
    from calibration.detect import detect_board
    from calibration.graycode import GrayCodeLayout, decode, patterns

    size = out.size
    seq = patterns(size)
    gen = capture_sequence(source, out, seq, settle_frames=settle, label=f"{name} pattern")
    try:
        while True:
            p = next(gen)
            yield Progress(0.9 * p.done / p.total, p.message)
    except StopIteration as stop:
        frames = stop.value
    finally:
        gen.close()
        w, h = size
        out.show(np.zeros((h, w), np.uint8))
    yield Progress(0.92, f"{name}: detecting the board in the white frame")
    white = frames[-2]
    det = detect_board(white, spec, name=name)
    if det is None:
        raise CalibrationError(f"{name}: the board was not found in the white frame; keep the whole board inside "
                               "the projected area and the camera's view")
    yield Progress(0.95, f"{name}: decoding")
    dec = decode(frames, GrayCodeLayout(size))
    pose = procam_pose(name, det, dec, spec)
    if len(pose.object_mm) < 6:
        raise CalibrationError(f"{name}: only {len(pose.object_mm)} corners have projector coordinates; "
                               "move the board into the projected area")
    return {"name": name, "white": white, "det": det, "dec": dec, "pose": pose}


def area_job(source, out, cal: Calibration):
    from app.surface.area import detect_projection_area

    yield Progress(0.1, "projecting white and black, reading depth")
    area = detect_projection_area(source, out, cal)
    w, h = out.size
    out.show(np.full((h, w), 255, np.uint8))
    fs = None
    for _ in range(2):
        fs = source.read()
    out.show(np.zeros((h, w), np.uint8))
    return area, fs.color, cal


_RETIRED: list = []


def retire(worker) -> None:
    """Keep a finished worker alive a little longer: its ``finished`` signal arrives (queued)
    while the pool thread may still be returning from its ``run``; dropping the last
    reference then would delete the runnable under it."""
    _RETIRED.append(worker)
    del _RETIRED[:-16]


def _exclusive_job(pump, func, *args):
    """Stop the preview's frame pump (and wait for its read in flight), then run ``func``."""
    if pump is not None:
        pump.stop()
        pump.wait()
    out = func(*args)
    if inspect.isgenerator(out):
        return (yield from out)
    return out


# --- pure helpers ------------------------------------------------------------------------------
def camera_advice(cc) -> list[str]:
    """What to do when the camera step's gate fails (which views to drop, which regions/tilts are missing)."""
    out = []
    per = cc.per_view_rms_px
    med = float(np.median(list(per.values())))
    for k, v in sorted(per.items(), key=lambda kv: -kv[1]):
        if v > max(2 * med, CAMERA_GATE_RMS_PX):
            out.append(f"drop {k} (RMS {v:.2f} px, the median view has {med:.2f} px)")
    for k, why in cc.views_rejected.items():
        out.append(f"{k} was left out: {why}")
    gy, gx = cc.coverage.shape
    names = {(0, 0): "top left", (0, 1): "top right", (1, 0): "bottom left", (1, 1): "bottom right"}
    for (r, c), label in names.items():
        cell = cc.coverage[r * gy // 2:(r + 1) * gy // 2, c * gx // 2:(c + 1) * gx // 2]
        if (cell > 0).mean() < 0.5:
            out.append(f"few corners in the {label} of the image: capture views there")
    tilts = list(cc.tilts_deg.values())
    if len(tilts) and np.ptp(tilts) < 10:
        out.append("the views have similar tilts: tilt the board more, in different directions")
    if cc.rms_px > CAMERA_GATE_RMS_PX and not out:
        out.append("the reprojection error is high: check the focus and hold the board still")
    return out


#: automatic capture: the board counts as still when its corners move less than this
#: (px) over AUTO_STILL_FRAMES detections in a row, and as new when its pose descriptor
#: differs from every captured view's by more than AUTO_NEW_DISTANCE
AUTO_STILL_PX = 1.0
AUTO_STILL_FRAMES = 3
AUTO_NEW_DISTANCE = 0.08


def pose_descriptor(det, spec: BoardSpec, size: tuple[int, int]) -> np.ndarray:
    """Where the board is in the image and how it is tilted, from its corners alone:
    centroid (fractions of the image), apparent size (fraction of the diagonal), and the
    foreshortening of opposite edges (log length ratios: a tilt about each board axis)."""
    w, h = size
    c = det.image_px
    if spec.kind == "chess" and len(c) == spec.rows * spec.cols:
        g = c.reshape(spec.rows, spec.cols, 2)
        top, bottom = g[0, -1] - g[0, 0], g[-1, -1] - g[-1, 0]
        left, right = g[-1, 0] - g[0, 0], g[-1, -1] - g[0, -1]
        lr = np.log(np.linalg.norm(top) / np.linalg.norm(bottom))
        ud = np.log(np.linalg.norm(left) / np.linalg.norm(right))
    else:
        lr = ud = 0.0
    extent = np.linalg.norm(c.max(axis=0) - c.min(axis=0)) / np.hypot(w, h)
    return np.array([c[:, 0].mean() / w, c[:, 1].mean() / h, extent, lr, ud])


def is_new_pose(desc: np.ndarray, captured: list[np.ndarray], min_distance: float = AUTO_NEW_DISTANCE) -> bool:
    return all(np.linalg.norm(desc - d) > min_distance for d in captured)


def project_points(model, P: np.ndarray) -> np.ndarray:
    """(N, 3) colour-frame points -> (N, 2) pixels (NaN behind the camera)."""
    P = np.asarray(P, np.float64).reshape(-1, 3)
    uv, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), model.K, model.dist)
    uv = uv.reshape(-1, 2)
    uv[P[:, 2] <= 0] = np.nan
    return uv


def _closed(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.vstack([pts, pts[:1]])
    return p[:, 0], p[:, 1]


# --- the common page ---------------------------------------------------------------------------

def _page_layout(page, buttons, body, legend=None) -> None:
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

class _StepPage(QWidget):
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
            w = Worker(_exclusive_job, self._paused_pump, func, ctl.device.source, self._out, *args)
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


def _image_view(widget: pg.GraphicsLayoutWidget, row: int, col: int, title: str):
    vb = widget.addViewBox(row=row, col=col, lockAspect=True, invertY=True, enableMouse=False, enableMenu=False)
    item = pg.ImageItem()
    vb.addItem(item)
    return vb, item


# --- step 2 ------------------------------------------------------------------------------------
class CameraCalibrationPage(_StepPage):
    """Live colour view with the board corners, capture, coverage, per-view errors, Calibrate."""

    def __init__(self, session: Session, controller: DeviceController, parent=None) -> None:
        super().__init__(session, controller, "Camera calibration", parent)
        self.views: list = []            # Detection per captured view
        self.result = None               # CameraCalibration
        self.model = None                # the camera model this step passes on
        self._virtual_poses: list | None = None
        self._virtual_k = 0
        self._detecting: Worker | None = None
        self._seen_seq = 0

        self.board = QLineEdit(DEFAULT_BOARD)
        self.board.setToolTip("board: chess:COLSxROWS:SQUARE_MM (inner corners) or charuco:...")
        self.virtual_button = QPushButton("Virtual board: next pose")
        self.virtual_button.setToolTip("virtual rig only: places the simulated board at the next generated pose")
        self.capture_button = QPushButton("Capture view")
        self.clear_button = QPushButton("Clear views")
        self.calibrate_button = QPushButton("Calibrate")
        self.auto = QCheckBox("Auto capture")
        self.auto.setToolTip("capture when the board is still and its position or tilt is new")
        self._still = 0
        self._last_px: np.ndarray | None = None
        self.detections_seen = 0
        self.factory_button = QPushButton("Use factory intrinsics")
        self.factory_button.setToolTip("the RealSense's own colour intrinsics (no board needed)")
        self.views_label = QLabel("0 views")
        self.result_label = QLabel("not calibrated")
        self.result_label.setWordWrap(True)

        self.plots = pg.GraphicsLayoutWidget()
        self.plots.setBackground("k")
        self.color_vb, self.color_item = _image_view(self.plots, 0, 0, "colour")
        self.corners_item = pg.ScatterPlotItem(size=7, pen=pg.mkPen("#00ff00"), brush=None, symbol="o")
        self.color_vb.addItem(self.corners_item)
        self.cov_vb, self.cov_item = _image_view(self.plots, 0, 1, "coverage")
        self.cov_item.setColorMap(pg.colormap.get("inferno"))
        self.err_plot = self.plots.addPlot(row=1, col=0, colspan=2, title="per-view RMS (px)")
        self.err_bars = pg.BarGraphItem(x=[], height=[], width=0.7, brush="#4080ff")
        self.err_plot.addItem(self.err_bars)

        _page_layout(self, (QLabel("Board"), self.board, self.virtual_button, self.capture_button, self.auto,
                            self.clear_button, self.calibrate_button, self.factory_button, self.views_label),
                     self.plots)

        self.virtual_button.clicked.connect(self.next_virtual_pose)
        self.capture_button.clicked.connect(self.capture)
        self.clear_button.clicked.connect(self.clear)
        self.calibrate_button.clicked.connect(self.calibrate)
        self.factory_button.clicked.connect(self.use_factory)
        self.timer = QTimer(self)
        self.timer.setInterval(30)
        self.timer.timeout.connect(self._pull_frame)
        self._unsubscribe = session.subscribe(self._model_changed)
        self.note.setText("Hold the board still in front of the camera, tilted, in different parts of the image; "
                          "capture 10-20 views, then Calibrate.")
        self._enable()
        adopt_new_toplevels(self, self._toplevels_before)
        self._toplevels_before = None  # the wrappers it held can go

    # --- model -----------------------------------------------------------------------------
    def _model_changed(self, ev: Event) -> None:
        if ev.field == "current_step":
            if ev.value == "camera":
                self.timer.start()
            else:
                self.timer.stop()
        elif ev.field == "steps":
            self._enable()
        elif ev.field == "calibration" and ev.value is not None and self.model is None:
            self.result_label.setText(f"camera model from the loaded calibration ({ev.value.camera.size[0]}x"
                                      f"{ev.value.camera.size[1]} px)")

    def spec(self) -> BoardSpec:
        return BoardSpec.parse(self.board.text().strip())

    def camera_model(self):
        """The model this step passes on: the calibrated one, or the session's calibration's."""
        if self.model is not None:
            return self.model
        cal = self.session.calibration
        return cal.camera if cal is not None else None

    def _enable(self) -> None:
        busy = self._busy()
        connected = self.controller.device is not None
        self.virtual_button.setVisible(self._is_virtual())
        self.virtual_button.setEnabled(not busy)
        self.capture_button.setEnabled(connected and not busy)
        self.calibrate_button.setEnabled(len(self.views) >= 4 and not busy)
        kind = self.controller.device.choice.kind if connected else ""
        self.factory_button.setEnabled(connected and not busy and kind in ("realsense", "bag")
                                       and getattr(self.controller.device.source, "color_model", None) is not None)
        self.views_label.setText(f"{len(self.views)} views")

    # --- live view with the detected corners (detection on a worker, one at a time) -------------
    def _pull_frame(self) -> None:
        pump = self.controller.pump
        if pump is None or self._busy():
            return
        seq, fs = pump.latest()
        if fs is None or seq == self._seen_seq:
            return
        self._seen_seq = seq
        first = self.color_item.image is None or self.color_item.image.shape != fs.color.shape
        self.color_item.setImage(fs.color[..., ::-1], autoLevels=False, levels=(0, 255))
        if first:
            self.color_vb.autoRange(padding=0)
        if self._detecting is None:
            try:
                spec = self.spec()
            except ValueError:
                return
            from calibration.detect import detect_board

            w = Worker(detect_board, fs.color.copy(), spec)
            w.signals.returned.connect(self._detected)
            w.signals.finished.connect(self._detect_done)
            self._detecting = w
            w.start()

    def _detected(self, det) -> None:
        self.detections_seen += 1
        if det is None:
            self.corners_item.setData([], [])
            self._still, self._last_px = 0, None
            return
        self.corners_item.setData(det.image_px[:, 0], det.image_px[:, 1])
        px = det.image_px
        if self._last_px is not None and self._last_px.shape == px.shape \
                and float(np.max(np.linalg.norm(px - self._last_px, axis=1))) < AUTO_STILL_PX:
            self._still += 1
        else:
            self._still = 0
        self._last_px = px
        if self.auto.isChecked() and self._still >= AUTO_STILL_FRAMES - 1 and not self._busy():
            size = self._image_size()
            spec = self.spec()
            desc = pose_descriptor(det, spec, size)
            if is_new_pose(desc, [pose_descriptor(v, spec, size) for v in self.views]):
                self._still = 0
                self.capture()

    def _image_size(self) -> tuple[int, int]:
        dev = self.controller.device
        return tuple(dev.source.color_model.size) if dev is not None else (1, 1)

    def _detect_done(self) -> None:
        retire(self._detecting)
        self._detecting = None

    # --- actions ---------------------------------------------------------------------------
    def next_virtual_pose(self) -> Worker | None:
        if not self._is_virtual():
            self._say("the virtual board exists only on the virtual rig")
            return None
        self._virtual_k += 1
        return self.start_job("virtual board", place_virtual_board_job, self.controller.device.rig, self.spec(),
                              self._virtual_poses, self._virtual_k - 1, VIRTUAL_CAMERA_POSES, 1000, False,
                              on_result=self._virtual_placed)

    def _virtual_placed(self, poses) -> None:
        self._virtual_poses = poses
        self._say(f"virtual board at pose {self._virtual_k} of {len(poses)}: capture it")

    def capture(self) -> Worker | None:
        try:
            spec = self.spec()
        except ValueError as exc:
            self._say(f"board: {exc}")
            return None
        name = f"view {len(self.views) + 1:02d}"
        return self.start_job("capture", capture_view_job, spec, name, _settle(self.controller),
                              on_result=self._captured)

    def _captured(self, value) -> None:
        color, det = value
        self.color_item.setImage(color[..., ::-1], autoLevels=False, levels=(0, 255))
        self.color_vb.autoRange(padding=0)
        if det is None:
            self.corners_item.setData([], [])
            self._say("no board found in this view: the whole board must be visible and sharp")
            return
        self.corners_item.setData(det.image_px[:, 0], det.image_px[:, 1])
        self.views.append(det)
        self._show_coverage_of(self.views, color.shape[1], color.shape[0])
        self._say(f"{det.name} captured ({len(det.image_px)} corners)")
        self._enable()

    def _show_coverage_of(self, views, w, h) -> None:
        from calibration.camera import COVERAGE_GRID

        gx, gy = COVERAGE_GRID
        grid = np.zeros((gy, gx))
        for d in views:
            cx = np.clip((d.image_px[:, 0] / w * gx).astype(int), 0, gx - 1)
            cy = np.clip((d.image_px[:, 1] / h * gy).astype(int), 0, gy - 1)
            np.add.at(grid, (cy, cx), 1)
        self._show_coverage(grid)

    def _show_coverage(self, grid: np.ndarray) -> None:
        self.cov_item.setImage(np.asarray(grid, np.float32), autoLevels=False, levels=(0, max(1.0, float(grid.max()))))
        self.cov_vb.autoRange(padding=0)

    def clear(self) -> None:
        self.views = []
        self.result = None
        self.err_bars.setOpts(x=[], height=[])
        self._show_coverage(np.zeros((1, 1)))
        self._enable()

    def calibrate(self) -> Worker | None:
        from calibration.camera import calibrate_camera

        size = self.controller.device.source.color_model.size if self.controller.device is not None else None
        if size is None:
            self._say("connect a camera first")
            return None
        return self.start_job("camera calibration", partial(calibrate_camera, name="color"), list(self.views),
                              tuple(size), on_result=self._calibrated, uses_devices=False)

    def _calibrated(self, cc) -> None:
        self.result = cc
        self.model = cc.model
        self._show_coverage(cc.coverage)
        names = list(cc.per_view_rms_px)
        self.err_bars.setOpts(x=np.arange(len(names)), height=[cc.per_view_rms_px[n] for n in names])
        self.err_plot.getAxis("bottom").setTicks([[(i, n.replace("view ", "")) for i, n in enumerate(names)]])
        cov = float((cc.coverage > 0).mean())
        ok = cc.rms_px <= CAMERA_GATE_RMS_PX and cov >= CAMERA_GATE_COVERAGE
        m = cc.model
        text = (f"RMS {cc.rms_px:.3f} px over {len(cc.views_used)} views, coverage {100 * cov:.0f} %; "
                f"fx {m.fx:.1f}, fy {m.fy:.1f}, cx {m.cx:.1f}, cy {m.cy:.1f} "
                f"(+- {cc.std.get('fx', float('nan')):.2f}, {cc.std.get('fy', float('nan')):.2f}, "
                f"{cc.std.get('cx', float('nan')):.2f}, {cc.std.get('cy', float('nan')):.2f} px)")
        advice = [] if ok else camera_advice(cc)
        if not ok:
            text += (f"<br><b>Quality gate not passed</b> (needs RMS <= {CAMERA_GATE_RMS_PX} px and coverage >= "
                     f"{100 * CAMERA_GATE_COVERAGE:.0f} %):<br>" + "<br>".join(advice))
        self.result_label.setText(text)
        self.session.set_step("camera", StepStatus("ok" if ok else "failed",
                                                   f"camera RMS {cc.rms_px:.2f} px, coverage {100 * cov:.0f} %"))

    def use_factory(self) -> None:
        dev = self.controller.device
        model = getattr(dev.source, "color_model", None) if dev is not None else None
        if model is None:
            self._say("this camera reports no factory intrinsics")
            return
        self.model = model
        self.result = None
        self.result_label.setText(f"factory intrinsics of {dev.choice.describe()}: fx {model.fx:.1f}, "
                                  f"fy {model.fy:.1f}, cx {model.cx:.1f}, cy {model.cy:.1f}")
        self.session.set_step("camera", StepStatus("ok", "factory intrinsics"))

    def dispose(self) -> None:
        self.timer.stop()
        super().dispose()
        if self._detecting is not None:
            self._detecting.done.wait(30)
        self._unsubscribe()


# --- step 3 ------------------------------------------------------------------------------------
class ProjectorCalibrationPage(_StepPage):
    """Gray code per board pose, the decoded map and corners, Calibrate, the rig picture."""

    def __init__(self, session: Session, controller: DeviceController, camera_page: CameraCalibrationPage,
                 parent=None) -> None:
        super().__init__(session, controller, "Projector calibration", parent)
        self.camera_page = camera_page
        self.captures: list[dict] = []
        self.result = None
        self._virtual_poses: list | None = None
        self._virtual_k = 0

        self.virtual_button = QPushButton("Virtual board: next pose")
        self.virtual_button.setToolTip("virtual rig only: places the simulated board at the next generated pose "
                                       "inside the projected area")
        self.capture_button = QPushButton("Capture pose (Gray code)")
        self.drop_button = QPushButton("Drop pose")
        self.calibrate_button = QPushButton("Calibrate")
        self.pose_list = QListWidget()
        self.pose_list.setMaximumWidth(330)
        self.result_label = QLabel("not calibrated (3 poses or more)")
        self.result_label.setWordWrap(True)

        self.plots = pg.GraphicsLayoutWidget()
        self.plots.setBackground("k")
        self.map_vb, self.map_item = _image_view(self.plots, 0, 0, "decoded projector x")
        self.map_item.setColorMap(pg.colormap.get("turbo"))
        self.corners_item = pg.ScatterPlotItem(size=7, pen=pg.mkPen("w"), brush=None)
        self.dropped_item = pg.ScatterPlotItem(size=9, pen=pg.mkPen("r"), brush=None, symbol="x")
        self.map_vb.addItem(self.corners_item)
        self.map_vb.addItem(self.dropped_item)
        self.rig_plot = self.plots.addPlot(row=0, col=1, title="rig, top view (colour frame, mm)")
        self.rig_plot.setAspectLocked(True)
        self.rig_plot.setLabel("bottom", "x (mm)")
        self.rig_plot.setLabel("left", "z (mm)")
        self.rig_plot.invertY(True)

        body = QHBoxLayout()
        body.addWidget(self.pose_list)
        body.addWidget(self.plots, 1)
        _page_layout(self, (self.virtual_button, self.capture_button, self.drop_button, self.calibrate_button), body)
        self.virtual_button.clicked.connect(self.next_virtual_pose)
        self.capture_button.clicked.connect(self.capture)
        self.drop_button.clicked.connect(self.drop)
        self.calibrate_button.clicked.connect(self.calibrate)
        self.pose_list.currentRowChanged.connect(self._show_capture)
        self._unsubscribe = session.subscribe(self._model_changed)
        self.note.setText("Hold the board still inside the projected area; Capture runs the Gray code on the "
                          "projector (the camera's exposure locked). 3 poses at least (6+ recommended), tilted "
                          "in different directions.")
        self._enable()
        adopt_new_toplevels(self, self._toplevels_before)
        self._toplevels_before = None  # the wrappers it held can go

    def _model_changed(self, ev: Event) -> None:
        if ev.field == "steps":
            self._enable()

    def _enable(self) -> None:
        busy = self._busy()
        self.virtual_button.setVisible(self._is_virtual())
        self.virtual_button.setEnabled(not busy)
        self.capture_button.setEnabled(self.controller.device is not None and not busy)
        self.drop_button.setEnabled(bool(self.captures) and not busy)
        self.calibrate_button.setEnabled(len(self.captures) >= 3 and not busy
                                         and self.camera_page.camera_model() is not None)

    def next_virtual_pose(self) -> Worker | None:
        if not self._is_virtual():
            self._say("the virtual board exists only on the virtual rig")
            return None
        self._virtual_k += 1
        return self.start_job("virtual board", place_virtual_board_job, self.controller.device.rig,
                              self.camera_page.spec(), self._virtual_poses, self._virtual_k - 1,
                              VIRTUAL_PROJECTOR_POSES, 0, True, on_result=self._virtual_placed)

    def _virtual_placed(self, poses) -> None:
        self._virtual_poses = poses
        self._say(f"virtual board at projector pose {self._virtual_k} of {len(poses)}: capture it")

    def capture(self) -> Worker | None:
        name = f"pose {len(self.captures) + 1:02d}"
        return self.start_job("Gray code capture", gray_code_job, self.camera_page.spec(), name,
                              _settle(self.controller), on_result=self._captured)

    def _captured(self, c: dict) -> None:
        self.captures.append(c)
        p = c["pose"]
        res = p.info.get("homography_residual_px_median")
        self.pose_list.addItem(f"{c['name']}: {p.info['corners_found']} corners, "
                               f"{p.info['corners_dropped']} dropped, residual "
                               f"{'-' if res is None else f'{res:.2f}'} px, decoded "
                               f"{100 * p.info['decode_valid_of_lit']:.0f} % of lit")
        self.pose_list.setCurrentRow(len(self.captures) - 1)
        self._say(f"{c['name']} captured")
        self._enable()

    def _show_capture(self, row: int) -> None:
        if not 0 <= row < len(self.captures):
            self.map_item.clear()
            self.corners_item.setData([], [])
            self.dropped_item.setData([], [])
            return
        c = self.captures[row]
        dec, det, pose = c["dec"], c["det"], c["pose"]
        m = np.where(dec.valid, dec.proj_x, np.nan).astype(np.float32)
        self.map_item.setImage(m, autoLevels=False, levels=(0, float(self.controller.output.size[0] or 1)))
        self.map_vb.autoRange(padding=0)
        self.corners_item.setData(pose.camera_px[:, 0], pose.camera_px[:, 1])
        kept = {tuple(np.round(q, 3)) for q in pose.camera_px}
        dropped = np.array([q for q in det.image_px if tuple(np.round(q, 3)) not in kept]).reshape(-1, 2)
        self.dropped_item.setData(dropped[:, 0], dropped[:, 1])

    def drop(self) -> None:
        row = self.pose_list.currentRow()
        if 0 <= row < len(self.captures):
            del self.captures[row]
            self.pose_list.takeItem(row)
            self._enable()

    def calibrate(self) -> Worker | None:
        from calibration.procam import calibrate_procam

        model = self.camera_page.camera_model()
        if model is None:
            self._say("calibrate the camera first (step 2)")
            return None
        poses = [c["pose"] for c in self.captures]
        return self.start_job("projector calibration", partial(calibrate_procam, camera=model), poses,
                              tuple(model.size), tuple(self.controller.output.size), on_result=self._calibrated,
                              uses_devices=False)

    def _calibrated(self, pc) -> None:
        self.result = pc
        src = self.controller.device.source
        cp = self.camera_page
        cc = cp.result
        spec = cp.spec()
        reports = {"procam": pc.report()}
        if cc is not None:
            reports["camera"] = cc.report()
        obs = {"board": str(spec), "camera_size": list(pc.camera.size), "projector_size": list(pc.projector.size),
               "camera_views": [{"name": v.name, "image_px": v.image_px.tolist(), "ids": v.ids.tolist()}
                                for v in cp.views],
               "procam_poses": [c["pose"].to_json() for c in self.captures],
               "source": {"kind": self.controller.device.choice.describe()}}
        identity = getattr(src, "identity", None)
        cal = Calibration(camera=cp.camera_model(), projector=pc.projector, T_proj_color=pc.T_proj_color,
                          depth=getattr(src, "depth_model", None),
                          T_color_depth=np.array(getattr(src, "T_color_depth", np.eye(4)), np.float64),
                          depth_unit_mm=float(getattr(src, "depth_unit_mm", 1.0)),
                          device=identity.to_json() if identity is not None else {"kind": "unknown", "name": "",
                                                                                    "serial": ""},
                          reports=reports, observations=obs, app_version=__version__)
        self.session.set_calibration(cal, dirty=True)
        ok = pc.stereo_rms_px <= PROJECTOR_GATE_STEREO_RMS_PX
        text = (f"camera RMS {pc.camera_rms_px:.3f} px, projector RMS {pc.projector_rms_px:.3f} px, stereo RMS "
                f"{pc.stereo_rms_px:.3f} px; baseline {pc.baseline_mm:.1f} mm, angle {pc.angle_deg:.1f} deg; "
                f"projector fx {pc.projector.fx:.1f}, fy {pc.projector.fy:.1f}, cx {pc.projector.cx:.1f}, "
                f"cy {pc.projector.cy:.1f}")
        if pc.warnings:
            text += "<br>" + "<br>".join(pc.warnings)
        if not ok:
            text += (f"<br><b>Quality gate not passed</b> (stereo RMS over {PROJECTOR_GATE_STEREO_RMS_PX} px): drop "
                     "the pose with the largest residual or capture more poses")
        self.result_label.setText(text)
        self.session.set_step("projector", StepStatus("ok" if ok else "failed",
                                                      f"stereo RMS {pc.stereo_rms_px:.2f} px"))
        self.draw_rig(pc)
        # the area step must be redone with a new calibration
        self.session.set_step("area", StepStatus("todo", "the calibration changed: detect the area again"))

    def draw_rig(self, pc) -> None:
        """Camera and projector frusta (top view: x, z in the colour frame) over the board poses."""
        p = self.rig_plot
        p.clear()
        depth = 600.0

        def frustum(model, T_color_dev, colour):
            w, h = model.size
            uv = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
            und = cv2.undistortPoints(uv.reshape(-1, 1, 2), model.K, model.dist).reshape(-1, 2)
            rays = np.column_stack([und, np.ones(4)]) * depth
            P = rays @ T_color_dev[:3, :3].T + T_color_dev[:3, 3]
            o = T_color_dev[:3, 3]
            for q in P:
                p.plot([o[0], q[0]], [o[2], q[2]], pen=pg.mkPen(colour))
            p.plot(*_closed(P[:, [0, 2]]), pen=pg.mkPen(colour, style=Qt.PenStyle.DashLine))
            p.plot([o[0]], [o[2]], pen=None, symbol="o", symbolBrush=colour)

        frustum(pc.camera, np.eye(4), "#40c0ff")
        frustum(pc.projector, np.linalg.inv(pc.T_proj_color), "#ffc040")
        for c in self.captures:
            pose = c["pose"]
            ok, r, t = cv2.solvePnP(pose.object_mm.astype(np.float64), pose.camera_px.astype(np.float64),
                                    pc.camera.K, pc.camera.dist)
            if ok:
                P = pose.object_mm @ cv2.Rodrigues(r)[0].T + t.ravel()
                p.plot(P[:, 0], P[:, 2], pen=None, symbol="s", symbolSize=3, symbolBrush="#a0ffa0")

    def dispose(self) -> None:
        super().dispose()
        self._unsubscribe()


# --- step 4 ------------------------------------------------------------------------------------
class ProjectionAreaPage(_StepPage):
    """Project white, detect the footprint, fit the plane, show the correction rectangle; accept or redo."""

    def __init__(self, session: Session, controller: DeviceController, parent=None) -> None:
        super().__init__(session, controller, "Projection area", parent)
        self.area = None
        self._candidate: Calibration | None = None
        self.detect_button = QPushButton("Detect projection area")
        self.accept_button = QPushButton("Accept")
        self.redo_button = QPushButton("Redo")
        self.result_label = QLabel("not detected")
        self.result_label.setWordWrap(True)
        self.plots = pg.GraphicsLayoutWidget()
        self.plots.setBackground("k")
        self.vb, self.item = _image_view(self.plots, 0, 0, "colour")
        self.footprint_curve = pg.PlotCurveItem(pen=pg.mkPen("#ffff00", width=2))
        self.predicted_curve = pg.PlotCurveItem(pen=pg.mkPen("#00e0ff", width=1, style=Qt.PenStyle.DashLine))
        self.plane_curve = pg.PlotCurveItem(pen=pg.mkPen("#ff60ff", width=1))
        self.rect_curve = pg.PlotCurveItem(pen=pg.mkPen("#40ff40", width=2))
        for c in (self.footprint_curve, self.predicted_curve, self.plane_curve, self.rect_curve):
            self.vb.addItem(c)
        legend = QLabel("<span style='color:#c0a000'>footprint (detected)</span>, "
                        "<span style='color:#0090b0'>footprint predicted from the calibration</span>, "
                        "<span style='color:#c040c0'>footprint on the fitted plane</span>, "
                        "<span style='color:#20a020'>correction rectangle</span>")
        _page_layout(self, (self.detect_button, self.accept_button, self.redo_button), self.plots, legend)
        self.detect_button.clicked.connect(self.detect)
        self.redo_button.clicked.connect(self.detect)
        self.accept_button.clicked.connect(self.accept)
        self._unsubscribe = session.subscribe(self._model_changed)
        self.note.setText("Take the board away. Detect projects white and black, finds the footprint, fits the "
                          "plane and picks the largest correction rectangle.")
        self._enable()
        adopt_new_toplevels(self, self._toplevels_before)
        self._toplevels_before = None  # the wrappers it held can go

    def _model_changed(self, ev: Event) -> None:
        if ev.field in ("steps", "calibration"):
            self._enable()

    def _enable(self) -> None:
        busy = self._busy()
        cal = self.session.calibration
        ready = cal is not None and cal.projector is not None and self.controller.device is not None
        self.detect_button.setEnabled(ready and not busy)
        self.redo_button.setEnabled(self._candidate is not None and not busy)
        self.accept_button.setEnabled(self._candidate is not None and not busy)

    def detect(self) -> Worker | None:
        cal = self.session.calibration
        if cal is None or cal.projector is None:
            self._say("calibrate the projector first (step 3)")
            return None
        self._candidate = None
        src = self.controller.device.source if self.controller.device is not None else None
        if src is not None and hasattr(src, "place_board"):
            src_job = _area_without_board
        else:
            src_job = area_job
        return self.start_job("area detection", src_job, copy.deepcopy(cal), on_result=self._detected)

    def _detected(self, value) -> None:
        area, color, cal = value
        self.area, self._candidate = area, cal
        self.item.setImage(color[..., ::-1], autoLevels=False, levels=(0, 255))
        self.vb.autoRange(padding=0)
        self.footprint_curve.setData(*_closed(area.footprint_px))
        pred = np.asarray(area.report.get("predicted_corners_color_mm", np.full((4, 3), np.nan)), np.float64)
        uv = project_points(cal.camera, pred)
        if np.all(np.isfinite(uv)):
            self.predicted_curve.setData(*_closed(uv))
        T = area.T_color_plane
        fp = np.column_stack([area.footprint_plane_mm, np.zeros(4)])
        self.plane_curve.setData(*_closed(project_points(cal.camera, fp @ T[:3, :3].T + T[:3, 3])))
        W, H = area.size_mm
        rect = np.array([[0, H, 0], [W, H, 0], [W, 0, 0], [0, 0, 0]], np.float64)
        self.rect_curve.setData(*_closed(project_points(cal.camera, rect @ T[:3, :3].T + T[:3, 3])))
        cross = ", ".join("-" if not np.isfinite(c) else f"{c:.1f}" for c in area.cross_check_mm)
        rep = area.report
        text = (f"correction area {W:.0f} x {H:.0f} mm; plane fit RMS {rep['plane_fit'].get('rms_mm', float('nan')):.2f}"
                f" mm; corner cross-check (detected vs predicted from the calibration, TL TR BR BL): {cross} mm")
        if not rep.get("cross_check_ok", False):
            text += f"<br><b>{rep.get('warning', 'cross-check failed')}</b>"
        self.result_label.setText(text)
        self._say("area detected: accept it, or redo")
        self._enable()

    def accept(self) -> None:
        if self._candidate is None:
            return
        cal, area = self._candidate, self.area
        self._candidate = None
        self.session.set_calibration(cal, dirty=True)
        ok = bool(area.report.get("cross_check_ok", False))
        worst = area.report.get("cross_check_max_mm")
        msg = f"{area.size_mm[0]:.0f} x {area.size_mm[1]:.0f} mm, cross-check " + \
              ("-" if worst is None else f"{worst:.1f} mm")
        self.session.set_step("area", StepStatus("ok" if ok else "failed", msg))
        self._say(f"projection area accepted: {msg}")
        self._enable()

    def dispose(self) -> None:
        super().dispose()
        self._unsubscribe()


def _area_without_board(source, out, cal):
    """The area step on the virtual rig: the virtual board is taken away first."""
    source.place_board(None, None)
    return (yield from area_job(source, out, cal))
