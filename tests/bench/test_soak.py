"""The soak run's figures (app/bench/soak.py) from made-up runs whose answers are known,
and its command line's refusals. The run itself is a benchmark command
(`omnisurface soak`, figures in docs/reliability.md), not a timed test."""

import numpy as np
import pytest

from app.bench.soak import RECOVER_LIMIT_S, _figures, _growth
from app.cli.main import main


def _times(t0, t1, fps):
    return list(np.arange(t0, t1, 1.0 / fps))


def _inj(kind, t, until, reported_s, recovered_s):
    j = {"kind": kind, "t": t, "until": until, "reported_s": reported_s, "recovered_s": recovered_s}
    if recovered_s is not None:
        j["recovered_at"] = until + recovered_s
    return j


def test_fps_windows_leave_out_the_faults_and_count_what_is_shown_outside():
    # 60 s at 30 fps; nothing shown during a fault at 20-21 s (recovered 0.5 s after);
    # a slow stretch at 15 fps in 40-45 s, away from any fault
    times = [t for t in _times(0.0, 60.0, 30.0) if not 20.0 <= t < 21.5 and not 40.0 <= t < 45.0]
    times = sorted(times + _times(40.0, 45.0, 15.0))
    inj = [_inj("read", 20.0, 21.0, 0.02, 0.5)]
    out = _figures(inj, times, 0.0, 60.0, 30.0, (100.0, 50.0), (101.0, 49.0), [], {}, {})
    # windows [0,5) ... [15,20) touch 19.9: left out; then from 22.5 (recovery + 1 s) on:
    # [22.5, 27.5) ... [52.5, 57.5): 7 windows, one of which holds 40-45 s partly
    assert out["fps_windows"] == 3 + 7
    # the window [37.5, 42.5): 2.5 s at 30 fps + 2.5 s at 15 fps = 22.5 fps
    assert out["projection_fps_min"] == pytest.approx(22.5, abs=0.25)
    assert out["projection_fps_ratio"] == pytest.approx(22.5 / 30.0, abs=0.01)
    assert (out["faults_injected"], out["faults_reported"], out["recovered"]) == (1, 1, 1)


def test_a_late_report_and_a_missing_recovery_are_not_counted():
    times = _times(0.0, 60.0, 30.0)
    inj = [_inj("stall", 10.0, 12.0, 1.3, 0.1),            # reported after the 1 s target
           _inj("child", 30.0, 30.0, 0.05, None),          # never recovered
           _inj("frame", 45.0, 46.0, 0.04, 0.3)]
    out = _figures(inj, times, 0.0, 60.0, 30.0, (0, 0), (0, 0), [], {}, {})
    assert (out["faults_injected"], out["faults_reported"], out["recovered"]) == (3, 2, 2)
    assert out["by_kind"]["stall"] == {"injected": 1, "reported": 0, "recovered": 1}
    assert out["by_kind"]["child"] == {"injected": 1, "reported": 1, "recovered": 0}
    assert out["report_s_max"] == pytest.approx(0.05)
    # left out: the stall 9.9-13.1 s (recovered at 12.1, + 1 s), the unrecovered child
    # 29.9-46.0 s (its end + the child's 15 s limit + 1 s), the frame fault 44.9-47.3 s;
    # windows: [0, 5), then from 13.1: three, then from 47.3: two
    assert out["fps_windows"] == 6
    assert RECOVER_LIMIT_S == 5.0


def test_rss_growth_is_the_median_of_the_last_samples_minus_the_first():
    # the child's use swings (a frame buffer), a restarted child starts small: medians
    series = [(5, 300.0, 180.0), (10, 301.0, 80.0), (15, 302.0, 190.0), (20, 302.0, 185.0), (25, 303.0, 182.0)]
    assert _growth((300.0, 185.0), (304.0, 181.0), series, 0) == pytest.approx(3.0)    # 303 - 300
    assert _growth((300.0, 185.0), (304.0, 181.0), series, 1) == pytest.approx(182.0 - 180.0)
    assert _growth((300.0, 185.0), (304.0, 181.0), series, None) == pytest.approx(485.0 - 480.0)


@pytest.mark.parametrize("argv, fragment", [
    (["soak", "--minutes", "0"], "--minutes"),
    (["soak", "--minutes", "nan"], "--minutes"),
    (["soak", "--fps", "0"], "--fps"),
    (["soak", "--period", "1"], "--period"),
    (["soak", "--pipeline", "gpu"], "--pipeline"),
])
def test_soak_refuses_bad_arguments_in_one_line(argv, fragment, capsys):
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("omnisurface: error:") and fragment in err[0]


def test_an_unknown_surface_is_one_error_line_after_the_progress(capsys):
    rc = main(["soak", "--surface", "nosuch", "--minutes", "0.1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("omnisurface: error: unknown surface 'nosuch'")
    assert not any("Traceback" in line for line in err)
