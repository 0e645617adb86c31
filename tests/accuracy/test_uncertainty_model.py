"""The landing-error prediction (app/accuracy/uncertainty.py) on a synthetic rig whose
answer is worked out here by hand: a projector at the colour camera's origin looking
along +z at a plane 500 mm away, tilted by ALPHA about the y axis, no lens distortion.

* a projector principal point uncertain by sigma px: the ray of the target's pixel turns
  by sigma / fx, its foot moves Z sigma / fx across the ray, and on a surface inclined by
  ALPHA to that, Z sigma / (fx cos ALPHA) along the plane's x axis (the incidence angle);
* the projector moved sideways by sigma mm: the landing moves sigma / cos ALPHA;
* the depth off by dz along the depth ray (depth camera at the same place, plane facing
  it): the projector's ray to a point x off its axis meets the moved plane dz x / Z
  further out (Intel's Z^2 law for dz, times the refinement's gain); on the axis of a
  tilted plane the landing slides along the ray, dz sin ALPHA along the plane.

No virtual rig: these run in milliseconds.
"""

import json
import math
import urllib.request

import numpy as np
import pytest

from app.accuracy.evaluate import _prediction_summary, summary_lines
from app.accuracy.uncertainty import (K95_2D, UncertaintyPredictor, refine_noise_gain, uncertainty_map)
from app.live.safety import D435_BASELINE_MM, D435_SUBPIXEL
from app.surface.area import ProjectionArea
from calibration.calfile import Calibration
from calibration.covariance import ProcamCovariance, projector_param_names
from calibration.models import CameraModel

Z = 500.0
FX = 1000.0
PRJ = CameraModel(np.array([[FX, 0, 480.0], [0, FX, 270.0], [0, 0, 1]]), np.zeros(5), (960, 540), name="projector")
DEPTH = CameraModel(np.array([[420.0, 0, 212.0], [0, 420.0, 120.0], [0, 0, 1]]), np.zeros(5), (424, 240),
                    name="depth")


def calibration():
    return Calibration(camera=PRJ, projector=PRJ, T_proj_color=np.eye(4), depth=DEPTH, T_color_depth=np.eye(4))


def tilted_area(alpha_deg):
    """The plane through (0, 0, Z) (colour frame) whose normal is tilted by alpha about y,
    its z axis towards the devices, its origin on the projector's optical axis."""
    a = math.radians(alpha_deg)
    z_axis = -np.array([math.sin(a), 0.0, math.cos(a)])
    x_axis = np.array([math.cos(a), 0.0, -math.sin(a)])
    y_axis = np.cross(z_axis, x_axis)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x_axis, y_axis, z_axis])
    T[:3, 3] = [0.0, 0.0, Z]
    return ProjectionArea(T_color_plane=T, size_mm=(200.0, 120.0), footprint_px=np.zeros((4, 2)))


def one_parameter_cov(name, sigma):
    names = projector_param_names("radial2")
    cov = np.zeros((len(names), len(names)))
    cov[names.index(name), names.index(name)] = sigma ** 2
    return ProcamCovariance(names, cov, 0.02, 0.08, 10, 8, camera_fixed=True)


@pytest.mark.parametrize("alpha", [0.0, 40.0])
def test_a_principal_point_uncertainty_lands_as_the_ray_geometry_says(alpha):
    sigma_px = 0.8
    pred = UncertaintyPredictor(calibration(), tilted_area(alpha), cov=one_parameter_cov("projector.cx", sigma_px))
    p = pred.predict(np.array([[0.0, 0.0]]))
    expect = Z * sigma_px / (FX * math.cos(math.radians(alpha)))       # along the plane's x axis
    c = p.cov_calibration_mm2[0]
    assert math.sqrt(c[0, 0]) == pytest.approx(expect, rel=0.005)
    assert abs(c[1, 1]) < 1e-6 * expect ** 2
    assert p.incidence_deg[0] == pytest.approx(alpha, abs=0.01)
    # a depth error moves the point along the depth ray, here the projector's ray itself: the
    # landing slides along the ray, and what shows in the plane is its part along the plane
    sigma_z = refine_noise_gain(DEPTH.size) * (Z * Z * D435_SUBPIXEL / (DEPTH.K[0, 0] * D435_BASELINE_MM))
    assert math.sqrt(p.cov_depth_mm2[0, 0, 0]) == pytest.approx(sigma_z * math.sin(math.radians(alpha)), abs=1e-6)
    # sigma per axis of the 2-D error: sqrt(trace / 2)
    assert p.sigma_mm[0] == pytest.approx(expect / math.sqrt(2), rel=0.005)


