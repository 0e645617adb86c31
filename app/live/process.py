"""The live pipeline's work in a child process: the camera stays here, the
refinement, the warp and the rendering run there.

:class:`ProcessPipeline` is, like :class:`app.live.pipeline.LivePipeline`, an
:class:`app.live.seams.Pipeline` (the interface the GUI and the robot API use); its
``warper`` is a :class:`~app.live.seams.WarpReport`, what the child reports of its
own warper; the child refines with the refiner given here, built afresh there from
its :class:`~app.live.seams.RefinerSpec`. Why: in a process with a GUI, the pipeline's
threads share Python's GIL with the GUI thread, so every paint that calls into
Python can wait behind them. In a child process they share nothing with it but
the CPUs, and the child runs at the workers' lower priority (:mod:`app.system.threads`).

How the frames travel:

* a reader thread here reads the camera (as :class:`~app.live.pipeline.LivePipeline` does)
  and sends each depth frame (uint16, 0.8 MB at 848x480) down the pipe; the child
  keeps only the newest, and its own :class:`~app.live.pipeline.LivePipeline` (pipelined,
  two threads) processes it exactly as in this process;
* each pre-warped projector frame comes back through a few frame slots of a
  memory-mapped file both processes map (no copy through the pipe), with the warp
  map that made it, the surface samples, the refined depth (shrunk to
  ``surface_max_w``) and the child's stage timings; a receiver thread here hands
  it to ``projector.show`` (the same call an in-process pipeline makes, on its
  thread) and gives the slot back;
* commands (content, viewing model, freeze, the camera gone) go down the pipe.

The child is started with ``spawn`` (never a fork of a process with a GUI). It
starts in the background: :meth:`start` returns at once, frames follow once the
child has imported its modules and built its warp (about 0.7 s on 2 cores). If the child fails,
``stats()["last_error"]`` says why and ``connected`` turns False. No Qt here.

Faults (:mod:`app.live.watchdog`, as :class:`~app.live.pipeline.LivePipeline`'s): no thread
here dies of an exception. The reader here reports the camera's errors (``read``), refuses
malformed frame sets before they travel (``frame``), survives a disconnect (tells the
child, and sends frames again when the camera is back: ``connected`` and a ``recovered``
entry) and, with a watchdog thread, reports a stall (``stall_s``) and a child that takes
frames but shows none (``stuck``, ``show_stall_s``); the child's own faults (its
refinement, warp, content) come back through the pipe and are reported here; a projector
that raises is a ``show`` fault. A child that dies is a ``child`` fault at once (its pipe
closes); the projector keeps the last image (``on_disconnect="freeze"``) or goes black
(``"blank"``), and the child is started again (0.5 s later; ``restarts`` times in a row at
most: a child that ran for ``RESTART_RESET_S`` before it died starts a new row;
``stats()["restarts"]`` counts them all), which clears the fault with its first frame.

Safety (:mod:`app.live.safety`, docs/safety.md): the child masks the intruders (its
pipeline's :class:`~app.live.safety.SafetyGate`); here a
:class:`~app.live.safety.RemoteSafety` runs the fail-closed rule again on what reaches the
projector: a frame shown here more than ``blank_after_s`` (100 ms) after its depth frame
was read here is replaced by black, and a 10 ms check blanks the projector when no fresh
frame came for that long (a child that dies or stalls, a camera that stops), whatever
``on_disconnect`` says (safety wins over ``"freeze"``). The next fresh frame brings the
picture back. ``safety.set_policy`` goes to the child; ``stats()["safety"]`` is the state.
"""

from __future__ import annotations

import copy
import multiprocessing as mp
import os
import tempfile
import threading
import time
from collections import deque

import numpy as np

from app.devices.base import DeviceDisconnected
from app.live.latency import LatencyMeter, capture_time_s
from app.live.seams import Refiner, RefinerSpec, ShownReporting, WarpReport
from app.live.watchdog import (FaultLog, Watchdog, backoff_s, check_stalls, describe, frame_problem,
                               show_black, source_ended)

#: frame slots in the shared file (one being filled, one being shown, one spare)
SLOTS = 3
#: a child that ran this long (s) before it died starts a new row of ``restarts``
RESTART_RESET_S = 30.0


