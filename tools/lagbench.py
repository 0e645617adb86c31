"""How long the GUI thread stalls while the Devices step's live preview runs, or
(``--live``) while the Live step runs the pipeline with its three views.

    python -m tools.lagbench [--live [--fps N] [--threads]] [--scale 1.0] [--seconds 4] [--runs 3] [--breakdown]
                          [--no-watch] [--json]

Offscreen with two screens (the app's and a 1920x1080 projector, on which the
projector window is open and paints every frame, as in use) unless
``QT_QPA_PLATFORM`` says otherwise (e.g. ``xcb`` under Xvfb: the projector window
goes on the last screen); the virtual rig (wavy wall) at ``--scale``. Each run
measures the timer-lag probe (a 5 ms timer on the GUI thread, in the app's event
loop) first idle (the preview stopped: nothing of ours runs), as the host's own
baseline, then with the preview (or Live) running. Prints the medians over the
runs (``max_over_runs``: the largest) of the worst stall, the 99th percentile of
tick lateness, the frames shown per second (preview; Live: the pipeline's own
fps, the frames the GUI put on the projector window, and the updates of the
three views, at most 30 a second) and the camera read time (preview);
``--breakdown`` adds each run's worst stalls with how the GUI thread spent them
(on a CPU, ready but waiting for one, asleep: see :meth:`ui.workers.LagProbe.breakdown`). ``--live``
uses the rig's true calibration with the projection area detected on an
identical rig. ``--live --fps N`` replays a few of the rig's frame sets at N
frames a second (fresh timestamps, paced on the reading thread as a camera is),
so the panel runs at a real sensor's rate (the rig itself renders 5-25 fps here).
Live runs the pipeline as the app does, in its child process
(:mod:`app.live.process`); ``--threads`` runs it on threads of the GUI's process
instead, to compare.

The machine's own pauses: on a shared virtual machine the whole process is
sometimes not run for 50-100 ms, which no code of ours can cause or prevent. A
watcher per CPU at real-time priority (:class:`app.system.host_pauses.HostPauseWatch`)
records those pauses while the probe runs. ``*_unexplained_ms`` is the worst
stall with the longest one-CPU pause inside it taken out (lenient for us),
``*_strict_ms`` the worst with only the time when every CPU was paused taken out
(lenient for the machine), ``*_host_pause_ms`` the longest pause the watchers
saw, and ``realtime`` whether they got real-time priority (without it our own
load can delay them, and their figures mean little). ``--no-watch`` leaves the
watchers out.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

# (one home: the bench --gui command's)
from ui.bench_gui import PacedReplay, open_window, probed, to_live, use_two_screens


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.lagbench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--live", action="store_true", help="measure the Live step instead of the Devices preview")
    ap.add_argument("--no-watch", action="store_true", help="no host-pause watchers")
    ap.add_argument("--threads", action="store_true",
                    help="--live: the pipeline on threads of the GUI's process (default: in its child process)")
    ap.add_argument("--breakdown", action="store_true",
                    help="also print, per run, the worst stalls with how the GUI thread spent them")
    ap.add_argument("--fps", type=float, default=None,
                    help="--live: replay the rig's frames at this rate (a sensor's, e.g. 30 or 90)")
    args = ap.parse_args(argv)
    import tempfile

    from PySide6.QtWidgets import QApplication

    use_two_screens()
    app = QApplication(sys.argv[:1])
    win, spin = open_window(app, args.scale, tempfile.mkdtemp())
    watch = not args.no_watch
    if args.fps:
        if not args.live:
            ap.error("--fps needs --live")
        win.controller.pause_preview()
        win.controller.device.source = PacedReplay(win.controller.device.source, args.fps)
    rows = [_live_run(win, spin, args.seconds, watch, args.threads) if args.live else _preview_run(win, spin, args.seconds, watch)
            for _ in range(args.runs)]
    stalls = [r.pop("live_worst_stalls") for r in rows]
    res = {k: round(statistics.median(r[k] for r in rows), 2) for k in rows[0] if k != "realtime"}
    # the medians hide the worst run: its stalls too
    res["max_over_runs"] = {k: round(max(r[k] for r in rows), 2) for k in rows[0]
                            if k.endswith(("_worst_ms", "_unexplained_ms", "_strict_ms"))}
    if watch:
        res["realtime"] = all(r["realtime"] for r in rows)
    res.update(scale=args.scale, source_fps=args.fps or "rig",
               pipeline=("threads" if args.threads else "process") if args.live else None, runs=args.runs, seconds=args.seconds, mode="live" if args.live else "preview",
               projector_window=(f"{win.controller.window.screen_name} {win.controller.window.size}"
                                 if win.controller.window.is_open() else "closed"))
    win.ask_unsaved = lambda: "discard"
    win.close()
    if args.breakdown:
        res["worst_stalls_per_run"] = stalls
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:16s} {v}")
    return 0


def _preview_run(win, spin, seconds: float, watch: bool) -> dict:
    import numpy as np

    page = win.devices_page
    page.timer.stop()
    win.controller.pause_preview()  # nothing runs: the host's own noise
    row = probed(spin, seconds / 2, watch, "idle")
    row.pop("idle_worst_stalls")
    win.controller.resume_preview()   # a new pump, as the app makes it
    page.timer.start()
    spin(0, lambda: win.controller.pump.frames_read >= 1)
    n0 = page.preview.frames_shown
    t0 = time.perf_counter()
    live = probed(spin, seconds, watch, "live")
    fps = (page.preview.frames_shown - n0) / (time.perf_counter() - t0)
    return {**row, **live, "realtime": row.get("realtime", False) and live.get("realtime", False),
            "preview_fps": fps, "camera_read_ms": float(np.median(win.controller.pump.read_ms))}


def _live_run(win, spin, seconds: float, watch: bool, threads: bool = False) -> dict:
    to_live(win)
    page = win.live_page
    page.pipeline_in_child = not threads
    win.controller.pause_preview()  # nothing runs: the host's own noise
    idle = probed(spin, seconds / 2, watch, "idle")
    idle.pop("idle_worst_stalls")
    if not page.start():
        raise RuntimeError(f"Live did not start: {page.note.text()}")
    spin(0, lambda: page.pipeline.frames >= 2)
    n0, v0, f0 = page.frames_shown, page.views_shown, page.pipeline.frames
    t0 = time.perf_counter()
    live = probed(spin, seconds, watch, "live")
    dt = time.perf_counter() - t0
    row = {**idle, **live, "realtime": idle.get("realtime", False) and live.get("realtime", False),
           "pipeline_fps": (page.pipeline.frames - f0) / dt, "projector_fps": (page.frames_shown - n0) / dt,
           "views_fps": (page.views_shown - v0) / dt}
    page.stop()
    return row


if __name__ == "__main__":
    sys.exit(main())
