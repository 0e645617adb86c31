"""Long work off the GUI thread (napari's ``qthreading`` pattern), a live frame
pump, the GUI thread first in line for a CPU (:class:`GuiFirst`), and a probe
that measures how long the GUI thread stalls.

The core's long steps are plain Python functions or generators. A generator
yields progress (a :class:`Progress`, or a float in [0, 1]) or intermediate
results, and stops early when the worker is cancelled: the worker checks the
cancel flag after every ``yield``. Signals are emitted from the worker thread
and delivered, queued, to slots on the GUI thread; no widget is touched from a
worker.
"""

from __future__ import annotations

import inspect
import os
import threading
import time
from typing import Any, Callable

import numpy as np
from PySide6.QtCore import QObject, QRunnable, QThread, QThreadPool, QTimer, Signal

from app.system.progress import Progress


class WorkerSignals(QObject):
    started = Signal()
    yielded = Signal(object)
    progress = Signal(float, str)
    returned = Signal(object)
    errored = Signal(object)     # the exception
    aborted = Signal()           # cancelled before the end
    finished = Signal()          # always last


class Worker(QRunnable):
    """Run ``func(*args, **kwargs)`` (a function or a generator function) on the thread pool.

    Connect to ``worker.signals`` before :meth:`start`. ``cancel()`` asks a
    generator to stop at its next ``yield`` (a plain function cannot be
    interrupted; it runs to its end and its result is dropped).
    """

    def __init__(self, func: Callable, *args, **kwargs) -> None:
        super().__init__()
        self.setAutoDelete(False)
        self.signals = WorkerSignals()
        self._func, self._args, self._kwargs = func, args, kwargs
        self._cancel = threading.Event()
        self.done = threading.Event()

    def cancel(self) -> None:
        self._cancel.set()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def start(self, pool: QThreadPool | None = None) -> "Worker":
        (pool or QThreadPool.globalInstance()).start(self)
        return self

    def run(self) -> None:  # on the worker thread
        s = self.signals
        s.started.emit()
        try:
            out = self._func(*self._args, **self._kwargs)
            if inspect.isgenerator(out):
                result = None
                while True:
                    if self._cancel.is_set():
                        out.close()
                        s.aborted.emit()
                        return
                    try:
                        item = next(out)
                    except StopIteration as stop:
                        result = stop.value
                        break
                    if isinstance(item, Progress):
                        s.progress.emit(float(item.fraction), item.message)
                    elif isinstance(item, float) and 0.0 <= item <= 1.0:
                        s.progress.emit(item, "")
                    else:
                        s.yielded.emit(item)
                out = result
            if self._cancel.is_set():
                s.aborted.emit()
            else:
                s.returned.emit(out)
        except Exception as exc:  # reported to the GUI, which shows it
            s.errored.emit(exc)
        finally:
            s.finished.emit()
            self.done.set()


def create_worker(func: Callable, *args, **kwargs) -> Worker:
    return Worker(func, *args, **kwargs)


