"""Calibration files: lossless round trip, atomic writes with a backup, clear refusals."""

import json

import numpy as np
import pytest

from app.sim import make_rig
from calibration.calfile import (VERSION, Calibration, CalibrationFileError, load_calibration, save_calibration)
from calibration.fileio import backups
from calibration.models import CameraModel


@pytest.fixture
def cal():
    c = make_rig("plane", 0.25).truth.calibration()
    c.reports = {"camera": {"rms_px": 0.1234567890123}}
    c.observations = {"procam_poses": [{"name": "p0", "camera_px": [[1.5, 2.25]]}]}
    return c


def test_round_trip_is_lossless(tmp_path, cal):
    path = save_calibration(cal, tmp_path / "cal.json")
    back = load_calibration(path)
    for a, b in ((cal.camera, back.camera), (cal.projector, back.projector), (cal.depth, back.depth)):
        assert np.array_equal(a.K, b.K) and np.array_equal(a.dist, b.dist) and a.size == b.size
    assert np.array_equal(cal.T_proj_color, back.T_proj_color)
    assert np.array_equal(cal.T_color_depth, back.T_color_depth)
    assert back.reports == cal.reports and back.observations == cal.observations
    d = json.loads(path.read_text())
    assert d["format"] == "omnisurface-calibration" and d["version"] == VERSION and d["created"]


def test_saving_again_keeps_the_previous_file_as_backup(tmp_path, cal):
    path = tmp_path / "cal.json"
    save_calibration(cal, path)
    first = path.read_text()
    cal.reports = {"second": True}
    save_calibration(cal, path)
    (bak,) = backups(path)                                   # NAME.YYYYMMDD-HHMMSS.bak
    assert bak.read_text() == first
    assert load_calibration(path).reports == {"second": True}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json", bak.name]  # no temporary left


def _write(tmp_path, d):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    return p


@pytest.mark.parametrize("mutate, field, why", [
    (lambda d: d["camera"].update(K=[[1, 0], [0, 1]]), "camera.K", "shape"),
    (lambda d: d["projector"]["K"][0].__setitem__(0, -5.0), "projector.K", "positive"),
    (lambda d: d["camera"]["dist"].__setitem__(0, float("nan")), "camera.dist", "NaN"),
    (lambda d: d["T_proj_color"][0].__setitem__(0, 2.0), "T_proj_color", "orthonormal"),
    (lambda d: d["camera"].update(size=[640]), "camera.size", "width, height"),
    (lambda d: d.update(depth_unit_mm=0), "depth_unit_mm", "positive"),
    (lambda d: d.pop("T_proj_color"), "T_proj_color", "missing"),
])
def test_loader_names_the_offending_field(tmp_path, cal, mutate, field, why):
    d = cal.to_json()
    mutate(d)
    p = _write(tmp_path, d)
    with pytest.raises(CalibrationFileError) as e:
        load_calibration(p)
    msg = str(e.value)
    assert str(p) in msg and f"'{field}'" in msg and why in msg


def test_newer_versions_other_files_and_bad_json_are_refused(tmp_path, cal):
    d = cal.to_json()
    d["version"] = VERSION + 1
    with pytest.raises(CalibrationFileError, match="newer than this app"):
        load_calibration(_write(tmp_path, d))
    with pytest.raises(CalibrationFileError, match="not an Omnisurface calibration"):
        load_calibration(_write(tmp_path, {"format": "something-else"}))
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(CalibrationFileError, match="not valid JSON"):
        load_calibration(tmp_path / "x.json")
    with pytest.raises(CalibrationFileError, match="cannot read"):
        load_calibration(tmp_path / "missing.json")


def test_camera_only_calibration_round_trips(tmp_path):
    cam = CameraModel(np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), np.zeros(5), (640, 480))
    p = save_calibration(Calibration(camera=cam), tmp_path / "cam.json")
    back = load_calibration(p)
    assert not back.has_projector and back.T_proj_color is None
    with pytest.raises(ValueError, match="both a projector model and T_proj_color"):
        Calibration(camera=cam, projector=cam)
