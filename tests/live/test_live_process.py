"""The live pipeline in a child process (app.live.process): the frames it shows are,
pixel for pixel, those of the pipeline run here on the same frames; content, the
first-shown report the robot API relies on, the camera going away, the child dying,
and nothing left behind."""

import os
import threading
import time

import numpy as np
import pytest

from app.content import GridContent, Symbol, SymbolScene
from app.devices.base import DeviceDisconnected
from app.live.pipeline import LivePipeline
from app.live.process import ProcessPipeline
from app.live.safety import SafetyConfig

#: these tests are about the process boundary: the fail-closed blank (black instead of a frame
#: later than 100 ms, such as the first one, which waits for the warp's build) is off in them,
#: but for test_a_child_that_dies_or_stalls_goes_black_within_100_ms
NO_BLANK = SafetyConfig(blank_after_s=None)


class Replay:
    """The same frame set at ~50 fps; ``gone`` makes the camera disconnect."""

    def __init__(self, fs) -> None:
        self.fs = fs
        self.gone = threading.Event()

    def read(self, timeout_s: float = 1.0):
        time.sleep(0.02)
        if self.gone.is_set():
            raise DeviceDisconnected("unplugged")
        return self.fs


class Keep:
    def __init__(self, size) -> None:
        self.size = tuple(size)
        self.frames = []
        self.lock = threading.Lock()

    def show(self, img) -> None:
        with self.lock:
            self.frames.append(np.array(img))


@pytest.fixture(scope="module")
def setup():
    from app.sim import make_rig
    from app.surface.area import detect_projection_area

    rig = make_rig("wavy", 0.25)
    cal = rig.truth.calibration()
    detect_projection_area(rig.camera, rig.projector, cal)
    return rig, cal, rig.camera.read()


def wait(cond, timeout_s=60.0):
    t = time.monotonic()
    while not cond():
        assert time.monotonic() - t < timeout_s, "timed out"
        time.sleep(0.02)


def run_child(setup, content, n, **kw):
    rig, cal, fs = setup
    out = Keep(rig.projector.size)
    kw.setdefault("safety", NO_BLANK)
    p = ProcessPipeline(Replay(fs), out, cal, content, **kw)
    p.start()
    assert p.wait_ready(120)
    wait(lambda: len(out.frames) >= n)
    return p, out


def test_frames_equal_the_pipeline_run_here(setup):
    rig, cal, fs = setup
    here = Keep(rig.projector.size)
    p1 = LivePipeline(Replay(fs), here, cal, GridContent(spacing_mm=50.0))
    for _ in range(4):
        assert p1.step()
    p2, out = run_child(setup, GridContent(spacing_mm=50.0), 4)
    p2.stop()
    # the same input frame after frame: the child's frames are the same frames, in order
    for a, b in zip(out.frames[:4], here.frames):
        assert np.array_equal(a, b)
    assert here.frames[0].any()                          # a grid, not black
    # the warp map of the frame shown last: the in-process one's, up to the filter still settling
    np.testing.assert_allclose(p2.shown_coarse, p1.shown_coarse, atol=0.01)
    assert p2.warper.us is not None and np.array_equal(p2.warper.us, p1.warper.us)
    assert p2.depth_roi == tuple(p1.depth_roi)
    s = p2.stats()
    assert s["frames"] == len(out.frames) and s["fps"] > 1 and s["latency_ms"] > 0
    assert s["stages_ms"]["refine_ms"] > 0 and s["connected"] and s["last_error"] is None
    # the refined depth of the frame shown last (the temporal filter still settles on the
    # same input frame after frame: hundredths of a micrometre)
    assert p2.surface_mm.shape == p1.surface_mm.shape
    np.testing.assert_allclose(p2.surface_mm, p1.surface_mm, atol=0.01)


def test_content_changes_and_the_first_shown_report(setup):
    """The robot API's content (a rendered scene that says when it is first shown):
    the report comes here right before the first frame that shows it."""
    from app.api.service import SceneContent

    p, out = run_child(setup, GridContent(spacing_mm=50.0), 2)
    W, H = p.area.size_mm
    image = SymbolScene([Symbol("stop", (W / 2, H / 2), 120.0, 0.0, (0, 0, 255))]).render(p.grid)
    told = []
    # (out.frames has the blacks too: p.frames counts pictures, p.safety.blanks the blacks)
    c = SceneContent(image, 7, on_shown=lambda version: told.append((version, p.frames + p.safety.blanks)))
    p.set_content(c)
    assert p.content is c
    n = len(out.frames)
    wait(lambda: told and len(out.frames) >= n + 3)   # (a loaded machine: frames in flight before it)
    p.stop()
    assert len(told) == 1 and told[0][0] == 7
    first = told[0][1]                 # frames shown when it was first used: the next one shows it
    red = [int(f[..., 2].sum()) > int(f[..., 1].sum()) + 1000 for f in out.frames]
    assert red[first] and not any(red[:first]), (first, red)


