"""A virtual-rig recording written through librealsense's software_device + recorder
plays back through the RealSense source with the rig's depth, intrinsics and extrinsics."""

import time

import numpy as np
import pytest

from app.devices import DeviceDisconnected, FrameSource
from app.devices.realsense.record import export_rig_recording
from app.devices.realsense.source import RealSenseSource, RecordingEnded
from rs_rig import (N12, N_FRAMES, T_COLOR_DEPTH, assert_librealsense_refuses, expected_frames,  # noqa: F401
                    make_rig, rig12, rig_depth_only, rig_recording, rig_recording_01mm, surface_residual_mm)


def test_playback_yields_the_rigs_depth_colour_and_frame_numbers(rig_recording):
    rig, expected = expected_frames()
    src = RealSenseSource(bag=rig_recording, real_time=False)
    try:
        assert isinstance(src, FrameSource)
        assert src.identity.kind == "recording" and src.identity.serial == "virtual"
        for exp in expected:
            fs = src.read(timeout_s=2.0)
            assert fs.depth_raw.dtype == np.uint16 and fs.color.dtype == np.uint8
            np.testing.assert_array_equal(fs.depth_raw, exp.depth_raw)
            np.testing.assert_array_equal(fs.depth_mm, exp.depth_mm)
            np.testing.assert_array_equal(fs.color, exp.color)       # BGR, byte for byte
            assert fs.depth_frame_number == exp.depth_frame_number
            assert fs.color_frame_number == exp.color_frame_number
            assert fs.depth_timestamp_ms == pytest.approx(exp.depth_timestamp_ms, abs=1e-3)
        with pytest.raises(RecordingEnded):
            src.read(timeout_s=0.5)
        assert issubclass(RecordingEnded, DeviceDisconnected)
    finally:
        src.close()


def test_playback_reports_the_rigs_intrinsics_extrinsics_and_unit(rig_recording):
    rig = make_rig()
    src = RealSenseSource(bag=rig_recording, real_time=False)
    try:
        for got, true in ((src.color_model, rig.config.color), (src.depth_model, rig.config.depth)):
            assert got.size == true.size
            # librealsense stores intrinsics as float32
            np.testing.assert_allclose(got.K, true.K, rtol=2e-7, atol=1e-4)
            np.testing.assert_allclose(got.dist, true.dist, rtol=1e-6, atol=1e-8)
        # the recording keeps the rotation as a float32 quaternion (~5e-7 after the round trip);
        # a transposed or inverted rotation would be off by ~0.05
        np.testing.assert_allclose(src.T_color_depth[:3, :3], T_COLOR_DEPTH[:3, :3], atol=1e-6)
        np.testing.assert_allclose(src.T_color_depth[:3, 3], T_COLOR_DEPTH[:3, 3], atol=1e-4)   # mm
        assert src.depth_unit_mm == 1.0
    finally:
        src.close()


def test_depth_unit_of_0_1_mm_is_converted_at_the_boundary(rig_recording_01mm):
    rig, expected = expected_frames(2, depth_unit_mm=0.1, noise=False)
    src = RealSenseSource(bag=rig_recording_01mm, real_time=False)
    try:
        assert src.depth_unit_mm == 0.1
        fs = src.read(2.0)
    finally:
        src.close()
    np.testing.assert_array_equal(fs.depth_raw, expected[0].depth_raw)
    valid = fs.depth_raw > 0
    assert valid.mean() > 0.8
    # noise-free depth in 0.1 mm units is the true depth to within half a unit
    truth = rig.truth.depth_mm()
    assert np.abs(fs.depth_mm[valid] - truth[valid]).max() <= 0.05 + 1e-3


def test_loop_restarts_the_recording(rig_recording):
    _, expected = expected_frames()
    src = RealSenseSource(bag=rig_recording, real_time=False, loop=True)
    try:
        numbers = [src.read(2.0).depth_frame_number for _ in range(N_FRAMES + 2)]
    finally:
        src.close()
    assert numbers[:N_FRAMES] == [e.depth_frame_number for e in expected]
    assert numbers[N_FRAMES:] == numbers[:2]


