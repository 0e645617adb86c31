"""Every bad command line is refused in one line (``omnisurface: error: ...``, rc 2), at
once, never with a traceback or a hang; a result that cannot be written is saved elsewhere.

Each case runs in-process through :func:`app.cli.main.main`; none simulates anything."""

import time

import numpy as np
import pytest

from app.cli.common import save_with_fallback
from app.cli.main import main
from calibration.calfile import Calibration, device_record, save_calibration
from calibration.models import CameraModel


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("refusals")
    np.save(d / "struct.npy", np.zeros((8, 8), dtype=[("a", "f4"), ("b", "f4")]))
    np.save(d / "complex.npy", np.zeros((8, 8), np.complex64) + 1j)
    np.save(d / "tall.npy", np.full((8, 8), 1e12))
    np.save(d / "flat.npy", np.zeros((8, 8), np.float32))
    # heights of +-50 mm changing at every 0.05 mm sample: slopes near 2800, a march of ~4000 steps per pixel
    np.save(d / "rough.npy", np.random.default_rng(0).uniform(-50, 50, (64, 64)))
    K = np.array([[600.0, 0, 320], [0, 600, 180], [0, 0, 1]])
    save_calibration(Calibration.for_camera(CameraModel(K, np.zeros(5), (640, 360), name="color"),
                                            board="chess:9x6:18", report={"rms_px": 0.1},
                                            device=device_record("images", "c"), app_version="0"),
                     d / "camera-only.json")
    (d / "a-file").write_text("not a folder\n")
    (d / "captures" / "pose0").mkdir(parents=True)
    (d / "images").mkdir()
    return d


PROCAM = ["calibrate", "procam", "--captures", "{d}/captures", "--board", "chess:9x6:18"]
CASES = [
    # board specs
    (["sim", "render", "--board", "charuco:5x7:40:20:DICT_FOO", "--out", "{d}/r"],
     "unknown ArUco dictionary DICT_FOO"),
    (["sim", "render", "--board", "chess:99999x99999:10", "--out", "{d}/r"], "2 to 100 inner corners per side"),
    (["calibrate", "camera", "--images", "{d}/images", "--board", "charuco:60x60:40:20:DICT_4X4_50",
      "--out", "{d}/c.json"], "needs 1800 markers, DICT_4X4_50 has 50"),
    (["calibrate", "camera", "--images", "{d}/images", "--board", "chess:9x6:1.2.3", "--out", "{d}/c.json"],
     "'1.2.3' is not a number of mm"),
    # projector size and Gray code step
    ([*PROCAM, "--projector", "0x0", "--out", "{d}/p.json"], "argument --projector: each side must be 16 to 16384"),
    ([*PROCAM, "--projector", "100000x100000", "--out", "{d}/p.json"], "got 100000x100000"),
    ([*PROCAM, "--projector", "1920", "--out", "{d}/p.json"], "expected WIDTHxHEIGHT"),
    ([*PROCAM, "--projector", "1920x1080", "--step", "0", "--out", "{d}/p.json"], "--step: must be at least 1, got 0"),
    ([*PROCAM, "--projector", "1920x1080", "--step", "-2", "--out", "{d}/p.json"], "at least 1, got -2"),
    ([*PROCAM, "--projector", "1920x1080", "--step", "600", "--out", "{d}/p.json"], "at most 540"),
    # --out that cannot take the result, refused before the work
    ([*PROCAM, "--projector", "1920x1080", "--out", "{d}"], "is a folder: give a file name"),
    (["calibrate", "camera", "--images", "{d}/images", "--board", "chess:9x6:18", "--out", "{d}/a-file/c.json"],
     "a-file is not a folder"),
    (["area", "--calib", "{d}/camera-only.json", "--out", "{d}"], "is a folder: give a file name"),
    (["error-budget", "--out", "{d}"], "is a folder: give a file name"),
    (["evaluate", "--truth-calibration", "--plot", "{d}"], "is a folder: give a file name"),
    (["record", "--rig", "sim", "--seconds", "1", "--out", "{d}"], "is a folder: give a file name"),
    (["sim", "render", "--out", "{d}/a-file"], "a-file is a file, not a folder"),
    (["demo", "--out", "{d}/a-file"], "a-file is a file, not a folder"),
    # height maps and their spacing
    (["sim", "render", "--surface", "{d}/struct.npy", "--spacing", "1", "--out", "{d}/r"],
     "dtype [('a', '<f4'), ('b', '<f4')] is not real numbers"),
    (["sim", "render", "--surface", "{d}/complex.npy", "--spacing", "1", "--out", "{d}/r"],
     "dtype complex64 is not real numbers"),
    (["sim", "render", "--surface", "{d}/tall.npy", "--spacing", "1", "--out", "{d}/r"],
     "heights reach 1e+12 mm, at most 10000 mm"),
    (["sim", "render", "--surface", "{d}/rough.npy", "--spacing", "0.05", "--out", "{d}/r"],
     "ray-march steps per pixel, at most 2000"),
    (["sim", "render", "--surface", "{d}/flat.npy", "--spacing", "inf", "--out", "{d}/r"],
     "--spacing: must be a finite number, got inf"),
    (["sim", "calibrate", "--surface", "{d}/flat.npy", "--spacing", "1e-6", "--out", "{d}/s.json"],
     "--spacing: must be between 0.01 and 1000, got 1e-6"),
    (["evaluate", "--truth-calibration", "--surface", "{d}/flat.npy", "--spacing", "nan"], "got nan"),
    # a camera-only calibration where a projector is needed
    (["evaluate", "--calib", "{d}/camera-only.json"], "camera-only calibration (no projector)"),
    # counts, numbers and names
    (["sim", "calibrate", "--poses", "0", "--out", "{d}/s.json"], "--poses: must be at least 1, got 0"),
    (["sim", "calibrate", "--scale", "0", "--out", "{d}/s.json"], "--scale: must be between 0.1 and 2, got 0"),
    (["sim", "render", "--seed", "-1", "--out", "{d}/r"], "--seed: must be between 0 and"),
    (["sim", "render", "--surface", " ", "--out", "{d}/r"], "--surface: must not be empty"),
    (["evaluate", "--truth-calibration", "--points", "-3"], "--points: must be between 1 and 10000, got -3"),
    (["evaluate", "--truth-calibration", "--view", "nan,0,100"], "--view: expected X,Y,Z"),
    (["demo", "--out", "{d}/demo", "--seconds", "inf"], "--seconds: must be a finite number"),
    (["record", "--rig", "sim", "--seconds", "-1", "--out", "{d}/x.db3"], "--seconds must be positive"),
    (["record", "--rig", "sim", "--seconds", "inf", "--out", "{d}/x.db3"], "--seconds: must be a finite number"),
    (["record", "--seconds", "1", "--out", "{d}/x.db3", "--depth", "0x0"], "--depth: each side must be 16 to 4096"),
    (["area", "--calib", "{d}/camera-only.json", "--out", "{d}/a.json", "--aspect", "0"],
     "--aspect: must be between 0.1 and 10"),
    (["bench-refine", "--holes", "2"], "--holes: must be between 0 and 0.9, got 2"),
    (["sim", "bench", "--frames", "-1"], "--frames: must be at least 1, got -1"),
    (["error-budget", "--jobs", "0"], "--jobs: must be between 1 and 256, got 0"),
    (["calibrate", "camera", "--images", "{d}/images", "--board", "chess:9x6:18"],
     "the following arguments are required: --out (see omnisurface calibrate camera --help)"),
]


