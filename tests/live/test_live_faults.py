"""The live pipeline never dies silently (issue 16): every fault injected through
app.live.faults (a driver error, a malformed frame, a content or a projector that raises,
an unplugged camera behind a ResilientSource, a stall, a stuck show path, a killed
child) shows in stats()["fault"] within 1 s, the projector gets no garbage (the last
good image or black), and frames are shown again once the input is good again.

Fake devices: the frames are one depth frame of a quarter-resolution virtual rig,
replayed; the calibration is that rig's (a fixture, read here only)."""

import copy
import threading
import time

import numpy as np
import pytest

from app.content import GridContent
from app.devices.base import FrameSet
from app.devices.resilient import ResilientSource
from app.live.faults import FaultySource, kill_child
from app.live.pipeline import LivePipeline
from app.live.process import ProcessPipeline

PX_PER_MM = 1.0
BOUND_S = 1.0          # the target: a fault is reported within 1 s


@pytest.fixture(scope="module")
def setup():
    from app.sim import make_rig
    from app.surface.area import ProjectionArea
    from app.warp.geometry import invert_T

    rig = make_rig("plane", 0.25, 2)
    cal = rig.truth.calibration()
    # a 200 x 120 mm area centred on the footprint (the rig's world: the plane, z towards the devices)
    T_world_plane = np.eye(4)
    T_world_plane[:3, 3] = [-100.0, -60.0, 0.0]
    cal.set_projection_area(ProjectionArea(invert_T(rig.config.T_world_color) @ T_world_plane, (200.0, 120.0)))
    return rig, cal, rig.camera.read()


class Replay:
    """One frame set, numbered, every 10 ms (a camera at 100 fps)."""

    def __init__(self, inner, fs) -> None:
        self.fs, self.count = fs, 0
        self.identity, self.color_model, self.depth_model = inner.identity, inner.color_model, inner.depth_model
        self.T_color_depth, self.depth_unit_mm = inner.T_color_depth, inner.depth_unit_mm

    def read(self, timeout_s: float = 1.0):
        time.sleep(0.01)
        self.count += 1
        f = self.fs
        return FrameSet(f.color, f.depth_raw, f.depth_unit_mm, f.color_timestamp_ms, f.depth_timestamp_ms,
                        self.count, self.count)

    def close(self) -> None:
        pass


class Proj:
    """Keeps what it was shown; ``fail`` makes ``show`` raise, ``hold`` makes it block."""

    def __init__(self, size) -> None:
        self.size = tuple(size)
        self.images: list[np.ndarray] = []
        self.fail = False
        self.hold = threading.Event()
        self.lock = threading.Lock()

    def show(self, img) -> None:
        if self.fail:
            raise RuntimeError("injected projector failure")
        while self.hold.is_set():
            time.sleep(0.01)
        with self.lock:
            self.images.append(np.array(img))
            del self.images[:-400]

    def count(self) -> int:
        with self.lock:
            return len(self.images)

    def since(self, n: int) -> list[np.ndarray]:
        with self.lock:
            return self.images[n:]


class Failing(GridContent):
    def render(self, grid):
        raise RuntimeError("injected content failure")


def until(cond, timeout_s: float = 20.0) -> float:
    """Seconds until ``cond()`` holds (fails the test after ``timeout_s``)."""
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout_s, "timed out"
        time.sleep(0.005)
    return time.monotonic() - t0


def fault_kind(p):
    f = p.stats()["fault"]
    return f["kind"] if f else None


def clean_or_black(images, good) -> None:
    """Every image is black or (nearly) the last good one: never a half-drawn frame."""
    for img in images:
        if not img.any():
            continue
        differ = np.mean(np.abs(img.astype(np.int16) - good.astype(np.int16)).max(axis=-1) > 30)
        assert differ < 0.01, f"{differ:.1%} of the pixels differ from the last good image"


def shows_again(p, proj, n_more: int = 3) -> None:
    """Frames are shown again (the counters grow) and no fault is left."""
    f0, n0 = p.stats()["frames"], proj.count()
    until(lambda: p.stats()["frames"] >= f0 + n_more and proj.count() >= n0 + n_more)
    until(lambda: p.stats()["fault"] is None, 3.0)


