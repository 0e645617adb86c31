"""End-to-end latency (app/live/latency.py): the meter's figures, the capture time a frame
set carries, and both pipelines' ``stats()["end_to_end"]`` on a source whose frames were
captured a known time before they are read."""

import dataclasses
import threading
import time

import numpy as np
import pytest

from app.content import GridContent
from app.live.latency import LatencyMeter, capture_time_s
from app.live.pipeline import LivePipeline
from app.live.process import ProcessPipeline
from app.live.safety import SafetyConfig
from app.sim import make_rig
from app.surface.area import detect_projection_area

AGE_S = 0.060      # the frames reach the app this long after their capture (a camera's transfer)


def test_the_meter_gives_median_p95_and_rate_of_what_it_was_given():
    m = LatencyMeter(window=100)
    t0 = 1000.0
    for i in range(100):           # latencies 1..100 ms, one frame every 10 ms
        end = t0 + 0.010 * i
        m.record(end - (i + 1) / 1000.0, end)
    s = m.summary()
    assert s["at"] == "show" and s["frames"] == 100
    assert s["median_ms"] == pytest.approx(50.5, abs=1e-6)
    assert s["p95_ms"] == pytest.approx(np.percentile(np.arange(1, 101), 95), abs=1e-6)
    assert s["shown_fps"] == pytest.approx(100.0, rel=1e-6)
    m.record(None, t0 + 1.0)        # of no known age: counted for the rate, not the latency
    assert m.summary()["frames"] == 101 and m.summary()["median_ms"] == pytest.approx(50.5, abs=1e-6)
    m.reset()
    assert m.summary() == {"at": "show", "median_ms": None, "p95_ms": None, "shown_fps": None, "frames": 0}
    with pytest.raises(ValueError, match="at must be"):
        LatencyMeter(at="screen")


def test_a_frames_capture_time_is_its_host_time_never_after_its_read():
    @dataclasses.dataclass
    class F:
        host_time_s: float | None

    assert capture_time_s(F(None), 5.0) == 5.0          # no device time: the read
    assert capture_time_s(F(4.94), 5.0) == 4.94         # the device's
    assert capture_time_s(F(5.2), 5.0) == 5.0           # a clock ahead of the host: not after the read
    assert capture_time_s(F(float("nan")), 5.0) == 5.0
    assert capture_time_s(object(), 5.0) == 5.0          # a source without the field


class AgedSource:
    """The rig's frame sets at ``fps``, each stamped as captured ``AGE_S`` before its read."""

    def __init__(self, cam, n=3, fps=30.0):
        self.bank = [cam.read() for _ in range(n)]
        self.identity, self.color_model, self.depth_model = cam.identity, cam.color_model, cam.depth_model
        self.T_color_depth, self.depth_unit_mm = cam.T_color_depth, cam.depth_unit_mm
        self.period = 1.0 / fps
        self.count = 0
        self.next_t = None

    def read(self, timeout_s=1.0):
        now = time.perf_counter()
        self.next_t = now if self.next_t is None else self.next_t
        if self.next_t > now:
            time.sleep(self.next_t - now)
        self.next_t += self.period
        fs = self.bank[self.count % len(self.bank)]
        self.count += 1
        return dataclasses.replace(fs, color_frame_number=self.count, depth_frame_number=self.count,
                                   host_time_s=time.perf_counter() - AGE_S)

    def close(self):
        pass


class Counting:
    def __init__(self, size):
        self.size = size
        self.lock = threading.Lock()
        self.n = 0

    def show(self, image):
        with self.lock:
            self.n += 1


@pytest.mark.parametrize("kind", [LivePipeline, ProcessPipeline], ids=["threads", "process"])
def test_end_to_end_latency_counts_the_frames_age_before_its_read(kind):
    rig = make_rig("plane", 0.25, 2)
    cal = rig.truth.calibration()
    detect_projection_area(rig.camera, rig.projector, cal)
    src = AgedSource(rig.camera)
    live = kind(src, Counting(rig.projector.size), cal, GridContent(), safety=SafetyConfig(blank_after_s=None))
    live.start()
    try:
        t0 = time.monotonic()
        while live.stats()["end_to_end"]["frames"] < 12 and time.monotonic() - t0 < 60:
            time.sleep(0.02)
    finally:
        live.stop()
    s = live.stats()
    e = s["end_to_end"]
    assert e["at"] == "show" and e["frames"] >= 12
    # each frame's latency is its age at the read plus read -> show (the pipeline's own
    # figure, the median of the same frames'); the two medians are of the same frames
    assert e["median_ms"] == pytest.approx(1000.0 * AGE_S + s["latency_ms"], abs=3.0)
    assert e["p95_ms"] >= e["median_ms"] and e["shown_fps"] > 5
