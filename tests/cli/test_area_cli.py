"""``omnisurface area``: the projection-area step headless on the virtual rig, against
the same step run in-process and against the rig's true geometry; its refusals."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli.main import main as omni_main
from app.sim import make_rig as make_virtual_rig
from app.surface.area import detect_projection_area
from app.warp.geometry import invert_T, transform
from calibration.calfile import Calibration, load_calibration, save_calibration
from calibration.fileio import backups

REPO = Path(__file__).resolve().parents[2]
SCALE = 0.25


# the ideal rig (no device errors): the step's plumbing and geometry against exact truth; how
# the area fares on a realistic device is the area step's own test (tests/surface/test_area.py)
IDEAL = ["--realism", "ideal"]


def make_rig(surface="plane", scale=SCALE):
    """The rig the command opens with ``IDEAL`` (device 0, seed 0), for the referee."""
    return make_virtual_rig(surface, scale, 0, realism="ideal", device_seed=0)


def omni(*args):
    return subprocess.run([sys.executable, "-m", "app.cli.main", *args], cwd=REPO, capture_output=True, text=True)


def true_calibration_file(path: Path, **changes) -> Path:
    """The rig's exact camera + projector calibration (no area), with an extra top-level field."""
    cal = make_rig().truth.calibration()
    for k, v in changes.items():
        setattr(cal, k, v)
    save_calibration(cal, path)
    d = json.loads(path.read_text())
    d["operator_note"] = {"bench": 3, "text": "kept by every tool"}
    path.write_text(json.dumps(d))
    return path


@pytest.fixture(scope="module")
def area_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("area")
    cal_in = true_calibration_file(d / "in.json")
    r = omni("area", "--calib", str(cal_in), "--rig", "sim", "--surface", "plane", "--sim-scale", str(SCALE),
             "--out", str(d / "out.json"), "--json", *IDEAL)
    return d, cal_in, r


def test_area_command_agrees_with_the_in_process_step_and_keeps_the_file(area_run):
    d, cal_in, r = area_run
    assert r.returncode == 0, r.stderr
    assert "projecting white and black" in r.stderr          # progress on stderr, one JSON object on stdout
    res = json.loads(r.stdout)
    out = load_calibration(d / "out.json")
    got = out.projection_area
    # the same step in this process, on a rig built the same way
    rig = make_rig()
    ref = detect_projection_area(rig.camera, rig.projector, rig.truth.calibration())
    assert np.abs(np.subtract(got["size_mm"], ref.size_mm)).max() <= 0.5        # measured: 0 (1 mm raster)
    T = np.asarray(got["T_color_plane"])
    assert np.linalg.norm(T[:3, 3] - ref.T_color_plane[:3, 3]) < 0.5
    assert res["size_mm"] == got["size_mm"] and res["out"] == str(d / "out.json")
    assert res["plane_fit_rms_mm"] == pytest.approx(got["report"]["plane_fit"]["rms_mm"])
    # the rest of the input file is kept: models, reports, and the field this app does not know
    back = json.loads((d / "out.json").read_text())
    assert back["operator_note"] == {"bench": 3, "text": "kept by every tool"}
    src = load_calibration(cal_in)
    assert np.array_equal(out.projector.K, src.projector.K) and np.array_equal(out.T_proj_color, src.T_proj_color)
    assert src.projection_area is None                                          # the input is untouched


def test_area_command_fits_the_true_footprint_and_plane(area_run):
    d, _, r = area_run
    assert r.returncode == 0, r.stderr
    area = load_calibration(d / "out.json").projection_area
    rig = make_rig()
    cfg = rig.config
    T_world_plane = cfg.T_world_color @ np.asarray(area["T_color_plane"])
    # the plane surface is the world's z = 0: the plane frame's normal is the world's z
    assert np.degrees(np.arccos(min(1.0, T_world_plane[2, 2]))) < 0.03            # measured 0.006 deg
    assert abs(T_world_plane[2, 3]) < 0.3                                            # origin on it (measured 0.04 mm)
    W, H = area["size_mm"]
    assert abs(W / H - 1.6) < 0.01
    pw, ph = cfg.projector.size

    def inside(s):
        """Whether the correction area, scaled by s about its centre, lies in the true lit footprint."""
        c = np.array([W / 2, H / 2])
        corners = c + s * (np.array([[0, 0], [W, 0], [W, H], [0, H]]) - c)
        Pw = transform(T_world_plane, np.c_[corners, np.zeros(4)])
        Pw[:, 2] = 0.0                                                               # onto the true surface
        u, v, front = cfg.projector.project(transform(invert_T(cfg.T_world_proj), Pw))
        return bool(front.all() and (u > -0.5).all() and (u < pw - 0.5).all() and (v > -0.5).all()
                    and (v < ph - 0.5).all())

    lo, hi = 0.5, 2.0
    for _ in range(30):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if inside(mid) else (lo, mid)
    # inside the true footprint, and nearly the largest rectangle that is: measured 1.046 at
    # this scale (the area is limited by its height: 4 mm to spare above and below, the 2 mm
    # margin and depth pixels 5 mm apart); an area 10 % smaller gives 1.16, half as wide 2
    assert 1.0 < lo < 1.07, lo


