"""How long the GUI thread stalls while steps 2-4 run their jobs on the virtual rig.

    python -m tools.calib_lagbench [--scale 0.5] [--views 8] [--poses 5] [--json]

Offscreen. Drives the camera, projector and area pages as an operator would (the
virtual board), with the timer-lag probe (a 5 ms timer on the GUI thread) running
during each job. Prints, per kind of job, how many ran, the median job time, the
worst stall and the 99th percentile of tick lateness over all its runs, and the
worst stall of each run (the first run of a kind also pays for imports); the
probe is also run idle first, as the host's own baseline (the machine is shared:
the figures are noisy).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.calib_lagbench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--poses", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    import tempfile
    import types

    import numpy as np
    from PySide6.QtCore import QSettings
    from PySide6.QtWidgets import QApplication

    from ui.app import build_window
    from ui.workers import LagProbe

    app = QApplication(sys.argv[:1])

    def spin(seconds: float = 0.0, cond=None, timeout_s: float = 300.0) -> None:
        t0 = time.monotonic()
        while (cond is None and time.monotonic() - t0 < seconds) or (cond is not None and not cond()):
            if time.monotonic() - t0 > timeout_s:
                raise TimeoutError("a job did not finish in time")
            app.processEvents()
            time.sleep(0.001)

    opts = types.SimpleNamespace(rig="sim", surface="wavy", projector_screen=None, calib=None, live=False,
                                 sim_scale=args.scale)
    settings = QSettings(os.path.join(tempfile.mkdtemp(), "s.ini"), QSettings.Format.IniFormat)
    win = build_window(opts, app, settings)
    win.ask_unsaved = lambda: "discard"
    win.show()
    win.devices_page.connect_device()
    spin(cond=lambda: win.controller.pump is not None and win.controller.pump.frames_read >= 2)
    idle = LagProbe(5)
    idle.start()
    spin(2.0)
    idle.stop()
    runs: dict[str, list[tuple[float, list[float]]]] = {}

    def job(kind: str, page, button) -> None:
        probe = LagProbe(5)
        probe.start()
        t0 = time.perf_counter()
        button.click()
        spin(cond=lambda: page.job is None)
        probe.stop()
        if page.last_error:
            raise RuntimeError(f"{kind}: {page.last_error}")
        runs.setdefault(kind, []).append((time.perf_counter() - t0, probe.lags_ms))

    s = win.session
    s.set_current_step("camera")
    cam, prj, area = win.camera_page, win.projector_page, win.area_page
    for _ in range(args.views):
        job("virtual board", cam, cam.virtual_button)
        job("camera capture", cam, cam.capture_button)
    job("camera calibrate", cam, cam.calibrate_button)
    s.set_current_step("projector")
    for _ in range(args.poses):
        job("virtual board", prj, prj.virtual_button)
        job("gray code pose", prj, prj.capture_button)
    job("projector calibrate", prj, prj.calibrate_button)
    s.set_current_step("area")
    job("area detect", area, area.detect_button)
    area.accept_button.click()
    s.set_current_step("live")
    live = win.live_page
    live.verify()
    spin(cond=lambda: not live.verifying)
    verify = live.verify_result.summary if live.verify_result is not None else {}
    res = {"idle": {"worst_ms": round(idle.worst_ms, 1), "p99_ms": round(idle.percentile_ms(99), 1)}}
    for kind, rr in runs.items():
        lags = [x for _, ls in rr for x in ls]
        res[kind] = {"n": len(rr), "median_s": round(statistics.median(t for t, _ in rr), 2),
                     "worst_ms": round(max(lags), 1) if lags else 0.0,
                     "p99_ms": round(float(np.percentile(lags, 99)), 1) if lags else 0.0,
                     "worst_per_run_ms": [round(max(ls), 1) if ls else 0.0 for _, ls in rr]}
    res["verify"] = {k: (round(verify[k], 3) if isinstance(verify.get(k), float) else verify.get(k))
                     for k in ("rmse_mm", "mean_mm", "max_mm", "n")}
    res["steps"] = {k: st.state for k, st in s.steps.items()}
    res["scale"] = args.scale
    win.close()
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:20s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
