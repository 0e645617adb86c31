"""Safety masking (app/live/safety.py): the detector on fake depth frames, the policy, and
the fail-closed blank with a source that stops."""

import time

import numpy as np
import pytest

from app.live.safety import IntrusionDetector, SafetyConfig, SafetyGate, depth_rms_mm
from app.sim import make_rig


@pytest.fixture(scope="module")
def scene():
    rig = make_rig("wavy", scale=0.5, seed=3)
    cal = rig.truth.calibration()
    w, h = cal.depth.size
    frames = [rig.render_depth().astype(np.float32) for _ in range(6)]
    return rig, cal, (0, 0, w, h), frames


def test_intel_rms_formula():
    # Z^2 * 0.08 / (fx * 50): 1 m at fx 425 px -> 3.76 mm
    assert float(depth_rms_mm(1000.0, 425.0)) == pytest.approx(1e6 * 0.08 / (425.0 * 50.0), rel=1e-6)


def test_static_noisy_workspace_is_not_masked(scene):
    rig, cal, roi, frames = scene
    det = IntrusionDetector(cal, roi)
    shares = [det.update(f, i / 30.0).mean() for i, f in enumerate(frames)]
    assert max(shares) <= 0.005                   # <= 0.5 % of the projector


def test_a_hand_nearer_than_the_surface_is_cut_where_the_projector_sees_it(scene):
    rig, cal, roi, frames = scene
    det = IntrusionDetector(cal, roi)
    det.update(frames[0], 0.0)
    det.update(frames[1], 1 / 30.0)
    d = frames[2].copy()
    h, w = d.shape
    yy, xx = np.mgrid[0:h, 0:w]
    disc = (xx - w / 2) ** 2 + (yy - h / 2) ** 2 < (h / 8) ** 2
    d[disc] -= 150.0                               # a hand 150 mm above the wall
    mask = det.update(d, 2 / 30.0)
    # where the projector sees the hand: project its points with the truth's own models
    from app.warp.geometry import pixel_rays, project
    rays = pixel_rays(cal.depth, xx[disc].astype(float), yy[disc].astype(float))
    P = rays * d[disc][:, None]
    T = cal.T_proj_color @ cal.T_color_depth
    u, v = project(cal.projector, P @ T[:3, :3].T + T[:3, 3])
    c = det.cell
    inside = (u >= 0) & (u < cal.projector.size[0]) & (v >= 0) & (v < cal.projector.size[1])
    hit = mask[(v[inside] // c).astype(int), (u[inside] // c).astype(int)]
    assert inside.sum() > 100 and hit.all()
    # entering, it has no velocity yet: dilated by 2 m/s over the horizon (most of the frame);
    # still in the next frame: only the hand and its margin
    assert mask.mean() > 0.5
    d2 = frames[3].copy()
    d2[disc] -= 150.0
    still = det.update(d2, 3 / 30.0)
    assert still[(v[inside] // c).astype(int), (u[inside] // c).astype(int)].all()
    assert 0.02 < still.mean() < 0.5 * mask.mean()     # the 2 m/s blanket is gone
    # the hand is lost for one frame (gone, or a seed the noise took): the last prediction
    # still holds its cells; the frame after, it is given back
    held = det.update(frames[4], 4 / 30.0)
    assert np.array_equal(held, still)
    assert not det.update(frames[5], 5 / 30.0).any()


def test_missing_depth_inside_the_light_is_an_intrusion(scene):
    rig, cal, roi, frames = scene
    det = IntrusionDetector(cal, roi)
    det.update(frames[0], 0.0)
    d = frames[1].copy()
    h, w = d.shape
    d[h // 3:h // 2, w // 3:w // 2] = 0            # black hair: no depth
    assert det.update(d, 1 / 30.0).mean() > 0.02


def test_policy_off_and_blank(scene):
    rig, cal, roi, frames = scene
    gate = SafetyGate(cal, roi)
    img = np.full((cal.projector.size[1], cal.projector.size[0], 3), 200, np.uint8)
    mask = np.zeros(gate.detector.grid_shape, bool)
    mask[2:5, 2:5] = True
    a = img.copy()
    assert gate.apply(a, mask)
    c = gate.detector.cell
    assert a[2 * c:5 * c, 2 * c:5 * c].max() == 0 and a[6 * c:, 6 * c:].min() == 200
    assert gate.state()["state"] == "masked"
    gate.set_policy("blank")
    b = img.copy()
    gate.apply(b, mask)
    assert b.max() == 0
    gate.set_policy("off")
    assert gate.process(frames[0], 0.0) is False
    with pytest.raises(ValueError):
        gate.set_policy("sometimes")


class _Out:
    def __init__(self, size):
        self.size = size
        self.black_at = []

    def show(self, img):
        if not np.asarray(img).any():
            self.black_at.append(time.perf_counter())


def test_fail_closed_decides_black_within_100_ms_at_any_phase_of_its_10_ms_check(scene):
    """The gate's decision on a simulated 10 ms check schedule (no wall clock): whatever the
    check's phase against the last fresh frame, black is decided by 100 ms, never at 50 ms."""
    import inspect

    from app.live.safety import SafetyWatch

    rig, cal, roi, frames = scene
    period = inspect.signature(SafetyWatch).parameters["period_s"].default     # the watch's own period
    worst = 0.0
    for phase in np.linspace(0.0, period, 10, endpoint=False):
        out = _Out(cal.projector.size)
        gate = SafetyGate(cal, roi)
        t_read = 1000.0
        gate.fresh(t_read)
        when = None
        for k in range(60):
            now = t_read + phase + period * k
            if gate.check(out, now=now):
                when = now - t_read
                break
        assert when is not None and len(out.black_at) == 1
        assert not gate.check(out, now=t_read + 0.5)           # once, not again while black
        worst = max(worst, when)
    assert 0.088 <= worst <= 0.0985                            # 88 ms early blank + one 10 ms period
    assert gate.state()["state"] == "blanked" and gate.state()["blanks"] == 1


def test_fail_closed_thread_blanks_once_and_a_fresh_frame_comes_back(scene):
    rig, cal, roi, frames = scene
    out = _Out(cal.projector.size)
    gate = SafetyGate(cal, roi)
    from app.live.safety import SafetyWatch
    gate.fresh(time.perf_counter())
    w = SafetyWatch(gate, out).start()
    try:
        time.sleep(0.25)
    finally:
        w.stop()
    assert len(out.black_at) == 1 and gate.blanks == 1
    # the thread's real wake-ups: 88-98 ms aimed at; the slack is a loaded machine's scheduling
    assert 85.0 <= gate.last_blank_ms <= 150.0
    assert gate.state()["state"] == "blanked" and gate.state()["blank_ms"] > 100
    # a stale frame is refused; a fresh one comes back
    img = np.full((cal.projector.size[1], cal.projector.size[0], 3), 9, np.uint8)
    none = np.zeros(gate.detector.grid_shape, bool)
    assert not gate.apply(img, none, time.perf_counter() - 0.2) and "ms old" in gate.why_refused
    assert gate.apply(img, none, time.perf_counter())
    gate.fresh(time.perf_counter())
    assert gate.state()["state"] == "ok" and gate.state()["blank_ms"] == 0.0
    # None: the fail-closed rule is off
    off = SafetyGate(cal, roi, SafetyConfig(blank_after_s=None))
    off.fresh(0.0)
    assert not off.check(out, now=10.0) and not off.stale(None)


def test_remote_safety_blanks_unknown_or_late_frames_and_sends_the_policy():
    from app.live.safety import RemoteSafety

    sent = []
    rs = RemoteSafety(send=sent.append)
    assert rs.stale(None) and rs.stale(time.perf_counter() - 0.11) and not rs.stale(time.perf_counter())
    out = _Out((64, 48))
    rs.fresh(time.perf_counter())
    rs.report({"state": "masked", "masked_pct": 12.5, "why": ""})
    assert rs.state()["state"] == "masked" and rs.state()["masked_pct"] == 12.5
    assert rs.blank(out, "late") and not rs.blank(out, "late again")     # black once
    assert rs.state()["state"] == "blanked" and len(out.black_at) == 1
    rs.set_policy("dim")
    assert sent == ["dim"] and rs.policy == "dim"
    with pytest.raises(ValueError):
        rs.set_policy("sometimes")
    assert sent == ["dim"]


def _hand_profile(shape, peak_mm):
    """A flat hand's height above the surface (an ellipsoid cap: ``peak_mm`` at the centre,
    0 at its outline), centred in a depth frame of ``shape``."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - w / 2) / (w / 16)) ** 2 + ((yy - h / 2) / (h / 16)) ** 2
    return xx, yy, np.where(r2 < 1, peak_mm * np.sqrt(np.clip(1 - r2, 0, 1)), 0.0)


def test_a_flat_hand_lying_on_the_surface_is_cut_to_its_edges(scene):
    """32 mm thick (the rig's resting hand) at scale 0.5, where the seed threshold is
    8 mm + 3 x 2.5 x sigma ~ 22-28 mm: its low edges join through the hysteresis threshold
    and the margin covers the rest. (The rule before, 12 mm + 6 x 2.5 x sigma ~ 40 mm, saw
    nothing of it.)"""
    rig, cal, roi, frames = scene
    det = IntrusionDetector(cal, roi)
    for i in range(3):
        det.update(frames[i], i / 30.0)
    xx, yy, hgt = _hand_profile(frames[0].shape, 32.0)
    hand = hgt > 0
    for i in (3, 4):
        d = frames[i].copy()
        d[hand] -= hgt[hand]
        mask = det.update(d, i / 30.0)
    from app.warp.geometry import pixel_rays, project
    P = pixel_rays(cal.depth, xx[hand].astype(float), yy[hand].astype(float)) * d[hand][:, None]
    T = cal.T_proj_color @ cal.T_color_depth
    u, v = project(cal.projector, P @ T[:3, :3].T + T[:3, 3])
    c = det.cell
    inside = (u >= 0) & (u < cal.projector.size[0]) & (v >= 0) & (v < cal.projector.size[1])
    assert inside.sum() > 1000
    assert mask[(v[inside] // c).astype(int), (u[inside] // c).astype(int)].all()
    assert mask.mean() < 0.25                      # the hand and its margin, not the frame


def _real_d435(shared_data, name):
    import cv2

    d = shared_data / "depth-d435-cleargrasp"
    raw = cv2.imread(str(d / "derived_png_mm" / f"{name}-transparent-depth-img_mm.png"), cv2.IMREAD_UNCHANGED)
    avg = cv2.imread(str(d / "derived_png_mm" / f"{name}-opaque-depth-img_mm.png"), cv2.IMREAD_UNCHANGED)
    objects = cv2.imread(str(d / f"{name}-mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    objects = cv2.dilate(objects.astype(np.uint8), np.ones((41, 41), np.uint8)) > 0
    return raw.astype(np.float32), avg.astype(np.float32), objects


@pytest.mark.parametrize("name", ["000000080", "000000123"])
def test_real_d435_noise_and_dropouts_are_not_intrusions(shared_data, name):
    """Real D435 frames (ClearGrasp, SOURCE.md): learned on the 8-frame average, shown one
    raw frame of the same table. Outside the objects that differ (dilated), nothing is an
    intrusion: the raw frame's noise (2.3-2.5 mm RMS, spatially correlated) and its dropouts
    (1.8 % / 7.5 % of the pixels, in blobs up to ~1000 mm^2) are the sensor's, not a person.
    The rule of the last version (holes after a 5 x 5 opening) took 0.70 % / 3.04 % of them
    as intruders. A dark head's hole (a 150 mm disc with no depth) still is one."""
    from types import SimpleNamespace

    import app.live.safety as safety
    from calibration.models import CameraModel

    raw, avg, objects = _real_d435(shared_data, name)
    K = np.array([[921.0, 0, 642], [0, 921.0, 359], [0, 0, 1]])     # camera_intrinsics.yaml
    cam = CameraModel(K=K, dist=np.zeros(5), size=(1280, 720))
    cal = SimpleNamespace(depth=cam, projector=cam, T_proj_color=np.eye(4), T_color_depth=np.eye(4))
    seen = {}
    project = safety.IntrusionDetector._project

    def spy(self, z, near, missing, intr, t_s):
        seen["near"], seen["missing"] = near.copy(), missing.copy()
        return project(self, z, near, missing, intr, t_s)

    det = IntrusionDetector(cal, (0, 0, 1280, 720))
    det._project = spy.__get__(det)
    det.update(avg, 0.0)
    det.update(raw, 1 / 30.0)
    k = det.k
    table = (avg[::k, ::k] > 0) & ~objects[::k, ::k]
    assert table.sum() > 150_000
    assert np.count_nonzero(seen["near"] & table) == 0
    assert np.count_nonzero(seen["missing"] & table) == 0
    # a dark head (150 mm across at the table's depth) in the same frame: no depth there
    head = raw.copy()
    yy, xx = np.mgrid[0:720, 0:1280]
    z0 = float(np.median(avg[avg > 0]))
    r_px = 75.0 * 921.0 / z0
    disc = (xx - 640) ** 2 + (yy - 360) ** 2 < r_px ** 2
    head[disc] = 0
    det.update(head, 2 / 30.0)
    hit = seen["missing"][disc[::k, ::k] & (avg[::k, ::k] > 0)]
    assert hit.mean() > 0.95


def test_a_box_left_still_joins_the_surface_a_drifting_hand_does_not(scene):
    """Settle (settle_s 3 s): a 60 mm box left still is surface 3 s later (the still test
    ignores the noise of its edges), with its occlusion shadow too; a still face beside black
    hair (a person-sized hole) does not; a flat hand lying there but drifting by +-4 mm at
    0.4 Hz (a hand at rest) stays masked for 6 s."""
    rig, cal, roi, frames = scene
    cfg = SafetyConfig()
    h, w = frames[0].shape
    fps = 30.0

    def run(make, n):
        det = IntrusionDetector(cal, roi, cfg)
        for i in range(2):
            det.update(frames[i], i / fps)
        shares = []
        for i in range(2, n):
            shares.append(det.update(make(frames[i % len(frames)].copy(), i / fps), i / fps).mean())
        return shares

    def box(d, t):
        d[h // 2 - 20:h // 2 + 20, w // 2 - 30:w // 2 + 30] -= 60.0
        return d

    yy, xx = np.mgrid[0:h, 0:w]

    def hand(d, t):
        x = w / 2 + 4.0 * (cal.depth.K[0, 0] / 500.0) * np.sin(2 * np.pi * 0.4 * t)   # +-4 mm at 0.5 m
        r2 = ((xx - x) / (w / 16)) ** 2 + ((yy - h / 2) / (h / 16)) ** 2
        # lying on the surface: steep sides 16 mm high, 32 mm at the top
        d -= np.where(r2 < 1, 16.0 + 16.0 * np.sqrt(np.clip(1 - r2, 0, 1)), 0.0).astype(np.float32)
        return d

    b = run(box, int(fps * 3.5))
    assert min(b[:int(fps * 2.9)]) > 0.02         # masked until it has been still for 3 s
    assert max(b[int(fps * 3.1):]) == 0.0         # then surface
    # its occlusion shadow (no depth in a strip beside it, well under 1500 mm^2) does not
    # keep it from settling; a person-sized hole against it (black hair beside a still face) does
    px_mm2 = (float(np.median(frames[0][frames[0] > 0])) / cal.depth.K[0, 0]) ** 2

    def shadowed(d, t, cols=6, rows=30):
        d = box(d, t)
        d[h // 2 - rows // 2:h // 2 + rows // 2, w // 2 + 30:w // 2 + 30 + cols] = 0
        return d

    assert 300 < 6 * 30 * px_mm2 < 1200
    sh = run(shadowed, int(fps * 3.5))
    assert min(sh[:int(fps * 2.9)]) > 0.02 and max(sh[int(fps * 3.1):]) == 0.0
    assert 24 * 40 * px_mm2 > 2 * 1500
    hair = run(lambda d, t: shadowed(d, t, cols=24, rows=40), int(fps * 4.5))

    def hole_alone(d, t):
        d[h // 2 - 20:h // 2 + 20, w // 2 + 30:w // 2 + 54] = 0
        return d

    alone = run(hole_alone, int(fps * 4.5))
    # (the hole itself is masked from 250 mm down either way: the face beside it stays masked
    # too, measured 0.71 of the projector against the hole's 0.64 alone)
    assert min(hair[2:]) > 1.05 * max(alone[2:])   # the face never joins
    hnd = run(hand, int(fps * 6.0))
    assert min(hnd[2:]) > 0.02                     # never joins


@pytest.mark.parametrize("in_child", [False, True], ids=["threads", "process"])
def test_the_shown_frame_comes_with_the_mask_that_cut_it(in_child):
    """Both pipelines hand the projector, with each frame, the safety mask that cut it
    (``shown_mask``, read inside ``show``), for the Live page's view: a head leaning into
    the light is cut, and every cut cell of the frame is black."""
    import threading
    import time

    from app.content import GridContent
    from app.live.pipeline import LivePipeline
    from app.live.process import ProcessPipeline
    from app.sim.intruders import Intruder, head_leaning
    from app.surface.area import detect_projection_area

    rig = make_rig("wavy", 0.25, 0)
    cal = rig.truth.calibration()
    detect_projection_area(rig.camera, rig.projector, cal)
    got = []

    class Out:
        size = rig.projector.size

        def show(self, image):
            m = pipe.shown_mask
            if m is not None and m.mean() < 0.6 and not got:   # (past a first sighting's 2 m/s blanket)
                got.append((image.copy(), m.copy()))

    kind = ProcessPipeline if in_child else LivePipeline
    pipe = kind(rig.camera, Out(), cal, GridContent(), safety=SafetyConfig(blank_after_s=None))
    head = head_leaning()
    # (absent while the workspace is learned, then well into the light at once)
    rig.set_intruders([Intruder("head", lambda t: [] if t < 0.1 else head.shapes(t + 0.7))])
    pipe.start()
    try:
        t0 = time.monotonic()
        while not got and time.monotonic() - t0 < 60:
            time.sleep(0.02)
    finally:
        pipe.stop()
    assert got, "no frame came with a mask"
    image, mask = got[0]
    c = SafetyConfig().cell
    assert mask.shape == (-(-image.shape[0] // c), -(-image.shape[1] // c)) and mask.any()
    cut = np.repeat(np.repeat(mask, c, 0), c, 1)[:image.shape[0], :image.shape[1]]
    assert not image[cut].any() and image[~cut].any()