def test_area_summary_on_stdout(tmp_path, capsys):
    cal_in = true_calibration_file(tmp_path / "in.json")
    rc = omni_main(["area", "--calib", str(cal_in), "--surface", "plane", "--sim-scale", str(SCALE),
                    "--out", str(tmp_path / "out.json"), *IDEAL])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    lines = cap.out.splitlines()
    size = load_calibration(tmp_path / "out.json").projection_area["size_mm"]
    assert lines[0] == f"correction area {size[0]:.0f} x {size[1]:.0f} mm"
    assert lines[1].startswith("  plane fit RMS ") and " mm over " in lines[1]
    # the virtual rig's plane drops no depth under the projector: every depth pixel in the footprint is valid
    assert lines[2] == "  valid depth 100.0 % of the footprint"
    assert lines[3].endswith("(ok)") and lines[-1] == f"wrote {tmp_path / 'out.json'}"


def run_main(capsys, *args):
    rc = omni_main(list(args))
    cap = capsys.readouterr()
    return rc, cap.err


def test_refusals_each_in_one_line(tmp_path, capsys):
    good = true_calibration_file(tmp_path / "in.json")
    out = tmp_path / "out.json"
    base = ["area", "--surface", "plane", "--sim-scale", str(SCALE), "--out", str(out), *IDEAL]
    # no projector calibration: a camera-only file
    cam_only = tmp_path / "camera.json"
    save_calibration(Calibration(camera=load_calibration(good).camera), cam_only)
    rc, err = run_main(capsys, *base, "--calib", str(cam_only))
    assert rc == 2 and "has no projector calibration" in err and len(err.strip().splitlines()) == 1
    # no camera: not a calibration this app can use
    no_cam = tmp_path / "nocam.json"
    d = json.loads(good.read_text())
    del d["camera"]
    no_cam.write_text(json.dumps(d))
    rc, err = run_main(capsys, *base, "--calib", str(no_cam))
    assert rc == 2 and err.startswith("omnisurface: error: ") and "field 'camera': missing" in err
    # another device's calibration, named with the rig's
    other = true_calibration_file(tmp_path / "other.json",
                                  device={"kind": "realsense", "name": "Intel RealSense D435", "serial": "728612070259"})
    rc, err = run_main(capsys, *base, "--calib", str(other))
    assert rc == 2 and "Intel RealSense D435, serial 728612070259" in err and "serial virtual" in err
    # another resolution: both sizes named
    rc, err = run_main(capsys, "area", "--calib", str(good), "--surface", "plane", "--sim-scale", "0.5",
                       "--out", str(out), *IDEAL)
    assert rc == 2 and "320x180" in err and "640x360" in err
    # a recording cannot project; a real camera's screen is the GUI's
    rc, err = run_main(capsys, *base, "--calib", str(good), "--rig", "bag:rec.db3")
    assert rc == 2 and "cannot project" in err
    rc, err = run_main(capsys, *base, "--calib", str(good), "--rig", "realsense", "--projector-screen", "1")
    assert rc == 2 and "GUI's Projection area step" in err and "--projector-screen 1" in err
    assert not out.exists()                                  # nothing refused wrote anything


def test_an_existing_out_is_kept_unless_overwrite(tmp_path, capsys):
    good = true_calibration_file(tmp_path / "in.json")
    out = tmp_path / "out.json"
    out.write_text("precious\n")
    args = ["area", "--calib", str(good), "--surface", "plane", "--sim-scale", str(SCALE), "--out", str(out), *IDEAL]
    rc, err = run_main(capsys, *args)
    assert rc == 2 and "would overwrite" in err and "--overwrite" in err
    assert out.read_text() == "precious\n"
    rc, err = run_main(capsys, *args, "--overwrite")
    assert rc == 0, err
    assert load_calibration(out).projection_area["size_mm"][0] > 300
    assert [p.read_text() for p in backups(out)] == ["precious\n"]           # the old file is kept, dated