class ProcessPipeline:
    """A :class:`app.live.pipeline.LivePipeline` run in a child process (see the module
    docstring). Arguments as :class:`~app.live.pipeline.LivePipeline`'s (``refiner``: the
    child builds the same, from its :class:`~app.live.seams.RefinerSpec`; this one is
    not used here); ``surface_max_w``: the refined depth comes back shrunk (nearest) to
    at most this width (None: as it is); ``stall_s``, ``show_stall_s``: the watchdog's
    limits (None: off); ``restarts``: how often in a row a child that died is started again;
    ``safety``: the :class:`~app.live.safety.SafetyConfig` (the child's masking, and the
    fail-closed blank here; None: the defaults)."""

    def __init__(self, source, projector, cal, content, method: str = "geometric", view=None,
                 freeze_surface: bool = False, on_disconnect: str = "freeze", px_per_mm: float = 5.0,
                 surface_max_w: int | None = None, window: int = 120, refiner=None,
                 stall_s: float | None = 0.75, show_stall_s: float | None = 1.0, restarts: int = 3,
                 safety=None) -> None:
        from app.live.pipeline import check_area_size
        from app.live.safety import RemoteSafety, SafetyConfig
        from app.surface.area import ProjectionArea
        from app.warp import ContentGrid, Orthographic

        if on_disconnect not in ("freeze", "blank"):
            raise ValueError(f"on_disconnect must be 'freeze' or 'blank', got {on_disconnect!r}")
        if method not in ("geometric", "paper"):
            raise ValueError(f"method must be 'geometric' or 'paper', got {method!r}")
        view = view or Orthographic()
        if method != "geometric" and not isinstance(view, Orthographic):
            raise ValueError("the paper's method has no viewing model (it is orthographic by construction)")
        self.source = source
        self.projector = projector
        self.cal = cal
        spec = RefinerSpec.default() if refiner is None else RefinerSpec.of(refiner)   # TypeError if not one
        self.area = ProjectionArea.from_calibration(cal)   # raises where the calibration has no area
        check_area_size(self.area.size_mm, px_per_mm)
        self.grid = ContentGrid.for_area(self.area.size_mm, px_per_mm)
        #: the refiner the child refines with (its spec travels; this object stays here, unused)
        self.refiner: Refiner = spec.build() if refiner is None else refiner
        #: the child's warper as it reports it: its grid once built, the maps of the frame shown last
        self.warper = WarpReport(method, view)
        self.on_disconnect = on_disconnect
        self._freeze = bool(freeze_surface)
        self._content = content
        self._content_id = 0
        self._contents: dict[int, object] = {}
        if safety is not None and not isinstance(safety, SafetyConfig):
            raise TypeError(f"safety must be an app.live.safety.SafetyConfig, got {type(safety).__name__}")
        #: the child masks; here the fail-closed blank runs again on what reaches the projector
        self.safety = RemoteSafety(safety, send=lambda policy: self._send(("safety_policy", policy)))
        self._safety_watch = None
        self._settings = dict(method=method, on_disconnect=on_disconnect, px_per_mm=px_per_mm,
                              surface_max_w=surface_max_w, window=window, refiner=spec, safety=self.safety.config)
        self.frames = 0
        self.connected = True
        self.last_error: str | None = None
        #: what the source reported of itself (damage of a recording), newest last
        self.notices: deque[str] = deque(maxlen=20)
        self.surface_mm: np.ndarray | None = None
        #: the part of the depth frame that is refined (x0, y0, x1, y1), once the child is ready
        self.depth_roi: tuple[int, int, int, int] | None = None
        self.shown_coarse = None
        #: the frame set sent to the child last (its colour frame is the camera's view)
        self.last_frameset = None
        self.shown_frameset = None
        self._child_stats: dict = {}
        self._stats_lock = threading.Lock()
        self._latency = deque(maxlen=window)
        #: camera frame -> projector (app/live/latency.py), as LivePipeline's
        self.e2e = LatencyMeter(window)
        self.shown_captured_s: float | None = None
        self.shown_mask: np.ndarray | None = None
        self._shown_at = deque(maxlen=window)
        self._sent: dict[int, tuple[object, float]] = {}    # frame id -> (frame set, read at)
        self._next_id = 0
        # everything for the child goes through the sender thread (no thread here ever
        # blocks on the pipe): commands in order, and the newest frame only
        self._out_cv = threading.Condition()
        self._commands: deque = deque()
        self._frame_msg = None
        self._sender: threading.Thread | None = None
        self._dead = False
        self._content_lock = threading.Lock()
        self._stop = threading.Event()
        self._proc = None
        self._conn = None
        self._reader: threading.Thread | None = None
        self._receiver: threading.Thread | None = None
        self._slots: np.memmap | None = None
        self._path: str | None = None
        self._ready = threading.Event()
        self._faults = FaultLog()
        self._stall_s = None if stall_s is None else float(stall_s)
        self._show_stall_s = None if show_stall_s is None else float(show_stall_s)
        self._restarts_max = int(restarts)
        self._restarts = 0
        self._restarts_in_row = 0
        self._spawned_at: float | None = None     # monotonic: the child running now was started
        self._restart_at: float | None = None     # monotonic: when to start a dead child again
        self._watchdog: Watchdog | None = None
        self._watch_from: float | None = None     # monotonic: the child became ready
        self._last_read_t: float | None = None
        self._last_sent_t: float | None = None
        self._last_shown_t: float | None = None
        self._camera_lost = False

    # --- control --------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the child and the threads here; returns at once (frames follow once the
        child is ready). ``RuntimeError`` (with nothing left behind) if it cannot."""
        if self._proc is not None:
            raise RuntimeError("the live pipeline is already running")
        self._stop.clear()
        self._restarts = self._restarts_in_row = 0
        self._restart_at = None
        self._spawn()
        if self._watchdog is None:
            self._watchdog = Watchdog(self._watch).start()
        if self._safety_watch is None and self.safety.config.blank_after_s is not None:
            from app.live.safety import SafetyWatch

            self._safety_watch = SafetyWatch(self.safety, self.projector).start()

    def _spawn(self, again: bool = False) -> None:
        """Start the child and the threads that talk to it (at start, and ``again`` after it
        died: then ``connected`` turns True, and the ``child`` fault clears, with its first frame)."""
        w, h = self.projector.size
        self._ready.clear()
        self._watch_from = self._last_read_t = self._last_sent_t = self._last_shown_t = None
        self._dead = False
        if not again:
            self.connected, self.last_error = True, None
        with self._out_cv:
            self._commands.clear()
            self._frame_msg = None
        self._contents = {}
        child = None
        try:
            fd, self._path = tempfile.mkstemp(prefix="omnisurface-live-", suffix=".frames",
                                              dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
            try:
                if hasattr(os, "posix_fallocate"):   # the room now, or a clear error (not a crash later)
                    os.posix_fallocate(fd, 0, SLOTS * h * w * 3)
            finally:
                os.close(fd)
            self._slots = np.memmap(self._path, np.uint8, "r+", shape=(SLOTS, h, w, 3))
            ctx = mp.get_context("spawn")
            self._conn, child = ctx.Pipe()
            self.set_content(self._content)   # the first command: not in the start arguments, which
            # are written to the child while it imports (the GUI thread would wait with a large image)
            settings = dict(self._settings, view=self.warper.view)
            proc = ctx.Process(target=_serve, name="omnisurface-live",
                               args=(child, self._path, (w, h), self.cal, self._freeze, settings), daemon=True)
            proc.start()
        except Exception as exc:
            for c in (self._conn, child):
                if c is not None:
                    c.close()
            self._conn, self._slots = None, None
            self._unlink()
            raise RuntimeError(f"the live pipeline's process could not start: {exc}") from exc
        self._proc = proc
        self._spawned_at = time.monotonic()
        child.close()
        self._receiver = threading.Thread(target=self._receive_loop, name="live-receiver", daemon=True)
        self._sender = threading.Thread(target=self._send_loop, args=(self._conn,), name="live-sender", daemon=True)
        self._reader = threading.Thread(target=self._read_loop, name="live-reader", daemon=True)
        for th in (self._receiver, self._sender, self._reader):
            th.start()

    def wait_ready(self, timeout_s: float = 120.0) -> bool:
        """Wait until the child has built its warp (tests; the GUI never waits)."""
        return self._ready.wait(timeout_s)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the child and the threads here, within about ``timeout_s`` in all (a
        child that does not stop by then is terminated)."""
        end = time.monotonic() + timeout_s
        left = lambda: max(0.05, end - time.monotonic())  # noqa: E731
        self._stop.set()
        if self._safety_watch is not None:
            self._safety_watch.stop()
            self._safety_watch = None
        if self._watchdog is not None:
            self._watchdog.stop(left())        # after a restart it may be doing
            self._watchdog = None
        self._halt(left)

    def _halt(self, left) -> None:
        """End the child and the threads that talk to it (``left()``: seconds still allowed)."""
        if self._reader is not None:
            self._reader.join(left())
        self._send(("stop", None))
        if self._receiver is not None:
            self._receiver.join(left())          # until the child says it stopped (or is gone)
        if self._proc is not None:
            self._proc.join(left())
            if self._proc.is_alive():
                self._proc.terminate()           # its pipe closes: the receiver ends too
                self._proc.join(2.0)
        if self._receiver is not None:
            self._receiver.join(2.0)
        with self._out_cv:
            self._commands.append((None, None))  # the sender's end
            self._out_cv.notify_all()
        if self._sender is not None:
            self._sender.join(2.0)
        if self._conn is not None:
            self._conn.close()
        self._reader = self._receiver = self._sender = self._proc = self._conn = None
        self._slots = None
        self._unlink()

    def _unlink(self) -> None:
        if self._path is not None:
            try:
                os.unlink(self._path)
                self._path = None
            except FileNotFoundError:
                self._path = None
            except OSError:       # (Windows: still mapped) tried again at stop
                pass

    def _send(self, msg, frame: bool = False) -> None:
        """Queue ``msg`` (a tuple, or ``(kind, pickled)``) for the child, pickled here on
        the caller's thread. A frame replaces a frame not sent yet, a content a content
        not sent yet; nothing is queued once the child is gone."""
        kind, data = (msg[0], _dumps(msg)) if not isinstance(msg[1], bytes) else msg
        with self._out_cv:
            if self._dead:
                return
            if frame:
                self._frame_msg = data
            else:
                if kind == "content":
                    self._commands = deque(c for c in self._commands if c[0] != "content")
                self._commands.append((kind, data))
            self._out_cv.notify_all()

    def _send_loop(self, conn) -> None:
        while True:
            with self._out_cv:
                while not self._commands and self._frame_msg is None:
                    self._out_cv.wait()
                if self._commands:
                    kind, data = self._commands.popleft()
                    if kind is None:
                        return
                else:
                    data, self._frame_msg = self._frame_msg, None
            try:
                conn.send_bytes(data)
            except (OSError, ValueError):    # the child is gone
                self._gone("the live pipeline's process ended unexpectedly")
                return

    def _gone(self, why: str) -> None:
        """The child is gone (not stopped by us): nothing more is sent; said; blanked
        when the output blanks on a disconnect."""
        with self._out_cv:
            first = not self._dead
            self._dead = True
            self._commands.clear()
            self._frame_msg = None
        if self._stop.is_set() or not first:
            return
        self.connected = False
        self.last_error = why
        self._faults.raise_fault("child", why)
        now = time.monotonic()
        if self._spawned_at is not None and now - self._spawned_at >= RESTART_RESET_S:
            self._restarts_in_row = 0           # it ran a good while: a new row of restarts
        if self._restarts_in_row < self._restarts_max:
            self._restart_at = now + 0.5
        if self.on_disconnect == "blank":
            show_black(self.projector)

    def _fault(self, kind: str, message: str) -> None:
        """Report a fault here; one that keeps frames from being shown blanks (``"blank"``)."""
        self.last_error = message
        if self._faults.raise_fault(kind, message) and kind in ("frame", "show") and self.on_disconnect == "blank":
            show_black(self.projector)

    def _watch(self) -> None:
        """The watchdog (every 50 ms while running): a dead child started again; a stall;
        frames sent to the child but none shown."""
        now = time.monotonic()
        if self._restart_at is not None and now >= self._restart_at and not self._stop.is_set():
            self._restart_at = None
            self._restarts += 1
            self._restarts_in_row += 1
            self._halt(lambda: 2.0)
            if self._stop.is_set():
                return
            try:
                self._spawn(again=True)
            except RuntimeError as exc:
                self._faults.raise_fault("child", str(exc))
                if self._restarts_in_row < self._restarts_max:
                    self._restart_at = time.monotonic() + 0.5
            return
        ready = self._watch_from
        if ready is None or self._dead or self._camera_lost:
            return
        check_stalls(self._faults, self._fault, now, ready, self._last_read_t, self._last_sent_t,
                     self._last_shown_t, self._stall_s, self._show_stall_s,
                     "frames go to the live pipeline's process but none came back")

    # --- what the GUI and the API change ---------------------------------------------------------
    @property
    def content(self):
        return self._content

    def set_content(self, content) -> None:
        """Show ``content`` from the next frame on. ``TypeError`` if it cannot be sent to
        the child (it must pickle: every content of :mod:`app.content` does)."""
        with self._content_lock:
            cid = self._content_id + 1
            data = _dumps(("content", (cid, _portable(content))))
            self._content = content
            self._content_id = cid
            self._contents = {k: v for k, v in self._contents.items() if k > cid - 8}
            self._contents[cid] = content
            self._send(("content", data))

    @property
    def view(self):
        return self.warper.view

    def set_view(self, view) -> None:
        from app.warp import Orthographic

        view = view or Orthographic()
        if self.warper.method != "geometric":
            if not isinstance(view, Orthographic):
                raise ValueError("the paper's method has no viewing model (it is orthographic by construction)")
            return
        self.warper.view = view
        self._send(("view", view))

    @property
    def freeze_surface(self) -> bool:
        return self._freeze

    @freeze_surface.setter
    def freeze_surface(self, on: bool) -> None:
        self._freeze = bool(on)
        self._send(("freeze", self._freeze))

    # --- threads here -------------------------------------------------------------------------------
    def _read_loop(self) -> None:
        while not self._ready.is_set():            # frames before the child can take them are of no use
            if self._stop.wait(0.05) or (self._proc is not None and not self._proc.is_alive()):
                return
        fails = 0
        while not self._stop.is_set() and not self._dead:
            try:
                fs = self.source.read(0.5)
            except TimeoutError:
                continue
            except DeviceDisconnected as exc:
                self.connected = False
                self.last_error = str(exc) or type(exc).__name__
                self._faults.raise_fault("disconnected", f"camera lost: {self.last_error}")
                if not self._camera_lost:
                    self._camera_lost = True
                    self._send(("disconnected", self.last_error))
                    if self.on_disconnect == "blank":   # here at once, not after the child's round trip
                        self.safety.blank(self.projector, f"camera lost: {self.last_error}", force=True)
                if source_ended(exc, self.source):
                    return                  # a recording that ended does not come back
                self._stop.wait(0.1)        # asked again: a ResilientSource reopens the camera
                continue
            except Exception as exc:        # a driver error: reported, asked again
                fails += 1
                self._fault("read", f"camera read failed: {describe(exc)}")
                self._stop.wait(backoff_s(fails))
                continue
            problem = frame_problem(fs, self.cal.depth.size)
            if problem is not None:         # refused here, before it travels
                fails += 1
                self._fault("frame", f"frame refused: {problem}")
                self._stop.wait(backoff_s(fails))
                continue
            fails = 0
            self._last_read_t = time.monotonic()
            self._camera_lost = False
            if not self._dead:
                self.connected = True
            for k in ("read", "stall", "disconnected", "frame"):
                self._faults.clear(k)
            t = time.perf_counter()
            take = getattr(self.source, "take_notices", None)
            for note in (take() if take is not None else ()):     # a damaged recording: the fault line
                self.notices.append(note)
                self.last_error = note
            self._next_id += 1
            fid = self._next_id
            self.last_frameset = fs
            with self._stats_lock:
                self._sent[fid] = (fs, t)
                for old in [k for k in self._sent if k < fid - 8]:
                    del self._sent[old]       # dropped by the child (it keeps only the newest)
            self._send(("frame", (fid, fs.depth_raw, float(fs.depth_unit_mm))), frame=True)
            self._last_sent_t = time.monotonic()

    def _receive_loop(self) -> None:
        conn, slots = self._conn, self._slots
        while True:
            try:
                kind, arg = conn.recv()
            except (EOFError, OSError):
                self._gone("the live pipeline's process ended unexpectedly")
                return
            if kind == "ready":
                self.warper.us, self.warper.vs, self.depth_roi = arg
                self._watch_from = time.monotonic()
                self._ready.set()
                self._unlink()            # both processes have it mapped: nothing left behind
            elif kind == "shown":
                self._shown(arg, slots)
            elif kind == "blank":         # the child blanked (its fail-closed rule, or a fault): always shown
                self.safety.blank(self.projector, f"the live process blanked: {arg}", force=True)
            elif kind == "content_used":
                c = self._contents.get(arg)
                if isinstance(c, ShownReporting):
                    c.mark_shown()        # tells whoever waits that it is shown now
            elif kind == "error":         # the child could not go on: "stopped" follows
                self._gone(arg)
            elif kind == "note":
                self.last_error = arg
            elif kind == "fault":         # the child's pipeline: a fault, or one that is over
                if arg["kind"] == "recovered":
                    self._faults.clear(arg.get("of", ""))
                else:
                    self._fault(arg["kind"], arg["message"])
            elif kind == "stopped":
                self._gone("the live pipeline's process stopped by itself")   # (said only if not asked)
                return

    def _shown(self, arg, slots) -> None:
        slot, fid, coarse, coarse_plane, surface, stats = arg
        with self._stats_lock:
            fs, t_read = self._sent.pop(fid, (None, None))
        if stats is not None:
            self._child_stats = stats
        if self._camera_lost and self.on_disconnect == "blank":
            self._send(("free", slot))   # made before the camera went away, arriving after: it stays black
            return
        if self.safety.stale(t_read):    # too late (or of no known age): black instead, once
            self._send(("free", slot))
            age = ("of no known age" if t_read is None
                   else f"{1000 * (time.perf_counter() - t_read):.0f} ms after its depth frame")
            self.safety.blank(self.projector, f"a frame from the live process came {age}")
            return
        if t_read is not None:
            self.safety.fresh(t_read)    # before show: the fast check must not blank this frame
        if stats is not None:
            self.safety.report(stats.get("safety"))
        self.shown_coarse = self.warper.coarse = coarse
        self.warper.coarse_plane = coarse_plane
        if surface is not None:
            self.surface_mm = surface
        if fs is not None:
            self.shown_frameset = fs
        captured = capture_time_s(fs, t_read) if t_read is not None else None
        self.shown_captured_s = captured
        self.shown_mask = stats.get("mask") if stats is not None else None
        try:
            self.projector.show(slots[slot])
            self.shown_captured_s = None      # (a black shown by the fail-closed rule has no capture time)
            if self.e2e.at == "show":
                self.e2e.record(captured)
        except Exception as exc:   # that frame is not shown; the next may be
            self._fault("show", f"the projector failed to show the frame: {describe(exc)}")
            return
        finally:
            self._send(("free", slot))
        self._last_shown_t = time.monotonic()
        if self._dead is False and not self._camera_lost:
            self.connected = True
        for k in ("show", "stuck", "child"):
            self._faults.clear(k)
        t = time.perf_counter()
        with self._stats_lock:
            if t_read is not None:
                self._latency.append(1000.0 * (t - t_read))
            self._shown_at.append(t)
            self.frames += 1

    # --- figures ---------------------------------------------------------------------------------------
    def stats(self) -> dict:
        """As :meth:`app.live.pipeline.LivePipeline.stats`: the child's stage times; fps, latency
        (from the camera read here to ``projector.show`` here) and counters from here."""
        with self._stats_lock:
            shown = list(self._shown_at)
            latency = list(self._latency)
        child = self._child_stats
        fps = (len(shown) - 1) / (shown[-1] - shown[0]) if len(shown) > 1 and shown[-1] > shown[0] else None
        from app.live.pipeline import STAGES

        return {"stages_ms": child.get("stages_ms", {k: None for k in STAGES}), "fps": fps,
                "latency_ms": float(np.median(latency)) if latency else None, "end_to_end": self.e2e.summary(),
                "frames": self.frames,
                "dropped": max(0, self._next_id - self.frames - len(self._sent)), "connected": self.connected,
                "last_error": self.last_error or child.get("last_error"), "notices": list(self.notices),
                "method": self.warper.method, "restarts": self._restarts, "safety": self.safety.state(),
                **self._faults.stats()}


