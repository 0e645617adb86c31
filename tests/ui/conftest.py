"""Fixtures for the widget tests (imported by each test module: a conftest.py here would
shadow tests/conftest.py): no leaked top-level widgets, a private QSettings file."""

import gc

import pytest


@pytest.fixture(autouse=True)
def no_leaked_widgets(qapp):
    from PySide6.QtCore import QCoreApplication, QEvent
    from PySide6.QtWidgets import QApplication

    def flush():
        for _ in range(3):
            QApplication.processEvents()
            QCoreApplication.sendPostedEvents(None, QEvent.Type.DeferredDelete)
            gc.collect()  # pyqtgraph's parentless context menus go with their Python owners

    flush()
    before = {id(w) for w in QApplication.topLevelWidgets()}
    yield
    flush()
    leaked = [w for w in QApplication.topLevelWidgets() if id(w) not in before]
    def describe(w):
        chain, p = [], w.parent()
        while p is not None:
            chain.append(type(p).__name__)
            p = p.parent()
        return f"{type(w).__name__}({w.windowTitle()!r}, parents={chain}, visible={w.isVisible()})"

    names = [describe(w) for w in leaked]
    for w in leaked:
        w.close()
        w.deleteLater()
    flush()
    assert not leaked, f"test leaked top-level widgets: {names}"


@pytest.fixture
def settings(tmp_path):
    from PySide6.QtCore import QSettings

    return QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)
