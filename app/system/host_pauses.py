"""When the machine itself stopped running us: pauses of each CPU seen by a watcher
that nothing of ours can delay.

On a shared virtual machine a process is sometimes not run at all for tens of
milliseconds (the host runs other guests): a plain Qt event loop with nothing to
do shows 50-100 ms "stalls" there. To tell those from stalls our code causes,
:class:`HostPauseWatch` runs one tiny watcher process per CPU, pinned to it and at
real-time priority where the OS allows it (``SCHED_FIFO``: it preempts every
normal thread, so our own load cannot delay it). Each watcher sleeps 0.5 ms at a
time and records every gap in ``time.monotonic()`` longer than ``min_gap_ms``: a
time when its CPU did not run at all. :func:`unexplained_ms` then takes a stall
seen by another thread (an interval of the same monotonic clock) and subtracts the
longest pause of any one CPU within it: what is left is the part of the stall the
machine does not explain. Which CPU the stalled thread was on is not known, so
this is lenient for us; ``strict=True`` takes out only the time when every CPU
was paused at once, which is lenient for the machine. The truth lies between.

    with HostPauseWatch() as watch:
        ...                                  # run and record stalls (t0, t1)
    left = [unexplained_ms(s, watch.pauses) for s in stalls]

No Qt here (the GUI's lag probes and benchmarks use it; see ``tools/lagbench.py``).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time

#: the watcher's sleep between looks at the clock (s)
WATCH_SLEEP_S = 0.0005


def _watch(cpu: int | None, realtime: bool, min_gap_s: float, conn, stop) -> None:  # in the child
    rt = False
    try:
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})
        if realtime:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
            rt = True
    except (OSError, AttributeError):  # no permission (not root, no CAP_SYS_NICE) or no such call
        pass
    gaps = []
    parent = os.getppid()
    last = time.monotonic()
    conn.send(("ready", rt))
    n = 0
    while not stop.is_set():
        time.sleep(WATCH_SLEEP_S)
        now = time.monotonic()
        if now - last > min_gap_s:
            gaps.append((last, now))
        last = now
        n += 1
        if n % 200 == 0 and os.getppid() != parent:   # the parent died without stopping us
            return
    conn.send(("gaps", gaps))


class HostPauseWatch:
    """One watcher process per CPU (see the module's text); :attr:`pauses` holds,
    after :meth:`stop`, each CPU's list of ``(t0, t1)`` gaps in ``time.monotonic()``;
    :attr:`realtime` says whether every watcher got real-time priority (without it
    our own load can delay a watcher, and a stall of ours may then be taken for a
    pause of the machine)."""

    def __init__(self, min_gap_ms: float = 3.0, realtime: bool = True) -> None:
        self.min_gap_s = min_gap_ms / 1000.0
        self.want_realtime = realtime
        try:
            self.cpus: list[int | None] = sorted(os.sched_getaffinity(0))
        except AttributeError:  # not Linux: one unpinned watcher
            self.cpus = [None]
        self.pauses: list[list[tuple[float, float]]] = []
        self.realtime = False
        self._procs: list = []

    def start(self) -> "HostPauseWatch":
        ctx = mp.get_context("spawn")
        self._stop = ctx.Event()
        self._procs = []
        for cpu in self.cpus:
            parent, child = ctx.Pipe(duplex=False)
            p = ctx.Process(target=_watch, args=(cpu, self.want_realtime, self.min_gap_s, child, self._stop),
                            daemon=True, name=f"host-pause-watch-{cpu}")
            p.start()
            child.close()
            self._procs.append((p, parent))
        rts = []
        for p, conn in self._procs:
            if not conn.poll(30):
                self.stop()
                raise RuntimeError("a host-pause watcher did not start")
            rts.append(conn.recv()[1])
        self.realtime = all(rts)
        return self

    def stop(self) -> None:
        if not self._procs:
            return
        self._stop.set()
        self.pauses = []
        for p, conn in self._procs:
            gaps = conn.recv()[1] if conn.poll(10) else []
            self.pauses.append([tuple(g) for g in gaps])
            p.join(5)
            if p.is_alive():
                p.kill()
        self._procs = []

    def __enter__(self) -> "HostPauseWatch":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def worst_pause_ms(self) -> float:
        return max(((t1 - t0) * 1000.0 for gaps in self.pauses for t0, t1 in gaps), default=0.0)


def paused_within_ms(t0: float, t1: float, pauses: list[list[tuple[float, float]]]) -> float:
    """The longest time any one CPU was paused within ``[t0, t1]`` (ms)."""
    best = 0.0
    for gaps in pauses:
        s = sum(max(0.0, min(t1, b) - max(t0, a)) for a, b in gaps)
        best = max(best, s)
    return best * 1000.0


def all_paused_within_ms(t0: float, t1: float, pauses: list[list[tuple[float, float]]]) -> float:
    """How long every CPU was paused at once within ``[t0, t1]`` (ms)."""
    if not pauses:
        return 0.0
    common = [(t0, t1)]
    for gaps in pauses:
        clipped = [(max(t0, a), min(t1, b)) for a, b in gaps if b > t0 and a < t1]
        common = [(max(a, c), min(b, d)) for a, b in common for c, d in clipped if min(b, d) > max(a, c)]
    return sum(b - a for a, b in common) * 1000.0


def unexplained_ms(stall: tuple[float, float, float], pauses: list[list[tuple[float, float]]],
                   strict: bool = False) -> float:
    """What is left of a stall once the machine's pauses are taken out: ``stall`` is
    ``(t0, t1, lag_ms)`` (the interval in ``time.monotonic()`` and how late it made
    the tick); the result is ``lag_ms`` less the longest one-CPU pause within the
    interval (``strict``: less only the time when every CPU was paused), never
    below 0."""
    t0, t1, lag = stall
    taken = all_paused_within_ms(t0, t1, pauses) if strict else paused_within_ms(t0, t1, pauses)
    return max(0.0, lag - taken)
