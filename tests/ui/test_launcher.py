"""The omnisurface console script: subcommands run headless without Qt; the GUI
options are checked before any window opens."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

QT = ("PySide6", "shiboken6", "pyqtgraph")


def launch(*args, env=None):
    code = ("import sys; from ui.launcher import main; rc = main(sys.argv[1:]); "
            f"bad = [m for m in sys.modules if m.split('.')[0] in {QT!r}]; "
            "print('QT_MODULES', bad); sys.exit(rc)")
    return subprocess.run([sys.executable, "-c", code, *args], cwd=REPO, capture_output=True, text=True, env=env)


def test_subcommand_runs_headless_without_importing_qt(tmp_path):
    out = tmp_path / "r"
    r = launch("sim", "render", "--surface", "plane", "--scale", "0.25", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "QT_MODULES []" in r.stdout
    assert (out / "color.png").is_file() and (out / "truth.json").is_file()


def test_bad_gui_options_fail_with_a_message_before_qt():
    r = launch("--rig", "kinect")
    assert r.returncode == 2 and "--rig must be sim, realsense" in r.stderr and "Traceback" not in r.stderr
    r = launch("--live")
    assert r.returncode == 2 and "--live needs --calib" in r.stderr


def test_console_script_points_at_the_launcher():
    text = (REPO / "pyproject.toml").read_text()
    assert 'omnisurface = "ui.launcher:main"' in text
    script = Path(sys.executable).parent / "omnisurface"
    if script.exists():  # the installed entry point (pip install -e .)
        r = subprocess.run([str(script), "--version"], capture_output=True, text=True)
        assert r.returncode == 0 and r.stdout.startswith("omnisurface ")


def test_gui_starts_reports_a_bad_calibration_file_without_a_traceback(tmp_path):
    bad = tmp_path / "cal.json"
    bad.write_text("{not json")
    import os

    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    r = launch("--rig", "sim", "--sim-scale", "0.25", "--calib", str(bad), env=env)
    assert r.returncode == 2 and "not valid JSON" in r.stderr and "Traceback" not in r.stderr
    r = launch("--rig", "sim", "--sim-scale", "0.25", "--projector-screen", "HDMI-9", env=env)
    assert r.returncode == 2 and "is not a screen; screens are 0:" in r.stderr
