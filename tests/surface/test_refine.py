"""Depth refinement against independent expectations: scipy's Gaussian, analytic
planes and steps, the virtual rig's ground truth, real D435 frames."""


import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from app.surface.iir_gauss import iir_gaussian, iir_gaussian_1d
from app.surface.refine import DepthRefiner

# Young & van Vliet 1995 approximates the Gaussian to a few per cent (relative L2
# error of the impulse response); the bounds sit just above that method's accuracy
IMPULSE_L2 = {1.0: 0.125, 2.0: 0.065, 4.0: 0.04, 8.0: 0.035}
RANDOM_L2 = {1.0: 0.18, 2.0: 0.10, 4.0: 0.065, 8.0: 0.055}


def _rel_l2(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.mark.parametrize("sigma", sorted(IMPULSE_L2))
def test_iir_gaussian_impulse_matches_scipy(sigma):
    for pos in (200, 0, 400):    # interior and both borders (replicated edge, like mode="nearest")
        x = np.zeros(401)
        x[pos] = 1.0
        ref = gaussian_filter(x, sigma, mode="nearest", truncate=8.0)
        got = iir_gaussian_1d(x, sigma)
        assert _rel_l2(got, ref) < IMPULSE_L2[sigma], (pos, _rel_l2(got, ref))
        if pos == 200:
            assert abs(got.sum() - 1.0) < 1e-6     # unit gain


@pytest.mark.parametrize("sigma", sorted(RANDOM_L2))
def test_iir_gaussian_random_image_matches_scipy(sigma):
    img = np.random.default_rng(3).normal(size=(90, 130)).astype(np.float32)
    ref = gaussian_filter(img.astype(np.float64), sigma, mode="nearest", truncate=8.0)
    got = iir_gaussian(img, sigma)
    assert got.dtype == np.float32 and got.shape == img.shape
    assert _rel_l2(got, ref) < RANDOM_L2[sigma]
    # a constant passes unchanged (unit gain, steady-state borders); a linear ramp
    # too, away from the borders (symmetric filter)
    assert np.abs(iir_gaussian(np.full((30, 40), 537.0, np.float32), sigma) - 537.0).max() < 1e-3
    ramp = np.tile(np.linspace(400, 600, 130), (90, 1))
    out = iir_gaussian(ramp, sigma)
    assert np.abs(out - ramp)[:, 60:-60].max() < 1e-3


def test_iir_gaussian_rejects_tiny_sigma():
    with pytest.raises(ValueError, match="sigma"):
        iir_gaussian(np.zeros((4, 4)), 0.1)


def _tilted_plane(h=240, w=320, seed=0, sigma=1.0):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    truth = 600.0 + 0.15 * xx - 0.1 * yy
    noisy = np.round(truth + np.random.default_rng(seed).normal(0, sigma, truth.shape)).astype(np.float32)
    return truth.astype(np.float32), noisy


@pytest.mark.parametrize("decimate", [1, 4])
def test_synthetic_hole_is_filled_within_noise(decimate):
    truth, z = _tilted_plane()
    yy, xx = np.mgrid[0:240, 0:320]
    hole = (yy - 120) ** 2 + (xx - 160) ** 2 < 15 ** 2     # a 30 px wide hole
    z[hole] = 0
    out = DepthRefiner("default", decimate=decimate).refine(z)
    err = out - truth
    # the noise is 1 mm per pixel: the fill must be within it (no median, no sag;
    # measured 0.65-0.7 mm rms: the fill is zero-order, the plane's slope shows)
    assert np.sqrt(np.mean(err[hole] ** 2)) < 1.0
    assert np.abs(err[hole]).max() < 2.0
    # and the valid part is smoothed well below the noise
    assert np.sqrt(np.mean(err[~hole] ** 2)) < 0.3


def _step(h=160, w=240, near=450.0, far=500.0, col=121, seed=1):
    truth = np.full((h, w), far, np.float32)
    truth[:, :col] = near
    z = np.round(truth + np.random.default_rng(seed).normal(0, 1.0, truth.shape)).astype(np.float32)
    return truth, z


@pytest.mark.parametrize("decimate, near_bound", [(1, 0.5), (4, 1.5)])
def test_step_edge_stays_a_step(decimate, near_bound):
    truth, z = _step()
    out = DepthRefiner("default", decimate=decimate).refine(z)
    prof = np.median(out[20:-20], axis=0)
    # 10 %-90 % rise of the 50 mm step: at most 1 pixel (a Gaussian of sigma 3 px: 7.7 px)
    lo, hi = 450 + 5, 500 - 5
    assert np.count_nonzero((prof > lo) & (prof < hi)) <= 1, prof[115:128]
    # rms error within 8 px of the step, and far from it
    near = np.zeros(truth.shape[1], bool)
    near[121 - 8:121 + 8] = True
    err = out - truth
    assert np.sqrt(np.mean(err[:, near] ** 2)) < near_bound
    assert np.sqrt(np.mean(err[:, ~near] ** 2)) < 0.3
    # the recursive Gaussian without edge preservation smears it (measured 10 mm rms
    # near the step at full resolution, 3.8 mm decimated)
    plain = DepthRefiner("default", decimate=decimate, edge_mm=None).refine(z)
    assert np.sqrt(np.mean((plain - truth)[:, near] ** 2)) > 2 * np.sqrt(np.mean(err[:, near] ** 2))
    if decimate == 1:
        smeared = np.median(plain[20:-20], axis=0)
        assert np.count_nonzero((smeared > lo) & (smeared < hi)) >= 5


def test_temporal_state_persists_and_resets():
    truth, _ = _tilted_plane(seed=0)
    frames = [_tilted_plane(seed=s)[1] for s in range(10)]
    r = DepthRefiner("default", decimate=1)
    rmse = []
    for f in frames:
        rmse.append(np.sqrt(np.mean((r.refine(f) - truth) ** 2)))
    # averaging over 8 frames: the residual noise drops (1/sqrt(8) for pure noise)
    assert rmse[-1] < 0.6 * rmse[0], rmse
    # a refiner recreated every frame does nothing over time
    fresh = [np.sqrt(np.mean((DepthRefiner("default", decimate=1).refine(f) - truth) ** 2)) for f in frames]
    assert min(fresh) > 0.8 * rmse[0]
    r.reset()
    again = np.sqrt(np.mean((r.refine(frames[0]) - truth) ** 2))
    assert abs(again - rmse[0]) < 1e-6


@pytest.mark.parametrize("decimate", [1, 4])
def test_hand_entering_is_followed_within_two_frames(decimate):
    truth, _ = _tilted_plane()
    r = DepthRefiner("default", decimate=decimate)
    for s in range(6):
        r.refine(_tilted_plane(seed=s)[1])
    hand = np.zeros(truth.shape, bool)
    hand[60:180, 100:200] = True
    scene = np.where(hand, truth - 80.0, truth)       # a hand 80 mm above the surface
    inner = np.zeros_like(hand)
    inner[70:170, 110:190] = True                     # away from its outline
    errs = []
    for s in range(6, 8):
        z = np.round(scene + np.random.default_rng(s).normal(0, 1.0, scene.shape)).astype(np.float32)
        errs.append(np.abs(r.refine(z) - scene)[inner].max())
    assert errs[1] < 3.0, errs    # followed by the second frame
    # and the surface where the hand was comes back when it leaves
    for s in range(8, 10):
        out = r.refine(_tilted_plane(seed=s)[1])
    assert np.abs(out - truth)[inner].max() < 3.0


def test_paper_mode_is_median_fill_then_gaussian():
    rng = np.random.default_rng(5)
    z = rng.uniform(400, 700, (60, 90)).astype(np.float32)
    z[10:30, 20:50] = 0                                # a hole
    z[rng.random(z.shape) < 0.05] = 0                  # dropouts
    med = np.median(z[z > 0])
    expected = gaussian_filter(np.where(z > 0, z, med).astype(np.float64), 2.0, mode="nearest", truncate=8.0)
    out = DepthRefiner("paper", sigma_px=2.0).refine(z)
    assert _rel_l2(out - med, expected - med) < RANDOM_L2[2.0]
    # deep inside the hole the surface is the global median (not the hole's neighbours)
    assert abs(float(out[20, 35]) - med) < 2.0


def test_bad_input_and_parameters_are_explained():
    with pytest.raises(ValueError, match="mode"):
        DepthRefiner("magic")
    with pytest.raises(ValueError, match="unknown parameter"):
        DepthRefiner("default", sigma=3)
    with pytest.raises(ValueError, match="decimate"):
        DepthRefiner("default", decimate=0)
    with pytest.raises(ValueError, match="sigma_px"):
        DepthRefiner("paper", sigma_px="wide")
    with pytest.raises(ValueError, match="edge_mm"):
        DepthRefiner("default", edge_mm=-1.0)
    with pytest.raises(ValueError, match="far_weight"):
        DepthRefiner("default", far_weight=2)
    with pytest.raises(ValueError, match="2-D"):
        DepthRefiner().refine(np.zeros((4, 4, 3), np.float32))
    # no valid depth at all: nothing to refine, all invalid
    assert not DepthRefiner().refine(np.zeros((8, 8), np.float32)).any()
    # odd sizes (not multiples of the decimation) keep their shape
    r = DepthRefiner()
    assert r.refine(np.full((37, 51), 500.0)).shape == (37, 51)
    assert r.coarse_mm.shape == (10, 13)


def test_coarse_surface_is_sampled_at_block_centres():
    truth, z = _tilted_plane(seed=4, sigma=0.0)
    r = DepthRefiner("default", decimate=4)
    r.refine(z)
    # coarse pixel (i, j) is centred at input (x, y) = (4 j + 1.5, 4 i + 1.5): on the
    # noise-free plane it equals the plane there (up to the 1 mm rounding of z)
    ii, jj = np.mgrid[0:60, 0:80]
    expected = 600.0 + 0.15 * (4 * jj + 1.5) - 0.1 * (4 * ii + 1.5)
    assert np.abs(r.coarse_mm - expected)[2:-2, 2:-2].max() < 0.3


def test_bench_refine_command(tmp_path, capsys):
    import json

    from app.cli.main import main

    args = ["bench-refine", "--surfaces", "plane", "--scale", "0.25", "--frames", "2", "--no-librealsense"]
    # a data folder without the ClearGrasp files: a clear error, no traceback
    assert main(args + ["--data", str(tmp_path)]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(args + ["--json", "--data", str(tmp_path / "absent")]) == 2
    assert main(["bench-refine", "--surfaces", "sphere"]) == 2
    assert "unknown surface" in capsys.readouterr().err
    from app.bench.refine import bench_rig

    res = bench_rig(("plane",), n=2, scale=0.25, with_librealsense=False)
    r = res["plane"]
    assert set(r) >= {"paper", "default", "default_full", "default_no_edges", "input"}
    assert r["default"]["last"]["rmse_valid_mm"] < r["input"]["rmse_valid_mm"]
    assert json.dumps(res)


def test_decimate_pads_like_numpy():
    from app.surface.refine import _decimate

    rng = np.random.default_rng(5)
    for shape, dt in [((297, 615), np.float32), ((297, 615), np.uint8), ((7, 9), np.float32),
                      ((295, 613, 2), np.float32), ((296, 616), np.float32)]:
        a = (rng.random(shape) * 200).astype(dt)
        H, W = -(-shape[0] // 4) * 4, -(-shape[1] // 4) * 4
        for pad in ("constant", "edge"):
            ref = np.pad(a, ((0, H - shape[0]), (0, W - shape[1])) + ((0, 0),) * (a.ndim - 2), mode=pad)
            exp = ref.reshape(H // 4, 4, W // 4, 4, *a.shape[2:]).astype(np.float64).mean(axis=(1, 3))
            got = _decimate(a, 4, pad=pad)
            assert got.shape == exp.shape
            assert np.abs(got - exp).max() <= (0.5 if dt == np.uint8 else 1e-3)
    with pytest.raises(ValueError, match="pad"):
        _decimate(np.zeros((5, 5), np.float32), 4, pad="reflect")