def _dumps(msg) -> bytes:
    """``msg`` pickled as ``Connection.send`` would (the child's ``recv`` reads it)."""
    from multiprocessing.reduction import ForkingPickler

    try:
        return bytes(ForkingPickler.dumps(msg))
    except Exception as exc:  # pickle raises several kinds; the caller gets one
        raise TypeError(f"{msg[0]} cannot be sent to the live pipeline's process: {exc}") from None


def _portable(content):
    """``content`` as it can travel to the child: a content that wants to be told when
    it is first shown (a :class:`~app.live.seams.ShownReporting`, the robot API's) goes
    without its ``on_shown`` (its first use is reported back, and the original here is told)."""
    if not isinstance(content, ShownReporting) or content.on_shown is None:
        return content
    c = copy.copy(content)
    c.on_shown = None
    return c


# --- the child -----------------------------------------------------------------------------------------
class _Told:
    """A content that reports its first render to the parent, then renders as itself."""

    def __init__(self, cid: int, content, report) -> None:
        self.cid, self.content, self.report = cid, content, report
        self._told = False

    def render(self, grid):
        if not self._told:
            self._told = True
            self.report(self.cid)
        return self.content.render(grid)


class _Depth:
    """The part of a frame set the pipeline uses."""

    def __init__(self, fid: int, depth_raw: np.ndarray, unit_mm: float) -> None:
        self.fid = fid
        self.depth_raw = depth_raw
        self.depth_unit_mm = unit_mm

    @property
    def depth_mm(self) -> np.ndarray:
        return self.depth_raw.astype(np.float32) * np.float32(self.depth_unit_mm)