def test_each_fault_of_a_running_pipeline_is_reported_within_1_s_and_recovered_from(setup):
    rig, cal, fs = setup
    src = FaultySource(Replay(rig.camera, fs))
    proj = Proj(rig.projector.size)
    live = LivePipeline(src, proj, cal, GridContent(spacing_mm=40.0), px_per_mm=PX_PER_MM, stall_s=0.4)
    live.start()
    try:
        until(lambda: proj.count() >= 3)
        good = proj.since(-1)[0]
        assert good.mean() > 1.0                     # a picture (the grid), not black
        lat = {}

        # a driver error on every read for 1 s: reported, counted once, no busy loop
        n, reads = proj.count(), src.reads
        src.fail(10 ** 9)
        lat["read"] = until(lambda: fault_kind(live) == "read")
        time.sleep(0.6)
        s = live.stats()
        assert "RuntimeError: injected driver error" in s["last_error"]
        assert src.reads - reads <= 9, "the reader spins on a failing camera"   # backed off: ~6 in 0.6 s
        assert s["faults_total"] == 1 and len(s["faults"]) <= 50
        assert len(proj.since(n)) <= 3     # at most the frames on their way (newest, handoff, being shown)
        src.fail(0)
        shows_again(live, proj)
        assert live.stats()["faults"][-1]["kind"] == "recovered"

        # malformed frames are refused before refinement
        n = proj.count()
        src.malformed(10 ** 9, "shape")
        lat["frame"] = until(lambda: fault_kind(live) == "frame")
        assert "uint16 (120, 212)" in live.stats()["fault"]["message"]
        time.sleep(0.2)
        assert len(proj.since(n)) <= 3
        src.malformed(0)
        shows_again(live, proj)

        # the content raises
        n = proj.count()
        t0 = time.monotonic()
        live.set_content(Failing())
        until(lambda: fault_kind(live) == "render")
        lat["render"] = time.monotonic() - t0
        assert "injected content failure" in live.last_error
        time.sleep(0.2)
        assert len(proj.since(n)) <= 3
        live.set_content(GridContent(spacing_mm=40.0))
        shows_again(live, proj)

        # the projector raises
        proj.fail = True
        lat["show"] = until(lambda: fault_kind(live) == "show")
        time.sleep(0.2)
        proj.fail = False
        shows_again(live, proj)

        # a stall past the limit (0.4 s): a fault, cleared when frames come again
        t0 = time.monotonic()
        src.stall(0.6)
        until(lambda: fault_kind(live) == "stall")
        lat["stall"] = time.monotonic() - t0
        assert 0.4 - 0.05 < lat["stall"] < 0.4 + 0.3   # not before the limit, soon after it
        assert "no frame from the camera" in live.stats()["fault"]["message"]
        shows_again(live, proj)

        clean_or_black(proj.since(0), good)
        assert all(v < BOUND_S for v in lat.values()), lat
        assert live._reader.is_alive() and live._thread.is_alive() and live._shower.is_alive()
    finally:
        live.stop()


@pytest.mark.parametrize("kind, said", [("none", "no frame set"), ("dtype", "float32"), ("3d", "(120, 212, 1)")])
def test_a_malformed_frame_is_refused_before_refinement(setup, kind, said):
    rig, cal, fs = setup
    src = FaultySource(Replay(rig.camera, fs))
    proj = Proj(rig.projector.size)
    live = LivePipeline(src, proj, cal, GridContent(), px_per_mm=PX_PER_MM)
    live.refiner.refine = None                     # would raise TypeError if it were reached
    src.malformed(1, kind)
    assert not live.step()
    f = live.stats()["fault"]
    assert f["kind"] == "frame" and said in f["message"] and proj.count() == 0


