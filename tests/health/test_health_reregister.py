"""The quick re-registration on the virtual rig (reduced: scale 0.25, one colour sub-sample
per pixel) restores where the content lands after a knock; its file is saved as a new
version, atomically, keeping what this app does not know. The rig's truth is the referee."""

import json

import numpy as np
import pytest

from app.bench.bump import landing_xy, knock
from app.health.reregister import ReregistrationError, quick_reregister, run_quick_reregister, save_reregistration
from app.sim import make_rig
from app.surface.area import detect_projection_area
from app.surface.refine import DepthRefiner
from app.warp import ContentGrid, make_warper, pick_step
from calibration.calfile import load_calibration, save_calibration
from calibration.fileio import backups


def _landing_error_mm(rig, cal, area) -> float:
    """Mean plane-frame (x, y) distance between where the warp with ``cal`` expects each
    content projector pixel to land (its intersection with the refined surface) and where it
    lands on the true surface (the referee)."""
    grid = ContentGrid.for_area(area.size_mm, 5.0)
    w = make_warper(cal, area, grid, step=pick_step(cal.projector.size, 24))
    ref = DepthRefiner()
    for _ in range(6):
        s = ref.refine(cal.depth_mm(rig.camera.read()))
    w.update(s)
    U, V = np.meshgrid(w.us, w.vs)
    pw, ph = rig.projector.size
    sel = (w.coarse[..., 0] > -1e5) & (U >= 0) & (U <= pw - 1) & (V >= 0) & (V <= ph - 1)
    predicted = w.coarse_plane[sel][:, :2]
    true = landing_xy(rig, area, np.stack([U[sel], V[sel]], axis=1))
    return float(np.nanmean(np.linalg.norm(predicted - true, axis=1)))


def test_health_quick_reregistration_restores_the_landing():
    rig = make_rig("wavy", scale=0.25, seed=5, realism="realistic", supersample=1)
    cal = rig.truth.calibration()
    area = detect_projection_area(rig.camera, rig.projector, cal)
    cal.set_projection_area(area)
    before = _landing_error_mm(rig, cal, area)
    assert before < 0.75                                        # measured 0.58 mm: the realistic D435's depth
    rig.bump_projector(knock(0.2, 0.0))
    after_bump = _landing_error_mm(rig, cal, area)
    assert 1.5 < after_bump < 2.3                               # measured 1.89 (500 mm x tan 0.2 deg = 1.75)
    steps = []
    new, rep = run_quick_reregister(rig.camera, rig.projector, cal, on_progress=steps.append)
    assert steps and steps[-1].done == steps[-1].total
    after_quick = _landing_error_mm(rig, new, area)
    assert after_quick < before + 0.15                          # measured 0.61 mm: back to the depth's floor
    assert rep["points"] > 1000 and rep["rms_px"] < 1.0        # measured 1893 points, 0.63 px
    # the intrinsics and everything else are kept; the report rides along
    assert np.array_equal(new.projector.K, cal.projector.K) and np.array_equal(new.camera.K, cal.camera.K)
    assert new.projection_area == cal.projection_area
    assert "quick_reregistration" in new.reports and "quick_reregistration" not in cal.reports


def test_health_quick_reregistration_refuses_without_projector_light():
    """A projector that shows nothing (unplugged, or off the camera's view) gives one clear
    error, not a pose fitted to noise."""
    rig = make_rig("plane", scale=0.25, seed=2, supersample=1)
    cal = rig.truth.calibration()

    class Dark:
        size = rig.projector.size

        def show(self, image):
            rig.projector.show(np.zeros_like(image))

    with pytest.raises((ReregistrationError, RuntimeError)) as ei:
        for _ in quick_reregister(rig.camera, Dark(), cal):
            pass
    assert "projector" in str(ei.value)


def test_health_save_reregistration_keeps_unknown_fields_and_a_backup(tmp_path):
    rig = make_rig("plane", scale=0.25, seed=0, supersample=1)
    cal = rig.truth.calibration()
    path = tmp_path / "cal.json"
    save_calibration(cal, path)
    d = json.loads(path.read_text())
    d["vendor_note"] = {"kept": True}                          # a field this app does not know
    path.write_text(json.dumps(d))
    loaded = load_calibration(path)
    T = loaded.T_proj_color.copy()
    T[0, 3] += 1.5
    import dataclasses
    new = dataclasses.replace(loaded, T_proj_color=T, reports={**loaded.reports, "quick_reregistration": {"x": 1}})
    save_reregistration(new, path)
    back = json.loads(path.read_text())
    assert back["vendor_note"] == {"kept": True}
    assert np.allclose(np.array(back["T_proj_color"]), T)
    assert back["reports"]["quick_reregistration"] == {"x": 1}
    assert len(backups(path)) == 1                              # the previous version kept
    assert np.allclose(load_calibration(backups(path)[0]).T_proj_color, loaded.T_proj_color)
