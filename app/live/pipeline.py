"""The live pipeline: depth frame -> refined surface -> warp map -> pre-warped
projector frame, every depth frame.

:class:`LivePipeline` takes frames from a :class:`~app.devices.base.FrameSource`,
refines the depth (:class:`app.surface.refine.DepthRefiner`), recomputes the warp
for every new depth frame (so a hand or an object entering the area is followed by
the next frame the refiner lets through; the refiner resets its temporal state
where the scene changes), renders the current content (cached until it changes),
and hands the frame to the :class:`~app.devices.base.ProjectorOutput`.

Two ways to drive it:

* :meth:`LivePipeline.step` reads one frame set and processes it (synchronous; tests
  and headless runs);
* :meth:`LivePipeline.start` / :meth:`stop`: a reader thread keeps only the newest
  frame set (older unprocessed ones are dropped and counted, never queued). By
  default (``pipelined``) two threads overlap consecutive frames: the surface thread
  refines frame N + 1 and computes its warp's coarse map while the show thread
  renders frame N through its own warp (fixed-point maps + remap, strip by strip)
  and shows it; once frame N + 1's map is done, the surface thread takes strips of
  frame N too, so both cores work all the time. The surface thread takes a frame
  set only once the show thread has taken its last result: frames are shown in
  order, each through its own surface, and nothing queues between the stages. A
  frame is shown about two frame times after it was read when the camera is faster
  than the pipeline, and within one when it is slower (the show thread then makes
  the strips with a helper thread while the surface thread waits for the camera). ``pipelined=False``: one worker does both
  halves of each frame in turn (the strips on two threads).

It exposes per-stage timings (median over the last frames), fps (frames shown per
second) and the frame-to-projector latency (from the moment the frame set was read
to the moment ``show`` returned; ``total_ms`` runs from the start of refinement, so
pipelined it includes the wait for the show thread). What the source tells of itself
(a damaged recording's ``take_notices``: frames lost, where) becomes ``last_error`` and
``stats()["notices"]``, the fault line. On
:class:`~app.devices.base.DeviceDisconnected` it holds the
last good surface and either freezes the output (keeps the last image) or blanks it
(``on_disconnect``); content changes are still rendered on the held surface. Safety
(:mod:`app.live.safety`, ``safety``: a :class:`~app.live.safety.SafetyConfig`, on by
default) cuts intruders out of every frame and wins over ``"freeze"`` while running: a
projector whose depth frames stopped for 100 ms goes black (a blank is not a frame
shown: ``stats()["safety"]["blanks"]``) and comes back with the next fresh frame.
``freeze_surface`` stops updating the surface (the warp stays as it is) while content
keeps updating.

Faults (:mod:`app.live.watchdog`): no exception ends a thread of the pipeline. Whatever a
loop cannot handle (the camera's read raises, a malformed frame set, refinement, the
warp, the content or the projector raises) is caught, reported (``stats()["fault"]``,
``["active_faults"]``, ``["faults"]``, ``last_error`` with the exception's type) and
the loop goes on with the next frame (backing off a little while every frame fails), so
the pipeline recovers as soon as the input is good again (a ``recovered`` entry). A frame
whose depth is not a 2-D uint16 array of the calibrated depth size is refused before
refinement. A frame that failed is never shown: the projector keeps the last good
image (``on_disconnect="freeze"``: a whole image, the next one is drawn into another
buffer) or goes black (``"blank"``) while the fault lasts. A disconnect is not the end:
the reader asks the source again (a :class:`~app.devices.resilient.ResilientSource`
reopens the camera by itself), holds the surface meanwhile and marks ``connected``
again when frames flow (only the end of a recording ends the reader). While running, a
watchdog thread reports a stall (no frame from the camera for ``stall_s``) and a stuck
show path (frames come in but none is shown for ``show_stall_s``); both clear when
frames come or are shown again. The first frame gets :data:`app.live.watchdog.START_GRACE_S` for both.
A projection area whose content grid would be absurd is refused at construction
(:func:`check_area_size`). Only the part of the depth frame that the projector's rays can cross
(between 250 mm and 2 m) is refined (``crop_depth``; ``surface_mm`` is that crop,
``depth_roi`` its place in the frame). ``last_frameset`` is the frame set it processed
last (a viewer shows its colour frame without a second reader on the camera);
:meth:`LivePipeline.set_view` changes the viewing model from the next frame on.
:func:`plane_at_projector_px` maps a projector pixel through a warp's coarse map to
the plane position the content there is drawn for.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

from app.devices.base import DeviceDisconnected
from app.live.latency import LatencyMeter, capture_time_s
from app.live.seams import Refiner, RefinerSpec
from app.live.watchdog import (PROCESSING, FaultLog, Watchdog, backoff_s, check_stalls, describe, frame_problem,
                               show_black, source_ended)
from app.warp import ContentGrid, Orthographic, make_warper, pick_step

STAGES = ("refine_ms", "intersect_ms", "upsample_ms", "render_ms", "remap_ms", "photometric_ms", "safety_ms", "show_ms",
          "total_ms")
#: the largest projection area side (mm) and content grid (pixels) a pipeline takes
MAX_AREA_MM = 20000.0
MAX_GRID_PX = 64_000_000


def check_area_size(size_mm, px_per_mm: float) -> None:
    """``ValueError`` naming the field when the projection area (``projection_area.size_mm``)
    or its content grid at ``px_per_mm`` is absurd: each side must be finite, positive and
    at most :data:`MAX_AREA_MM`, the grid at most :data:`MAX_GRID_PX` pixels."""
    try:
        w, h = (float(v) for v in size_mm)
    except (TypeError, ValueError):
        raise ValueError(f"projection_area.size_mm must be two lengths in mm, got {size_mm!r}") from None
    if not all(np.isfinite(v) and 0 < v <= MAX_AREA_MM for v in (w, h)):
        raise ValueError(f"projection_area.size_mm [{w:g}, {h:g}] must be two lengths between 0 and "
                         f"{MAX_AREA_MM:g} mm")
    ppm = float(px_per_mm)
    if not (np.isfinite(ppm) and ppm > 0):
        raise ValueError(f"px_per_mm must be a positive number, got {px_per_mm!r}")
    gw, gh = round(w * ppm), round(h * ppm)
    if gw * gh > MAX_GRID_PX:
        raise ValueError(f"projection_area.size_mm [{w:g}, {h:g}] at {ppm:g} px/mm makes a content grid of "
                         f"{gw}x{gh} px (more than {MAX_GRID_PX / 1e6:g} Mpx); lower px_per_mm")


class LivePipeline:
    """See the module docstring. A :class:`app.live.seams.Pipeline` (as is
    :class:`app.live.process.ProcessPipeline`, the same run in a child process).

    Args:
        source: frame source; projector: projector output.
        cal: the calibration (with the projection area) ; area: the
            :class:`~app.surface.area.ProjectionArea` (default: from ``cal``).
        content: anything with ``render(grid) -> (h, w, 3) uint8`` (:mod:`app.content`).
        refiner: a :class:`~app.live.seams.Refiner` (default: a new ``DepthRefiner("default")``).
        method: ``geometric`` or ``paper``; view: viewing model (geometric only).
        on_disconnect: ``"freeze"`` (keep the last image) or ``"blank"`` (show black), on a
            disconnect and while a fault keeps frames from being shown. Safety wins: while
            running, the fail-closed blank (``safety.blank_after_s``) blacks a frozen image
            100 ms after its depth frame (``safety=SafetyConfig(blank_after_s=None)``: it stays).
        stall_s: no frame from the camera for this long while running is a fault (None: off).
        show_stall_s: frames read but none shown for this long is a fault (None: off).
        on_fault: called with each new fault history entry (a dict; the child process's
            pipeline tells its parent through it).
        safety: the :class:`~app.live.safety.SafetyConfig` (None: the defaults: masking on,
            black 100 ms after the last fresh depth frame); ``self.safety`` is its gate.
        compensator: the photometric compensation of the projector frame
            (:class:`app.photometric.model.Compensator`; None: none), applied after the
            remap while ``self.photometric`` is True (the default).
    """

    def __init__(self, source, projector, cal, content, area=None, refiner=None, method: str = "geometric",
                 view=None, px_per_mm: float = 5.0, step: int | None = None, on_disconnect: str = "freeze",
                 freeze_surface: bool = False, window: int = 120, crop_depth: bool = True,
                 pipelined: bool = True, stall_s: float | None = 0.75, show_stall_s: float | None = 1.0,
                 on_fault=None, safety=None, compensator=None) -> None:
        from app.surface.area import ProjectionArea

        if on_disconnect not in ("freeze", "blank"):
            raise ValueError(f"on_disconnect must be 'freeze' or 'blank', got {on_disconnect!r}")
        if refiner is None:
            refiner = RefinerSpec.default().build()
        elif not isinstance(refiner, Refiner):
            raise TypeError(f"refiner must have refine(), reset(), mode and params (app.live.seams.Refiner), "
                            f"got {type(refiner).__name__}")
        self.source = source
        self.projector = projector
        self.cal = cal
        self.area = area or ProjectionArea.from_calibration(cal)
        check_area_size(self.area.size_mm, px_per_mm)
        self.grid = ContentGrid.for_area(self.area.size_mm, px_per_mm)
        self.refiner = refiner
        self.warper = make_warper(cal, self.area, self.grid, method=method, view=view,
                                  step=step or pick_step(cal.projector.size, 24))
        # refine only the part of the depth frame the projector's rays can cross
        w, h = cal.depth.size
        align = int(refiner.params.get("decimate", 1))     # on the refiner's block grid
        self.depth_roi = self.warper.depth_roi(align=align) if crop_depth else (0, 0, w, h)
        self.on_disconnect = on_disconnect
        self.freeze_surface = bool(freeze_surface)
        self._content = content
        self._content_img = None
        self._content_dirty = True
        self._lock = threading.Lock()
        self._stats_lock = threading.Lock()
        self._times = {k: deque(maxlen=window) for k in STAGES}
        self._latency = deque(maxlen=window)
        self._shown_at = deque(maxlen=window)
        #: camera frame -> projector (app/live/latency.py): recorded here when ``show`` returns;
        #: a GUI sets ``e2e.at = "paint"`` and records the window's paints itself
        self.e2e = LatencyMeter(window)
        #: the capture time (perf_counter s) of the frame being shown (read it from the
        #: projector's ``show``; None for a re-show of the held surface)
        self.shown_captured_s: float | None = None
        #: the safety mask that cut the frame being shown (None: nothing cut; read it from ``show``)
        self.shown_mask: np.ndarray | None = None
        self.frames = 0
        self.dropped = 0
        self.connected = True
        self.last_error: str | None = None
        #: what the source reported of itself (damage of a recording), newest last
        self.notices: deque[str] = deque(maxlen=20)
        self.surface_mm: np.ndarray | None = None
        self.last_frame: np.ndarray | None = None
        #: the frame set processed last (read it, never modify it: the worker replaces it)
        self.last_frameset = None
        self._view_pending = None
        self._out = None
        #: the frame set whose image was shown last (pipelined, one behind last_frameset
        #: while the next is being refined)
        self.shown_frameset = None
        #: the coarse map of the frame being shown (read it from the projector's ``show``:
        #: when pipelined, the warper's own ``coarse`` may already be the next frame's)
        self.shown_coarse = None
        #: threaded mode: refine + warp map of the next frame on one thread while the
        #: previous frame is rendered and shown on another (see :meth:`start`)
        self.pipelined = bool(pipelined)
        self._thread: threading.Thread | None = None
        self._reader: threading.Thread | None = None
        self._shower: threading.Thread | None = None
        self._stop = threading.Event()
        self._newest = None
        self._handoff = None
        self._surface_done = False
        self._surface_busy = False
        self._cv = threading.Condition()          # frame sets: reader -> worker / surface thread
        self._stage_cv = threading.Condition()    # pipelined: surface thread -> show thread
        self._faults = FaultLog(on_change=on_fault)
        self._stall_s = None if stall_s is None else float(stall_s)
        self._show_stall_s = None if show_stall_s is None else float(show_stall_s)
        self._watchdog: Watchdog | None = None
        self._started_at: float | None = None     # monotonic; None when not running threaded
        self._last_read_t: float | None = None    # monotonic: the last good read
        self._last_shown_t: float | None = None   # monotonic: the last frame shown
        self._spare = None                        # the buffer the next image is drawn into
        # safety masking and the fail-closed blank (app/live/safety.py): on unless told otherwise
        from app.live.safety import SafetyConfig, SafetyGate

        if safety is not None and not isinstance(safety, SafetyConfig):
            raise TypeError(f"safety must be an app.live.safety.SafetyConfig, got {type(safety).__name__}")
        self.safety = SafetyGate(cal, self.depth_roi, safety)
        self._safety_watch = None
        #: the photometric compensation (:class:`app.photometric.model.Compensator`, None: none)
        #: and whether it is applied (on by default where there is one; the GUI and API toggle it)
        self.compensator = compensator
        self.photometric = True
        #: calibration health (:class:`app.health.monitor.HealthMonitor`, see :meth:`attach_health`)
        self.health = None

    def attach_health(self, monitor) -> None:
        """Hand every shown frame (references: its frame set, content image, coarse map and
        refined surface points) to ``monitor.offer`` (None: detach). The monitor checks them
        on its own thread; nothing is copied or computed on the live path."""
        self.health = monitor

    # --- content ---------------------------------------------------------------------------
    @property
    def content(self):
        return self._content

    def set_content(self, content) -> None:
        """Show ``content`` from the next frame on (re-shown at once on a held surface)."""
        with self._lock:
            self._content = content
            self._content_dirty = True
        if not self.connected and self.warper.map1 is not None:
            try:
                self._render_and_show(time.perf_counter(), {})
            except Exception:  # reported as a fault; the projector keeps its image
                pass

    def _content_image(self, t: dict) -> np.ndarray:
        if self._content_dirty or self._content_img is None:
            t0 = time.perf_counter()
            with self._lock:
                c = self._content
                self._content_dirty = False
            try:
                img = c.render(self.grid)
            except BaseException:
                with self._lock:
                    self._content_dirty = True      # rendered again with the next frame
                raise
            self._content_img = np.ascontiguousarray(img)
            t["render_ms"] = 1000.0 * (time.perf_counter() - t0)
        else:
            t["render_ms"] = 0.0
        return self._content_img

    # --- viewing model -----------------------------------------------------------------------
    @property
    def view(self):
        """The warper's viewing model (:class:`~app.warp.Orthographic` for the paper's method)."""
        return self.warper.view if self.warper.method == "geometric" else Orthographic()

    def set_view(self, view) -> None:
        """Use viewing model ``view`` (None = orthographic, or a :class:`~app.warp.Perspective`)
        from the next frame on; on a frozen or held surface the warp is recomputed with it
        at the next frame (frozen) or at once (device gone). The paper's method has no
        viewing model: anything but orthographic raises ``ValueError``."""
        view = view or Orthographic()
        if self.warper.method != "geometric":
            if not isinstance(view, Orthographic):
                raise ValueError("the paper's method has no viewing model (it is orthographic by construction)")
            return
        with self._lock:
            self._view_pending = view
        if not self.connected and self.surface_mm is not None:
            self._apply_view()
            x0, y0 = self.depth_roi[:2]
            try:
                self.warper.update(self.surface_mm, offset=(x0, y0))
            except Exception as exc:
                self._fault("surface", f"the warp failed: {describe(exc)}")
                return
            try:
                self._render_and_show(time.perf_counter(), {})
            except Exception:  # reported as a fault; the projector keeps its image
                pass

    def _apply_view(self) -> bool:
        with self._lock:
            view, self._view_pending = self._view_pending, None
        if view is None:
            return False
        self.warper.view = view
        return True

    # --- one frame ---------------------------------------------------------------------------
    def process(self, frames, t_arrival: float | None = None) -> np.ndarray:
        """Refine, warp, render and show one frame set; returns the projector image."""
        return self._show_stage(self._surface_stage(frames, t_arrival))

    def _surface_stage(self, frames, t_arrival: float | None = None):
        """Refine the depth and compute the warp's coarse map: the first half of
        :meth:`process` (the surface thread's work when pipelined). A malformed frame set
        (:func:`~app.live.watchdog.frame_problem`) is refused (``ValueError``) and, like a
        failure of the refinement or the warp, reported as a fault."""
        t_arrival = time.perf_counter() if t_arrival is None else t_arrival
        problem = frame_problem(frames, self.cal.depth.size)
        if problem is not None:
            self._fault("frame", f"frame refused: {problem}")
            raise ValueError(problem)
        self._faults.clear("frame")
        try:
            out = self._surface_work(frames, t_arrival)
        except Exception as exc:
            self._fault("surface", f"refinement or warp failed: {describe(exc)}")
            try:
                self.refiner.reset()            # its temporal state may be half updated
            except Exception:  # nothing more to do: the next frame starts afresh or fails alike
                pass
            raise
        self._faults.clear("surface")
        return out

    def _surface_work(self, frames, t_arrival: float):
        t: dict[str, float] = {}
        t0 = time.perf_counter()
        self.last_frameset = frames
        view_changed = self._apply_view()
        depth = None
        if view_changed and self.freeze_surface and self.surface_mm is not None:
            x0, y0 = self.depth_roi[:2]
            self.warper.update(self.surface_mm, offset=(x0, y0))   # the held surface, seen the new way
            t["refine_ms"] = 0.0
            t["intersect_ms"] = self.warper.timings.get("intersect_ms", 0.0)
        elif not self.freeze_surface or self.surface_mm is None:
            x0, y0, x1, y1 = self.depth_roi
            depth = self.cal.depth_mm(frames)          # raw x unit x the calibrated depth scale
            if (x0, y0, x1, y1) != (0, 0, depth.shape[1], depth.shape[0]):
                depth = depth[y0:y1, x0:x1]          # a view: the refiner's first pass copies it
            self.surface_mm = self.refiner.refine(depth)
            t["refine_ms"] = 1000.0 * (time.perf_counter() - t0)
            self.warper.update(self.surface_mm, offset=(x0, y0))
            t["intersect_ms"] = self.warper.timings.get("intersect_ms", 0.0)
        else:
            t["refine_ms"] = t["intersect_ms"] = t["upsample_ms"] = 0.0
        # safety: the intrusion mask from the RAW depth (never the refined one), every frame
        ts = time.perf_counter()
        if depth is None:
            x0, y0, x1, y1 = self.depth_roi
            depth = self.cal.depth_mm(frames)[y0:y1, x0:x1]
        stamp = getattr(frames, "depth_timestamp_ms", None)
        mask = self.safety.process(depth, t_arrival if stamp is None else float(stamp) / 1000.0)
        t["safety_ms"] = 1000.0 * (time.perf_counter() - ts)
        return frames, t_arrival, t, t0, self.warper.current_warp(), mask

    def _show_stage(self, item, threads: int | None = None) -> np.ndarray:
        """Render the content through the frame's warp and show it: the second half of
        :meth:`process` (the show thread's work when pipelined)."""
        frames, t_arrival, t, t0, warp, mask = item
        self.shown_frameset = frames
        return self._render_and_show(t_arrival, t, t0, warp, threads, mask=mask,
                                     captured=capture_time_s(frames, t_arrival))

    def _render_and_show(self, t_arrival: float, t: dict, t0: float | None = None, warp=None,
                         threads: int | None = None, mask=None, captured: float | None = None) -> np.ndarray:
        t0 = time.perf_counter() if t0 is None else t0
        stage, before = "render", self.shown_coarse
        try:
            content = self._content_image(t)
            t1 = time.perf_counter()
            stage = "warp"
            # drawn into the spare buffer: the image shown last stays whole if this one fails
            # photometric compensation (app/photometric): its table on the content (once per
            # content), the pre-warp, then its per-pixel correction of the frame
            comp = self.compensator if self.photometric else None
            src = content if comp is None else comp.prepare(content)
            out = self.warper.apply(src, dst=self._spare, warp=warp, threads=threads)
            t2 = time.perf_counter()
            self.shown_coarse = (warp if warp is not None else self.warper.current_warp()).coarse
            if comp is not None:
                comp.apply(out, (warp if warp is not None else self.warper.current_warp()).crop)
                t["photometric_ms"] = 1000.0 * (time.perf_counter() - t2)
            # safety: the intruders cut (policy), or black when the depth is stale or missing
            ts = time.perf_counter()
            # (the age limit holds while running threaded; step() leaves the timing to its caller)
            fresh = self.safety.apply(out, mask, t_arrival if self._started_at is not None else None)
            t["safety_ms"] = t.get("safety_ms", 0.0) + 1000.0 * (time.perf_counter() - ts)
            stage = "show"
            if not fresh:       # black instead (once); a blank is not a frame shown
                out[...] = 0
                self.safety.blank(self.projector, self.safety.why_refused)
                self._spare, self._out = self._out, out
                self.last_frame = self._out
                return self._out
            self.safety.fresh(t_arrival)      # before show: the fast check must not blank this frame
            self.shown_captured_s = captured
            self.shown_mask = mask if isinstance(mask, np.ndarray) and mask.any() else None
            self.projector.show(out)
            t3 = time.perf_counter()
            self.shown_captured_s = None      # (a black shown by the fail-closed rule has no capture time)
            if self.e2e.at == "show":
                self.e2e.record(captured, t3)
        except Exception as exc:
            self.shown_coarse = before
            what = {"render": "the content failed to render", "warp": "the pre-warp failed",
                    "show": "the projector failed to show the frame"}[stage]
            self._fault(stage, f"{what}: {describe(exc)}")
            raise
        self._spare, self._out = self._out, out
        self._last_shown_t = time.monotonic()
        if self.health is not None:     # references only (app/health/monitor.py checks on its thread)
            self.health.offer(self.shown_frameset, content, self.shown_coarse,
                              getattr(self.warper, "coarse_plane", None))
        for k in ("render", "warp", "show", "stuck"):
            self._faults.clear(k)
        # a new warp's fixed-point maps are made inside apply, strip by strip with the remap
        up = self.warper.timings.get("upsample_ms", 0.0)
        t["upsample_ms"] = up
        t["remap_ms"] = 1000.0 * (t2 - t1) - up
        t["show_ms"] = 1000.0 * (t3 - t2)
        t["total_ms"] = 1000.0 * (t3 - t0)
        with self._stats_lock:
            for k, v in t.items():
                self._times[k].append(v)
            self._latency.append(1000.0 * (t3 - t_arrival))
            self._shown_at.append(t3)
            self.frames += 1
        self.last_frame = self._out
        return self._out

    def _disconnected(self, exc: Exception) -> None:
        first = self.connected
        self.connected = False
        self.last_error = str(exc) or type(exc).__name__
        self._faults.raise_fault("disconnected", f"camera lost: {self.last_error}")
        if first and self.on_disconnect == "blank":
            show_black(self.projector)
            # "freeze": the projector keeps showing the last image

    def _fault(self, kind: str, message: str) -> None:
        """Report a fault of ``kind``; a processing fault blanks the output (``"blank"``)."""
        self.last_error = message
        if self._faults.raise_fault(kind, message) and kind in PROCESSING and self.on_disconnect == "blank":
            show_black(self.projector)

    def _frame_in(self) -> None:
        """A frame set came from the camera: it is there (again), not stalled."""
        self._last_read_t = time.monotonic()
        self.connected = True
        for k in ("read", "stall", "disconnected"):
            self._faults.clear(k)

    def _watch(self) -> None:
        """The watchdog's check (every 50 ms while running, and in :meth:`stats`)."""
        started = self._started_at
        if started is None or not self.connected:
            return
        read = self._last_read_t
        check_stalls(self._faults, self._fault, time.monotonic(), started, read, read, self._last_shown_t,
                     self._stall_s, self._show_stall_s, "frames come from the camera but none was shown")

    def step(self, timeout_s: float = 1.0) -> bool:
        """Read one frame set and process it. Returns False when the device is gone
        (the output is frozen or blanked, the surface held) or no frame came in time."""
        try:
            fs = self.source.read(timeout_s)
        except DeviceDisconnected as exc:
            self._disconnected(exc)
            return False
        except TimeoutError as exc:
            self.last_error = f"no frame within {timeout_s} s ({exc})"
            return False
        except Exception as exc:
            self._fault("read", f"camera read failed: {describe(exc)}")
            return False
        self._frame_in()                # a frame came: the device is there (again)
        self._source_notices()
        try:
            self.process(fs)
        except Exception:  # reported as a fault (stats()); the frame was not shown
            return False
        return True

    def _source_notices(self) -> None:
        """The source's own notices (a damaged recording) as the fault line."""
        take = getattr(self.source, "take_notices", None)
        for note in (take() if take is not None else ()):
            self.notices.append(note)
            self.last_error = note

    # --- threaded -------------------------------------------------------------------------------
    def start(self) -> None:
        """Run on threads: a reader keeps the newest frame set; pipelined (default), a
        surface thread refines it and computes the warp's coarse map (then helps with
        the previous frame's strips) while a show thread renders and shows the previous
        frame; otherwise one worker does both in turn."""
        if self._thread is not None:
            raise RuntimeError("the live pipeline is already running")
        self._stop.clear()
        self._handoff = None
        self._surface_done = False
        self._shower = None
        self._started_at = time.monotonic()
        self._last_read_t = self._last_shown_t = None
        self._reader = threading.Thread(target=self._read_loop, name="live-reader", daemon=True)
        if self.pipelined:
            self._thread = threading.Thread(target=self._surface_loop, name="live-surface", daemon=True)
            self._shower = threading.Thread(target=self._show_loop, name="live-show", daemon=True)
        else:
            self._thread = threading.Thread(target=self._work_loop, name="live-worker", daemon=True)
        self._reader.start()
        self._thread.start()
        if self._shower is not None:
            self._shower.start()
        if self._stall_s is not None or self._show_stall_s is not None:
            self._watchdog = Watchdog(self._watch).start()
        if self.safety.config.blank_after_s is not None:
            from app.live.safety import SafetyWatch

            self._safety_watch = SafetyWatch(self.safety, self.projector).start()
        if self.health is not None:
            self.health.start()             # its own low-rate thread (app/health/monitor.py)

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        self._started_at = None
        if self.health is not None:
            self.health.stop()
        if self._watchdog is not None:
            self._watchdog.stop()
            self._watchdog = None
        if self._safety_watch is not None:
            self._safety_watch.stop()
            self._safety_watch = None
        for cv in (self._cv, self._stage_cv):
            with cv:
                cv.notify_all()
        for th in (self._reader, self._thread, self._shower):
            if th is not None:
                th.join(timeout_s)
        self._reader = self._thread = self._shower = None

    def _read_loop(self) -> None:
        fails = 0
        while not self._stop.is_set():
            try:
                fs = self.source.read(0.5)
            except TimeoutError:
                continue
            except DeviceDisconnected as exc:
                self._disconnected(exc)
                with self._cv:
                    self._cv.notify_all()
                if source_ended(exc, self.source):
                    return                  # a recording that ended does not come back
                self._stop.wait(0.1)        # asked again: a ResilientSource reopens the camera
                continue
            except Exception as exc:        # a driver error: reported, asked again
                fails += 1
                self._fault("read", f"camera read failed: {describe(exc)}")
                self._stop.wait(backoff_s(fails))
                continue
            fails = 0
            self._frame_in()         # only this thread marks it (a frame read before the device
            # went away, processed after, must not mark it back)
            self._source_notices()
            with self._cv:
                if self._newest is not None:
                    self.dropped += 1          # never processed: stale, dropped
                self._newest = (fs, time.perf_counter())
                self._cv.notify_all()

    def _take_newest(self):
        """The newest frame set (and when it was read), once one is there; None when
        stopping (or after a while without one)."""
        with self._cv:
            while self._newest is None and not self._stop.is_set():
                self._cv.wait(0.5)
            item, self._newest = self._newest, None
        return item

    def _work_loop(self) -> None:
        fails = 0
        while not self._stop.is_set():
            item = self._take_newest()
            if item is None:
                continue
            try:
                self.process(*item)
                fails = 0
            except Exception:  # reported as a fault; the next frame is tried
                fails += 1
                self._stop.wait(backoff_s(fails))

    def _surface_loop(self) -> None:
        """Pipelined, first stage: the next frame's surface and coarse map, computed
        while the show thread works on the previous frame. A frame set is taken only
        once the show thread has taken the last result: the frame is the newest one at
        that moment, and at most one finished frame waits between the stages."""
        fails = 0
        while not self._stop.is_set():
            with self._stage_cv:
                while self._handoff is not None and not self._stop.is_set():
                    self._stage_cv.wait(0.5)
            item = self._take_newest()
            if item is None:
                continue
            self._surface_busy = True
            try:
                done = self._surface_stage(*item)
                fails = 0
            except Exception:  # reported as a fault; nothing goes to the show thread
                fails += 1
                self._stop.wait(backoff_s(fails))
                continue
            finally:
                self._surface_busy = False
            self.warper.help()                  # the show thread's strips of the previous frame
            with self._stage_cv:
                self._handoff = done
                self._stage_cv.notify_all()
        with self._stage_cv:
            self._surface_done = True
            self._stage_cv.notify_all()

    def _show_loop(self) -> None:
        """Pipelined, second stage: render and show each frame the surface thread
        finished, in order (it never holds more than one)."""
        fails = 0
        while True:
            with self._stage_cv:
                while self._handoff is None and not self._stop.is_set() and not self._surface_done:
                    self._stage_cv.wait(0.5)
                done, self._handoff = self._handoff, None
                self._stage_cv.notify_all()
            if done is None:
                if self._stop.is_set() or self._surface_done:
                    return
                continue
            if not self.connected and self.on_disconnect == "blank":
                continue                        # the device went away meanwhile: stay black
            # the strips: alone while the surface thread refines the next frame (it joins in
            # once that is done), with a helper thread while it waits for the camera
            busy = self._surface_busy or self._newest is not None
            try:
                self._show_stage(done, threads=1 if busy else None)
                fails = 0
            except Exception:  # reported as a fault; the projector keeps the last good image
                fails += 1
                self._stop.wait(backoff_s(fails))

    # --- figures ------------------------------------------------------------------------------
    def stats(self) -> dict:
        """Median per-stage times (ms) over the last frames, fps, latency, counters and
        the faults (:meth:`app.live.watchdog.FaultLog.stats`)."""
        self._watch()
        with self._stats_lock:
            times = {k: list(v) for k, v in self._times.items()}
            shown = list(self._shown_at)
            latency = list(self._latency)
        med = {k: float(np.median(v)) if len(v) else None for k, v in times.items()}
        fps = (len(shown) - 1) / (shown[-1] - shown[0]) if len(shown) > 1 and shown[-1] > shown[0] else None
        return {"stages_ms": med, "fps": fps,
                "latency_ms": float(np.median(latency)) if latency else None,
                "end_to_end": self.e2e.summary(), "frames": self.frames, "dropped": self.dropped, "connected": self.connected,
                "last_error": self.last_error, "notices": list(self.notices), "method": self.warper.method,
                "safety": self.safety.state(), **self._faults.stats()}


def plane_at_projector_px(coarse: np.ndarray, us: np.ndarray, vs: np.ndarray, grid: ContentGrid, u: float,
                          v: float) -> tuple[float, float] | None:
    """The plane position (x, y) mm whose content projector pixel (u, v) shows, or None
    where it shows no content.

    ``coarse`` (ny, nx, 2) is a warper's coarse map (content px at projector
    positions ``us`` x ``vs``, a regular grid; ``OUTSIDE`` where nothing); the warp
    upsamples it bilinearly to every projector pixel (``cv2.resize`` on the aligned
    grid), so the same bilinear interpolation here gives the content coordinate the
    final remap samples at (u, v), sub-pixel positions included. A pixel whose four
    coarse neighbours are not all inside the content, or whose content coordinate
    lies outside the content grid, shows no content (None). The content coordinate is
    then converted with :meth:`ContentGrid.px_to_plane`: content drawn at that plane
    position appears at (u, v) exactly, whatever the viewing model.
    """
    c = np.asarray(coarse)
    if c.ndim != 3 or c.shape[2] != 2 or c.shape[:2] != (len(vs), len(us)):
        raise ValueError(f"coarse map must be ({len(vs)}, {len(us)}, 2) for the given grid, got {c.shape}")
    step_u = float(us[1] - us[0]) if len(us) > 1 else 1.0
    step_v = float(vs[1] - vs[0]) if len(vs) > 1 else 1.0
    fx, fy = (u - us[0]) / step_u, (v - vs[0]) / step_v
    i0, j0 = int(np.floor(fx)), int(np.floor(fy))
    if not (0 <= i0 < len(us) - 1 and 0 <= j0 < len(vs) - 1):
        return None
    q = c[j0:j0 + 2, i0:i0 + 2].astype(np.float64)
    if np.any(q < -1.0e5):        # a neighbour sees no content (OUTSIDE)
        return None
    tx, ty = fx - i0, fy - j0
    top = q[0, 0] * (1 - tx) + q[0, 1] * tx
    bottom = q[1, 0] * (1 - tx) + q[1, 1] * tx
    cu, cv = top * (1 - ty) + bottom * ty
    gw, gh = grid.size_px
    if not (-0.5 <= cu <= gw - 0.5 and -0.5 <= cv <= gh - 0.5):
        return None
    x, y = grid.px_to_plane(np.array([cu, cv]))
    return float(x), float(y)
