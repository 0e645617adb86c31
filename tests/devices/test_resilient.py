"""Fault handling with scripted fake sources: timeouts, disconnects, hangs, reconnects."""

import threading
import time

import numpy as np
import pytest

from app.devices import DeviceDisconnected, DeviceIdentity, FrameSet, FrameSource
from app.devices.realsense.source import RecordingEnded
from app.devices.resilient import DISCONNECTED, ENDED, STREAMING, TIMEOUT, ResilientSource
from calibration.models import CameraModel

MODEL = CameraModel(K=[[100, 0, 32], [0, 100, 24], [0, 0, 1]], dist=np.zeros(5), size=(64, 48), name="depth")


class Bus:
    """A fake USB bus: which serials are plugged in, and a script of what reads do."""

    def __init__(self):
        self.plugged = {"A1"}
        self.script = []       # per read: "ok", "timeout", "unplug", "hang", "end"
        self.opened = 0
        self.release = threading.Event()


class FakeCamera:
    def __init__(self, bus, serial="A1"):
        if serial not in bus.plugged:
            raise RuntimeError(f"no camera {serial}")
        bus.opened += 1
        self.bus = bus
        self.identity = DeviceIdentity("realsense", "Fake D435", serial)
        self.color_model = MODEL
        self.depth_model = MODEL
        self.T_color_depth = np.eye(4)
        self.depth_unit_mm = 1.0
        self.n = 0
        self.closed = False

    def read(self, timeout_s=1.0):
        step = self.bus.script.pop(0) if self.bus.script else "ok"
        if self.identity.serial not in self.bus.plugged or step == "unplug":
            self.bus.plugged.discard(self.identity.serial)
            raise DeviceDisconnected("unplugged")
        if step == "timeout":
            time.sleep(min(timeout_s, 0.01))
            raise TimeoutError("no frame")
        if step == "hang":
            self.bus.release.wait(10)
            raise TimeoutError("late")
        if step == "end":
            raise RecordingEnded("recording ended")
        self.n += 1
        d = np.full((48, 64), self.n, np.uint16)
        return FrameSet(np.zeros((48, 64, 3), np.uint8), d, 1.0, 33.3 * self.n, 33.3 * self.n, self.n, self.n)

    def close(self):
        self.closed = True


def _src(bus, **kw):
    return ResilientSource(lambda: FakeCamera(bus), reconnect_interval_s=0.0, **kw)


def test_it_is_a_frame_source_with_the_wrapped_models():
    bus = Bus()
    src = _src(bus)
    assert isinstance(src, FrameSource)
    assert src.identity.serial == "A1" and src.depth_model is MODEL and src.depth_unit_mm == 1.0
    assert src.read(0.1).depth_raw[0, 0] == 1


def test_timeouts_are_retried_a_bounded_number_of_times_then_reported():
    bus = Bus()
    events = []
    src = _src(bus, retries=2, on_event=lambda s, m: events.append(s))
    bus.script = ["timeout", "timeout", "ok"]
    r = src.poll(0.05)
    assert r.fresh and r.status == STREAMING and src.stats.timeouts == 2
    bus.script = ["timeout"] * 3 + ["ok"]
    r = src.poll(0.05)
    assert not r.fresh and r.status == TIMEOUT and "3 attempts" in r.message
    assert r.frames is not None and r.frames.depth_raw[0, 0] == 1      # the last good frame set, held
    assert src.stats.timeout_reports == 1 and events == [TIMEOUT]
    with pytest.raises(TimeoutError):
        bus.script = ["timeout"] * 3
        src.read(0.05)
    assert src.read(0.05).depth_raw[0, 0] == 2      # the stream resumes
    assert src.status == STREAMING


def test_disconnect_holds_state_and_reconnects_when_the_serial_returns():
    bus = Bus()
    src = _src(bus)
    first = src.read(0.1)
    models = (src.identity, src.color_model, src.depth_model)
    bus.script = ["unplug"]
    r = src.poll(0.1)
    assert r.status == DISCONNECTED and not r.fresh and r.frames is first and src.source is None
    # while it is away: fast answers, no hang, the same last frame set
    t0 = time.perf_counter()
    for _ in range(5):
        r = src.poll(0.5)
        assert r.status == DISCONNECTED and r.frames is first
    assert time.perf_counter() - t0 < 0.5
    with pytest.raises(DeviceDisconnected):
        src.read(0.1)
    bus.plugged.add("A1")
    r = src.poll(0.1)
    assert r.fresh and r.status == STREAMING and "reconnected" in src.stats.events[-1][2]
    assert (src.identity, src.color_model, src.depth_model) == models
    assert src.stats.disconnects == 1 and src.stats.reconnects == 1 and bus.opened == 2