def test_real_time_playback_takes_the_recorded_time(tmp_path):
    rig = make_rig()
    path = tmp_path / "paced.db3"
    n = 8
    export_rig_recording(rig, path, n, paced=True)   # capture times 1/30 s apart
    t0 = time.perf_counter()
    src = RealSenseSource(bag=path, real_time=True)
    try:
        numbers = []
        while len(numbers) < n:
            try:
                numbers.append(src.read(2.0).depth_frame_number)
            except RecordingEnded:
                break
        took = time.perf_counter() - t0
    finally:
        src.close()
    assert numbers[-1] == n - 1 and numbers == sorted(set(numbers))
    # the playback clock starts with the source; a loaded machine can only make it slower
    assert took >= 0.8 * (n - 1) / rig.config.fps


def test_alignment_to_colour_lies_on_the_true_surface(tmp_path):
    from app.sim.config import default_T_color_depth

    kw = dict(T_color_depth=default_T_color_depth(), noise=False)
    path = tmp_path / "align.db3"
    export_rig_recording(make_rig(**kw), path, 1)
    rig = make_rig(**kw)
    residual = {}
    for mode in ("own", "color"):
        src = RealSenseSource(bag=path, real_time=False, align=mode)
        try:
            fs = src.read(2.0)
            assert fs.depth_raw.shape == (rig.config.color.size[1], rig.config.color.size[0])
            assert src.depth_model.size == rig.config.color.size
            np.testing.assert_array_equal(src.T_color_depth, np.eye(4))
        finally:
            src.close()
        r, m = surface_residual_mm(rig, fs.depth_mm)
        assert m.mean() > 0.95, mode
        residual[mode] = r
    # 1 mm depth units alone give a median error of 0.25 mm; at this quarter resolution a depth
    # pixel's footprint spans ~5 mm of the sloped surface, which adds up to ~0.5 mm
    own = residual["own"]
    assert abs(own.mean()) < 0.2 and np.median(np.abs(own)) < 1.0
    # librealsense's align keeps the depth camera's Z values (not Z in the colour frame)
    assert np.median(np.abs(own)) < np.median(np.abs(residual["color"])) < 2.0


