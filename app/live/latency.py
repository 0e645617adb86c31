"""End-to-end latency: from the camera frame's capture to the projector's pixels.

A frame's capture time is its :attr:`~app.devices.base.FrameSet.host_time_s` where the
device gives it in this host's clock (a live D435 in librealsense's global time domain:
the frame's own timestamp), else the moment the app read it (the virtual rig renders a
frame when it is read; a recording's timestamps are of another day). Both are on
``time.perf_counter()``'s clock, which on Linux is the system-wide monotonic clock, so a
child process's times compare with this one's.

Where the frame ends: in the operator GUI, the projector window's paint of it (the
window records it: ``at="paint"``); headless, the projector output's ``show`` returning
(``at="show"``: no window paints there). Neither includes the display's own scan-out
and the projector's input lag (16-100 ms on real projectors, docs/virtual-rig.md), which
no software can see; the safety configuration's ``latency_s`` is where to add them.

:class:`LatencyMeter` keeps the last ``window`` frames' latencies and end times
(thread-safe): ``summary()`` gives the median, the 95th percentile and the rate of
frames that reached the end (``shown_fps``). No Qt here."""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np


def capture_time_s(frames, t_read: float) -> float:
    """The capture time of frame set ``frames`` read at ``t_read`` (perf_counter s): its
    ``host_time_s`` where the device gave one (never later than the read), else ``t_read``."""
    t = getattr(frames, "host_time_s", None)
    if t is None or not np.isfinite(t):
        return float(t_read)
    return float(min(t, t_read))


class LatencyMeter:
    """Latencies (ms) of the last ``window`` frames from capture to ``at`` ("show" or
    "paint"), and when each ended."""

    def __init__(self, window: int = 300, at: str = "show") -> None:
        if at not in ("show", "paint"):
            raise ValueError(f"at must be 'show' or 'paint', got {at!r}")
        self.at = at
        self._lock = threading.Lock()
        self._ms: deque = deque(maxlen=window)
        self._ends: deque = deque(maxlen=window)
        self.count = 0

    def record(self, captured_s: float | None, end_s: float | None = None) -> None:
        """One frame that reached the end at ``end_s`` (default: now), captured at
        ``captured_s`` (None: of no known age, counted for the rate only)."""
        end = time.perf_counter() if end_s is None else float(end_s)
        with self._lock:
            if captured_s is not None:
                self._ms.append(1000.0 * (end - float(captured_s)))
            self._ends.append(end)
            self.count += 1

    def reset(self) -> None:
        with self._lock:
            self._ms.clear()
            self._ends.clear()
            self.count = 0

    def summary(self) -> dict:
        """``{"at", "median_ms", "p95_ms", "shown_fps", "frames"}`` (None where too few)."""
        with self._lock:
            ms = np.asarray(self._ms, np.float64)
            ends = list(self._ends)
            n = self.count
        fps = (len(ends) - 1) / (ends[-1] - ends[0]) if len(ends) > 1 and ends[-1] > ends[0] else None
        return {"at": self.at, "median_ms": float(np.median(ms)) if ms.size else None,
                "p95_ms": float(np.percentile(ms, 95)) if ms.size else None, "shown_fps": fps, "frames": n}
