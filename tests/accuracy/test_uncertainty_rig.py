"""The prediction against the virtual rig, with the calibration the app's own simulated
flow estimated (tests/conftest.py's plane_calibration_half: plane, half resolution, 8
Gray-code poses, 10 camera views, the ideal rig; shared with test_evaluate.py and
test_procam.py). The rig's truth is read here only, as the referee.

docs/uncertainty.md has the 10-seed figures (``/tmp``-free script there); this file pins
seed 0's, measured by itself (``-s`` prints them): a figure must lie between measured /
1.5 and measured x 1.4, so a prediction twice too large or too small fails.
"""

import copy

import cv2
import numpy as np

from app.accuracy.evaluate import evaluate
from app.accuracy.uncertainty import K95_2D
from app.sim import rig_config
from calibration.covariance import calibration_covariance, projector_param_names


def test_the_covariance_covers_the_calibrations_true_error(plane_calibration_half):
    cal, rig = plane_calibration_half
    cov = calibration_covariance(cal)
    names = projector_param_names(cal.reports["procam"]["projector_model"])
    cfg = rig.config
    Kt, dt = cfg.projector.model().K, cfg.projector.model().dist
    K, d = cal.projector.K, cal.projector.dist
    Tt, T = cfg.T_proj_color, cal.T_proj_color
    err = np.r_[K[0, 0] - Kt[0, 0], K[1, 1] - Kt[1, 1], K[0, 2] - Kt[0, 2], K[1, 2] - Kt[1, 2], d[:2] - dt[:2],
                cv2.Rodrigues(T[:3, :3])[0].ravel() - cv2.Rodrigues(Tt[:3, :3])[0].ravel(), T[:3, 3] - Tt[:3, 3]]
    m2 = float(err @ np.linalg.solve(cov.block(names), err))
    print(f"Mahalanobis^2 of the true error: {m2:.2f} (12 parameters; measured 10.3)")
    # chi-square(12): 99 % of draws within 3.1-28.3; measured 10.3; a covariance 2x off in sigma gives 41 or 2.6
    assert 3.1 < m2 < 28.3
    assert "T_color_depth.tz" in cov.names      # the depth-to-colour estimate shares the boards' error


def test_evaluate_reports_a_calibrated_prediction(plane_calibration_half):
    cal, _ = plane_calibration_half
    res = evaluate(copy.deepcopy(cal), "plane", points=40, seed=0, config=rig_config(0.5, realism="ideal"))
    s = res.summary
    assert s["n"] == 40 and len(s["targets"]) == 40
    err = np.linalg.norm(res.landed_mm - res.targets_mm, axis=1)
    t = s["targets"]
    assert np.allclose([x["error_mm"] for x in t], err, atol=1e-3)
    assert np.allclose([x["target_mm"] for x in t], res.targets_mm, atol=1e-3)
    sig = np.array([x["predicted_sigma_mm"] for x in t])
    ratio = s["predicted_rmse_mm"] / s["rmse_mm"]
    within = float(np.mean(err <= K95_2D * sig))
    print(f"plane, seed 0: measured RMSE {s['rmse_mm']:.4f} mm, predicted {s['predicted_rmse_mm']:.4f} mm "
          f"(ratio {ratio:.3f}; measured 1.50), {100 * within:.0f} % within the 95 % bound")
    assert s["within_95_fraction"] == within
    # measured: all 40 within (the issue asks 90-98 % over 10 seeds: docs/uncertainty.md); ratio 1.50
    assert within >= 0.9
    assert 1.50 / 1.5 <= ratio <= 1.50 * 1.4
    # the calibration's share dominates here; the depth noise after refinement is a few hundredths
    assert sig.min() > 0.1 and sig.max() < 0.5
