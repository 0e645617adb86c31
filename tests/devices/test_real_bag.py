"""A real D435 recording (librealsense's own, rosbag1, in ../shared/data) played by the app:
its own resolution, intrinsics and colour order; through the live pipeline onto the
office corner it shows; damaged copies of it; calibrations that do not belong to it.

Independent expectations: the recording's SOURCE.md, rosbags' own decoding of its
messages, librealsense's refusals, and the geometry of an office corner."""

import shutil

import numpy as np
import pytest

from app.devices.realsense.source import RealSenseSource, RecordingEnded
from app.rigs.open import open_rig
from rs_rig import (Sink, assert_librealsense_refuses, hand_calibration, real_bag, without_index,  # noqa: F401
                    write_rosbag1_frames)

SERIAL = "728612070259"
# the walls, chosen on the false-colour depth (x range, y range in depth pixels): the left
# (yellow) wall 1.6-1.9 m away, and the right wall with the whiteboard 0.4-0.8 m away,
# clear of the backpack, the hanging bag and the electronics board
LEFT_WALL = ((40, 220), (50, 330))
RIGHT_WALL = ((420, 590), (50, 160))


def _rosbags_images(path):
    """The recording's images as rosbags decodes them (topic kind -> [(seq, pixels)])."""
    from rosbags.rosbag1 import Reader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    out = {}
    with Reader(path) as r:
        for c in r.connections:
            ts.register(get_types_from_msg(c.msgdef.data, c.msgtype))
        for c, _, raw in r.messages():
            if c.topic.endswith("/image/data"):
                m = ts.deserialize_ros1(raw, c.msgtype)
                dtype = np.uint16 if m.encoding == "mono16" else np.uint8
                img = np.frombuffer(bytes(m.data), dtype).reshape(m.height, m.width, -1).squeeze()
                out.setdefault("depth" if "Depth" in c.topic else "color", []).append((m.header.seq, img))
    return out


def test_the_real_recording_plays_at_its_own_resolution_with_its_own_intrinsics(real_bag):
    rig = open_rig(f"bag:{real_bag}", real_time=False)
    src = rig.source
    try:
        assert rig.kind == "bag" and "depth 640x480, colour 640x480" in rig.message
        assert (src.identity.kind, src.identity.name, src.identity.serial, src.identity.firmware) == (
            "recording", "Intel RealSense D435", SERIAL, "05.09.14.00")
        # SOURCE.md: fx = fy = 390.431, ppx 331.388, ppy 242.187 / fx 613.204, fy 613.419, ppx 319.939, ppy 239.183
        assert src.depth_model.size == (640, 480) and src.color_model.size == (640, 480)
        np.testing.assert_allclose(src.depth_model.K[[0, 1, 0, 1], [0, 1, 2, 2]], [390.431, 390.431, 331.388,
                                                                                      242.187], atol=6e-4)
        np.testing.assert_allclose(src.color_model.K[[0, 1, 0, 1], [0, 1, 2, 2]], [613.204, 613.419, 319.939,
                                                                                      239.183], atol=6e-4)
        assert np.all(src.depth_model.dist == 0) and np.all(src.color_model.dist == 0)
        np.testing.assert_allclose(src.T_color_depth[:3, 3], [14.31, 0.60, 0.61], atol=6e-3)   # mm
        assert src.depth_unit_mm == 1.0
        # the file's own reader agrees with librealsense on the intrinsics
        d = src.report.stream("depth").intrinsics
        np.testing.assert_allclose([d["fx"], d["fy"], d["ppx"], d["ppy"]],
                                   src.depth_model.K[[0, 1, 0, 1], [0, 1, 2, 2]], atol=1e-4)
        sets = []
        while True:
            try:
                sets.append(src.read(2.0))
            except RecordingEnded as exc:
                end = str(exc)
                break
    finally:
        src.close()
    # two depth frames (169, 170) and one colour frame (162), each depth frame with that colour frame
    assert [(fs.depth_frame_number, fs.color_frame_number) for fs in sets] == [(169, 162), (170, 162)]
    assert end.endswith("ended (2 frame sets played)")
    ref = _rosbags_images(real_bag)
    for fs, (seq, depth) in zip(sets, ref["depth"]):
        assert fs.depth_frame_number == seq
        np.testing.assert_array_equal(fs.depth_raw, depth)
    (seq, rgb), = ref["color"]
    np.testing.assert_array_equal(sets[0].color, rgb[..., ::-1])     # rgb8 recorded, BGR delivered
    # SOURCE.md: about 93 % of the depth pixels valid; 5/50/95th percentiles 0.40 / 1.48 / 1.84 m
    z = sets[0].depth_mm
    assert (z > 0).mean() == pytest.approx(0.93, abs=0.005)
    p5, p50, p95 = np.percentile(z[z > 0], [5, 50, 95])
    assert p5 == pytest.approx(400, abs=5) and p50 == pytest.approx(1480, abs=10) and p95 == pytest.approx(1840, abs=5)


