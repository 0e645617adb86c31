"""How long the GUI thread stalls while the Devices step's live preview runs, or
(``--live``) while the Live step runs the pipeline with its three views.

    python -m ui.lagbench [--live] [--scale 1.0] [--seconds 4] [--runs 3] [--json]

Offscreen; the virtual rig (wavy wall) at ``--scale``. Each run measures the
timer-lag probe (a 5 ms timer on the GUI thread) first idle, as the host's own
baseline, then with the preview (or Live) running. Prints the medians over the
runs of the worst stall, the 99th percentile of tick lateness, the frames shown
per second (preview; Live: frames the GUI put on the views, and the pipeline's
own fps) and the camera read time (preview). ``--live`` uses the rig's true
calibration with the projection area detected on an identical rig.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ui.lagbench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--live", action="store_true", help="measure the Live step instead of the Devices preview")
    args = ap.parse_args(argv)
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    import tempfile
    import types

    from PySide6.QtCore import QSettings
    from PySide6.QtWidgets import QApplication

    from ui.app import build_window

    app = QApplication(sys.argv[:1])

    def spin(seconds: float, cond=None) -> None:
        t0 = time.monotonic()
        while (cond is None and time.monotonic() - t0 < seconds) or (cond is not None and not cond()):
            app.processEvents()
            time.sleep(0.001)

    opts = types.SimpleNamespace(rig="sim", surface="wavy", projector_screen=None, calib=None, live=False,
                                 sim_scale=args.scale)
    settings = QSettings(os.path.join(tempfile.mkdtemp(), "s.ini"), QSettings.Format.IniFormat)
    win = build_window(opts, app, settings)
    win.show()
    page = win.devices_page
    page.connect_device()
    spin(0, lambda: page.preview.frames_shown >= 3)
    rows = [_live_run(win, spin, args.seconds) if args.live else _preview_run(win, spin, args.seconds)
            for _ in range(args.runs)]
    res = {k: round(statistics.median(r[k] for r in rows), 2) for k in rows[0]}
    res.update(scale=args.scale, runs=args.runs, seconds=args.seconds, mode="live" if args.live else "preview")
    win.ask_unsaved = lambda: "discard"
    win.close()
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:16s} {v}")
    return 0


def _preview_run(win, spin, seconds: float) -> dict:
    import numpy as np

    from ui.workers import LagProbe

    page = win.devices_page
    idle = LagProbe(5)
    page.timer.stop()
    win.controller.pump.stop()  # nothing runs: the host's own noise
    idle.start()
    spin(seconds / 2)
    idle.stop()
    win.controller.pump = type(win.controller.pump)(win.controller.device.source, win.controller.output.apply_pending)
    win.controller.pump.start()
    page.timer.start()
    spin(0, lambda: win.controller.pump.frames_read >= 1)
    live = LagProbe(5)
    n0 = page.preview.frames_shown
    t0 = time.perf_counter()
    live.start()
    spin(seconds)
    live.stop()
    fps = (page.preview.frames_shown - n0) / (time.perf_counter() - t0)
    return {"idle_worst_ms": idle.worst_ms, "idle_p99_ms": idle.percentile_ms(99),
            "live_worst_ms": live.worst_ms, "live_p99_ms": live.percentile_ms(99),
            "preview_fps": fps, "camera_read_ms": float(np.median(win.controller.pump.read_ms))}


def _live_run(win, spin, seconds: float) -> dict:
    from ui.workers import LagProbe

    s = win.session
    if s.calibration is None:
        from app.sim import VirtualRig
        from app.surface.area import detect_projection_area
        from ui.main_window import mark_steps_from_calibration

        twin = win.controller.device.rig
        ref = VirtualRig(twin.surface, twin.config)
        cal = ref.truth.calibration()
        detect_projection_area(ref.camera, ref.projector, cal)
        s.set_calibration(cal, dirty=False)
        mark_steps_from_calibration(s, cal, "the rig's truth")
        s.set_current_step("live")
    page = win.live_page
    idle = LagProbe(5)
    idle.start()
    spin(seconds / 2)
    idle.stop()
    if not page.start():
        raise RuntimeError(f"Live did not start: {page.note.text()}")
    spin(0, lambda: page.pipeline.frames >= 2)
    live = LagProbe(5)
    n0, f0 = page.frames_shown, page.pipeline.frames
    t0 = time.perf_counter()
    live.start()
    spin(seconds)
    live.stop()
    dt = time.perf_counter() - t0
    row = {"idle_worst_ms": idle.worst_ms, "idle_p99_ms": idle.percentile_ms(99),
           "live_worst_ms": live.worst_ms, "live_p99_ms": live.percentile_ms(99),
           "views_fps": (page.frames_shown - n0) / dt, "pipeline_fps": (page.pipeline.frames - f0) / dt}
    page.stop()
    return row


if __name__ == "__main__":
    sys.exit(main())
