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
    from app.sim import RigConfig, VirtualRig
    from app.surface.area import detect_projection_area

    ref = VirtualRig("plane", RigConfig(seed=0).scaled(SCALE))
    cal = ref.truth.calibration()
    cal.device = ref.camera.identity.to_json()
    detect_projection_area(ref.camera, ref.projector, cal)
    return cal.to_json()