def _plane(surface, roi, K, region):
    """Least-squares plane of a region of the refined depth: unit normal towards the camera,
    RMS residual (mm), mean distance (mm), valid fraction."""
    x0, y0, x1, y1 = roi
    (xa, xb), (ya, yb) = region
    assert x0 <= xa and xb <= x1 and y0 <= ya and yb <= y1, "the wall lies outside the refined crop"
    ys, xs = np.mgrid[ya:yb, xa:xb]
    Z = surface[ys - y0, xs - x0].astype(np.float64)
    m = Z > 0
    P = np.c_[(xs[m] - K[0, 2]) / K[0, 0] * Z[m], (ys[m] - K[1, 2]) / K[1, 1] * Z[m], Z[m]]
    c = P.mean(0)
    n = np.linalg.svd(P - c, full_matrices=False)[2][2]
    n = -n if n @ c > 0 else n
    return n, float(np.sqrt(np.mean(((P - c) @ n) ** 2))), float(c[2]), float(m.mean())


def test_the_office_corner_through_the_live_pipeline(real_bag):
    """The refined depth of the live pipeline (DepthRefiner, on the crop the projector can
    reach) of the real recording: the two walls are planes and meet at about a right angle."""
    from app.content import SymbolScene
    from app.live.pipeline import LivePipeline

    rig = open_rig(f"bag:{real_bag}", real_time=False, need_color=False)
    src = rig.source
    try:
        pipe = LivePipeline(src, Sink(), hand_calibration(src), SymbolScene())
        assert pipe.step(2.0)
    finally:
        src.close()
    surface, roi = pipe.surface_mm, pipe.depth_roi
    assert pipe.last_frameset.depth_frame_number == 169
    assert (surface > 0).mean() > 0.995                          # the holes (7 % of the frame) are filled
    K = src.depth_model.K
    nl, rms_l, z_l, valid_l = _plane(surface, roi, K, LEFT_WALL)
    nr, rms_r, z_r, valid_r = _plane(surface, roi, K, RIGHT_WALL)
    assert valid_l == valid_r == 1.0
    assert z_l == pytest.approx(1754, abs=30) and z_r == pytest.approx(577, abs=30)
    # the D435's depth RMS error is under 2 % of the distance (datasheet, at 2 m); measured 24.5 mm
    # at 1.75 m (the far wall, with the sensor's blotchy low-frequency noise) and 2.1 mm at 0.58 m
    assert rms_l < 0.02 * z_l and rms_r < 0.02 * z_r
    assert 19.0 < rms_l < 30.0 and 1.5 < rms_r < 2.8
    # an office corner: about 90 degrees between the walls; measured 94.4 (94.2-94.7 over other
    # choices of the two regions)
    interior = 180.0 - np.degrees(np.arccos(np.clip(nl @ nr, -1.0, 1.0)))
    assert abs(interior - 90.0) < 6.0
    assert interior == pytest.approx(94.4, abs=1.0)


