"""Capture sequencing through the seams, on the virtual rig."""

import threading
import numpy as np
import pytest

from app.calibrate.capture import Cancelled, capture_sequence, run
from app.sim import Lighting, make_rig


def _rig(latency, auto_exposure=False):
    return make_rig("plane", 0.25, noise_free=True, projector_latency_frames=latency,
                    lighting=Lighting(auto_exposure=auto_exposure))


def _levels(rig, n=4):
    w, h = rig.projector.size
    return [np.full((h, w), v, np.uint8) for v in np.linspace(0, 255, n).astype(np.uint8)]


@pytest.mark.parametrize("latency", [0, 2])
def test_each_frame_shows_its_own_pattern_when_the_settle_covers_the_lag(latency):
    rig = _rig(latency)
    imgs = _levels(rig)
    progress = []
    frames = run(capture_sequence(rig.camera, rig.projector, imgs, settle_frames=latency), progress.append)
    means = [f.mean() for f in frames]
    assert means == sorted(means) and len(set(np.round(means))) == len(imgs)  # brighter pattern, brighter frame
    assert [p.done for p in progress] == [1, 2, 3, 4] and progress[-1].total == 4


def test_a_too_short_settle_captures_the_previous_pattern():
    rig = _rig(2)
    frames = run(capture_sequence(rig.camera, rig.projector, _levels(rig), settle_frames=0))
    assert abs(frames[1].mean() - frames[0].mean()) < 1  # still the first (black) pattern


def test_exposure_is_locked_during_the_sequence_and_restored():
    rig = _rig(0, auto_exposure=True)
    gen = capture_sequence(rig.camera, rig.projector, _levels(rig), settle_frames=0)
    next(gen)
    assert rig.camera.auto_exposure is False
    run(gen)
    assert rig.camera.auto_exposure is True


def test_cancel_stops_between_frames():
    rig = _rig(0)
    stop = threading.Event()
    gen = capture_sequence(rig.camera, rig.projector, _levels(rig), settle_frames=0, cancel=stop)
    next(gen)
    stop.set()
    with pytest.raises(Cancelled, match="after 1 of 4"):
        run(gen)
