"""The robot API inside the GUI (app/api/bridge.py) on the quarter-resolution rig: it
refuses changes until Live runs, draws the robot's symbols over the operator's
content (which the operator can still change), blanks the Live output, reports a
lost projector screen, and stops with the window."""

import urllib.error
import urllib.request

import pytest

from app.api.client import ApiError, OmnisurfaceClient
from app.content import GridContent


@pytest.fixture
def win(make_live_window):
    return make_live_window("plane")


def latest(page):
    with page.output._lock:
        return None if page.output._latest is None else page.output._latest.copy()


def green_px(img):
    return int(((img[..., 1] > 200) & (img[..., 0] < 60) & (img[..., 2] < 60)).sum())


def white_px(img):
    return int((img.min(axis=-1) > 200).sum())


def test_robot_symbols_over_operator_content_blank_and_faults(qtbot, win):
    page = win.live_page
    url = win.start_api("127.0.0.1", 0)
    assert url
    robot = OmnisurfaceClient(url, client_id="arm")
    with pytest.raises(ApiError) as e:
        robot.put_symbol("a", kind="arrow", position_mm=[150, 100], size_mm=80, color="#00ff00")
    assert e.value.status == 409 and "no live projection" in e.value.message
    assert page.start()
    qtbot.waitUntil(lambda: page.output is not None and latest(page) is not None, timeout=60000)
    r = robot.put_symbol("a", kind="arrow", position_mm=[150, 100], size_mm=80, color="#00ff00")
    qtbot.waitUntil(lambda: win.api.target.shown_version == r["version"], timeout=30000)
    qtbot.waitUntil(lambda: green_px(latest(page)) > 200, timeout=30000)
    frame = latest(page)
    assert white_px(frame) > 500                      # the operator's 50 mm grid is still there
    # the operator changes the content: the robot's arrow stays on top
    page.set_content(GridContent(spacing_mm=20.0))
    v = win.api.service.scene.version
    qtbot.waitUntil(lambda: white_px(latest(page)) > 1.5 * white_px(frame) and green_px(latest(page)) > 200,
                    timeout=30000)
    assert win.api.service.scene.version == v         # the robot's scene did not change
    # blank from the API: the Live output goes black; unblank: back
    robot.blank()
    qtbot.waitUntil(lambda: latest(page).max() == 0, timeout=30000)
    assert robot.status()["blank"]
    robot.unblank()
    qtbot.waitUntil(lambda: green_px(latest(page)) > 200, timeout=30000)
    # a lost projector screen is a fault
    win.controller.projector_lost.emit("HDMI-2")
    assert any("projector screen lost: HDMI-2" in f for f in robot.status()["faults"])
    win.controller.projector_back.emit("HDMI-2")
    assert not any("projector screen" in f for f in robot.status()["faults"])
    page.stop()
    win.close()
    with pytest.raises((urllib.error.URLError, ConnectionError, OSError)):
        urllib.request.urlopen(url + "/api/v1/status", timeout=2)


def test_port_in_use_leaves_the_gui_running_and_says_so(qtbot, win):
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    try:
        assert win.start_api("127.0.0.1", s.getsockname()[1]) is None
        assert "robot API not started" in win.statusBar().currentMessage()
        assert win.api is None
    finally:
        s.close()