def test_another_serial_is_not_taken_for_the_lost_camera():
    bus = Bus()
    serial = {"s": "A1"}
    src = ResilientSource(lambda: FakeCamera(bus, serial["s"]), reconnect_interval_s=0.0)
    src.read(0.1)
    bus.script = ["unplug"]
    src.poll(0.1)
    bus.plugged.add("B2")
    serial["s"] = "B2"
    r = src.poll(0.1)
    assert r.status == DISCONNECTED and "different camera (B2)" in r.message
    serial["s"] = "A1"
    bus.plugged.add("A1")
    assert src.poll(0.1).fresh


def test_the_availability_check_gates_reconnect_attempts():
    bus = Bus()
    calls = []
    src = ResilientSource(lambda: FakeCamera(bus), reconnect_interval_s=0.0,
                          available=lambda s: calls.append(s) or s in bus.plugged)
    src.read(0.1)
    bus.script = ["unplug"]
    src.poll(0.1)
    opened = bus.opened
    for _ in range(3):
        src.poll(0.1)
    assert bus.opened == opened and calls == ["A1"] * 3       # no reopen attempts while absent
    bus.plugged.add("A1")
    assert src.poll(0.1).fresh and bus.opened == opened + 1


def test_a_hung_read_never_blocks_the_caller():
    bus = Bus()
    src = _src(bus, hang_margin_s=0.2)
    src.read(0.1)
    bus.script = ["hang"]
    t0 = time.perf_counter()
    r = src.poll(0.1)
    took = time.perf_counter() - t0
    assert r.status == DISCONNECTED and "stopped answering" in r.message
    assert took < 1.0
    # while the stuck read is still inside the driver, nothing new is started on it
    t0 = time.perf_counter()
    assert src.poll(0.1).status == DISCONNECTED
    assert time.perf_counter() - t0 < 0.2
    bus.release.set()
    time.sleep(0.05)
    assert src.poll(0.1).fresh      # reopened once the stuck read returned


def test_a_recording_that_ends_is_reported_and_not_reopened():
    bus = Bus()
    src = _src(bus)
    src.read(0.1)
    bus.script = ["end"]
    r = src.poll(0.1)
    assert r.status == ENDED and "ended" in r.message
    opened = bus.opened
    assert src.poll(0.1).status == ENDED and bus.opened == opened
    src.close()
    assert src.poll(0.1).status == "closed"


def test_the_wrapped_cameras_controls_stay_reachable_and_open_rig_wraps_a_camera_by_default(monkeypatch):
    """Issue 16: reconnect is the default for a real camera; its controls (the calibration
    capture locks its exposure through them) are still there through the wrapper."""
    import app.devices.realsense.source as rs_source
    from app.rigs.open import open_rig

    bus = Bus()

    class Camera(FakeCamera):
        def __init__(self, serial=None, streams=None):
            super().__init__(bus, serial or "A1")

        def set_auto_exposure(self, enabled, exposure=None, gain=None):
            self.auto = enabled

    class Watcher:
        def present(self, serial=None):
            return serial in bus.plugged

    monkeypatch.setattr(rs_source, "RealSenseSource", Camera)
    monkeypatch.setattr(rs_source, "DeviceWatcher", Watcher)
    rig = open_rig("realsense", fallback=False)
    src = rig.source
    assert isinstance(src, ResilientSource) and rig.kind == "realsense"
    src.set_auto_exposure(False)
    assert src.source.auto is False
    bus.script = ["unplug"]
    with pytest.raises(DeviceDisconnected):
        src.read(0.1)
    with pytest.raises(AttributeError, match="disconnected"):
        src.set_auto_exposure(True)
    bus.plugged.add("A1")
    src.reconnect_interval_s = 0.0
    assert src.read(0.1).depth_raw[0, 0] == 1 and src.stats.reconnects == 1   # a new camera object
    assert not isinstance(open_rig("realsense", fallback=False, resilient=False).source, ResilientSource)
