"""``omnisurface bench --gui`` (ui/bench_gui.py): the operator GUI's Live on a paced replay,
run as a user runs it (the installed command, offscreen with its two screens), briefly and
at quarter resolution: the figures it prints and that they agree with what was asked."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

EXE = Path(sys.executable).with_name("omnisurface")
FPS = 30.0


@pytest.mark.skipif(not EXE.is_file(), reason="the omnisurface command is not installed (pip install -e .)")
def test_bench_gui_prints_the_issues_figures(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "QT_QPA_PLATFORM"}   # its own two screens
    cmd = [str(EXE), "bench", "--gui", "--fps", str(FPS), "--seconds", "2", "--scale", "0.25", "--no-watch",
           "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    for k in ("input_fps", "shown_fps", "latency_ms_median", "latency_ms_p95", "gui_stall_ms_max"):
        assert isinstance(res[k], (int, float)), (k, res)
    assert res["projector_window"] == "projector (1920, 1080)" and res["gui_frames"] == "woken per frame"
    # the replay delivers what was asked (a reader that falls behind skips frames, never more)
    assert 0.8 * FPS <= res["input_fps"] <= 1.05 * FPS, res
    # frames painted: at most one per frame delivered, and most of them at this size
    assert 0.4 * res["input_fps"] <= res["shown_fps"] <= res["input_fps"] + 1.0, res
    # from capture to paint: positive, and of a few frame intervals, not seconds
    assert 0 < res["latency_ms_median"] <= res["latency_ms_p95"] < 1000.0, res


def test_the_core_command_line_sends_bench_gui_to_the_omnisurface_command(capsys):
    from app.cli.main import main

    assert main(["bench", "--gui"]) != 0
    assert "start it with the omnisurface command" in capsys.readouterr().err
