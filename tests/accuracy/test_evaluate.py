"""End-to-end accuracy on the virtual rig (half resolution), and the evaluation's own pieces.

Bounds are the issue's targets, unscaled (RMSE <= 1.0 mm, max <= 2.5 mm): at half
resolution the depth is coarser and the projector's pixels twice as large, so the
full-resolution figures can only be better (docs/accuracy.md has them)."""

import json

import cv2
import numpy as np
import pytest

from app.cli.main import main
from app.accuracy.evaluate import blob_centroids, draw_targets, evaluate, fig7_plot
from app.sim import make_rig, rig_config
from calibration.calfile import save_calibration

SCALE = 0.5


def truth_cal(surface="plane", scale=SCALE):
    return make_rig(surface, scale).truth.calibration()


@pytest.mark.parametrize("surface", ["plane", "wavy", "corner", "floor"])
def test_geometric_accuracy_with_the_exact_calibration(surface):
    cfg = rig_config(SCALE)
    res = evaluate(truth_cal(surface), surface, method="geometric", points=40, seed=0, config=cfg)
    s = res.summary
    assert s["n"] == 40
    assert s["rmse_mm"] <= 1.0
    assert s["max_mm"] <= 2.5
    # the landing points are the rig's truth: independent of the warp's geometry
    err = np.linalg.norm(res.landed_mm - res.targets_mm, axis=1)
    assert np.isclose(np.sqrt(np.mean(err ** 2)), s["rmse_mm"])
    W, H = s["correction_area_mm"]
    assert np.isclose(s["error_pct"], 100 * s["rmse_mm"] / np.hypot(W, H))


def test_perspective_view_is_accurate_for_its_eye():
    # pre-warped for an eye at (150, 100, 600) mm in the plane frame, measured where that
    # eye sees each landing point on the plane
    from app.warp import Perspective

    cfg = rig_config(SCALE)
    s = evaluate(truth_cal("wavy"), "wavy", points=20, seed=2, config=cfg,
                 view=Perspective((150.0, 100.0, 600.0))).summary
    assert s["n"] == 20 and s["rmse_mm"] <= 1.0 and s["max_mm"] <= 2.5
    assert s["view"] == {"perspective_eye_mm": [150.0, 100.0, 600.0]}


def test_a_wrong_calibration_shows_up_in_the_error():
    # the calibration under test, not the truth, drives the warp: a projector focal
    # length 1 % too long must cost millimetres
    cfg = rig_config(0.25)
    cal = truth_cal("plane", 0.25)
    K = cal.projector.K.copy()
    K[0, 0] *= 1.01
    K[1, 1] *= 1.01
    cal.projector = type(cal.projector)(K=K, dist=cal.projector.dist, size=cal.projector.size, name="projector")
    s = evaluate(cal, "plane", points=20, seed=1, config=cfg).summary
    assert s["rmse_mm"] > 1.0


def test_targets_are_seeded_uniform_and_separate():
    a = draw_targets(40, (400.0, 250.0), seed=3)
    b = draw_targets(40, (400.0, 250.0), seed=3)
    assert np.array_equal(a, b)
    assert (a[:, 0] >= 6).all() and (a[:, 0] <= 394).all() and (a[:, 1] >= 6).all() and (a[:, 1] <= 244).all()
    d = np.linalg.norm(a[:, None] - a[None], axis=2) + np.eye(40) * 1e9
    assert d.min() >= 12.0
    with pytest.raises(ValueError, match="cannot place"):
        draw_targets(500, (50.0, 50.0), seed=0, max_tries=2000)


def test_blob_centroids_on_an_identity_map():
    from app.warp import ContentGrid
    from app.accuracy.evaluate import dots_content

    grid = ContentGrid.for_area((100.0, 60.0), 4.0)
    t = np.array([[20.0, 20.0], [70.3, 41.7]])
    img = dots_content(grid, t)
    w, h = grid.size_px
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    ident = np.dstack([uu, vv])
    c = blob_centroids(img, ident, grid, t)
    # the centroid of an anti-aliased disc is its centre
    assert np.max(np.abs(c - grid.plane_to_px(t))) < 0.05


def test_fig7_plot_colours():
    t = np.array([[50.0, 50.0], [300.0, 200.0]])
    l = t + [[3.0, 0.0], [0.0, -3.0]]
    img = fig7_plot(t, l, (400.0, 250.0), px_per_mm=2.0)
    # target (green) drawn at x = 70 + 2 * 50, y = 70 + 2 * (250 - 50)
    b, g, r = img[70 + 400, 70 + 100 - 3].astype(int)       # left part of the green disc (radius 5 px)
    assert g > 120 and r < 80 and b < 80
    b, g, r = img[70 + 400, 70 + 106].astype(int)            # the red landed point (3 mm right)
    assert r > 150 and g < 80


def test_evaluate_command(tmp_path, capsys):
    cal = truth_cal("plane", 0.25)
    path = save_calibration(cal, tmp_path / "cal.json")
    plot = tmp_path / "fig7.png"
    rc = main(["evaluate", "--calib", str(path), "--surface", "plane", "--scale", "0.25", "--points", "15",
               "--method", "paper", "--plot", str(plot), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("rmse_mm", "mean_mm", "max_mm", "error_pct", "n", "method", "surface"):
        assert k in out
    assert out["method"] == "paper" and out["surface"] == "plane" and out["n_requested"] == 15
    # at quarter resolution the paper's method loses some dots (they merge or leave the image)
    assert 0 < out["n"] and out["n"] + out["n_missed"] == 15
    assert cv2.imread(str(plot)) is not None
    # never silently overwritten
    rc = main(["evaluate", "--calib", str(path), "--surface", "plane", "--scale", "0.25", "--plot", str(plot)])
    assert rc == 2 and "overwrite" in capsys.readouterr().err


def test_evaluate_command_errors(tmp_path, capsys):
    assert main(["evaluate", "--calib", str(tmp_path / "missing.json"), "--surface", "plane"]) == 2
    assert "cannot read" in capsys.readouterr().err
    path = save_calibration(truth_cal("plane", 0.25), tmp_path / "cal.json")
    assert main(["evaluate", "--calib", str(path), "--surface", "plane"]) == 2     # made at --scale 0.25
    assert "--scale" in capsys.readouterr().err
    assert main(["evaluate", "--calib", str(path), "--surface", "nosuch", "--scale", "0.25"]) == 2
