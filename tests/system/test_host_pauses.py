"""The machine's own pauses: a watcher that is stopped for a known time records that
gap, and a stall is cleared of the pauses within it (leniently and strictly)."""

import os
import signal
import time

import pytest

from app.system.host_pauses import HostPauseWatch, all_paused_within_ms, paused_within_ms, unexplained_ms


def test_stall_arithmetic_lenient_and_strict():
    pauses = [[(10.0, 10.040), (11.0, 11.010)],      # cpu 0: 40 ms, then 10 ms
              [(10.020, 10.050)]]                    # cpu 1: 30 ms, 20 of them with cpu 0
    assert paused_within_ms(9.9, 10.1, pauses) == pytest.approx(40.0)
    assert all_paused_within_ms(9.9, 10.1, pauses) == pytest.approx(20.0)
    assert paused_within_ms(10.030, 10.045, pauses) == pytest.approx(15.0)  # cut to the stall
    stall = (9.99, 10.07, 70.0)
    assert unexplained_ms(stall, pauses) == pytest.approx(30.0)
    assert unexplained_ms(stall, pauses, strict=True) == pytest.approx(50.0)
    assert unexplained_ms((10.0, 10.035, 30.0), pauses) == 0.0                # never below 0
    assert unexplained_ms((12.0, 12.1, 95.0), pauses) == 95.0                 # nothing paused then
    assert all_paused_within_ms(0.0, 1.0, []) == 0.0


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="per-CPU watchers need Linux")
def test_a_stopped_watcher_records_the_gap():
    watch = HostPauseWatch(min_gap_ms=3.0).start()
    try:
        assert len(watch._procs) == len(os.sched_getaffinity(0)) >= 1
        pid = watch._procs[0][0].pid
        time.sleep(0.05)
        t0 = time.monotonic()
        os.kill(pid, signal.SIGSTOP)   # what a paused CPU does to everything on it
        time.sleep(0.15)
        os.kill(pid, signal.SIGCONT)
        t1 = time.monotonic()
        time.sleep(0.05)
    finally:
        watch.stop()
    assert len(watch.pauses) == len(watch.cpus)
    gaps = [(a, b) for a, b in watch.pauses[0] if b - a > 0.1]
    assert gaps, watch.pauses[0]
    a, b = max(gaps, key=lambda g: g[1] - g[0])
    # it began before the stop and ended after it (a loaded or paused host may add to its end)
    assert t0 - 0.01 <= a and b <= t1 + 1.0 and 0.14 <= b - a <= 1.2
    assert paused_within_ms(t0, t1, watch.pauses) >= 140.0
    assert watch.worst_pause_ms() >= 140.0


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="per-CPU watchers need Linux")
def test_watchers_end_when_their_parent_dies_without_stopping_them(tmp_path):
    """A watcher runs at real-time priority: it must not outlive a parent killed with SIGKILL."""
    import subprocess
    import sys

    code = ("import os, sys, time\n"
            "from app.system.host_pauses import HostPauseWatch\n"
            "w = HostPauseWatch().start()\n"
            "print(' '.join(str(p.pid) for p, _ in w._procs), flush=True)\n"
            "time.sleep(60)\n")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=root,
                            env={**os.environ, "PYTHONPATH": root})
    pids = [int(x) for x in proc.stdout.readline().split()]
    assert pids
    proc.kill()
    proc.wait(10)
    deadline = time.monotonic() + 10
    alive = pids
    while alive and time.monotonic() < deadline:
        time.sleep(0.1)
        alive = [p for p in pids if _alive(p)]
    assert not alive, f"watchers {alive} outlived their parent"


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False