class FramePump(QThread):
    """Reads a :class:`~app.devices.base.FrameSource` as fast as it delivers, on its own
    thread, and keeps only the newest frame set (stale frames are dropped, never
    queued). The GUI pulls it with :meth:`take` from a timer.

    ``before_read`` (optional, called on the pump thread before every read) lets
    the owner hand work to the device's thread, e.g. the image the virtual
    projector should show next. ``prepare`` (optional, called on the pump thread
    with each frame set) makes what a view needs from it (e.g. the preview's
    finished images), so the GUI thread does not: :meth:`take_prepared` gives both.
    """

    failed = Signal(str)

    def __init__(self, source, before_read: Callable[[], None] | None = None, parent=None,
                 prepare: Callable[[Any], Any] | None = None) -> None:
        super().__init__(parent)
        self.source = source
        self.before_read = before_read
        self.prepare = prepare
        #: why the last ``prepare`` failed ("" if none has; the frame set still comes, unprepared)
        self.prepare_error = ""
        self._lock = threading.Lock()
        self._latest = None
        self._latest_prepared = None
        self._seq = 0
        self._taken = 0
        self._stop = threading.Event()
        self.read_ms: list[float] = []

    def stop(self) -> None:
        self._stop.set()
        self.wait(5000)

    def run(self) -> None:
        from app.devices.base import DeviceDisconnected

        while not self._stop.is_set():
            try:
                if self.before_read is not None:
                    self.before_read()
                t0 = time.perf_counter()
                fs = self.source.read(timeout_s=1.0)
                self.read_ms.append(1000 * (time.perf_counter() - t0))
            except TimeoutError:
                continue
            except DeviceDisconnected as exc:
                self.failed.emit(f"the camera went away: {exc}")
                return
            except Exception as exc:  # shown to the operator, the pump stops
                self.failed.emit(f"{type(exc).__name__}: {exc}")
                return
            prepared = None
            if self.prepare is not None:
                try:
                    prepared = self.prepare(fs)
                except Exception as exc:
                    self.prepare_error = f"{type(exc).__name__}: {exc}"
            with self._lock:
                self._latest = fs
                self._latest_prepared = prepared
                self._seq += 1

    def take(self):
        """The newest frame set if one arrived since the last call, else None."""
        return self.take_prepared()[0]

    def take_prepared(self):
        """(newest frame set, what ``prepare`` made of it) if one arrived since the last
        take, else (None, None)."""
        with self._lock:
            if self._seq == self._taken:
                return None, None
            self._taken = self._seq
            return self._latest, self._latest_prepared

    def latest(self):
        """(sequence number, newest frame set) without taking it (several views may watch
        one pump); (0, None) before the first frame."""
        with self._lock:
            return self._seq, self._latest

    @property
    def frames_read(self) -> int:
        return self._seq


def favour_gui_thread() -> int:
    """Call on the GUI thread: every other thread of this process gets the workers'
    lower priority (:func:`app.system.threads.lower_all_but`), so the GUI thread never waits
    behind them for a CPU. Returns how many threads were lowered now."""
    from app.system.threads import lower_all_but

    return lower_all_but(threading.get_native_id())


class GuiFirst(QObject):
    """Keeps the GUI thread first in line for a CPU: :func:`favour_gui_thread` now and
    every ``period_ms`` (threads come and go: OpenCV's, the strip helpers', the
    workers'). Code that starts busy threads calls :func:`favour_gui_thread` itself
    right after, so they never run a second at the GUI thread's priority."""

    def __init__(self, period_ms: int = 1000, parent=None) -> None:
        super().__init__(parent)
        self.lowered = favour_gui_thread()
        self._timer = QTimer(self)
        self._timer.setInterval(period_ms)
        self._timer.timeout.connect(self._again)
        self._timer.start()

    def _again(self) -> None:
        self.lowered += favour_gui_thread()


