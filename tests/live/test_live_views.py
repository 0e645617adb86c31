"""The Live output's own buffers (a frame handed out is never written again until the
next take) and the views' feeder (shrunk RGB frames, false-colour depth, the tag of
the frame on view, only what changed)."""

import threading

import numpy as np
import pyqtgraph as pg

from app.viz import depth_rgb
from app.live.output import LiveOutput
from app.live.views import ViewFeeder


def frame(value, size=(64, 48)):
    w, h = size
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = value
    img[..., 2] = 255 - value
    return img


def test_a_taken_frame_stays_as_it_was_while_the_renderer_reuses_its_buffer():
    out = LiveOutput((64, 48))
    buf = np.empty((48, 64, 3), np.uint8)   # the pipeline renders every frame into one buffer

    def show(v):
        buf[:] = frame(v)
        out.show(buf)

    show(1)
    taken = out.take()
    show(2)
    seq, peeked, _ = out.peek()
    for v in range(3, 40):
        show(v)
    # what take and peek handed out is still what it was, however many frames came since
    assert np.array_equal(taken, frame(1)) and seq == 2 and np.array_equal(peeked, frame(2))
    assert np.array_equal(out._latest, frame(39)) and out._latest is not buf
    assert len(out._pool) <= 4                         # a few buffers, not one per frame
    # a new take hands out the newest; from then on that one is kept
    newest = out.take()
    assert np.array_equal(newest, frame(39)) and out.take() is None
    for v in range(40, 50):
        show(v)
    assert np.array_equal(newest, frame(39)) and np.array_equal(peeked, frame(2))
    assert np.array_equal(out.take(), frame(49)) and len(out._pool) <= 4


def test_shows_from_another_thread_never_tear_a_taken_frame():
    out = LiveOutput((64, 48))
    buf = np.empty((48, 64, 3), np.uint8)
    stop = threading.Event()

    def render():
        v = 0
        while not stop.is_set():
            v = (v + 1) % 256
            buf[:] = v                                  # a whole frame of one value
            out.show(buf)

    t = threading.Thread(target=render)
    t.start()
    try:
        seen = 0
        while seen < 200:
            img = out.take()
            if img is None:
                continue
            first = int(img[0, 0, 0])
            for _ in range(3):                          # the renderer goes on meanwhile
                assert (img == first).all(), "a frame changed after it was taken"
            seen += 1
    finally:
        stop.set()
        t.join()


class FakePipeline:
    def __init__(self, fs=None, surface=None):
        self.last_frameset = fs
        self.surface_mm = surface


class FS:
    def __init__(self, color):
        self.color = color


def test_feeder_prepares_shrunk_rgb_views_false_colour_depth_and_only_what_changed():
    lut = pg.colormap.get("turbo").getLookupTable(0.0, 1.0, 256, alpha=False, mode="byte")
    out = LiveOutput((1920, 1080), tag=lambda: "map-1")
    rng = np.random.default_rng(0)
    big = rng.integers(0, 256, (1080, 1920, 3), dtype=np.uint8)
    cam = rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8)
    surf = rng.uniform(250, 850, (240, 424)).astype(np.float32)
    surf[:10] = 0
    p = FakePipeline(FS(cam), surf)
    feeder = ViewFeeder(out, p, (960, 640, 424), (300.0, 800.0), lut)
    assert feeder.prepare()  # the camera and the depth (no projector frame yet)
    out.show(big)
    assert feeder.prepare()
    v = feeder.take()
    # the projector frame: half size (integer factor), RGB, the tag of that frame
    assert v.frame.shape == (540, 960, 3) and v.frame_size == (1920, 1080) and v.tag == "map-1"
    import cv2

    assert np.array_equal(v.frame, cv2.resize(big, (960, 540), interpolation=cv2.INTER_AREA)[..., ::-1])
    assert v.camera.shape == (360, 640, 3) and v.camera_size == (1280, 720)
    assert np.array_equal(v.camera, cv2.resize(cam, (640, 360), interpolation=cv2.INTER_AREA)[..., ::-1])
    assert v.depth_size == (424, 240) and np.array_equal(v.depth, depth_rgb(surf, 300.0, 800.0, lut))
    assert not v.depth[:10].any()
    # nothing new: nothing to prepare or take; a new surface only: the depth only
    assert not feeder.prepare() and feeder.take() is None
    p.surface_mm = surf + 100
    assert feeder.prepare()
    v2 = feeder.take()
    assert v2.frame is None and v2.camera is None and v2.depth is not None
    assert not np.array_equal(v2.depth, v.depth)
    # images handed out are never written again
    keep = v.frame.copy()
    out.show(np.zeros_like(big))
    feeder.prepare()
    assert np.array_equal(v.frame, keep) and not feeder.take().frame.any()


def test_feeder_thread_follows_the_output():
    lut = np.zeros((256, 3), np.uint8)
    out = LiveOutput((64, 48))
    feeder = ViewFeeder(out, None, (32, 32, 32), (300.0, 800.0), lut, max_fps=200)
    feeder.start()
    try:
        for v in (10, 20, 30):
            out.show(frame(v))
            deadline = threading.Event()
            for _ in range(200):
                got = feeder.take()
                if got is not None and got.frame is not None and got.frame[0, 0, 2] == v:
                    break
                deadline.wait(0.01)
            else:
                raise AssertionError(f"the feeder did not show frame {v}")
            assert got.frame.shape == (24, 32, 3)       # shrunk by 2, RGB (value was in blue)
    finally:
        feeder.stop()
    assert feeder.last_error == ""


def test_the_cells_the_safety_mask_cut_are_tinted_red_in_the_projector_view():
    """A frame whose tag carries a safety mask (8 px cells): the projector view shows those
    cells half red over the frame, the rest as it is."""
    lut = pg.colormap.get("turbo").getLookupTable(0.0, 1.0, 256, alpha=False, mode="byte")
    mask = np.zeros((1080 // 8, 1920 // 8), bool)
    mask[10:20, 40:60] = True                          # frame pixels x 320-479, y 80-159
    out = LiveOutput((1920, 1080), tag=lambda: ("map", mask))
    feeder = ViewFeeder(out, FakePipeline(), (960, 640, 424), (300.0, 800.0), lut,
                        mask_of=lambda tag: (tag[1], 8))
    out.show(np.full((1080, 1920, 3), 100, np.uint8))   # grey content
    assert feeder.prepare()
    v = feeder.take().frame                             # half size, RGB
    red = v[40:80, 160:240]                             # the cut cells, at half size
    assert (red == [178, 50, 50]).all()                 # 0.5 x (255, 0, 0) + 0.5 x 100
    assert (v[:40] == 100).all() and (v[80:] == 100).all() and (v[:, :160] == 100).all() and (v[:, 240:] == 100).all()
    # no mask (nothing cut): the view as it is
    mask[:] = False
    out.show(np.full((1080, 1920, 3), 100, np.uint8))
    feeder.prepare()
    assert (feeder.take().frame == 100).all()