def test_a_content_that_cannot_travel_is_refused_at_once(setup):
    p, out = run_child(setup, GridContent(spacing_mm=50.0), 1)

    class Local(GridContent):      # a class of a function's own: pickle cannot name it
        pass

    with pytest.raises(TypeError, match="cannot be sent"):
        p.set_content(Local(spacing_mm=20.0))
    n = len(out.frames)
    wait(lambda: len(out.frames) >= n + 2)       # still running, with the content it had
    assert isinstance(p.content, GridContent) and p.content.spacing_mm == 50.0
    p.stop()


def test_the_camera_going_away_blanks_or_freezes(setup):
    rig, cal, fs = setup
    for mode in ("blank", "freeze"):
        p, out = run_child(setup, GridContent(spacing_mm=50.0), 2, on_disconnect=mode)
        p.source.gone.set()
        wait(lambda: not p.connected)
        time.sleep(0.5)
        n = len(out.frames)
        s = p.stats()
        assert not s["connected"] and "unplugged" in s["last_error"]
        if mode == "blank":
            wait(lambda: not out.frames[-1].any())   # black
        else:
            assert out.frames[-1].any()
            # content still changes on the held surface
            p.set_content(GridContent(spacing_mm=25.0))
            wait(lambda: len(out.frames) > n)
            assert not np.array_equal(out.frames[-1], out.frames[n - 1])
        p.stop()


def _made_files(monkeypatch):
    """The frame-slot files this process's pipelines make (another xdist worker's are not ours)."""
    import tempfile

    made = []
    real = tempfile.mkstemp

    def spy(*a, **kw):
        fd, path = real(*a, **kw)
        made.append(path)
        return fd, path

    monkeypatch.setattr("app.live.process.tempfile.mkstemp", spy)
    return made


def test_a_dead_child_is_reported_and_nothing_is_left_behind(setup, monkeypatch):
    made = _made_files(monkeypatch)
    p, out = run_child(setup, GridContent(spacing_mm=50.0), 1, on_disconnect="blank", restarts=0)
    assert len(made) == 1 and not os.path.exists(made[0])   # unlinked once both had it mapped
    os.kill(p._proc.pid, 9)
    wait(lambda: not p.connected)
    assert "ended unexpectedly" in p.stats()["last_error"]
    wait(lambda: not out.frames[-1].any())       # blanked, as for a camera gone
    wait(lambda: not p._reader.is_alive())       # the camera is no longer read for nobody
    p.set_content(GridContent(spacing_mm=20.0))  # nothing queues for a child that is gone
    assert not p._commands and p._frame_msg is None
    t = time.monotonic()
    p.stop()
    assert p._proc is None and time.monotonic() - t < 6


class Failing(GridContent):
    """A content whose rendering fails."""

    def render(self, grid):
        raise RuntimeError("this content cannot be drawn")


def test_a_child_that_fails_says_why(setup):
    p, out = run_child(setup, GridContent(spacing_mm=50.0), 2)
    p.source.gone.set()                          # on a held surface, a content is drawn at once
    wait(lambda: not p.connected)
    p.set_content(Failing())
    wait(lambda: any("cannot be drawn" in f["message"] for f in p.stats()["active_faults"]))
    # a fault beside the camera's loss (either may be the newest): the child goes on (issue 16)
    render = [f for f in p.stats()["active_faults"] if f["kind"] == "render"]
    assert len(render) == 1 and "failed" in render[0]["message"], p.stats()["active_faults"]
    assert p._proc.is_alive()
    p.stop()


def test_a_start_that_fails_leaves_nothing_and_can_be_retried(setup, monkeypatch):
    rig, cal, fs = setup
    made = _made_files(monkeypatch)

    class Local(GridContent):      # cannot travel to the child
        pass

    out = Keep(rig.projector.size)
    p = ProcessPipeline(Replay(fs), out, cal, Local(spacing_mm=50.0), safety=NO_BLANK)
    with pytest.raises(RuntimeError, match="could not start"):
        p.start()
    assert p._proc is None and p._conn is None
    assert len(made) == 1 and not os.path.exists(made[0])
    p._content = GridContent(spacing_mm=50.0)
    p.start()
    assert p.wait_ready(120)
    wait(lambda: len(out.frames) >= 1)
    p.stop()