@pytest.mark.parametrize("argv, fragment", CASES, ids=[" ".join(a[:2]) + f" [{i}]" for i, (a, _) in enumerate(CASES)])
def test_a_bad_command_line_is_one_line_at_once(files, capsys, argv, fragment):
    argv = [a.format(d=files) for a in argv]
    t0 = time.perf_counter()
    rc = main(argv)
    seconds = time.perf_counter() - t0
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert len(lines) == 1 and lines[0].startswith("omnisurface: error: "), err
    assert fragment in lines[0] and "Traceback" not in err
    assert seconds < 1.0, seconds


def test_out_is_checked_before_the_solve(files, capsys):
    """A whole simulated calibration takes minutes; a folder or a path under a file as
    --out is refused before it starts (it used to fail after the solve, the result lost)."""
    for out, fragment in ((files, "is a folder: give a file name"),
                          (files / "a-file" / "cal.json", "cannot write")):
        t0 = time.perf_counter()
        rc = main(["sim", "calibrate", "--surface", "plane", "--scale", "0.25", "--poses", "3", "--out", str(out)])
        assert rc == 2 and time.perf_counter() - t0 < 1.0
        assert fragment in capsys.readouterr().err
    assert not any(files.glob("**/.omnisurface-probe-*"))        # the writability probe leaves nothing


def test_a_result_that_cannot_be_written_is_saved_beside_it(tmp_path):
    target = tmp_path / "cal.json"
    tried = []

    def save(path):
        tried.append(path)
        if path == target:
            raise OSError(28, "No space left on device")
        path.write_text("{}")
        return path

    written, why = save_with_fallback(save, target)
    assert written.parent == tmp_path and written.name.startswith("cal.unsaved-") and written.suffix == ".json"
    assert written.read_text() == "{}" and tried == [target, written]
    assert why.startswith(f"could not write {target} (No space left on device)") and str(written) in why
    # a plain success says nothing and writes once
    other = tmp_path / "b.json"
    assert save_with_fallback(save, other) == (other, None) and tried[-1] == other
