"""Workers: results, progress, errors and cancel arrive as signals on the GUI thread;
the lag probe sees a stall of known length."""

import os
import threading
import time

import pytest

from PySide6.QtCore import QThread
from PySide6.QtWidgets import QApplication

from ui.workers import LagProbe, Progress, Worker


def test_function_worker_returns_on_the_gui_thread(qtbot):
    seen = {}
    w = Worker(lambda a, b: (a + b, threading.current_thread().name), 2, 3)
    w.signals.returned.connect(lambda v: seen.update(value=v, thread=QThread.currentThread()))
    with qtbot.waitSignal(w.signals.finished, timeout=5000):
        w.start()
    assert seen["value"][0] == 5
    assert seen["value"][1] != threading.main_thread().name          # ran on a pool thread
    assert seen["thread"] is QApplication.instance().thread()        # delivered on the GUI thread


def test_generator_progress_yields_and_return_value(qtbot):
    def gen(n):
        for i in range(n):
            yield Progress((i + 1) / n, f"step {i + 1}")
            yield {"i": i}
        return "done"

    progress, items, result = [], [], []
    w = Worker(gen, 4)
    w.signals.progress.connect(lambda f, m: progress.append((f, m)))
    w.signals.yielded.connect(items.append)
    w.signals.returned.connect(result.append)
    with qtbot.waitSignal(w.signals.finished, timeout=5000):
        w.start()
    assert progress == [(0.25, "step 1"), (0.5, "step 2"), (0.75, "step 3"), (1.0, "step 4")]
    assert items == [{"i": i} for i in range(4)] and result == ["done"]


def test_errors_are_signalled_not_raised(qtbot):
    def boom():
        raise ValueError("board not found in view 3")

    errs = []
    w = Worker(boom)
    w.signals.errored.connect(errs.append)
    with qtbot.waitSignal(w.signals.finished, timeout=5000):
        w.start()
    assert len(errs) == 1 and isinstance(errs[0], ValueError) and "view 3" in str(errs[0])


def test_cancel_stops_a_generator_at_its_next_yield(qtbot):
    gate = threading.Event()
    steps = []

    def gen():
        for i in range(1000):
            steps.append(i)
            if i == 2:
                gate.wait(5)
            yield (i + 1) / 1000
        return "finished"

    returned, aborted = [], []
    w = Worker(gen)
    w.signals.returned.connect(returned.append)
    w.signals.aborted.connect(lambda: aborted.append(True))
    w.start()
    qtbot.waitUntil(lambda: len(steps) == 3, timeout=5000)
    w.cancel()
    gate.set()
    qtbot.waitUntil(w.done.is_set, timeout=5000)
    QApplication.processEvents()
    assert aborted == [True] and returned == []
    assert len(steps) <= 4  # at most the step that was running when cancel came


def test_lag_probe_measures_a_known_stall(qtbot):
    probe = LagProbe(interval_ms=5)
    probe.start()
    qtbot.wait(100)
    t_sleep = time.monotonic()
    time.sleep(0.12)  # the GUI thread is blocked for 120 ms on purpose: what the probe must see
    qtbot.wait(50)
    probe.stop()
    # it sees at least the stall (a loaded host can only make it longer)
    assert 115 <= probe.worst_ms < 1000
    # ... and when: the stall's interval in time.monotonic() spans the sleep
    t0, t1, lag = max(probe.stalls, key=lambda s: s[2])
    assert lag == probe.worst_ms and t0 <= t_sleep and t1 >= t_sleep + 0.12
    assert (t1 - t0) * 1000 == pytest.approx(lag + probe.interval_ms, abs=3.0)
    # with no pause of the machine it is all unexplained; a pause covering it explains it
    assert probe.worst_unexplained_ms([[]]) == pytest.approx(max(s[2] for s in probe.stalls))
    others = max((s[2] for s in probe.stalls if s != (t0, t1, lag)), default=0.0)
    assert probe.worst_unexplained_ms([[(t0, t1)]], strict=True) == others


@pytest.mark.skipif(not os.path.exists("/proc/thread-self/schedstat"), reason="no per-thread scheduler statistics "
                    "(Linux /proc/thread-self/schedstat) on this system")
def test_lag_probe_tells_a_busy_stall_from_a_blocked_one(qtbot):
    """A stall the GUI thread spends computing shows as CPU time; one it spends
    blocked (here a sleep, as on a lock or the GIL) shows as asleep."""
    probe = LagProbe(interval_ms=5)
    probe.start()
    qtbot.wait(50)
    t_busy, t = time.monotonic(), time.thread_time()
    while time.thread_time() - t < 0.08:      # 80 ms of this thread's own CPU time
        pass
    qtbot.wait(50)
    t_blocked = time.monotonic()
    time.sleep(0.08)                          # 80 ms blocked
    qtbot.wait(50)
    probe.stop()

    def around(t_mid):       # the stall whose interval holds that moment (not some pause of the machine)
        return next((st, sc) for st, sc in zip(probe.stalls, probe.stall_sched) if st[0] <= t_mid <= st[1])

    (busy, busy_sched), (blocked, blocked_sched) = around(t_busy + 0.04), around(t_blocked + 0.04)
    for (t0, t1, lag), (cpu, runq) in ((busy, busy_sched), (blocked, blocked_sched)):
        assert lag >= 75 and cpu >= 0 and runq >= 0 and cpu + runq <= 1e3 * (t1 - t0) + 1.0
    assert busy_sched[0] >= 80                                # the spin: at least its own CPU time
    assert blocked_sched[0] < 20                              # the sleep: next to no CPU time
    rows = {r["lag_ms"]: r for r in probe.breakdown(len(probe.stalls))}
    assert {round(busy[2], 2), round(blocked[2], 2)} <= set(rows)
    for r in rows.values():
        assert r["cpu_ms"] + r["runq_ms"] + r["asleep_ms"] == pytest.approx(r["interval_ms"], abs=0.05)
    assert rows[round(blocked[2], 2)]["asleep_ms"] >= 80 - 20
    assert rows[round(busy[2], 2)]["asleep_ms"] < rows[round(blocked[2], 2)]["asleep_ms"]
