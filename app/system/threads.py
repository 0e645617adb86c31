"""Thread priorities: in a process with a GUI, every thread but the GUI thread
yields the CPU to it.

On a machine with few cores the live pipeline's threads (and the views', the
camera's, OpenCV's and the strip helpers') keep the cores busy. When the GUI
thread wakes (a timer, a paint, the operator's click) it then waits on the
kernel's run queue for a CPU: 6-19 ms of its worst stalls on a 2-core machine
(measured with ``python -m tools.lagbench --live --fps 30 --breakdown``). A thread
with a higher nice value loses to a nice-0 thread whenever both are ready, and
still gets all the CPU the GUI thread leaves, so the pipeline's rate is the same
unless the CPU is truly short, and then the operator's window is what stays
responsive.

Linux only: there a nice value belongs to each thread (``setpriority`` on a
thread id). Elsewhere (where it would change the whole process) these functions
do nothing and return 0, except :func:`lower_process`, meant for a worker
process, which lowers the whole process where the system has ``os.nice``. Nice
values are only ever raised (that needs no privilege; lowering them again does),
so a thread lowered once stays lowered.
"""

from __future__ import annotations

import os
import sys
import threading

#: the nice value worker threads get (0 is the default; 19 the lowest priority)
WORKER_NICE = 10
#: threads left as they are: the window system's, which feed the GUI thread its events
KEEP = ("QXcbEventQueue", "QDBusConnection", "QWaylandEventTh")

_LINUX = sys.platform.startswith("linux")


def supported() -> bool:
    """Whether each thread has its own nice value here (Linux)."""
    return _LINUX


def lower_thread(tid: int | None = None, nice: int = WORKER_NICE) -> bool:
    """Give thread ``tid`` (default: the calling thread) at least nice value ``nice``.
    True if it has it now; False where it is gone or not supported."""
    if not _LINUX:
        return False
    return _lower(threading.get_native_id() if tid is None else int(tid), nice) is not None


def _lower(tid: int, nice: int, keep=()) -> bool | None:
    """Thread ``tid`` to at least ``nice`` unless its name starts with one of ``keep``:
    True if lowered now, False if it already was (or is kept), None if it is gone."""
    try:
        if os.getpriority(os.PRIO_PROCESS, tid) >= nice:
            return False
        if keep:
            with open(f"/proc/self/task/{tid}/comm") as f:
                if f.read().strip().startswith(keep):
                    return False
        os.setpriority(os.PRIO_PROCESS, tid, nice)
        return True
    except OSError:        # the thread ended meanwhile, or no such thread
        return None


def lower_all_but(keep_tid: int, nice: int = WORKER_NICE) -> int:
    """Give every thread of this process except ``keep_tid`` (and the window
    system's, :data:`KEEP`) at least nice value ``nice`` (``keep_tid=0``: every
    thread, the caller's too); returns how many threads were lowered now. Cheap (a
    few microseconds per thread): call it again after threads were started, or now
    and then."""
    if not _LINUX:
        return 0
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return 0
    return sum(bool(_lower(tid, nice, KEEP)) for tid in tids if tid != keep_tid)


def lower_process(nice: int = WORKER_NICE) -> bool:
    """For a worker process (the virtual rig's, the live pipeline's): every thread of it,
    and all it starts later, at least nice value ``nice``. On Linux each thread
    (:func:`lower_all_but`); elsewhere with a process-wide ``os.nice`` where there is
    one (macOS: there a nice value is the process's, which is what is wanted here).
    True if done."""
    if _LINUX:
        lower_all_but(0, nice)
        return True
    if hasattr(os, "nice"):
        try:
            now = os.nice(0)
            if now < nice:
                os.nice(nice - now)
            return True
        except OSError:
            return False
    return False


def nice_of(tid: int | None = None) -> int | None:
    """The nice value of thread ``tid`` (default: the caller); None where unknown."""
    if not _LINUX:
        return None
    try:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id() if tid is None else int(tid))
    except OSError:
        return None
