"""Fault injection for the live pipeline (tests, the soak run): a frame source that
misbehaves on command, and the end of a :class:`~app.live.process.ProcessPipeline`'s child.

    src = FaultySource(camera)
    live = LivePipeline(src, projector, cal, content); live.start()
    src.fail(5)              # the next 5 reads raise RuntimeError (a driver error)
    src.malformed(3, "shape")  # the next 3 reads return a frame set with a wrong depth frame
    src.stall(2.0)           # no frame for 2 s (each read waits its timeout, then TimeoutError)
    src.unplug(1.5)          # DeviceDisconnected for 1.5 s (None: until replug())
    kill_child()             # SIGKILL the live pipeline's child process(es)

Every injection is recorded in ``injected`` as ``(monotonic s, kind)``. As the factory of a
:class:`~app.devices.resilient.ResilientSource`, :meth:`FaultySource.reopen` fails while
unplugged and returns the source once it is plugged in again (``close`` is ignored
while unplugged: the ResilientSource closes what it dropped), so the reconnect path
is the real one. No Qt here.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import threading
import time

import numpy as np

from app.devices.base import DeviceDisconnected

MALFORMED = ("shape", "dtype", "none", "3d")


class FaultySource:
    """A :class:`~app.devices.base.FrameSource` around ``wrapped`` that misbehaves on
    command (see the module docstring). Thread-safe: inject from any thread."""

    def __init__(self, wrapped) -> None:
        self.wrapped = wrapped
        self.identity = wrapped.identity
        self.color_model = wrapped.color_model
        self.depth_model = wrapped.depth_model
        self.T_color_depth = wrapped.T_color_depth
        self.depth_unit_mm = wrapped.depth_unit_mm
        self._lock = threading.Lock()
        self._fail = 0
        self._fail_exc: Exception | None = None
        self._bad = 0
        self._bad_kind = "shape"
        self._stall_until = 0.0
        self._unplug_until: float | None = None     # math.inf: until replug()
        #: (monotonic s, kind) of every injection, oldest first
        self.injected: list[tuple[float, str]] = []
        self.reads = 0

    def _note(self, kind: str) -> None:
        self.injected.append((time.monotonic(), kind))

    # --- injections ------------------------------------------------------------------------
    def fail(self, n: int = 1, exc: Exception | None = None) -> None:
        """The next ``n`` reads raise ``exc`` (default ``RuntimeError("injected driver error")``)."""
        with self._lock:
            self._fail, self._fail_exc = int(n), exc
            self._note("read")

    def malformed(self, n: int = 1, kind: str = "shape") -> None:
        """The next ``n`` reads return a malformed frame set: ``shape`` (the depth frame
        half its size), ``dtype`` (float32 depth), ``3d`` (a (h, w, 1) depth), ``none`` (None)."""
        if kind not in MALFORMED:
            raise ValueError(f"kind must be one of {', '.join(MALFORMED)}, got {kind!r}")
        with self._lock:
            self._bad, self._bad_kind = int(n), kind
            self._note("frame")

    def stall(self, seconds: float) -> None:
        """No frame for ``seconds``: each read waits its timeout (or the stall's end), then
        raises ``TimeoutError``."""
        with self._lock:
            self._stall_until = time.monotonic() + float(seconds)
            self._note("stall")

    def unplug(self, seconds: float | None = None) -> None:
        """Reads raise :class:`DeviceDisconnected` for ``seconds`` (None: until :meth:`replug`)."""
        with self._lock:
            self._unplug_until = float("inf") if seconds is None else time.monotonic() + float(seconds)
            self._note("disconnected")

    def replug(self) -> None:
        with self._lock:
            self._unplug_until = None

    @property
    def pending(self) -> bool:
        """Injected failing or malformed reads are still to come, or a stall or an unplug lasts."""
        with self._lock:
            return self._fail > 0 or self._bad > 0 or time.monotonic() < self._stall_until or self.unplugged

    @property
    def unplugged(self) -> bool:
        u = self._unplug_until
        return u is not None and time.monotonic() < u

    # --- the FrameSource -----------------------------------------------------------------------
    def reopen(self) -> "FaultySource":
        """A ResilientSource's factory: this source, unless it is unplugged (then ``RuntimeError``)."""
        if self.unplugged:
            raise RuntimeError(f"{self.identity.name} {self.identity.serial} is not connected")
        return self

    def read(self, timeout_s: float = 1.0):
        with self._lock:
            self.reads += 1
            if self.unplugged:
                raise DeviceDisconnected(f"{self.identity.name} {self.identity.serial} was unplugged (injected)")
            if self._fail > 0:
                self._fail -= 1
                raise self._fail_exc or RuntimeError("injected driver error")
            stall_left = self._stall_until - time.monotonic()
            bad = self._bad > 0
            if bad:
                self._bad -= 1
                kind = self._bad_kind
        if stall_left > 0:
            time.sleep(min(stall_left, timeout_s))
            if stall_left > timeout_s:
                raise TimeoutError(f"no frame within {timeout_s:g} s (injected stall)")
        fs = self.wrapped.read(timeout_s)
        if not bad:
            return fs
        if kind == "none":
            return None
        d = fs.depth_raw
        depth = {"shape": lambda: d[::2, ::2].copy(), "dtype": lambda: d.astype(np.float32),
                 "3d": lambda: d[:, :, None].copy()}[kind]()
        return dataclasses.replace(fs, depth_raw=depth)

    def close(self) -> None:
        if not self.unplugged:
            self.wrapped.close()


def kill_child(name: str = "omnisurface-live") -> int:
    """SIGKILL this process's live pipeline children (a
    :class:`~app.live.process.ProcessPipeline`'s, named ``name``); returns how many."""
    import multiprocessing as mp

    n = 0
    for child in mp.active_children():
        if child.name == name and child.pid is not None:
            os.kill(child.pid, getattr(signal, "SIGKILL", signal.SIGTERM))
            n += 1
    return n
