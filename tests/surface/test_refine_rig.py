"""Refinement on the virtual rig (ground truth) and on real D435 frames (ClearGrasp),
side by side with the paper's mode and librealsense's own filter chain."""

from pathlib import Path

import numpy as np
import pytest

from app.bench.refine import CLEARGRASP, bench_cleargrasp, bench_rig, default_cleargrasp_dir


def _librealsense_available() -> bool:
    try:
        from app.devices.realsense import load_pyrealsense2

        load_pyrealsense2()
        return True
    except Exception:
        return False


HAVE_RS = _librealsense_available()


@pytest.fixture(scope="module")
def rig_results():
    # half resolution (424x240 depth), 4 frames of each static scene, 2 % blob holes
    return bench_rig(("plane", "wavy", "boxes"), n=4, scale=0.5, seed=2, holes=0.02, with_librealsense=False,
                     only=["paper", "default"])


@pytest.fixture(scope="module")
def rig_results_full():
    # the D435's 848x480 (the refiner's parameters are set for it; at half resolution
    # the sensor noise doubles and librealsense's stronger smoothing wins on plane
    # valid pixels in the first frame), 4 frames per scene
    return bench_rig(("plane", "wavy", "boxes"), n=4, scale=1.0, seed=2, holes=0.02, with_librealsense=True,
                     only=["default", "librealsense"])


@pytest.mark.parametrize("surface", ["plane", "wavy", "boxes"])
def test_default_beats_the_paper_on_the_rig(rig_results, surface):
    r = rig_results[surface]
    for when in ("first", "last"):
        d, p = r["default"][when], r["paper"][when]
        assert d["rmse_valid_mm"] < 0.5 * p["rmse_valid_mm"], (when, d, p)
        assert d["rmse_holes_mm"] < 0.5 * p["rmse_holes_mm"], (when, d, p)
        assert d["n_unfilled"] == 0
    # and it removes most of the sensor noise (the raw input's error on valid pixels)
    assert r["default"]["last"]["rmse_valid_mm"] < 0.5 * r["input"]["rmse_valid_mm"]


@pytest.mark.skipif(not HAVE_RS, reason="pyrealsense2 cannot be loaded here")
@pytest.mark.parametrize("surface", ["plane", "wavy", "boxes"])
def test_default_beats_librealsense_chain_on_the_rig(rig_results_full, surface):
    r = rig_results_full[surface]
    for when in ("first", "last"):
        d, rs = r["default"][when], r["librealsense"][when]
        assert d["rmse_valid_mm"] < rs["rmse_valid_mm"], (when, d, rs)
        assert d["rmse_holes_mm"] < rs["rmse_holes_mm"], (when, d, rs)


def test_librealsense_chain_really_filters_over_time():
    """The chain keeps its filters across frames (its temporal filter accumulates)."""
    if not HAVE_RS:
        pytest.skip("pyrealsense2 cannot be loaded here")
    from app.devices.realsense.filters import LibrealsenseChain

    h, w = 60, 80
    rng = np.random.default_rng(0)
    frames = [np.round(500 + rng.normal(0, 2.0, (h, w))).astype(np.float32) for _ in range(6)]
    with LibrealsenseChain((w, h)) as chain:
        outs = [chain.refine(f) for f in frames]
        chain.reset()
        again = chain.refine(frames[0])
    rms = [np.sqrt(np.mean((o - 500.0) ** 2)) for o in outs]
    assert rms[-1] < rms[0], rms
    assert np.allclose(again, outs[0])
    with pytest.raises(ValueError, match="shape"):
        LibrealsenseChain((w, h)).refine(np.zeros((h + 1, w), np.float32))


def test_cleargrasp_real_d435_frames(shared_data):
    data = shared_data / CLEARGRASP
    if not data.is_dir():
        pytest.skip(f"{CLEARGRASP} not in ../shared/data")
    res = bench_cleargrasp(data, reps=1, with_librealsense=HAVE_RS, only=["paper", "default", "librealsense"])
    for frame, r in res.items():
        d, p = r["default"]["opaque"], r["paper"]["opaque"]
        raw = r["input"]["opaque"]["rmse_valid_mm"]
        # against the 8-frame average: closer than the raw frame on valid pixels, far
        # better than the median fill in the holes
        assert d["rmse_valid_mm"] < raw, (frame, d, raw)
        assert d["rmse_valid_mm"] < p["rmse_valid_mm"]
        assert d["rmse_holes_mm"] < 0.5 * p["rmse_holes_mm"], (frame, d, p)
        assert d["n_unfilled"] == 0
        if HAVE_RS:
            rs = r["librealsense"]["opaque"]
            assert d["rmse_holes_mm"] < rs["rmse_holes_mm"], (frame, d, rs)
            assert d["rmse_valid_mm"] < rs["rmse_valid_mm"] + 0.05, (frame, d, rs)


def test_bench_refine_finds_the_shared_data_by_default():
    """``omnisurface bench-refine`` without ``--data`` reads ../shared/data beside the repository
    (a move of the module once made it look one level too deep, and the real frames were skipped)."""
    repo = Path(__file__).resolve().parents[2]
    assert default_cleargrasp_dir() == repo.parent / "shared" / "data" / CLEARGRASP