def test_a_projector_moved_sideways_moves_the_landing_by_as_much():
    pred = UncertaintyPredictor(calibration(), tilted_area(40.0), cov=one_parameter_cov("T_proj_color.tx", 0.3))
    c = pred.predict(np.array([[0.0, 0.0]])).cov_calibration_mm2[0]
    assert math.sqrt(c[0, 0]) == pytest.approx(0.3 / math.cos(math.radians(40.0)), rel=0.005)
    # and along the ray it moves nothing sideways
    pred = UncertaintyPredictor(calibration(), tilted_area(0.0), cov=one_parameter_cov("T_proj_color.tz", 0.3))
    assert np.abs(pred.predict(np.array([[0.0, 0.0]])).cov_calibration_mm2).max() < 1e-9


def test_the_depth_noise_moves_an_off_axis_landing_by_its_slope():
    pred = UncertaintyPredictor(calibration(), tilted_area(0.0), cov=one_parameter_cov("projector.cx", 0.0))
    x = 100.0
    # (the plane frame's x axis is the colour frame's x here; its y axis points to -y)
    p = pred.predict(np.array([[x, 0.0]]))
    gain = refine_noise_gain(DEPTH.size)
    sigma_z = gain * (Z * Z * D435_SUBPIXEL / (DEPTH.K[0, 0] * D435_BASELINE_MM))
    c = p.cov_depth_mm2[0]
    assert math.sqrt(c[0, 0]) == pytest.approx(sigma_z * x / Z, rel=0.005)
    assert abs(c[1, 1]) < 1e-9
    # the projector's own light raises the noise: 2.5 x (the safety masking's factor)
    bright = UncertaintyPredictor(calibration(), tilted_area(0.0), cov=one_parameter_cov("projector.cx", 0.0),
                                  bright_factor=2.5)
    assert math.sqrt(bright.predict(np.array([[x, 0.0]])).cov_depth_mm2[0, 0, 0]) == pytest.approx(
        2.5 * sigma_z * x / Z, rel=0.005)


def test_the_refinement_gain_is_the_temporal_mean_over_its_frames():
    # the refiner's temporal filter is a running mean over up to 8 frames: its output noise
    # falls as 1 / sqrt(frames) (the spatial smoothing after it is linear); measured ratio 2.8
    g1, g8 = refine_noise_gain((424, 240), 1), refine_noise_gain((424, 240), 8)
    print(f"refinement gain: 1 frame {g1:.4f}, 8 frames {g8:.4f}")
    assert g1 / g8 == pytest.approx(math.sqrt(8), rel=0.15)
    # and the spatial part (4 x 4 decimation, then smoothing) is below a block mean's 1/4
    assert g1 < 0.25


def test_the_map_covers_the_correction_area_top_row_first():
    area = tilted_area(30.0)
    m = uncertainty_map(calibration(), area, None, spacing_mm=20.0,
                        predictor=UncertaintyPredictor(calibration(), area,
                                                       cov=one_parameter_cov("projector.cx", 0.5)))
    assert m.sigma_mm.shape == (6, 10)
    assert m.x_mm[0] == pytest.approx(10.0) and m.y_mm[0] == pytest.approx(110.0) and m.y_mm[-1] == pytest.approx(10.0)
    # the point of the 30-degree plane nearest the projector (the foot of its perpendicular) is
    # at x = Z sin 30 = 250 mm, past the area's +x side: towards it the rays are shorter and
    # less oblique, so the error falls along x (and hardly changes along y, the tilt's axis)
    assert np.all(np.diff(m.sigma_mm, axis=1) < 0)
    assert np.ptp(m.sigma_mm, axis=0).max() < 0.1 * np.ptp(m.sigma_mm, axis=1).min()
    j = m.to_json()
    assert len(j["sigma_mm"]) == 6 and len(j["sigma_mm"][0]) == 10
    assert j["bound_95_factor"] == pytest.approx(2.448, abs=1e-3)
    assert j["predicted_rmse_mm"] == pytest.approx(math.sqrt(np.mean(2 * m.sigma_mm ** 2)), rel=1e-3)


