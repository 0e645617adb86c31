"""A frame source that survives what real hardware does.

:class:`ResilientSource` wraps any :class:`~app.devices.base.FrameSource` made by
a factory and

* retries frame timeouts a bounded number of times, then reports them;
* never blocks its caller for longer than a bounded time, even when the wrapped
  source itself hangs (reads run on a worker thread with a deadline);
* turns :class:`~app.devices.base.DeviceDisconnected` into the status
  ``disconnected`` and, when the same serial is available again, reopens it by
  itself (refusing a different serial, which would not match the calibration);
* keeps its state across all of this: the identity, the device models, the last
  good frame set and the counters and events, so the live pipeline can hold the
  last surface and the session and calibration stay untouched;
* passes on what else the wrapped source offers (its controls: ``set_auto_exposure``
  and the like) to the source there now;
* passes on what the wrapped source tells of itself (a damaged recording's
  ``take_notices``): each notice becomes a ``damaged`` event and is handed on by
  :meth:`ResilientSource.take_notices`, so the live pipeline reports it.

:meth:`ResilientSource.poll` never raises for hardware faults: it returns the
fresh frame set or the last good one with the status, which is what a live loop
wants. :meth:`ResilientSource.read` keeps the ``FrameSource`` contract.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from app.devices.base import DeviceDisconnected, FrameSet, FrameSource

STREAMING, TIMEOUT, DISCONNECTED, ENDED, CLOSED = "streaming", "timeout", "disconnected", "ended", "closed"
DAMAGED = "damaged"     # an event (not a status): the source reported damage and goes on


@dataclass
class ReadResult:
    """What :meth:`ResilientSource.poll` returns.

    ``frames`` is the fresh frame set when ``fresh``, else the last good one (or
    None before the first); ``status`` is one of ``streaming``, ``timeout``,
    ``disconnected``, ``ended``, ``closed``; ``message`` says what happened."""

    frames: FrameSet | None
    fresh: bool
    status: str
    message: str = ""


@dataclass
class SourceStats:
    frames: int = 0
    timeouts: int = 0            # single attempts that timed out
    timeout_reports: int = 0     # reads that failed after all retries
    disconnects: int = 0
    reconnects: int = 0
    reconnect_failures: int = 0
    events: list = field(default_factory=list)   # (monotonic time, status, message), newest last

    def to_json(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "events"} | {
            "events": [{"t": t, "status": s, "message": m} for t, s, m in self.events[-50:]]}


class _Worker:
    """One read at a time on a daemon thread, waited for with a deadline."""

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None
        self._result = None

    @property
    def busy(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def run(self, fn, deadline_s: float):
        if self.busy:
            return ("stuck", None)
        box = {}

        def target():
            try:
                box["ok"] = fn()
            except BaseException as exc:  # handed to the caller
                box["err"] = exc

        self._thread = threading.Thread(target=target, daemon=True, name="frame-read")
        self._thread.start()
        self._thread.join(deadline_s)
        if self._thread.is_alive():
            return ("stuck", None)
        self._thread = None
        if "err" in box:
            return ("err", box["err"])
        return ("ok", box["ok"])


class ResilientSource:
    """Bounded retries, disconnect detection and reconnection around a frame source.

    Args:
        factory: opens the source (and reopens it after a disconnect); raises when it cannot.
        retries: extra attempts after a timed-out read before the timeout is reported.
        available: optional cheap check whether the device is back (e.g. librealsense's
            devices-changed callback through ``DeviceWatcher.present(serial)``); without it,
            the factory is simply tried every ``reconnect_interval_s``.
        reconnect_interval_s: at most one reopen attempt per interval.
        hang_margin_s: how much longer than its own timeout a read may take before the
            source is treated as hung (reported ``disconnected``, never blocking the caller).
        on_event: called with (status, message) on every change of status.
    """

    def __init__(self, factory: Callable[[], FrameSource], *, retries: int = 2,
                 available: Callable[[str], bool] | None = None, reconnect_interval_s: float = 1.0,
                 hang_margin_s: float = 1.0, on_event: Callable[[str, str], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if retries < 0:
            raise ValueError("retries must be >= 0")
        self._factory = factory
        self.retries = int(retries)
        self._available = available
        self.reconnect_interval_s = float(reconnect_interval_s)
        self.hang_margin_s = float(hang_margin_s)
        self._on_event = on_event
        self._clock = clock
        self.stats = SourceStats()
        self.last_good: FrameSet | None = None
        self._worker = _Worker()
        self._next_reconnect = 0.0
        self.status = STREAMING
        self.message = ""
        self._notices: list[str] = []
        self._src = factory()
        self.identity = self._src.identity
        self.color_model = self._src.color_model
        self.depth_model = self._src.depth_model
        self.T_color_depth = self._src.T_color_depth
        self.depth_unit_mm = self._src.depth_unit_mm

    def __getattr__(self, name: str):
        """What else the wrapped source offers (a camera's exposure or emitter controls),
        from the source there now: ``AttributeError`` while it is disconnected."""
        src = self.__dict__.get("_src")
        if name.startswith("_") or src is None:
            raise AttributeError(f"{type(self).__name__} has no attribute {name!r}"
                                 + (" (the camera is disconnected)" if src is None and not name.startswith("_") else ""))
        return getattr(src, name)

    @property
    def source(self) -> FrameSource | None:
        """The wrapped source now (None while disconnected)."""
        return self._src

    def _set_status(self, status: str, message: str) -> None:
        changed = status != self.status or message != self.message
        self.status, self.message = status, message
        if changed:
            self.stats.events.append((self._clock(), status, message))
            del self.stats.events[:-200]
            if self._on_event is not None:
                self._on_event(status, message)

    # --- disconnect / reconnect ----------------------------------------------------------
    def _drop(self, message: str, status: str = DISCONNECTED) -> None:
        src, self._src = self._src, None
        if status == DISCONNECTED:
            self.stats.disconnects += 1
        self._next_reconnect = self._clock()
        self._set_status(status, message)
        if src is not None and not self._worker.busy:
            try:
                src.close()
            except Exception:  # a source that is gone may fail to close; nothing to keep
                pass

    def _try_reconnect(self) -> bool:
        now = self._clock()
        if now < self._next_reconnect or self._worker.busy:
            return False
        self._next_reconnect = now + self.reconnect_interval_s
        serial = self.identity.serial
        if self._available is not None and not self._available(serial):
            return False
        try:
            src = self._factory()
        except Exception as exc:
            self.stats.reconnect_failures += 1
            self._set_status(DISCONNECTED, f"{self.identity.name} {serial} is disconnected "
                                           f"(reconnect failed: {exc})")
            return False
        if src.identity.serial != serial:
            src.close()
            self.stats.reconnect_failures += 1
            self._set_status(DISCONNECTED, f"a different camera ({src.identity.serial}) appeared; waiting for "
                                           f"{serial}, which the session and calibration belong to")
            return False
        self._src = src
        # the device's own calibration may have been updated while it was away; report, keep ours
        self.stats.reconnects += 1
        self._set_status(STREAMING, f"{self.identity.name} {serial} reconnected")
        return True

    # --- reading -------------------------------------------------------------------------
    def poll(self, timeout_s: float = 1.0) -> ReadResult:
        """The next frame set, or the last good one with the reason; never raises for
        timeouts or disconnects and returns within about
        ``(retries + 1) * timeout_s + hang_margin_s``."""
        if self.status == CLOSED:
            return ReadResult(self.last_good, False, CLOSED, "the source is closed")
        if self.status == ENDED:
            return ReadResult(self.last_good, False, ENDED, self.message)
        if self._src is None and not self._try_reconnect():
            return ReadResult(self.last_good, False, self.status, self.message)
        last_err = ""
        for attempt in range(self.retries + 1):
            src = self._src
            kind, val = self._worker.run(lambda: src.read(timeout_s), timeout_s + self.hang_margin_s)
            if kind == "ok":
                self.last_good = val
                self.stats.frames += 1
                if self.status != STREAMING:
                    self._set_status(STREAMING, "")
                self._pass_notices(src)
                return ReadResult(val, True, STREAMING)
            if kind == "stuck":
                self._drop(f"{self.identity.name} {self.identity.serial} stopped answering (a read took more "
                           f"than {timeout_s + self.hang_margin_s:g} s); treated as disconnected")
                return ReadResult(self.last_good, False, self.status, self.message)
            if isinstance(val, DeviceDisconnected):
                ended = type(val).__name__ == "RecordingEnded"
                self._drop(str(val), ENDED if ended else DISCONNECTED)
                return ReadResult(self.last_good, False, self.status, self.message)
            if isinstance(val, TimeoutError):
                self.stats.timeouts += 1
                last_err = str(val)
                continue
            raise val
        self.stats.timeout_reports += 1
        self._set_status(TIMEOUT, f"no frames after {self.retries + 1} attempts of {timeout_s:g} s ({last_err})")
        return ReadResult(self.last_good, False, TIMEOUT, self.message)

    def _pass_notices(self, src) -> None:
        take = getattr(src, "take_notices", None)
        for note in (take() if take is not None else ()):
            self.stats.events.append((self._clock(), DAMAGED, note))
            del self.stats.events[:-200]
            self._notices.append(note)
            if self._on_event is not None:
                self._on_event(DAMAGED, note)

    def take_notices(self) -> list[str]:
        """The wrapped source's notices since the last call (oldest first)."""
        out, self._notices = self._notices, []
        return out

    def read(self, timeout_s: float = 1.0) -> FrameSet:
        """The ``FrameSource`` contract: a fresh frame set, ``TimeoutError`` after the
        bounded retries, :class:`DeviceDisconnected` while the device is away."""
        r = self.poll(timeout_s)
        if r.fresh:
            return r.frames
        if r.status == TIMEOUT:
            raise TimeoutError(r.message)
        raise DeviceDisconnected(r.message)

    def close(self) -> None:
        if self._src is not None and not self._worker.busy:
            self._src.close()
        self._src = None
        self._set_status(CLOSED, "closed")