def test_missing_or_bad_recordings_are_explained(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        RealSenseSource(bag=tmp_path / "nope.db3")
    bad = tmp_path / "bad.db3"
    bad.write_bytes(b"not a recording")
    with pytest.raises(ValueError, match=r"cannot play the recording: .*bad\.db3 is neither a rosbag1 \.bag nor"):
        RealSenseSource(bag=bad)


def test_export_refuses_to_overwrite(rig_recording):
    with pytest.raises(FileExistsError, match="overwrite"):
        export_rig_recording(make_rig(), rig_recording, 1)
    with pytest.raises(ValueError, match=".db3"):
        export_rig_recording(make_rig(), rig_recording.with_suffix(".mp4"), 1)


def test_a_resilient_recording_reports_its_end_and_keeps_the_last_frames(rig_recording):
    from app.devices.resilient import ENDED, ResilientSource

    src = ResilientSource(lambda: RealSenseSource(bag=rig_recording, real_time=False))
    try:
        got = [src.poll(2.0) for _ in range(N_FRAMES + 1)]
    finally:
        src.close()
    assert [r.fresh for r in got] == [True] * N_FRAMES + [False]
    assert got[-1].status == ENDED and got[-1].frames is got[-2].frames
    assert src.stats.frames == N_FRAMES and src.stats.disconnects == 0


# --- damaged and partial recordings -----------------------------------------------------------------
@pytest.fixture(scope="module")
def rig12_truth(rig12):
    """The 12-frame recording and the frames the rig rendered for it, by frame number."""
    _, frames = expected_frames(N12)
    return rig12, {f.depth_frame_number: f for f in frames}


def _play_all(src, limit=100):
    """Every frame set until the end, the notices as they came, and the end's message."""
    got, notes = [], list(src.take_notices())
    for _ in range(limit):
        try:
            fs = src.read(2.0)
        except RecordingEnded as exc:
            return got, notes, str(exc)
        got.append(fs)
        notes += src.take_notices()
    raise AssertionError("the recording did not end")


def _zero(path, lo, hi):
    with open(path, "r+b") as f:
        f.seek(lo)
        f.write(b"\0" * (hi - lo))


def test_a_recording_damaged_in_the_middle_plays_on_and_says_what_was_lost(rig12_truth, tmp_path):
    import shutil

    src_path, truth = rig12_truth
    path = tmp_path / "zeroed.db3"
    shutil.copyfile(src_path, path)
    size = path.stat().st_size
    _zero(path, size // 2, size // 2 + 60000)
    assert_librealsense_refuses(path, "malformed")
    src = RealSenseSource(bag=path, real_time=False)
    repaired = src.played_path
    assert repaired != path
    try:
        report = src.report
        got, notes, end = _play_all(src)
    finally:
        src.close()
    assert not repaired.exists()                                # the repaired copy goes with the source
    lost_depth = sorted(set(range(N12)) - set(report.stream("depth").frame_numbers))
    assert lost_depth                                           # (test_inspect checks which ones)
    played = [fs.depth_frame_number for fs in got]
    assert sorted(set(played)) == [n for n in range(N12) if n not in lost_depth]
    assert played[-1] == N12 - 1                                # it went on past the damage to the end
    for fs in got:                                              # what plays is what the rig rendered
        np.testing.assert_array_equal(fs.depth_raw, truth[fs.depth_frame_number].depth_raw)
    # told: once at the start, then the lost frames by number when playback reached them
    assert "is damaged" in notes[0] and "playing what is readable" in notes[0]
    which = f"frame {lost_depth[0]}" if len(lost_depth) == 1 else f"frames {lost_depth[0]}-{lost_depth[-1]}"
    assert any(f"depth {which} missing" in n and "the file is damaged there" in n for n in notes[1:])
    assert end.endswith(f"ended ({len(got)} frame sets played)")   # the end is the end, not damage


def test_a_truncated_recording_plays_to_the_cut_and_ends_early(rig12_truth, tmp_path):
    import shutil

    src_path, truth = rig12_truth
    path = tmp_path / "cut.db3"
    shutil.copyfile(src_path, path)
    with open(path, "r+b") as f:
        f.truncate(int(path.stat().st_size * 0.6))
    src = RealSenseSource(bag=path, real_time=False)
    try:
        kept = src.report.stream("depth").frame_numbers
        got, notes, end = _play_all(src)
    finally:
        src.close()
    assert [fs.depth_frame_number for fs in got] == kept == list(range(len(kept)))
    for fs in got:
        np.testing.assert_array_equal(fs.depth_raw, truth[fs.depth_frame_number].depth_raw)
        np.testing.assert_array_equal(fs.color, truth[fs.depth_frame_number].color)
    assert "the end is missing" in notes[0]
    assert "ended early" in end and "cut short" in end


def test_a_recording_without_colour_is_refused_or_played_depth_only(rig_depth_only):
    from app.rigs.open import open_rig

    path = rig_depth_only
    with pytest.raises(ValueError, match="the colour stream is missing"):
        RealSenseSource(bag=path, real_time=False)
    with pytest.raises(ValueError, match="the colour stream is missing"):
        open_rig(f"bag:{path}", real_time=False)
    rig = open_rig(f"bag:{path}", real_time=False, need_color=False)
    try:
        assert "no colour" in rig.message and rig.source.color_model is None
        _, expected = expected_frames(3)
        got, notes, end = _play_all(rig.source)
    finally:
        rig.source.close()
    assert [fs.depth_frame_number for fs in got] == [0, 1, 2] and notes == []
    for fs, exp in zip(got, expected):
        assert fs.color is None
        np.testing.assert_array_equal(fs.depth_raw, exp.depth_raw)
    assert end.endswith("ended (3 frame sets played)")


def test_the_live_pipeline_and_the_resilient_source_surface_the_damage(rig12, tmp_path):
    import shutil

    from app.content import SymbolScene
    from app.devices.resilient import DAMAGED, ResilientSource
    from app.live.pipeline import LivePipeline
    from rs_rig import Sink, hand_calibration

    src_path = rig12
    path = tmp_path / "zeroed.db3"
    shutil.copyfile(src_path, path)
    size = path.stat().st_size
    _zero(path, size // 2, size // 2 + 60000)
    src = ResilientSource(lambda: RealSenseSource(bag=path, real_time=False))
    kept = src.source.report.stream("depth").frames
    try:
        pipe = LivePipeline(src, Sink(), hand_calibration(src, 600.0), SymbolScene())
        steps = [pipe.step(2.0) for _ in range(N12 + 1)]
    finally:
        src.close()
    assert kept < N12 and steps == [True] * kept + [False] * (N12 + 1 - kept)
    notices = pipe.stats()["notices"]
    assert "is damaged" in notices[0] and any("depth frame" in n and "missing" in n for n in notices)
    assert [m for _, s, m in src.stats.events if s == DAMAGED] == notices
    assert "ended" in pipe.last_error and not pipe.connected    # and then the end, as the end
