"""``omnisurface bench --gui``: the operator GUI's Live, measured as the operator runs it.

    omnisurface bench --gui [--fps 90] [--seconds 20] [--scale 1.0] [--runs 1] [--threads]
                            [--no-watch] [--json]

The real window (:func:`ui.app.build_window`) on the virtual rig (wavy wall) at ``--scale``,
with the rig's true calibration and its projection area, offscreen with two screens (the
operator's and a 1920x1080 projector, on which the projector window is open and paints
every frame) unless ``QT_QPA_PLATFORM`` says otherwise (``xcb`` under an X server: the
projector window goes on the last screen). The depth stream is a few of the rig's frame
sets replayed at ``--fps`` (:class:`PacedReplay`: each due 1/fps after the last, as from a
camera; the rig itself renders 5-25 fps here), each stamped with its due time as its capture
time. Live runs its pipeline as the app does, in its child process (``--threads``: on
threads of the GUI's process). The replay does not look at the rig's projector, so the
frames are not handed to it (a copy of each frame to the rig's process that a real set-up
does not make; ``--feed-rig``: they are).

Per run, first ``seconds / 2`` with nothing of ours running (the host's own stalls), then
``seconds`` of Live. Printed (medians over the runs; ``max_over_runs``: the worst run's):

* ``input_fps``: frame sets the camera (the replay) delivered per second;
* ``shown_fps``: new frames painted in the projector window per second (``blank_fps``: the
  black frames the fail-closed rule painted instead of frames too old, not counted there);
* ``latency_ms_median``, ``latency_ms_p95``: from each painted frame's capture time to the
  end of its paint in the projector window (:mod:`app.live.latency`; the display's scan-out
  and the projector's own lag come on top);
* ``gui_stall_ms_max``: the GUI thread's worst stall while Live runs (a 5 ms timer's
  lateness, :class:`ui.workers.LagProbe`), raw; ``gui_stall_unexplained_ms``: the same less
  the longest pause of the machine itself inside it (real-time watchers per CPU,
  :class:`app.system.host_pauses.HostPauseWatch`; ``--no-watch``: none), ``host_pause_ms``
  the longest such pause, and ``idle_stall_ms_max`` the worst stall with nothing of ours
  running: the host's own figure beside ours (docs/gui-responsiveness.md). The watchers
  themselves cost the pipeline frames on 2 cores (they wake every 0.5 ms at real-time
  priority): take the rates and latencies from a ``--no-watch`` run;
* ``pipeline_fps``: frames the pipeline handed to the GUI per second; ``pipeline_latency_ms``:
  its median from the camera read to that hand-over (the part of the latency before the
  GUI); ``paint_ms_median``: the projector window's paint of a frame; ``child_stages_ms``:
  the pipeline's stage times (last run).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

#: the offscreen platform's screens: the operator's and a 1920x1080 projector
SCREENS = {"screens": [
    {"name": "main", "x": 0, "y": 0, "width": 1400, "height": 860, "dpr": 1.0},
    {"name": "projector", "x": 1400, "y": 0, "width": 1920, "height": 1080, "dpr": 1.0},
]}


def use_two_screens() -> None:
    """Offscreen with :data:`SCREENS`, unless ``QT_QPA_PLATFORM`` is set already (call
    before the QApplication is made)."""
    if "QT_QPA_PLATFORM" in os.environ:
        return
    cfg = os.path.join(tempfile.mkdtemp(prefix="omnisurface-screens-"), "screens.json")
    with open(cfg, "w") as f:
        json.dump(SCREENS, f)
    os.environ["QT_QPA_PLATFORM"] = f"offscreen:configfile={cfg}"


class PacedReplay:
    """A frame source that replays ``n`` frame sets read from ``source`` at ``fps`` (the
    next one is due 1/fps after the last was due, as from a camera; a reader that falls
    behind gets the due one at once, and the ones it missed are gone, as on a camera), with
    fresh timestamps, frame numbers and, as ``host_time_s``, the due time. Everything else
    (identity, models, ...) is the wrapped source's. ``reads``: frame sets delivered."""

    def __init__(self, source, fps: float, n: int = 6) -> None:
        import dataclasses

        self._source = source
        self._sets = [source.read(30.0) for _ in range(n)]
        self._replace = dataclasses.replace
        self._period = 1.0 / fps
        self._due = time.perf_counter()
        self._i = 0
        self.reads = 0

    def __getattr__(self, name):
        return getattr(self._source, name)

    def read(self, timeout_s: float = 1.0):
        self._due = max(self._due + self._period, time.perf_counter() - self._period)
        wait = self._due - time.perf_counter()
        if wait > timeout_s:
            time.sleep(timeout_s)
            raise TimeoutError("no frame in time")
        if wait > 0:
            time.sleep(wait)
        fs = self._sets[self._i % len(self._sets)]
        self._i += 1
        self.reads += 1
        t = self._due * 1000.0
        return self._replace(fs, color_timestamp_ms=t, depth_timestamp_ms=t, color_frame_number=self._i,
                             depth_frame_number=self._i, host_time_s=self._due)

    def close(self) -> None:
        self._source.close()


