"""Fixtures for every test under tests/ui: no leaked top-level widgets (autouse), a
private QSettings file, and a calibration of the quarter-resolution plane rig.

pytest loads this next to tests/conftest.py (it drops the other ``conftest`` module
from ``sys.modules`` before importing one), so nothing may ``import conftest``."""

import gc

import pytest

#: the virtual rig's resolution factor in the widget tests
SCALE = 0.25


def _flush():
    from PySide6.QtCore import QCoreApplication, QEvent
    from PySide6.QtWidgets import QApplication

    for _ in range(3):
        QApplication.processEvents()
        QCoreApplication.sendPostedEvents(None, QEvent.Type.DeferredDelete)
        gc.collect()  # pyqtgraph's parentless context menus go with their Python owners


def _describe(w) -> str:
    chain, p = [], w.parent()
    while p is not None:
        chain.append(type(p).__name__)
        p = p.parent()
    return f"{type(w).__name__}({w.windowTitle()!r}, parents={chain}, visible={w.isVisible()})"


@pytest.fixture(autouse=True)
def no_leaked_widgets():
    """Fail a test that leaves top-level widgets alive which were not there before it
    (after processing deferred deletes). Tests that never make a QApplication pay nothing."""
    from PySide6.QtWidgets import QApplication

    had_app = QApplication.instance() is not None
    if had_app:
        _flush()
    # hold the wrappers: a wrapper made only for this listing would be freed and its id
    # taken by a new widget's, which would then pass for an old one
    before = {id(w): w for w in QApplication.topLevelWidgets()} if had_app else {}
    yield
    if QApplication.instance() is None:
        return
    _flush()
    leaked = [w for w in QApplication.topLevelWidgets() if id(w) not in before]
    names = [_describe(w) for w in leaked]
    for w in leaked:
        w.close()
        w.deleteLater()
    _flush()
    assert not leaked, f"test leaked top-level widgets: {names}"


@pytest.fixture
def settings(tmp_path):
    from PySide6.QtCore import QSettings

    return QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)


@pytest.fixture(scope="session")
def plane_calibration_json():
    """The quarter-resolution plane rig's true calibration plus the projection area
    detected on an identical rig (seed 0), as JSON (make a fresh Calibration per test
    with ``calibration_from_json``)."""
    from app.sim import make_rig
    from app.surface.area import detect_projection_area

    ref = make_rig("plane", SCALE)
    cal = ref.truth.calibration()
    cal.device = ref.camera.identity.to_json()
    detect_projection_area(ref.camera, ref.projector, cal)
    return cal.to_json()


@pytest.fixture
def make_window(qtbot, settings):
    """``make_window(surface="plane", scale=SCALE)``: a shown main window on the virtual
    rig (not connected yet); closing it discards unsaved work without asking."""
    import types

    from PySide6.QtWidgets import QApplication

    from ui.app import build_window

    def make(surface: str = "plane", scale: float = SCALE):
        opts = types.SimpleNamespace(rig="sim", surface=surface, projector_screen=None, calib=None, live=False,
                                     sim_scale=scale)
        w = build_window(opts, QApplication.instance(), settings)
        qtbot.addWidget(w)
        w.ask_unsaved = lambda: "discard"
        w.show()
        return w
    return make


@pytest.fixture
def make_live_window(qtbot, make_window, plane_calibration_json):
    """``make_live_window(surface="plane")``: a window on that quarter-resolution rig,
    connected, holding the plane rig's calibration and projection area, on the Live
    step (Live not started); closed after the test."""
    from calibration.calfile import calibration_from_json
    from app.session import mark_steps_from_calibration

    made = []

    def make(surface: str = "plane"):
        w = make_window(surface)
        made.append(w)
        with qtbot.waitSignal(w.controller.connected, timeout=60000):
            w.devices_page.connect_button.click()
        cal = calibration_from_json(plane_calibration_json)
        w.session.set_calibration(cal, path="", dirty=False)
        mark_steps_from_calibration(w.session, cal, "test")
        w.session.set_current_step("live")
        return w
    yield make
    for w in made:
        w.close()
