"""The dependency direction of ../shared/DESIGN.md, checked on the source and at run time."""

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


QT = ("PySide6", "PyQt5", "PyQt6", "shiboken6", "pyqtgraph")


def _imports(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0]


def _package_imports(pkg):
    files = sorted((REPO / pkg).rglob("*.py"))
    assert files, f"no sources found in {pkg}/"
    return {str(f.relative_to(REPO)): set(_imports(f)) for f in files}


def test_calibration_imports_no_app_ui_or_qt():
    for f, mods in _package_imports("calibration").items():
        bad = mods & {"app", "ui", *QT}
        assert not bad, f"{f} imports {bad}"


def test_app_imports_no_ui_or_qt():
    for f, mods in _package_imports("app").items():
        bad = mods & {"ui", *QT}
        assert not bad, f"{f} imports {bad}"


def test_pyrealsense2_only_in_the_realsense_package():
    allowed = "app/devices/realsense/"
    for pkg in ("app", "calibration", "ui"):
        for f, mods in _package_imports(pkg).items():
            if "pyrealsense2" in mods:
                assert f.startswith(allowed), f"{f} imports pyrealsense2; only {allowed} may"


def test_pyrealsense2_loads_with_libusb_from_the_wheel():
    code = "from app.devices.realsense import load_pyrealsense2 as l; rs = l(); print(rs.software_device.__name__)"
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "software_device", r.stderr[-800:]


def test_core_loads_without_qt_at_run_time():
    code = ("import sys, app, app.cli.main, app.sim, app.devices, app.devices.realsense, calibration, "
            "calibration.models, calibration.boards; "
            "bad = [m for m in sys.modules if m.split('.')[0] in %r or m == 'pyrealsense2']; "
            "print(bad); sys.exit(1 if bad else 0)" % (QT,))
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, f"core imported {r.stdout.strip()} {r.stderr[-500:]}"
