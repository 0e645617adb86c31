"""The calibration health monitor on the virtual rig (reduced: scale 0.25, one colour
sub-sample per pixel): a still scene raises no flag, a 0.2 deg knock of the projector is
flagged within a second and its shift estimated; the rig's truth is only the referee."""

import numpy as np
import pytest

from app.bench.bump import content_landing_xy, knock, landing_xy
from app.content.render import GridContent
from app.health.monitor import HealthMonitor
from app.live.pipeline import LivePipeline
from app.sim import make_rig
from app.surface.area import detect_projection_area

CHECK_HZ = 4.0


@pytest.fixture(scope="module")
def live():
    rig = make_rig("wavy", scale=0.25, seed=3, realism="realistic", supersample=1)
    cal = rig.truth.calibration()
    area = detect_projection_area(rig.camera, rig.projector, cal)
    pipe = LivePipeline(rig.camera, rig.projector, cal, GridContent(), area=area)
    events = []
    mon = HealthMonitor.for_pipeline(pipe, rate_hz=CHECK_HZ, on_event=events.append)
    pipe.attach_health(mon)
    return rig, area, pipe, mon, events


def _tick(rig, pipe, mon):
    rig.skip_frames(int(rig.config.fps / CHECK_HZ) - 1)     # the monitor samples at 4 Hz of simulated time
    pipe.step()
    return mon.check_pending()


def test_health_still_no_flag_then_knock_flagged_with_its_shift(live):
    rig, area, pipe, mon, events = live
    shifts = []
    for _ in range(44):                                       # 11 simulated seconds still
        _tick(rig, pipe, mon)
        if mon.last_shift_mm is not None:
            shifts.append(mon.last_shift_mm)
    assert mon.status()["state"] == "ok"
    assert mon.alarms == 0 and not events
    assert len(shifts) >= 35                                  # it measured (a skipped check is no proof)
    assert max(shifts) < 0.9                                  # measured 0.70 mm at this coarse scale (0.2 at 0.5)
    before, uv = content_landing_xy(rig, area, pipe)
    rig.bump_projector(knock(0.2, 0.0))
    true_shift = float(np.mean(np.linalg.norm(landing_xy(rig, area, uv) - before, axis=1)))
    # a 0.2 deg turn ~0.5 m above the surface: about 500 mm x tan(0.2 deg) = 1.75 mm
    assert 1.6 < true_shift < 2.1
    flagged_after = None
    for k in range(8):
        _tick(rig, pipe, mon)
        if mon.flagged:
            flagged_after = k + 1
            break
    assert flagged_after is not None and flagged_after <= 4   # measured 3 checks (0.75 s)
    assert [e["event"] for e in events] == ["bump"]
    _tick(rig, pipe, mon)
    est = mon.status()["shift_mm"]
    assert abs(est - true_shift) < 0.15 * true_shift          # measured within 3 %
    # the new state after a re-registration: a new reference, the flag cleared
    mon.reset_reference()
    assert not mon.flagged and mon.status()["state"] == "learning" and events[-1]["event"] == "cleared"


@pytest.fixture(scope="module")
def plane():
    rig = make_rig("plane", scale=0.25, seed=1, supersample=1)
    cal = rig.truth.calibration()
    return rig, cal, detect_projection_area(rig.camera, rig.projector, cal)


def test_health_monitor_skips_a_blank_content(plane):
    """Nothing to align (a black content) is no measurement, not a zero shift."""
    rig, cal, area = plane

    class Black:
        def render(self, grid):
            w, h = grid.size_px
            return np.zeros((h, w, 3), np.uint8)

    pipe = LivePipeline(rig.camera, rig.projector, cal, Black(), area=area)
    mon = HealthMonitor.for_pipeline(pipe, settle_s=0.0)
    pipe.attach_health(mon)
    for _ in range(3):
        pipe.step()
        assert mon.check_pending() is None
    assert mon.checks == 0 and "structure" in mon.status()["skip_reason"]


def test_health_monitor_thread_follows_the_threaded_pipeline(plane):
    """Live on threads: pipeline.start() starts the monitor's thread, which checks what the
    pipeline shows, at most ``rate_hz`` times a second; pipeline.stop() ends it."""
    import time

    rig, cal, area = plane
    from app.live.safety import SafetyConfig

    # (the monitor's thread, not the fail-closed rule: under load that rule would show black
    # instead of late frames, and the monitor is handed only what is shown)
    pipe = LivePipeline(rig.camera, rig.projector, cal, GridContent(), area=area,
                        safety=SafetyConfig(blank_after_s=None))
    mon = HealthMonitor.for_pipeline(pipe, rate_hz=5.0, settle_s=0.0)
    pipe.attach_health(mon)
    pipe.start()
    t0 = time.monotonic()
    try:
        while mon.checks < 2 and time.monotonic() - t0 < 20.0:   # (its low-priority thread waits under load)
            time.sleep(0.05)
        elapsed = time.monotonic() - t0
    finally:
        pipe.stop()
    assert mon.checks >= 2 and pipe.frames > mon.checks      # it checked what Live showed, not every frame
    assert mon.checks + mon.skipped <= 5.0 * elapsed + 1     # never above its rate
    assert mon.status()["state"] == "learning" and mon.status()["check_ms"] > 0
    n = mon.checks
    time.sleep(0.5)
    assert mon.checks == n                                   # stopped with Live