class LagProbe(QObject):
    """Measures GUI-thread stalls: a timer that should fire every ``interval_ms``
    records how late each tick comes. ``worst_ms`` is the longest the GUI thread
    was busy beyond the interval (a stall), ``lags_ms`` every tick's lateness, and
    ``stalls`` each tick later than 2 ms as ``(t0, t1, lag_ms)`` in
    ``time.monotonic()``, so that the machine's own pauses can be taken out
    (:meth:`worst_unexplained_ms`, :mod:`app.system.host_pauses`).

    Where the kernel keeps scheduler statistics per thread (Linux,
    ``/proc/thread-self/schedstat``), ``stall_sched`` holds, for each stall, how the
    GUI thread spent the late tick's interval: ``(cpu_ms, runq_ms)``, the time
    it ran (its own CPU clock) and the time it was ready but waited for a CPU; the
    rest of the interval it slept (in the event loop's wait, or blocked on a lock such as Python's
    GIL). :meth:`breakdown` sums that up for the worst stalls."""

    def __init__(self, interval_ms: int = 5, parent=None) -> None:
        super().__init__(parent)
        self.interval_ms = interval_ms
        self._timer = QTimer(self)
        self._timer.setInterval(interval_ms)
        self._timer.timeout.connect(self._tick)
        self._last: float | None = None
        self._last_mono = 0.0
        self.lags_ms: list[float] = []
        self.stalls: list[tuple[float, float, float]] = []
        self.stall_sched: list[tuple[float, float] | None] = []
        self._sched_fd: int | None = None
        self._last_sched: tuple[int, int] | None = None

    def start(self) -> None:
        self.lags_ms = []
        self.stalls = []
        self.stall_sched = []
        self._last = None
        self._last_sched = None
        if self._sched_fd is None:
            try:   # opened on the GUI thread: thread-self is the thread that opens it
                self._sched_fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
            except OSError:
                self._sched_fd = None
        self._timer.start()

    def stop(self) -> None:
        self._timer.stop()
        if self._sched_fd is not None:
            os.close(self._sched_fd)
            self._sched_fd = None

    def _sched(self) -> tuple[int, int] | None:
        if self._sched_fd is None:
            return None
        try:
            wait_ns = os.pread(self._sched_fd, 96, 0).split()[1]
        except (OSError, ValueError, IndexError):
            return None
        # the CPU time from the thread's own clock: the kernel's schedstat figure for a
        # running thread lags by up to a scheduler tick; its run-queue wait is current
        # (it only grows while the thread waits, and this thread runs now)
        return time.thread_time_ns(), int(wait_ns)

    def _tick(self) -> None:
        mono = time.monotonic()   # one clock for the lateness and the stall's interval
        now = mono * 1e3
        sched = self._sched()
        if self._last is not None:
            lag = max(0.0, now - self._last - self.interval_ms)
            self.lags_ms.append(lag)
            if lag > 2.0:
                self.stalls.append((self._last_mono, mono, lag))
                prev = self._last_sched
                self.stall_sched.append(None if sched is None or prev is None else
                                        ((sched[0] - prev[0]) / 1e6, (sched[1] - prev[1]) / 1e6))
        self._last = now
        self._last_mono = mono
        self._last_sched = sched

    @property
    def worst_ms(self) -> float:
        return max(self.lags_ms) if self.lags_ms else 0.0

    def percentile_ms(self, q: float) -> float:
        return float(np.percentile(self.lags_ms, q)) if self.lags_ms else 0.0

    def worst_unexplained_ms(self, pauses, strict: bool = False) -> float:
        """The worst stall once the machine's pauses (:class:`app.system.host_pauses.HostPauseWatch`'s
        ``pauses``, watched over the same time) are taken out of each (``strict``: see
        :func:`app.system.host_pauses.unexplained_ms`)."""
        from app.system.host_pauses import unexplained_ms

        return max((unexplained_ms(s, pauses, strict) for s in self.stalls), default=0.0)

    def breakdown(self, n: int = 5, pauses=None) -> list[dict[str, float]]:
        """The ``n`` worst stalls (by what the machine's ``pauses`` leave unexplained,
        else by lateness), each with the GUI thread's interval split into ``cpu_ms``
        (it ran), ``runq_ms`` (ready, waiting for a CPU) and ``asleep_ms`` (the rest:
        the event loop's wait, or blocked on a lock or the GIL); None where the
        kernel gives no per-thread statistics."""
        from app.system.host_pauses import unexplained_ms

        rows = []
        for (t0, t1, lag), sc in zip(self.stalls, self.stall_sched):
            un = unexplained_ms((t0, t1, lag), pauses) if pauses is not None else lag
            row = {"lag_ms": round(lag, 2), "unexplained_ms": round(un, 2), "interval_ms": round(1e3 * (t1 - t0), 2)}
            if sc is not None:
                row.update(cpu_ms=round(sc[0], 2), runq_ms=round(sc[1], 2),
                           asleep_ms=round(1e3 * (t1 - t0) - sc[0] - sc[1], 2))
            rows.append(row)
        rows.sort(key=lambda r: r["unexplained_ms"], reverse=True)
        return rows[:n]

    def summary(self) -> dict[str, Any]:
        return {"ticks": len(self.lags_ms), "worst_ms": round(self.worst_ms, 2),
                "p99_ms": round(self.percentile_ms(99), 2), "median_ms": round(self.percentile_ms(50), 2)}
