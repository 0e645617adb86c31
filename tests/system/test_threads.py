"""Thread priorities (app.system.threads): a worker thread is lowered, the thread that is
kept is not, and nothing happens where threads have no nice value of their own."""

import threading

import pytest

from app.system import threads

linux_only = pytest.mark.skipif(not threads.supported(), reason="per-thread nice values are Linux's")


class Sleeper:
    """A thread that waits until told to end (its id known once started)."""

    def __init__(self, body=None) -> None:
        self.go, self.done = threading.Event(), threading.Event()
        self.seen = {}
        self.th = threading.Thread(target=self._run, args=(body,), daemon=True)
        self.th.start()
        assert self.go.wait(5)

    def _run(self, body) -> None:
        if body is not None:
            body(self.seen)
        self.go.set()
        self.done.wait(10)

    def end(self) -> None:
        self.done.set()
        self.th.join(5)


@linux_only
def test_a_thread_lowers_itself_and_only_itself():
    main_before = threads.nice_of()
    s = Sleeper(lambda seen: seen.update(ok=threads.lower_thread(), nice=threads.nice_of()))
    try:
        assert s.seen["ok"] and s.seen["nice"] >= threads.WORKER_NICE
        assert threads.nice_of(s.th.native_id) == s.seen["nice"]
        assert threads.nice_of() == main_before              # the caller's own thread is untouched
    finally:
        s.end()


@linux_only
def test_threads_started_by_a_lowered_thread_start_lowered():
    """What keeps OpenCV's and the strip helpers' threads low: the kernel hands a new
    thread its creator's nice value."""
    def body(seen):
        threads.lower_thread()
        child = Sleeper()
        seen["child_nice"] = threads.nice_of(child.th.native_id)
        child.end()

    s = Sleeper(body)
    s.end()
    assert s.seen["child_nice"] >= threads.WORKER_NICE


@linux_only
def test_lower_all_but_keeps_the_given_thread():
    main = threading.get_native_id()
    main_before = threads.nice_of()
    if main_before >= threads.WORKER_NICE:
        pytest.skip(f"this test runs at nice {main_before} already: its threads start lowered")
    workers = [Sleeper() for _ in range(3)]
    try:
        before = [threads.nice_of(w.th.native_id) for w in workers]
        assert any(b < threads.WORKER_NICE for b in before)   # the test starts from unlowered threads
        n = threads.lower_all_but(main)
        assert n >= sum(b < threads.WORKER_NICE for b in before)
        assert all(threads.nice_of(w.th.native_id) >= threads.WORKER_NICE for w in workers)
        assert threads.nice_of() == main_before
        assert threads.lower_all_but(main) == 0               # nothing left to lower
    finally:
        for w in workers:
            w.end()


def test_nothing_happens_where_nice_values_are_per_process(monkeypatch):
    monkeypatch.setattr(threads, "_LINUX", False)
    assert threads.lower_thread() is False
    assert threads.lower_all_but(threading.get_native_id()) == 0
    assert threads.nice_of() is None and not threads.supported()


def test_a_worker_process_lowers_itself_where_nice_is_per_process(monkeypatch):
    calls = []
    monkeypatch.setattr(threads, "_LINUX", False)
    monkeypatch.setattr(threads.os, "nice", lambda inc: calls.append(inc) or 3 + inc, raising=False)
    assert threads.lower_process() is True
    assert calls == [0, threads.WORKER_NICE - 3]    # asked where it is (3), then raised to 10


@linux_only
def test_a_worker_process_lowers_every_thread_on_linux():
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=_lowered_child, args=(q,))
    proc.start()
    nices = q.get(timeout=60)
    proc.join(10)
    assert nices and all(n >= threads.WORKER_NICE for n in nices), nices


def _lowered_child(q):
    import os as _os

    started = threading.Event()
    t = threading.Thread(target=started.wait, daemon=True)   # a thread from before
    t.start()
    threads.lower_process()
    after = threading.Thread(target=started.wait, daemon=True)   # and one from after
    after.start()
    q.put([_os.getpriority(_os.PRIO_PROCESS, int(tid)) for tid in _os.listdir("/proc/self/task")])
    started.set()
