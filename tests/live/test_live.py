"""The live pipeline on a quarter-resolution virtual rig and on fake devices."""

import threading
import time

import numpy as np
import pytest

from app.content import GridContent, Symbol, SymbolScene
from app.devices.base import DeviceDisconnected, FrameSet
from app.live.pipeline import LivePipeline
from app.live.safety import SafetyConfig
from app.sim import make_rig
from app.surface.area import detect_projection_area
from app.warp.geometry import invert_T, transform

SCALE = 0.25


@pytest.fixture(scope="module")
def setup():
    rig = make_rig("plane", SCALE, 2)
    cal = rig.truth.calibration()
    area = detect_projection_area(rig.camera, rig.projector, cal)
    return rig, cal, area


def shown(rig):
    return rig._shown[-1][1]


def board_pose(T_world_plane, x, y, height):
    """A board lying flat ``height`` mm above the plane at plane (x, y), facing the devices."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])            # board z away from the devices
    T[:3, 3] = [x, y, height]
    return T_world_plane @ T


def test_each_frame_is_shown_and_black_outside_the_area(setup):
    rig, cal, area = setup
    live = LivePipeline(rig.camera, rig.projector, cal, GridContent(spacing_mm=20.0), area=area)
    assert live.step()
    img = shown(rig)
    assert img.shape[:2] == (rig.projector.size[1], rig.projector.size[0])
    # projector pixels whose true landing point is outside the correction area show black
    w, h = rig.projector.size
    uu, vv = np.meshgrid(np.arange(0, w, 3), np.arange(0, h, 3))
    Pw = rig.truth.projector_points(uu.ravel(), vv.ravel())
    xy = transform(invert_T(rig.config.T_world_color @ area.T_color_plane), Pw)[:, :2]
    W, H = area.size_mm
    out = (xy[:, 0] < -2) | (xy[:, 0] > W + 2) | (xy[:, 1] < -2) | (xy[:, 1] > H + 2)
    vals = img[vv.ravel(), uu.ravel()].max(axis=-1)
    assert vals[out].max() == 0
    assert vals[~out].max() == 255
    s = live.stats()
    for k in ("refine_ms", "intersect_ms", "upsample_ms", "remap_ms", "total_ms"):
        assert s["stages_ms"][k] is not None and s["stages_ms"][k] >= 0
    assert s["latency_ms"] >= s["stages_ms"]["total_ms"]
    assert s["frames"] == 1


def test_an_object_entering_is_followed_within_two_frames(setup):
    rig, cal, area = setup
    live = LivePipeline(rig.camera, rig.projector, cal, GridContent(), area=area)
    for _ in range(3):
        live.step()
    T_world_plane = rig.config.T_world_color @ area.T_color_plane
    W, H = area.size_mm
    rig.place_board("chess:5x4:20", board_pose(T_world_plane, W / 2 - 50, H / 2 + 40, 80.0))
    try:
        live.step()
        live.step()
        # where the truth says projector rays land on the board, the warp's surface points agree
        w = live.warper
        uu, vv = np.meshgrid(w.us, w.vs)
        Pw = rig.truth.projector_points(uu.ravel(), vv.ravel())
        Pt = transform(invert_T(T_world_plane), Pw)
        Pe = w.coarse_plane.reshape(-1, 3)
        on_board = np.isfinite(Pt[:, 2]) & (Pt[:, 2] > 75)
        assert on_board.sum() > 10
        # interior of the board (away from its edges, where depth smoothing blends)
        b = rig.board
        Pb = transform(invert_T(b.T_world_board), np.where(np.isfinite(Pw), Pw, 0.0))
        inner = on_board & (Pb[:, 0] > b.xlim[0] + 15) & (Pb[:, 0] < b.xlim[1] - 15) & \
            (Pb[:, 1] > b.ylim[0] + 15) & (Pb[:, 1] < b.ylim[1] - 15)
        assert inner.sum() > 3
        assert np.nanmax(np.abs(Pe[inner, 2] - Pt[inner, 2])) < 3.0
    finally:
        rig.set_board(None)


def test_freeze_surface_keeps_the_warp(setup):
    rig, cal, area = setup
    live = LivePipeline(rig.camera, rig.projector, cal, GridContent(), area=area, freeze_surface=True)
    live.step()
    before = live.warper.coarse.copy()
    T_world_plane = rig.config.T_world_color @ area.T_color_plane
    rig.place_board("chess:5x4:20", board_pose(T_world_plane, 40, 40, 80.0))
    try:
        live.step()
        assert np.array_equal(before, live.warper.coarse)
        # content changes still show
        live.set_content(SymbolScene([Symbol("stop", (area.size_mm[0] / 2, area.size_mm[1] / 2), 60.0)]))
        live.step()
        assert not np.array_equal(shown(rig), np.zeros_like(shown(rig)))
    finally:
        rig.set_board(None)


class FlakySource:
    """Frames from a real source, then DeviceDisconnected."""

    def __init__(self, inner, n):
        self.inner, self.n = inner, n
        self.identity, self.color_model, self.depth_model = inner.identity, inner.color_model, inner.depth_model
        self.T_color_depth, self.depth_unit_mm = inner.T_color_depth, inner.depth_unit_mm

    def read(self, timeout_s=1.0):
        if self.n <= 0:
            raise DeviceDisconnected("unplugged")
        self.n -= 1
        return self.inner.read(timeout_s)

    def close(self):
        pass


@pytest.mark.parametrize("mode", ["freeze", "blank"])
def test_disconnect_holds_the_surface(setup, mode):
    rig, cal, area = setup
    live = LivePipeline(FlakySource(rig.camera, 2), rig.projector, cal, GridContent(), area=area,
                        on_disconnect=mode)
    assert live.step() and live.step()
    last = shown(rig).copy()
    surface = live.surface_mm.copy()
    assert not live.step()
    assert not live.connected and "unplugged" in live.last_error
    if mode == "blank":
        assert shown(rig).max() == 0
    else:
        assert np.array_equal(shown(rig), last)
    assert np.array_equal(live.surface_mm, surface)
    # new content is rendered on the held surface
    live.set_content(SymbolScene([Symbol("target", (area.size_mm[0] / 2, area.size_mm[1] / 2), 60.0)]))
    assert not np.array_equal(shown(rig), last)
    with pytest.raises(ValueError, match="on_disconnect"):
        LivePipeline(rig.camera, rig.projector, cal, GridContent(), area=area, on_disconnect="explode")


@pytest.mark.parametrize("pipelined", [True, False])
def test_threaded_run_stays_disconnected_after_the_last_frame_is_processed(setup, pipelined):
    """The camera goes away right after a frame was read: that frame is still
    processed, and the pipeline must not report the camera back because of it."""
    rig, cal, area = setup
    # (fail-closed off: the first frame's warp build takes longer than its 100 ms, which would
    # send black instead of that frame; test_safety.py tests that rule)
    live = LivePipeline(FlakySource(rig.camera, 1), rig.projector, cal, GridContent(), area=area,
                        pipelined=pipelined, safety=SafetyConfig(blank_after_s=None))
    live.start()
    t = time.monotonic()
    while live.frames < 1 and time.monotonic() - t < 60:
        time.sleep(0.01)
    time.sleep(0.2)
    live.stop()
    assert live.frames == 1
    assert not live.connected and not live.stats()["connected"] and "unplugged" in live.last_error


class FastSource:
    """Serves pre-rendered frame sets as fast as asked (a camera faster than the pipeline)."""

    def __init__(self, inner, frames):
        self.inner = inner
        self.bank = frames
        self.count = 0
        self.identity, self.color_model, self.depth_model = inner.identity, inner.color_model, inner.depth_model
        self.T_color_depth, self.depth_unit_mm = inner.T_color_depth, inner.depth_unit_mm

    def read(self, timeout_s=1.0):
        time.sleep(0.002)
        fs = self.bank[self.count % len(self.bank)]
        self.count += 1
        return FrameSet(fs.color, fs.depth_raw, fs.depth_unit_mm, fs.color_timestamp_ms, fs.depth_timestamp_ms,
                        self.count, self.count)

    def close(self):
        pass


class SlowProjector:
    def __init__(self, size):
        self.size = size
        self.shown = 0
        self.lock = threading.Lock()

    def show(self, image):
        time.sleep(0.03)
        with self.lock:
            self.shown += 1


@pytest.mark.parametrize("pipelined", [True, False])
def test_threaded_run_drops_stale_frames(setup, pipelined):
    rig, cal, area = setup
    src = FastSource(rig.camera, [rig.camera.read() for _ in range(2)])
    proj = SlowProjector(rig.projector.size)
    live = LivePipeline(src, proj, cal, GridContent(), area=area, pipelined=pipelined)
    live.start()
    try:
        t0 = time.perf_counter()
        while live.frames < 5 and time.perf_counter() - t0 < 20:
            time.sleep(0.02)
    finally:
        live.stop()
    s = live.stats()
    # every show is a frame or a fail-closed blank (a frame late by > 100 ms: black instead,
    # which is not a frame shown)
    assert s["frames"] >= 5 and s["frames"] + s["safety"]["blanks"] == proj.shown
    # the camera delivered many more frames than were shown: the stale ones were dropped
    assert s["dropped"] > 0
    assert src.count >= s["frames"] + s["dropped"]
    assert s["fps"] is not None and s["fps"] > 0
    with pytest.raises(RuntimeError):
        live.start()
        live.start()
    live.stop()


class PacedSource:
    """Pre-rendered frame sets at a fixed rate, numbered; from frame ``change_at`` on
    the second bank (the scene changed). Records when each frame was delivered."""

    def __init__(self, inner, before, after, change_at, period_s):
        self.inner, self.before, self.after = inner, before, after
        self.change_at, self.period_s = change_at, period_s
        self.count = 0
        self.delivered = {}
        self.next_t = None
        self.identity, self.color_model, self.depth_model = inner.identity, inner.color_model, inner.depth_model
        self.T_color_depth, self.depth_unit_mm = inner.T_color_depth, inner.depth_unit_mm

    def read(self, timeout_s=1.0):
        now = time.perf_counter()
        self.next_t = now if self.next_t is None else self.next_t
        if self.next_t > now:
            time.sleep(self.next_t - now)
        self.next_t += self.period_s
        bank = self.after if self.count >= self.change_at else self.before
        fs = bank[self.count % len(bank)]
        out = FrameSet(fs.color, fs.depth_raw, fs.depth_unit_mm, fs.color_timestamp_ms, fs.depth_timestamp_ms,
                       self.count, self.count)
        self.delivered[self.count] = time.perf_counter()
        self.count += 1
        return out

    def close(self):
        pass


class RecordingProjector:
    """Keeps (depth frame number, time shown, image) of every frame the pipeline shows."""

    def __init__(self, size):
        self.size = size
        self.live = None
        self.shown = []

    def show(self, image):
        fs = self.live.shown_frameset if self.live is not None else None
        self.shown.append((None if fs is None else fs.depth_frame_number, time.perf_counter(), image.copy()))


def test_pipelined_run_shows_frames_in_order_and_follows_a_change_within_two_frames(setup):
    rig, cal, area = setup
    T_world_plane = rig.config.T_world_color @ area.T_color_plane
    W, H = area.size_mm
    before = [rig.camera.read() for _ in range(3)]
    rig.place_board("chess:5x4:20", board_pose(T_world_plane, W / 2 - 50, H / 2 + 40, 80.0))
    try:
        after = [rig.camera.read() for _ in range(3)]
    finally:
        rig.set_board(None)
    # what the synchronous pipeline shows without and with the board
    ref = {}
    for name, bank in (("before", before), ("after", after)):
        p = LivePipeline(FastSource(rig.camera, bank), RecordingProjector(rig.projector.size), cal, GridContent(),
                         area=area)
        for _ in range(4):
            p.step()
        ref[name] = p.last_frame.copy()
    changed = np.any(np.abs(ref["before"].astype(int) - ref["after"].astype(int)) > 40, axis=2)
    assert changed.sum() > 200                       # the board moves the grid lines

    def looks_like(img):
        d = {k: np.abs(img.astype(int) - v.astype(int))[changed].mean() for k, v in ref.items()}
        return min(d, key=d.get)

    # a camera at about 16 fps: slow enough for this test to hold on a loaded 2-core
    # machine, where the quarter-resolution pipeline takes up to ~30 ms a frame
    K = 10
    period = 0.06
    src = PacedSource(rig.camera, before, after, change_at=K, period_s=period)
    proj = RecordingProjector(rig.projector.size)
    # (about order and following, not the fail-closed rule: under load a frame can be ready more
    # than 100 ms after its depth frame, and the rule would show black instead, tests/live/test_safety.py)
    live = LivePipeline(src, proj, cal, GridContent(), area=area, safety=SafetyConfig(blank_after_s=None))
    assert live.pipelined
    proj.live = live
    live.start()
    try:
        t0 = time.perf_counter()
        while src.count < K + 8 and time.perf_counter() - t0 < 20:
            time.sleep(0.01)
    finally:
        live.stop()
    nums = [n for n, _, _ in proj.shown]
    assert len(nums) >= (K + 8) // 2 and None not in nums
    assert all(a < b for a, b in zip(nums[:-1], nums[1:]))          # in order, none twice
    # every image shown once frame K + 2 was delivered comes from frame K or later and
    # shows the board; the frames before K show the surface without it
    late = [(n, img) for n, t, img in proj.shown if t > src.delivered[K + 2]]
    assert late and all(n >= K for n, _ in late)
    assert all(looks_like(img) == "after" for _, img in late)
    assert all(looks_like(img) == "before" for n, _, img in proj.shown if 3 <= n < K)
    s = live.stats()
    assert s["frames"] == len(proj.shown) and s["latency_ms"] < 2 * 1000 * period


def test_bench_live_run_counts_the_frames_the_pipeline_shows(setup):
    from app.bench.live import run_live

    rig, cal, area = setup
    raw = [rig.render_depth() for _ in range(2)]
    for pipelined in (True, False):
        r = run_live(cal, area, GridContent(), raw, float(cal.depth_unit_mm), 40, pipelined=pipelined,
                     camera_fps=500.0)
        assert r["frames"] == 40 and r["pipelined"] is pipelined
        assert r["fps"] > 0 and r["latency_ms"] > 0
        # the camera's frames were shown (10 of warm-up, then 40), dropped as stale, or
        # still in flight when it stopped
        assert r["camera_frames"] >= 50 + r["dropped"]
        assert r["stages_ms"]["remap_ms"] is not None


def test_demo_command_writes_its_pictures(tmp_path, capsys):
    import json

    import cv2

    from app.cli.main import main

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--scale", "0.25", "--seconds", "0.5", "--truth-calibration"]) == 0
    from app.accuracy.demo import DEMO_FILES
    for name in DEMO_FILES:
        assert (out / name).is_file(), name
    rep = json.loads((out / "report.json").read_text())
    assert rep["calibration"]["source"] == "truth"
    assert rep["evaluation"]["n"] == 40 and rep["live"]["frames"] >= 1
    assert cv2.imread(str(out / "camera_corrected.png")).shape == (180, 320, 3)
    # refuses to overwrite
    assert main(["demo", "--out", str(out), "--scale", "0.25", "--truth-calibration"]) == 2
    assert "overwrite" in capsys.readouterr().err


def test_last_frameset_and_a_view_change_on_a_frozen_surface(setup):
    from app.warp import Perspective

    rig, cal, area = setup
    live = LivePipeline(rig.camera, rig.projector, cal, GridContent(), area=area, freeze_surface=True)
    assert live.last_frameset is None and type(live.view).__name__ == "Orthographic"
    live.step()
    fs = live.last_frameset
    assert fs is not None and fs.color.shape == (rig.camera.color_model.size[1], rig.camera.color_model.size[0], 3)
    live.step()
    assert live.last_frameset.color_frame_number == fs.color_frame_number + 1
    surface = live.surface_mm
    ortho = live.warper.coarse.copy()
    W, H = area.size_mm
    eye = (W / 2, -300.0, 500.0)
    live.set_view(Perspective(eye))
    assert type(live.warper.view).__name__ == "Orthographic"   # from the next frame on
    live.step()
    assert live.warper.view == Perspective(eye) and live.surface_mm is surface   # frozen: not refined again
    # the held surface seen from the eye: each node's content coordinate is where the line
    # from the eye through its surface point meets z = 0 (by hand)
    P = live.warper.coarse_plane.reshape(-1, 3)
    c = live.warper.coarse.reshape(-1, 2).astype(np.float64)
    ok = np.all(np.isfinite(P), axis=1) & (c[:, 0] > -1e5)
    E = np.array(eye)
    xy = E[:2] + (E[2] / (E[2] - P[ok, 2]))[:, None] * (P[ok, :2] - E[:2])
    sx, sy = live.grid.scale
    assert np.abs(c[ok] - np.stack([xy[:, 0] * sx - 0.5, (H - xy[:, 1]) * sy - 0.5], axis=1)).max() < 0.01
    assert not np.array_equal(ortho, live.warper.coarse)
    paper = LivePipeline(rig.camera, rig.projector, cal, GridContent(), area=area, method="paper")
    with pytest.raises(ValueError, match="no viewing model"):
        paper.set_view(Perspective(eye))
    paper.set_view(None)  # orthographic: fine


def test_plane_at_projector_px_follows_the_full_resolution_map(setup):
    from app.live.pipeline import plane_at_projector_px

    rig, cal, area = setup
    live = LivePipeline(rig.camera, rig.projector, cal, GridContent(), area=area)
    live.step()
    w = live.warper
    full = w.full_map()
    rng = np.random.default_rng(1)
    gw, gh = live.grid.size_px
    checked = 0
    for u, v in rng.integers(0, [rig.projector.size[0], rig.projector.size[1]], size=(400, 2)):
        c = full[v, u].astype(np.float64)
        got = plane_at_projector_px(w.coarse, w.us, w.vs, live.grid, float(u), float(v))
        inside = (c > 0).all() and c[0] < gw - 1 and c[1] < gh - 1
        if inside and got is not None:
            # the same content coordinate as the upsampled map, converted by hand to mm
            sx, sy = live.grid.scale
            assert np.hypot(got[0] - (c[0] + 0.5) / sx, got[1] - (area.size_mm[1] - (c[1] + 0.5) / sy)) < 1e-3
            checked += 1
        elif c[0] < -1e5:
            assert got is None   # no content there
    assert checked > 50
    with pytest.raises(ValueError, match="coarse map"):
        plane_at_projector_px(w.coarse[:-1], w.us, w.vs, live.grid, 10.0, 10.0)


def test_the_map_read_at_show_is_the_one_that_made_the_frame_when_pipelined(setup):
    """Pipelined, frame N+1's map is made while frame N is shown: what the projector's
    ``show`` reads as the frame's map (``shown_coarse``) must be frame N's."""
    rig, cal, area = setup
    seen = []

    class Out:
        size = rig.projector.size

        def show(self, img):
            seen.append((live.shown_coarse, live.warper.coarse))

    live = LivePipeline(rig.camera, Out(), cal, GridContent(), area=area)
    a = live._surface_stage(rig.camera.read())
    b = live._surface_stage(rig.camera.read())        # the next frame's map, made before a is shown
    assert a[4].coarse is not b[4].coarse and live.warper.coarse is b[4].coarse
    live._show_stage(a)
    live._show_stage(b)
    (shown_a, warper_at_a), (shown_b, _) = seen
    assert shown_a is a[4].coarse and warper_at_a is b[4].coarse   # the warper's own was already b's
    assert shown_b is b[4].coarse
    live.step()                                                     # one frame after the other: the same
    assert seen[-1][0] is seen[-1][1]
