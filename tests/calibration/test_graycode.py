"""Gray code patterns and decoding against OpenCV and real captures."""

import time

import cv2
import numpy as np
import pytest

from calibration.detect import detect_board
from calibration.boards import BoardSpec
from calibration.graycode import GrayCodeLayout, corners_to_projector, decode, patterns


@pytest.mark.parametrize("size", [(10, 6), (1024, 768), (1920, 1080), (800, 600)])
def test_patterns_are_opencvs_in_opencvs_order(size):
    ours = patterns(size)
    ok, ref = cv2.structured_light.GrayCodePattern.create(*size).generate()
    assert ok and len(ours) == len(ref) + 2
    for i, (a, b) in enumerate(zip(ours, ref)):
        assert np.array_equal(a, b), f"pattern {i} differs"
    assert ours[-2].min() == 255 and ours[-1].max() == 0  # white, then black


def test_patterns_match_the_real_capture_tools_files(shared_data):
    folder = shared_data / "procam-graycode-kamino410-subset" / "graycode_pattern"
    files = sorted(folder.glob("pattern_*.png"))
    ours = patterns((1024, 768))
    assert len(files) == len(ours) == 42
    for f, p in zip(files, ours):
        assert np.array_equal(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), p), f.name


def _synthetic_capture(layout, H_cam_from_proj, cam_size, blur=0.8, noise=2.0, seed=0):
    """Camera images of the patterns through a known homography (projector -> camera),
    with blur, ambient light and noise: an independent model of a capture."""
    rng = np.random.default_rng(seed)
    out = []
    for p in patterns(layout.size, layout.step):
        img = cv2.warpPerspective(p.astype(np.float32), H_cam_from_proj, cam_size, flags=cv2.INTER_AREA,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        img = cv2.GaussianBlur(img, (0, 0), blur) * 0.7 + 20 + rng.normal(0, noise, img.shape)
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


@pytest.mark.parametrize("step", [1, 2])
def test_decode_recovers_a_known_mapping(step):
    layout = GrayCodeLayout((400, 300), step)
    # camera sees the projector image magnified about 1.5x, rotated and in perspective
    H = np.array([[1.45, 0.12, 40.0], [-0.08, 1.5, 30.0], [0.0002, 0.0001, 1.0]])
    imgs = _synthetic_capture(layout, H, (700, 560))
    dec = decode(imgs, layout)
    ys, xs = np.nonzero(dec.valid)
    assert dec.valid.sum() > 0.8 * dec.lit.sum()
    Hinv = np.linalg.inv(H)
    q = np.stack([xs, ys, np.ones_like(xs)], 1).astype(float) @ Hinv.T
    true = q[:, :2] / q[:, 2:]
    err = np.abs(np.stack([dec.proj_x[ys, xs], dec.proj_y[ys, xs]], 1) - true)
    # a decoded value is the centre of the stripe the pixel sees: within half a stripe (+ blur)
    assert np.percentile(err, 99) < 0.5 * step + 0.6
    assert np.median(err) < 0.3 * step + 0.1


def test_local_homographies_give_subpixel_projector_corners():
    layout = GrayCodeLayout((400, 300))
    H = np.array([[1.45, 0.12, 40.0], [-0.08, 1.5, 30.0], [0.0002, 0.0001, 1.0]])
    dec = decode(_synthetic_capture(layout, H, (700, 560)), layout)
    rng = np.random.default_rng(3)
    corners = np.c_[rng.uniform(150, 550, 30), rng.uniform(120, 420, 30)]
    cp = corners_to_projector(dec, corners, half_window=20)
    assert cp.kept.all()
    q = np.c_[corners, np.ones(30)] @ np.linalg.inv(H).T
    err = np.linalg.norm(cp.proj_px - q[:, :2] / q[:, 2:], axis=1)
    assert err.max() < 0.1, f"corner errors up to {err.max():.3f} projector px"
    # a corner in an unlit area is dropped, with the reason
    cp2 = corners_to_projector(dec, np.array([[5.0, 5.0]]), half_window=4)
    assert not cp2.kept[0] and "decoded pixels" in cp2.reasons[0]


def test_decode_refuses_a_wrong_sequence():
    layout = GrayCodeLayout((1024, 768))
    with pytest.raises(ValueError, match="expected 42 images"):
        decode([np.zeros((4, 4), np.uint8)] * 40, layout)
    with pytest.raises(ValueError, match="image 3 is"):
        decode([np.zeros((4, 4), np.uint8)] * 3 + [np.zeros((5, 4), np.uint8)] * 39, layout)


@pytest.mark.parametrize("pose", ["capture_0", "capture_1"])
def test_real_capture_decodes_densely_and_every_corner_gets_projector_coordinates(shared_data, pose):
    folder = shared_data / "procam-graycode-kamino410-subset" / pose
    imgs = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in sorted(folder.glob("graycode_*.png"))]
    assert len(imgs) == 42
    t0 = time.perf_counter()
    dec = decode(imgs, GrayCodeLayout((1024, 768)))
    elapsed = time.perf_counter() - t0
    print(f"{pose}: decode {elapsed:.2f} s, {dec.report}")
    assert dec.report["valid_fraction"] > 0.4 and dec.report["valid_of_lit"] > 0.6
    det = detect_board(imgs[-2], BoardSpec.parse("chess:9x7:75"))
    assert det is not None and len(det.image_px) == 63
    cp = corners_to_projector(dec, det.image_px, half_window=24)
    assert cp.kept.all(), [r for r in cp.reasons if r]
    # decoded values are stripe centres (uniform quantization: 0.29 px rms per axis)
    assert np.median(cp.residual_px) < 0.5
    # the corners land inside the 1024 x 768 projector image, in grid order
    assert np.all((cp.proj_px > 0) & (cp.proj_px < [1024, 768]))
    grid = cp.proj_px.reshape(7, 9, 2)
    steps = np.linalg.norm(np.diff(grid, axis=1), axis=2)
    assert steps.min() > 0.5 * np.median(steps)