class _PipeSource:
    """The child's frame source: the newest depth frame the parent sent."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._newest = None
        self._gone: str | None = None
        self.closed = False

    def put(self, item) -> None:
        with self._cv:
            self._newest = item
            self._gone = None         # frames again: the camera is back
            self._cv.notify_all()

    def gone(self, why: str) -> None:
        with self._cv:
            self._gone = why
            self._cv.notify_all()

    def read(self, timeout_s: float = 1.0):
        with self._cv:
            if self._newest is None and self._gone is None:
                self._cv.wait(timeout_s)
            item, self._newest = self._newest, None
            if item is None:
                if self._gone is not None:
                    raise DeviceDisconnected(self._gone)
                raise TimeoutError("no frame from the parent")
            return item


class _SlotOutput:
    """The child's projector: copies each frame into a free slot of the shared file and
    tells the parent, with what belongs with the frame."""

    def __init__(self, slots: np.ndarray, size, send) -> None:
        self.slots = slots
        self.size = tuple(size)
        self.send = send
        self.pipeline = None
        self.surface_max_w: int | None = None
        self._free = set(range(len(slots)))
        self._cv = threading.Condition()
        #: frames not shown because the parent held every slot
        self.skipped = 0

    def free(self, slot: int) -> None:
        with self._cv:
            self._free.add(slot)
            self._cv.notify_all()

    def show_black(self) -> None:
        """Black (:func:`app.live.watchdog.show_black`): the parent is told, and blanks its projector."""
        p = self.pipeline
        why = p.safety.state()["why"] if p is not None else ""
        self.send(("blank", why or "black"))

    def show(self, image: np.ndarray) -> None:
        with self._cv:
            if not self._free:
                self._cv.wait(1.0)
            if not self._free:
                self.skipped += 1      # the parent is stuck: this frame is not shown
                return
            slot = self._free.pop()
        img = np.asarray(image)
        if img.ndim == 2:
            img = img[:, :, None]
        np.copyto(self.slots[slot], img)
        p = self.pipeline
        if p is None:         # (a frame shown before the pipeline is made: nothing goes with it)
            self.send(("shown", (slot, None, None, None, None, None)))
            return
        fs = p.shown_frameset           # a _Depth (or None before the first frame)
        s = p.stats()                   # the stage times so far (this frame's are added once show returns)
        stats = {"stages_ms": s["stages_ms"], "last_error": s["last_error"], "safety": s["safety"],
                 "mask": p.shown_mask}    # (a small bool grid, only while someone is cut out)
        self.send(("shown", (slot, fs.fid if fs is not None else None, p.shown_coarse, p.warper.coarse_plane,
                             _shrunk(p.surface_mm, self.surface_max_w), stats)))


def _shrunk(surface, max_w):
    if surface is None or max_w is None or surface.shape[1] <= max_w:
        return surface
    f = -(-surface.shape[1] // max_w)
    return np.ascontiguousarray(surface[::f, ::f])


def _serve(conn, path: str, size, cal, freeze: bool, settings: dict) -> None:  # in the child
    from app.system.threads import lower_process

    lower_process()   # every thread of the child (numpy's too), and all it starts, yield the CPU to the GUI
    send_lock = threading.Lock()

    def send(msg) -> None:
        with send_lock:
            try:
                conn.send(msg)
            except (OSError, ValueError):
                pass

    commands: deque = deque()
    content = None
    while content is None:   # the first content comes first; anything else before it waits
        try:
            kind, arg = conn.recv()
        except (EOFError, OSError):
            return
        if kind == "content":
            content = arg
        elif kind == "stop":
            send(("stopped", None))
            return
        else:
            commands.append((kind, arg))
    try:
        from app.live.pipeline import LivePipeline

        w, h = size
        slots = np.memmap(path, np.uint8, "r+", shape=(SLOTS, h, w, 3))
        source = _PipeSource()
        out = _SlotOutput(slots, size, send)
        out.surface_max_w = settings.get("surface_max_w")
        report = lambda cid: send(("content_used", cid))  # noqa: E731
        cid, c = content
        # its faults go to the parent; the parent's watchdog sees stalls and a stuck child
        pipe = LivePipeline(source, out, cal, _Told(cid, c, report), refiner=settings["refiner"].build(),
                            method=settings["method"],
                            view=settings["view"], px_per_mm=settings["px_per_mm"],
                            on_disconnect=settings["on_disconnect"], freeze_surface=freeze,
                            window=settings["window"], stall_s=None, show_stall_s=None,
                            on_fault=lambda entry: send(("fault", entry)), safety=settings.get("safety"))
        out.pipeline = pipe
    except Exception as exc:  # reported to the parent as text
        send(("error", f"the live pipeline could not start: {type(exc).__name__}: {exc}"))
        send(("stopped", None))
        return
    send(("ready", (pipe.warper.us, pipe.warper.vs, tuple(int(v) for v in pipe.depth_roi))))
    cv = threading.Condition()

    def receive() -> None:   # frames and freed slots at once; the rest in order to the main thread
        from multiprocessing.reduction import ForkingPickler

        while True:
            try:
                data = conn.recv_bytes()
            except (EOFError, OSError):
                kind, arg = "stop", None
            else:
                try:
                    kind, arg = ForkingPickler.loads(data)
                except Exception as exc:   # one message that does not unpickle: said, skipped
                    send(("note", f"a message to the live pipeline was lost: {type(exc).__name__}: {exc}"))
                    continue
            if kind == "frame":
                source.put(_Depth(*arg))
            elif kind == "free":
                out.free(arg)
            else:
                with cv:
                    commands.append((kind, arg))
                    cv.notify_all()
                if kind == "stop":
                    return

    threading.Thread(target=receive, name="live-child-receiver", daemon=True).start()
    pipe.start()
    try:
        while True:
            with cv:
                while not commands:
                    cv.wait()
                kind, arg = commands.popleft()
            if kind == "content":
                cid, c = arg
                pipe.set_content(_Told(cid, c, report))
            elif kind == "view":
                try:
                    pipe.set_view(arg)
                except ValueError as exc:   # checked in the parent already; said, not fatal
                    send(("note", str(exc)))
            elif kind == "freeze":
                pipe.freeze_surface = bool(arg)
            elif kind == "safety_policy":
                try:
                    pipe.safety.set_policy(arg)
                except ValueError as exc:   # checked in the parent already; said, not fatal
                    send(("note", str(exc)))
            elif kind == "disconnected":
                source.gone(arg)
            elif kind == "stop":
                break
    except Exception as exc:  # the parent is told why this process ends
        send(("error", f"the live pipeline failed: {type(exc).__name__}: {exc}"))
    finally:
        pipe.stop()
        send(("stopped", None))