def test_the_evaluation_summary_per_target_and_in_words():
    targets = np.array([[10.0, 10.0], [50.0, 20.0], [80.0, 60.0]])
    landed = targets + [[0.3, 0.0], [0.0, -0.4], [np.nan, np.nan]]

    class P:
        sigma_mm = np.array([0.2, 0.1, 0.2])
        cov_mm2 = np.array([np.eye(2) * 0.04, np.eye(2) * 0.01, np.eye(2) * 0.04])

        def predicted_rmse_mm(self):
            return float(np.sqrt(np.mean(np.trace(self.cov_mm2, axis1=1, axis2=2))))

    class Pred:
        notes = ["a note"]

    out = _prediction_summary(targets, landed, (Pred(), P()))
    # 0.3 <= 2.45 x 0.2 (inside), 0.4 > 2.45 x 0.1 (outside); the lost dot is left out
    assert out["within_95_fraction"] == 0.5
    assert out["predicted_rmse_mm"] == pytest.approx(math.sqrt((0.08 + 0.02 + 0.08) / 3), abs=1e-4)
    assert out["targets"][0] == {"target_mm": [10.0, 10.0], "landed_mm": [10.3, 10.0], "error_mm": 0.3,
                                 "predicted_sigma_mm": 0.2}
    assert out["targets"][2]["landed_mm"] is None and out["targets"][2]["error_mm"] is None
    s = {"surface": "plane", "method": "geometric", "view": "orthographic", "n": 2, "n_requested": 3,
         "rmse_mm": 0.35, "mean_mm": 0.35, "median_mm": 0.35, "max_mm": 0.4, "error_pct": 0.1,
         "correction_area_mm": [100.0, 80.0], **out}
    text = "\n".join(summary_lines(s))
    assert "predicted_rmse_mm" in text and "50 % of the dots within their predicted 95 % bound" in text
    assert K95_2D == pytest.approx(2.448, abs=1e-3)


def test_get_uncertainty_serves_the_map(tmp_path):
    from app.api.service import ApiService, ProjectionTarget
    from app.warp import ContentGrid

    area = tilted_area(20.0)
    cal = calibration()
    cal.extra["covariance"] = one_parameter_cov("projector.cx", 0.5).to_json()   # the file's optional field

    class Warper:
        # the live warp's surface samples: the plane itself
        gx, gy = np.meshgrid(np.linspace(-20, 220, 25), np.linspace(-20, 140, 17))
        coarse_plane = np.dstack([gx, gy, np.zeros_like(gx)])

    class Pipe:
        def __init__(self):
            self.cal, self.area, self.warper = cal, area, Warper()
            self.grid = ContentGrid.for_area(area.size_mm, 2.0)
            self.frames = 0

        def stats(self):
            return {"fps": 30.0, "frames": 0, "connected": True}

        def set_content(self, content):
            pass

    from app.accuracy.uncertainty import LiveUncertainty

    target = ProjectionTarget(Pipe(), None, device={"kind": "fake"})
    svc = ApiService(target)
    url = svc.start("127.0.0.1", 0)
    try:
        # not offered until whoever builds the service says how (serve and the GUI do)
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(f"{url}/api/v1/uncertainty", timeout=10)
        assert e.value.code == 409
        target.uncertainty_map = LiveUncertainty()
        with urllib.request.urlopen(f"{url}/api/v1/uncertainty?spacing_mm=20", timeout=10) as r:
            got = json.loads(r.read())
        expect = uncertainty_map(cal, area, None, spacing_mm=20.0)
        assert got["size_mm"] == [200.0, 120.0] and len(got["sigma_mm"]) == 6
        assert np.allclose(np.array(got["sigma_mm"], float), expect.sigma_mm, atol=1e-3)
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(f"{url}/api/v1/uncertainty?spacing_mm=1", timeout=10)
        assert e.value.code == 400 and "spacing_mm" in e.value.read().decode()
    finally:
        svc.stop()