def test_bad_arguments_are_refused_here(setup):
    from app.warp import Perspective

    rig, cal, fs = setup
    with pytest.raises(ValueError, match="viewing model"):
        ProcessPipeline(Replay(fs), Keep(rig.projector.size), cal, GridContent(), method="paper",
                        view=Perspective((0.0, 0.0, 500.0)))
    with pytest.raises(ValueError, match="on_disconnect"):
        ProcessPipeline(Replay(fs), Keep(rig.projector.size), cal, GridContent(), on_disconnect="explode")


def test_the_child_refines_with_the_refiner_given(setup):
    """The operator's refiner, not the default one, runs in the child: its surface and
    frames are those of the pipeline run here with that refiner, and not the default's."""
    from app.surface.refine import DepthRefiner

    rig, cal, fs = setup
    chosen = dict(sigma_px=9.0, edge_mm=None, temporal_frames=1)     # far from the default's smoothing
    here = Keep(rig.projector.size)
    p1 = LivePipeline(Replay(fs), here, cal, GridContent(spacing_mm=50.0), refiner=DepthRefiner("default", **chosen))
    for _ in range(3):
        assert p1.step()
    default = LivePipeline(Replay(fs), Keep(rig.projector.size), cal, GridContent(spacing_mm=50.0))
    for _ in range(3):
        assert default.step()
    p2, out = run_child(setup, GridContent(spacing_mm=50.0), 3, refiner=DepthRefiner("default", **chosen))
    p2.stop()
    assert p2.refiner.params["sigma_px"] == 9.0
    assert p2.depth_roi == tuple(p1.depth_roi)
    np.testing.assert_allclose(p2.surface_mm, p1.surface_mm, atol=0.01)
    for a, b in zip(out.frames[:3], here.frames):
        assert np.array_equal(a, b)
    # and the default refiner gives another surface (and other frames): the child did not run it
    assert p1.surface_mm.shape == default.surface_mm.shape
    assert np.abs(p2.surface_mm - default.surface_mm).max() > 0.5
    assert not np.array_equal(out.frames[2], default.projector.frames[2])


class Timed(Keep):
    """Keep, with when each frame came and whether it was black."""

    def __init__(self, size) -> None:
        super().__init__(size)
        self.log = []

    def show(self, img) -> None:
        with self.lock:
            self.log.append((time.perf_counter(), bool(np.asarray(img).any())))
            self.frames.append(np.array(img))


def test_a_child_that_dies_or_stalls_goes_black_within_100_ms(setup):
    """Safety wins over on_disconnect="freeze": the child stalled (stopped), then killed, the
    projector here goes black from its own check (the watchdog's stall is 0.75 s), and comes
    back by itself with the next fresh frame (the child going on; the restarted child)."""
    import signal

    rig, cal, fs = setup
    out = Timed(rig.projector.size)
    p = ProcessPipeline(Replay(fs), out, cal, GridContent(spacing_mm=50.0), on_disconnect="freeze", restarts=1)
    p.start()

    def goes_black_then_back(hurt, heal, timeout_s):
        wait(lambda: p.frames >= 3 and out.log[-1][1])        # pictures flow
        blanks, n = p.safety.blanks, len(out.log)
        hurt()
        wait(lambda: p.safety.blanks > blanks, 5.0)
        # the gate's own measure: the last fresh frame's camera read here -> the black sent
        # (100 ms is the rule; a 10 ms check blanking 12 ms early aims at 88-98 ms; the slack
        # is a loaded 2-core machine's thread wake-up)
        ms = p.safety.last_blank_ms
        assert 80.0 <= ms <= 150.0, ms
        assert not out.log[-1][1] and p.stats()["safety"]["state"] == "blanked"
        assert all(lit for _, lit in out.log[n:-1])          # nothing black before it
        heal()
        n = len(out.log)
        wait(lambda: any(lit for _, lit in out.log[n:]), timeout_s)
        assert p.stats()["safety"]["state"] in ("ok", "masked")
        return ms

    try:
        assert p.wait_ready(120)
        assert p.stats()["safety"]["policy"] == "mask"
        pid = p._proc.pid
        goes_black_then_back(lambda: os.kill(pid, signal.SIGSTOP), lambda: os.kill(pid, signal.SIGCONT), 10.0)
        goes_black_then_back(lambda: os.kill(pid, signal.SIGKILL), lambda: None, 60.0)
        assert p.stats()["restarts"] == 1
    finally:
        try:
            os.kill(pid, signal.SIGCONT)      # (a stopped child cannot be stopped)
        except (OSError, NameError):
            pass
        p.stop()