def test_a_calibration_of_another_device_or_resolution_is_refused_naming_both(real_bag):
    from app.sim import make_rig

    other = make_rig("plane", 0.25).truth.calibration()           # the virtual rig: serial "virtual"
    with pytest.raises(ValueError) as e:
        open_rig(f"bag:{real_bag}", real_time=False, calibration=other)
    msg = str(e.value)
    for part in ("another device and another resolution", "serial virtual", f"serial {SERIAL}",
                 "depth 212x120, colour 320x180", "depth 640x480, colour 640x480"):
        assert part in msg
    rig = open_rig(f"bag:{real_bag}", real_time=False)
    try:
        own = hand_calibration(rig.source)                          # its own device and models
    finally:
        rig.source.close()
    ok = open_rig(f"bag:{real_bag}", real_time=False, calibration=own)
    ok.source.close()
    from calibration.models import CameraModel

    own.depth = CameraModel(K=own.depth.K * [[848 / 640], [1], [1]], dist=own.depth.dist, size=(848, 480),
                            name="depth")
    with pytest.raises(ValueError) as e:
        open_rig(f"bag:{real_bag}", real_time=False, calibration=own)
    msg = str(e.value)
    assert "(another resolution)" in msg and "depth 848x480" in msg and "depth 640x480" in msg
    assert msg.count(f"serial {SERIAL}") == 2


@pytest.fixture(scope="module")
def bag6(tmp_path_factory, real_bag):
    return write_rosbag1_frames(real_bag, tmp_path_factory.mktemp("realbag6") / "six.bag", 6)


def test_a_damaged_copy_of_the_real_recording_plays_on(bag6, tmp_path):
    """A chunk in the middle zeroed (librealsense then refuses the whole file): the other
    frames play, and the lost depth frame is named when playback reaches it."""
    from rosbags.rosbag1 import Reader

    with Reader(bag6) as r:
        depth = next(c.id for c in r.connections if c.topic == "/device_0/sensor_0/Depth_0/image/data")
        chunks = [(ci.pos, ci.connection_counts.get(depth, 0)) for ci in r.chunk_infos]
    j = [i for i, (_, n) in enumerate(chunks) if n][2]              # the third depth frame's chunk
    path = tmp_path / "zeroed.bag"
    shutil.copyfile(bag6, path)
    with open(path, "r+b") as f:
        f.seek(chunks[j][0])
        f.write(b"\0" * (chunks[j + 1][0] - chunks[j][0]))
    src = RealSenseSource(bag=path, real_time=False)
    got, notes = [], src.take_notices()
    try:
        while True:
            try:
                got.append(src.read(2.0).depth_frame_number)
            except RecordingEnded as exc:
                end = str(exc)
                break
            notes += src.take_notices()
    finally:
        src.close()
    assert sorted(set(got)) == [169, 170, 172, 173, 174]            # 171 was in the zeroed chunk
    assert "1 frame lost" in notes[0] and any("depth frame 171 missing" in n for n in notes[1:])
    assert "ended (" in end and "early" not in end


def test_an_unindexed_copy_of_the_real_recording_plays_whole(bag6, tmp_path):
    """As a recorder stopped before closing the file leaves it: librealsense refuses it
    ("Bag unindexed"); the source says so and plays every frame."""
    path = without_index(bag6, tmp_path / "unindexed.bag")
    assert_librealsense_refuses(path, "Bag unindexed")
    src = RealSenseSource(bag=path, real_time=False)
    notes, got = src.take_notices(), []
    try:
        while True:
            try:
                fs = src.read(2.0)
            except RecordingEnded:
                break
            got.append((fs.depth_frame_number, fs.color_frame_number))
    finally:
        src.close()
    assert "no index" in notes[0] and "Bag unindexed" in notes[0]
    assert sorted({d for d, _ in got}) == list(range(169, 175)) and sorted({c for _, c in got}) == list(range(162, 168))