def probed(spin, seconds: float, watch: bool, prefix: str) -> dict:
    """The lag probe over ``seconds`` of the event loop, with the host-pause watchers when
    ``watch``: ``{prefix}_worst_ms``, ``_p99_ms``, and with the watchers ``_unexplained_ms``,
    ``_strict_ms``, ``_host_pause_ms`` and ``realtime``; ``_worst_stalls``: the worst three."""
    from app.system.host_pauses import HostPauseWatch
    from ui.workers import LagProbe

    probe = LagProbe(5)
    w = HostPauseWatch().start() if watch else None
    probe.start()
    spin(seconds)
    probe.stop()
    row = {f"{prefix}_worst_ms": probe.worst_ms, f"{prefix}_p99_ms": probe.percentile_ms(99)}
    if w is not None:
        w.stop()
        row.update({f"{prefix}_unexplained_ms": probe.worst_unexplained_ms(w.pauses),
                    f"{prefix}_strict_ms": probe.worst_unexplained_ms(w.pauses, strict=True),
                    f"{prefix}_host_pause_ms": w.worst_pause_ms(), "realtime": w.realtime})
    row[f"{prefix}_worst_stalls"] = probe.breakdown(3, w.pauses if w is not None else None)
    return row


def make_spin(app):
    def spin(seconds: float, cond=None, timeout_s: float = 120.0) -> None:
        """The app's own event loop for ``seconds``, or until ``cond()`` (at most ``timeout_s``)."""
        from PySide6.QtCore import QEventLoop, QTimer

        if cond is None:
            loop = QEventLoop()
            QTimer.singleShot(int(seconds * 1000), loop.quit)
            loop.exec()
            return
        end = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > end:
                raise TimeoutError("the GUI did not get there in time")
            app.processEvents()
            time.sleep(0.001)
    return spin


def open_window(app, scale: float, settings_dir: str):
    """The operator window on the virtual rig at ``scale``, connected, with the projector
    window open on the last screen (if there are two)."""
    import types

    from PySide6.QtCore import QSettings

    from ui.app import build_window

    spin = make_spin(app)
    screens = app.screens()
    opts = types.SimpleNamespace(rig="sim", surface="wavy", projector_screen=screens[-1].name() if len(screens) > 1
                                 else None, calib=None, live=False, sim_scale=scale)
    settings = QSettings(os.path.join(settings_dir, "s.ini"), QSettings.Format.IniFormat)
    win = build_window(opts, app, settings)
    win.show()
    page = win.devices_page
    page.connect_device()
    spin(0, lambda: page.preview.frames_shown >= 3)
    if opts.projector_screen is not None:
        win.controller.open_projector()
        spin(0.5)
    return win, spin


