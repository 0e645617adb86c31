"""The virtual rig in a child process gives the very frames an in-process rig gives
for the same surface, seed and projector images."""

import numpy as np
import pytest

from app.sim import make_rig
from app.viz import grid_test_pattern
from app.sim.process import RigProcessSource


def test_process_frames_equal_in_process_frames():
    src = RigProcessSource("wavy", scale=0.25, seed=3)
    try:
        ref = make_rig("wavy", 0.25, 3)
        assert src.twin.projector.size == ref.projector.size == (480, 270)
        assert np.allclose(src.color_model.K, ref.camera.color_model.K)
        grid = grid_test_pattern(ref.projector.size)
        for i in range(3):
            if i == 1:
                src.show_projector(grid)
                ref.projector.show(grid)
            a, b = src.read(), ref.camera.read()
            assert a.color_frame_number == b.color_frame_number == i
            assert np.array_equal(a.color, b.color) and np.array_equal(a.depth_raw, b.depth_raw)
        with pytest.raises(ValueError, match=r"\(270, 480\)"):
            src.show_projector(np.zeros((10, 10), np.uint8))
    finally:
        src.close()
    assert not src._proc.is_alive()
    with pytest.raises(RuntimeError, match="closed"):
        src.read()


def test_bad_surface_is_reported_before_a_process_starts():
    with pytest.raises(ValueError):
        RigProcessSource("no-such-surface")
