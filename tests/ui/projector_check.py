"""Run in a subprocess under a chosen Qt platform (offscreen with a screen
configuration, or xcb under Xvfb): opens the projector window on the screen
named by argv[1], sends a one-pixel grid frame, and prints a JSON report of
what Qt says and what the window painted. The test compares it with the
screen configuration it wrote (the independent expectation)."""

import json
import sys

import numpy as np
from PySide6.QtWidgets import QApplication


def one_pixel_frame(w: int, h: int) -> np.ndarray:
    """Every 7th column and 5th row white, a colour ramp elsewhere: any resampling,
    smoothing or offset by one pixel changes it."""
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([(x * 7) % 256, (y * 3) % 256, ((x + y) * 5) % 256], axis=2).astype(np.uint8)
    img[:, ::7] = 255
    img[::5, :] = 255
    return img


def main() -> int:
    want = sys.argv[1]
    app = QApplication(sys.argv[:1])
    from ui.projector_window import ProjectorWindow

    screens = {s.name(): s for s in app.screens()}
    scr = screens.get(want) or app.screens()[int(want) if want.isdigit() else 0]
    pw = ProjectorWindow()
    pw.open_on(scr)
    w, h = pw.size
    frame = one_pixel_frame(w, h)
    pw.show(frame)
    for _ in range(50):
        app.processEvents()
    wid = pw.widget
    handle = wid.windowHandle()
    got = pw.grab_frame()
    diff = np.abs(got.astype(int) - frame.astype(int)) if got.shape == frame.shape else None
    # what the window system really shows, read back from the screen (xcb: the X server's framebuffer)
    shot = None
    if app.platformName() == "xcb":
        from PySide6.QtGui import QImage

        q = scr.grabWindow(0).toImage().convertToFormat(QImage.Format.Format_BGR888)
        arr = np.frombuffer(q.constBits(), np.uint8, count=q.bytesPerLine() * q.height())
        shot = arr.reshape(q.height(), q.bytesPerLine())[:, : 3 * q.width()].reshape(q.height(), q.width(), 3)
    g = wid.geometry()
    fg = wid.frameGeometry()
    out = {
        "screens": [{"name": s.name(), "geometry": list(s.geometry().getRect()), "dpr": s.devicePixelRatio()}
                    for s in app.screens()],
        "window_screen": handle.screen().name() if handle else None,
        "geometry": [g.x(), g.y(), g.width(), g.height()],
        "frame_geometry": [fg.x(), fg.y(), fg.width(), fg.height()],
        "fullscreen": wid.isFullScreen(),
        "frameless": bool(wid.windowFlags() & wid.windowFlags().FramelessWindowHint),
        "window_dpr": wid.devicePixelRatioF(),
        "size": list(pw.size),
        "grab_shape": list(got.shape),
        "pixels_differing": int((diff.max(axis=2) > 0).sum()) if diff is not None else -1,
        "max_abs_diff": int(diff.max()) if diff is not None else -1,
        "platform": app.platformName(),
        "screen_grab_shape": list(shot.shape) if shot is not None else None,
        "screen_grab_differing": int((shot != frame).any(axis=2).sum()) if shot is not None and shot.shape == frame.shape
        else None,
    }
    print("REPORT " + json.dumps(out))
    pw.dispose()
    app.processEvents()
    return 0


if __name__ == "__main__":
    sys.exit(main())