def to_live(win) -> None:
    """The rig's true calibration (with the projection area detected on an identical rig)
    in the session, on the Live step."""
    from app.session import mark_steps_from_calibration
    from app.sim import VirtualRig
    from app.surface.area import detect_projection_area

    s = win.session
    if s.calibration is None:
        twin = win.controller.device.rig
        ref = VirtualRig(twin.surface, twin.config)
        cal = ref.truth.calibration()
        detect_projection_area(ref.camera, ref.projector, cal)
        s.set_calibration(cal, dirty=False)
        mark_steps_from_calibration(s, cal, "the rig's truth")
        s.set_current_step("live")


def live_run(win, spin, seconds: float, watch: bool, threads: bool = False, poll: bool = False) -> dict:
    """One run (see the module docstring): the host's idle stalls, then Live for ``seconds``."""
    import numpy as np

    to_live(win)
    page = win.live_page
    page.pipeline_in_child = not threads
    page.wake_on_frame = not poll
    win.controller.pause_preview()  # nothing runs: the host's own noise
    idle = probed(spin, seconds / 2, watch, "idle")
    idle.pop("idle_worst_stalls")
    if not page.start():
        raise RuntimeError(f"Live did not start: {page.note.text()}")
    spin(0, lambda: page.pipeline.frames >= 2)
    src = win.controller.device.source
    pwin = win.controller.window
    paints: list = []
    record = pwin.on_painted

    def painted(captured_s):
        paints.append((time.perf_counter(), captured_s))
        if record is not None:
            record(captured_s)

    pwin.on_painted = painted
    reads0 = getattr(src, "reads", None)
    f0, v0 = page.pipeline.frames, page.views_shown
    t0 = time.perf_counter()
    live = probed(spin, seconds, watch, "live")
    dt = time.perf_counter() - t0
    pwin.on_painted = record
    st = page.pipeline.stats()
    paint_ms = list(pwin.paint_ms)[-len(paints):] if paints else []
    lat = np.array([1000.0 * (t - c) for t, c in paints if c is not None])
    row = {**idle, **live, "realtime": idle.get("realtime", False) and live.get("realtime", False),
           "input_fps": (src.reads - reads0) / dt if reads0 is not None else None,
           "shown_fps": lat.size / dt, "blank_fps": (len(paints) - lat.size) / dt,
           "latency_ms_median": float(np.median(lat)) if lat.size else None,
           "latency_ms_p95": float(np.percentile(lat, 95)) if lat.size else None,
           "pipeline_fps": (page.pipeline.frames - f0) / dt, "views_fps": (page.views_shown - v0) / dt,
           "pipeline_latency_ms": st["latency_ms"], "paint_ms_median": float(np.median(paint_ms)) if paint_ms else None,
           "child_stages_ms": st["stages_ms"]}
    page.stop()
    return row


#: bench --gui's JSON keys: the printed name -> the run row's
KEYS = {"input_fps": "input_fps", "shown_fps": "shown_fps", "latency_ms_median": "latency_ms_median",
        "latency_ms_p95": "latency_ms_p95", "blank_fps": "blank_fps", "gui_stall_ms_max": "live_worst_ms",
        "gui_stall_unexplained_ms": "live_unexplained_ms", "host_pause_ms": "live_host_pause_ms",
        "idle_stall_ms_max": "idle_worst_ms", "pipeline_fps": "pipeline_fps", "views_fps": "views_fps",
        "pipeline_latency_ms": "pipeline_latency_ms", "paint_ms_median": "paint_ms_median"}


