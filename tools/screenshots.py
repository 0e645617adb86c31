"""Screenshots of every step of the GUI on the virtual rig, for the docs.

    python -m tools.screenshots [--out docs/images] [--scale 0.5]

Runs on Qt's offscreen platform with two screens (the app's and a 1920x1080
projector screen), connects the virtual rig, shows the test pattern on the
projector, runs steps 2-4 through their pages with the virtual board, starts Live
and runs Verify, and saves one PNG per step (``gui-1-devices.png``, ...). Files are
written atomically; existing ones are replaced only with ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from ui.bench_gui import SCREENS  # the operator's screen and a 1920x1080 projector


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.screenshots", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("docs/images"))
    ap.add_argument("--scale", type=float, default=0.5, help="virtual rig resolution factor (default 0.5)")
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)

    from app.session import STEPS

    names = [f"gui-{i + 1}-{key}.png" for i, (key, _) in enumerate(STEPS)]
    from app.io import check_writable

    try:
        check_writable([args.out / n for n in names], args.overwrite)
    except FileExistsError as exc:
        print(f"screenshots: error: {exc}", file=sys.stderr)
        return 2
    cfg = Path(tempfile.mkdtemp()) / "screens.json"
    cfg.write_text(json.dumps(SCREENS))
    os.environ["QT_QPA_PLATFORM"] = f"offscreen:configfile={cfg}"

    import types

    from PySide6.QtCore import QSettings
    from PySide6.QtWidgets import QApplication

    from app.io import atomic_write_bytes
    from ui.app import build_window

    app = QApplication(sys.argv[:1])
    opts = types.SimpleNamespace(rig="sim", surface="wavy", projector_screen="projector", calib=None, live=False,
                                 sim_scale=args.scale)
    settings = QSettings(str(cfg.with_name("settings.ini")), QSettings.Format.IniFormat)
    win = build_window(opts, app, settings)
    win.resize(1400, 860)
    win.show()
    page = win.devices_page

    def spin_until(cond, timeout_s=120.0):
        t0 = time.monotonic()
        while not cond():
            if time.monotonic() - t0 > timeout_s:
                raise TimeoutError("the virtual rig did not deliver frames in time")
            app.processEvents()
            time.sleep(0.005)

    page.connect_device()
    spin_until(lambda: page.preview.frames_shown >= 2)
    page.show_test_pattern()
    n = page.preview.frames_shown
    spin_until(lambda: page.preview.frames_shown >= n + 4)  # the grid is in the camera's view now
    args.out.mkdir(parents=True, exist_ok=True)
    from PySide6.QtCore import QBuffer, QIODevice

    def save(widget_pixmap, path: Path) -> None:
        buf = QBuffer()
        buf.open(QIODevice.OpenModeFlag.WriteOnly)
        widget_pixmap.save(buf, "PNG")
        atomic_write_bytes(path, bytes(buf.data()))
        print(path)

    def run_job(step_page, button) -> None:
        button.click()
        spin_until(lambda: step_page.job is None, timeout_s=300.0)
        if step_page.last_error:
            raise RuntimeError(f"{button.text()}: {step_page.last_error}")

    def calibrate_through_the_pages(key: str) -> None:
        """Steps 2-4 as an operator runs them on the virtual rig (the virtual board)."""
        if key == "camera":
            cam = win.camera_page
            for _ in range(8):
                run_job(cam, cam.virtual_button)
                run_job(cam, cam.capture_button)
            run_job(cam, cam.calibrate_button)
        elif key == "projector":
            prj = win.projector_page
            for _ in range(5):
                run_job(prj, prj.virtual_button)
                run_job(prj, prj.capture_button)
            run_job(prj, prj.calibrate_button)
            prj.pose_list.setCurrentRow(0)
        elif key == "area":
            run_job(win.area_page, win.area_page.detect_button)
            win.area_page.accept_button.click()

    for i, (key, _) in enumerate(STEPS):
        win.session.set_current_step(key)  # the model, not the sidebar: no gate, nothing overridden
        app.processEvents()
        calibrate_through_the_pages(key)
        if key == "live":
            from app.content import Symbol, SymbolScene

            lp = win.live_page
            W, H = lp.area_size()
            lp.set_content(SymbolScene([Symbol("arrow", (W * 0.25, H * 0.5), 80.0, 30.0, (0, 255, 255)),
                                        Symbol("target", (W * 0.6, H * 0.55), 70.0, 0.0, (255, 255, 255)),
                                        Symbol("text", (W * 0.6, H * 0.2), 25.0, 0.0, (0, 255, 0), text="Omnisurface")]))
            # Verify first (it needs Live stopped), then Live running for the picture: a
            # stopped Live shows a dark projector frame, as the projector is then
            win.live_page.verify()
            spin_until(lambda: not win.live_page.verifying, timeout_s=300.0)
            for _ in range(5):  # the Verify plot appeared: let the layout settle
                app.processEvents()
            win.live_page.verify_item.autoRange()
            win.live_page.start()
            spin_until(lambda: win.live_page.frames_shown >= 12)  # enough frames for the fps
            win.live_page.pull_frames()
        app.processEvents()
        if key == "devices":
            page.timer.stop()  # freeze the preview for a stable picture
        save(win.grab(), args.out / names[i])
        if key == "devices":
            page.timer.start()
        if key == "live":
            win.live_page.stop()
    win.ask_unsaved = lambda: "discard"
    win.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