def test_unplugged_behind_a_resilient_source_blanks_and_comes_back(setup):
    rig, cal, fs = setup
    cam = FaultySource(Replay(rig.camera, fs))
    src = ResilientSource(cam.reopen, reconnect_interval_s=0.1)
    proj = Proj(rig.projector.size)
    live = LivePipeline(src, proj, cal, GridContent(spacing_mm=40.0), px_per_mm=PX_PER_MM, on_disconnect="blank")
    live.start()
    try:
        until(lambda: proj.count() >= 3)
        good = proj.since(-1)[0]
        assert good.mean() > 1.0                     # a picture (the grid), not black
        n = proj.count()
        cam.unplug(None)
        lat = until(lambda: fault_kind(live) == "disconnected")
        assert lat < BOUND_S
        assert not live.stats()["connected"]
        until(lambda: proj.count() > n and not proj.since(-1)[0].any(), BOUND_S)   # black
        time.sleep(0.5)                              # unplugged for a while: the reader keeps asking
        assert live._reader.is_alive()
        cam.replug()
        shows_again(live, proj)
        s = live.stats()
        assert s["connected"] and src.stats.reconnects == 1
        assert s["faults"][-1] == {**s["faults"][-1], "kind": "recovered", "of": "disconnected"}
        clean_or_black(proj.since(0), good)
        assert proj.since(-1)[0].any()               # the picture is back
    finally:
        live.stop()


def test_a_stuck_show_path_is_a_fault(setup):
    rig, cal, fs = setup
    proj = Proj(rig.projector.size)
    live = LivePipeline(Replay(rig.camera, fs), proj, cal, GridContent(), px_per_mm=PX_PER_MM, show_stall_s=0.3)
    live.start()
    try:
        until(lambda: proj.count() >= 2)
        t0 = time.monotonic()
        proj.hold.set()                              # show() blocks: frames come, none is shown
        until(lambda: fault_kind(live) == "stuck")
        assert 0.3 - 0.05 < time.monotonic() - t0 < BOUND_S
        proj.hold.clear()
        shows_again(live, proj)
    finally:
        proj.hold.clear()
        live.stop()


def test_an_absurd_projection_area_is_refused_at_construction(setup):
    rig, cal, fs = setup
    bad = copy.deepcopy(cal)
    bad.projection_area["size_mm"] = [1e7, 1e7]
    for make in (LivePipeline, ProcessPipeline):
        with pytest.raises(ValueError, match=r"projection_area\.size_mm \[1e\+07, 1e\+07\]"):
            make(Replay(rig.camera, fs), Proj(rig.projector.size), bad, GridContent())
    bad.projection_area["size_mm"] = [400.0, 250.0]
    with pytest.raises(ValueError, match="content grid of 40000x25000 px"):
        LivePipeline(Replay(rig.camera, fs), Proj(rig.projector.size), bad, GridContent(), px_per_mm=100.0)


def test_the_robot_api_target_reports_the_pipelines_fault(setup):
    from app.api.service import ProjectionTarget

    rig, cal, fs = setup
    src = FaultySource(Replay(rig.camera, fs))
    live = LivePipeline(src, Proj(rig.projector.size), cal, GridContent(), px_per_mm=PX_PER_MM)
    target = ProjectionTarget(live)
    src.fail(1)
    assert not live.step()
    assert target.faults() == ["live projection: camera read failed: RuntimeError: injected driver error"]
    src.malformed(1, "none")
    assert not live.step()                           # the camera answers again: that fault is over
    assert target.faults() == ["live projection: frame refused: the camera returned no frame set (None)"]


def test_the_child_process_pipeline_reports_a_driver_error_and_a_killed_child(setup):
    rig, cal, fs = setup
    src = FaultySource(Replay(rig.camera, fs))
    proj = Proj(rig.projector.size)
    p = ProcessPipeline(src, proj, cal, GridContent(spacing_mm=40.0), px_per_mm=PX_PER_MM, on_disconnect="blank")
    p.start()
    try:
        assert p.wait_ready(60)
        until(lambda: proj.count() >= 3)
        good = proj.since(-1)[0]
        assert good.mean() > 1.0                     # a picture (the grid), not black
        src.fail(10 ** 9)
        assert until(lambda: fault_kind(p) == "read") < BOUND_S
        assert "RuntimeError" in p.stats()["last_error"]
        src.fail(0)
        shows_again(p, proj)

        n = proj.count()
        t0 = time.monotonic()
        assert kill_child() == 1
        until(lambda: fault_kind(p) == "child")
        assert time.monotonic() - t0 < BOUND_S
        assert not p.stats()["connected"]
        until(lambda: proj.count() > n and not proj.since(-1)[0].any(), BOUND_S)   # blanked at once
        shows_again(p, proj)                          # the child was started again
        s = p.stats()
        assert s["restarts"] == 1 and s["connected"] and proj.since(-1)[0].any()
        clean_or_black(proj.since(0), good)
    finally:
        p.stop()