def run_gui_bench(fps: float = 90.0, seconds: float = 20.0, scale: float = 1.0, runs: int = 1,
                  threads: bool = False, watch: bool = True, progress=None, poll: bool = False,
                  feed_rig: bool = False) -> dict:
    """The bench (module docstring) in this process (its QApplication is made here)."""
    from PySide6.QtWidgets import QApplication

    from PySide6.QtCore import qInstallMessageHandler

    say = progress or (lambda m: None)
    use_two_screens()
    app = QApplication.instance() or QApplication(sys.argv[:1])
    # (the offscreen platform says this of every window it makes: not a finding of the bench)
    qInstallMessageHandler(lambda kind, ctx, msg: None if "propagateSizeHints" in msg else
                           print(msg, file=sys.stderr))
    say(f"opening the GUI on the virtual rig (wavy, scale {scale:g}) ...")
    win, spin = open_window(app, scale, tempfile.mkdtemp(prefix="omnisurface-bench-gui-"))
    try:
        if not win.controller.window.is_open():
            raise RuntimeError("no projector window: it needs a second screen (offscreen: leave QT_QPA_PLATFORM unset)")
        win.controller.pause_preview()
        say(f"reading 6 frame sets to replay at {fps:g} fps ...")
        win.controller.device.source = PacedReplay(win.controller.device.source, fps)
        if not feed_rig:
            win.controller.output.sink = None     # (the Live output feeds the rig through it)
        rows = []
        for k in range(runs):
            say(f"run {k + 1} of {runs}: {seconds / 2:g} s idle, {seconds:g} s Live ...")
            rows.append(live_run(win, spin, seconds, watch, threads, poll))
    finally:
        win.ask_unsaved = lambda: "discard"
        win.close()

    def med(key):
        vals = [r[key] for r in rows if r.get(key) is not None]
        return round(statistics.median(vals), 2) if vals else None

    res = {name: med(key) for name, key in KEYS.items()}
    res["max_over_runs"] = {name: round(max(r[key] for r in rows), 2) for name, key in KEYS.items()
                            if name.startswith(("gui_stall", "latency_ms_p95", "idle")) and
                            all(r.get(key) is not None for r in rows)}
    res.update(fps=fps, seconds=seconds, scale=scale, runs=runs, pipeline="threads" if threads else "process",
               gui_frames="15 ms poll" if poll else "woken per frame", rig_fed=feed_rig,
               realtime_watchers=all(r.get("realtime", False) for r in rows) if watch else None,
               projector_window=f"{win.controller.window.screen_name} {win.controller.window.size}",
               worst_stalls=rows[-1].get("live_worst_stalls"), child_stages_ms=rows[-1].get("child_stages_ms"))
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="omnisurface bench --gui", description=__doc__.split("\n\n")[0])
    ap.add_argument("--gui", action="store_true", help="(this bench)")
    ap.add_argument("--fps", type=float, default=90.0, help="the depth stream's rate (default 90)")
    ap.add_argument("--seconds", type=float, default=20.0, help="Live per run (default 20)")
    ap.add_argument("--scale", type=float, default=1.0, help="the virtual rig's resolution scale (default 1.0)")
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--threads", action="store_true", help="the pipeline on threads of the GUI's process")
    ap.add_argument("--no-watch", action="store_true", help="no host-pause watchers")
    ap.add_argument("--poll", action="store_true",
                    help="the GUI polls for frames every 15 ms instead of being woken by each (the version before)")
    ap.add_argument("--feed-rig", action="store_true",
                    help="hand every frame to the virtual rig's projector too (the replay does not need it)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    for name in ("fps", "seconds", "scale"):
        if not getattr(args, name) > 0:
            ap.error(f"--{name} must be > 0")
    if args.runs < 1:
        ap.error("--runs must be at least 1")
    say = (lambda m: print(m, file=sys.stderr, flush=True))
    try:
        res = run_gui_bench(args.fps, args.seconds, args.scale, args.runs, args.threads, not args.no_watch, say,
                            poll=args.poll, feed_rig=args.feed_rig)
    except (RuntimeError, TimeoutError) as exc:
        print(f"omnisurface bench --gui: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            if k != "worst_stalls":
                print(f"{k:26s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
