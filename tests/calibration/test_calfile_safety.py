"""Calibration files are never damaged (mode kept, dated backups, no stale overwrite,
unknown fields kept) and every field is range-checked with the field named; files
that are not calibrations (a FIFO, a device, binary, deep nesting) are refused at once
with one line. All on hand-made calibrations: no rig."""

import json
import os
import re
import stat
import threading
import time
from datetime import datetime, timezone
from types import SimpleNamespace

import numpy as np
import pytest

from app.api.robot_frame import check_rigid, robot_frame_record
from app.api.service import ProjectionTarget
from app.rigs.match import calibration_mismatch
from calibration.calfile import (Calibration, CalibrationFileError, calibration_from_json, load_calibration,
                                 save_calibration)
from calibration.fileio import atomic_write_bytes, backups
from calibration.models import CameraModel


def _T(rx_deg=0.0, t=(0.0, 0.0, 0.0)):
    a = np.radians(rx_deg)
    T = np.eye(4)
    T[1:3, 1:3] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:3, 3] = t
    return T


def _cal() -> Calibration:
    """A small camera + projector + depth calibration with an area and a robot frame."""
    cam = CameraModel(K=[[230.0, 0, 161], [0, 230, 89], [0, 0, 1]], dist=[0.08, -0.17, 0, 0, 0.06],
                      size=(320, 180), name="color")
    proj = CameraModel(K=[[576.0, 0, 240], [0, 576, 268], [0, 0, 1]], dist=[-0.03, 0.01, 0, 0, 0],
                       size=(480, 270), name="projector")
    depth = CameraModel(K=[[106.0, 0, 106], [0, 106, 60], [0, 0, 1]], dist=np.zeros(5), size=(212, 120),
                        name="depth")
    cal = Calibration(camera=cam, projector=proj, T_proj_color=_T(10, (-80.0, 5.0, 10.0)), depth=depth,
                      T_color_depth=_T(0, (-15.0, 0, 0)), device={"kind": "virtual", "name": "v", "serial": "s1"},
                      reports={"camera": {"rms_px": 0.2}}, observations={"board": "chess:9x6:18"})
    cal.projection_area = {"version": 1, "T_color_plane": _T(180, (-200.0, 120.0, 600.0)).tolist(),
                           "size_mm": [400.0, 250.0], "footprint_px": [[10, 10], [300, 12], [298, 170], [12, 168]],
                           "footprint_plane_mm": [[-5, 255], [405, 255], [405, -5], [-5, -5]],
                           "cross_check_mm": [1.0, 2.0, None, 0.5], "report": {"aspect": 1.6}}
    cal.robot_frame = robot_frame_record(_T(30, (100.0, -400.0, 900.0)), np.array([0.2, 0.3, 0.1]), 3)
    return cal


@pytest.fixture(scope="module")
def good_json() -> dict:
    return _cal().to_json()


def _write_json(path, d) -> None:
    path.write_text(json.dumps(d, indent=1) + "\n")


# --- 1. the mode (and owner) of a replaced file is kept; a new file gets the umask's mode --

def test_a_replaced_file_keeps_its_mode_and_a_new_one_gets_the_umask_mode(tmp_path):
    old_umask = os.umask(0o022)
    try:
        path = save_calibration(_cal(), tmp_path / "new.json")
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o644                 # 0o666 & ~0o022, not 0o600
        for mode in (0o644, 0o640):
            os.chmod(path, mode)
            save_calibration(load_calibration(path), path)
            assert stat.S_IMODE(os.stat(path).st_mode) == mode
        os.umask(0o077)
        atomic_write_bytes(tmp_path / "other.bin", b"x")
        assert stat.S_IMODE(os.stat(tmp_path / "other.bin").st_mode) == 0o600
    finally:
        os.umask(old_umask)


# --- 2. dated backups, never overwritten, at most N kept ------------------------------------

def test_two_saves_leave_two_dated_backups_and_the_original(tmp_path):
    path = tmp_path / "cal.json"
    cal = _cal()
    save_calibration(cal, path)
    original = path.read_bytes()
    cal.reports = {"run": 2}
    save_calibration(cal, path)
    second = path.read_bytes()
    cal.reports = {"run": 3}
    save_calibration(cal, path)                        # within the same second: a counter, not an overwrite
    baks = backups(path)
    assert [b.read_bytes() for b in baks] == [original, second]
    now = datetime.now(timezone.utc)
    for b in baks:                                     # NAME.YYYYMMDD-HHMMSS[-N].bak, UTC
        m = re.fullmatch(r"cal\.json\.(\d{8}-\d{6})(-\d+)?\.bak", b.name)
        assert m, b.name
        stamp = datetime.strptime(m.group(1), "%Y%m%d-%H%M%S").replace(tzinfo=timezone.utc)
        assert abs((now - stamp).total_seconds()) < 5
    assert load_calibration(path).reports == {"run": 3}
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["cal.json"] + [b.name for b in baks])


def test_only_the_newest_backups_are_kept(tmp_path):
    path = tmp_path / "f.txt"
    for i in range(6):
        atomic_write_bytes(path, b"v%d" % i, backup=True, keep_backups=3)
    assert [b.read_bytes() for b in backups(path)] == [b"v2", b"v3", b"v4"]
    assert path.read_bytes() == b"v5"


# --- 3. a file changed on disk since it was loaded: merged (robot frame) or refused ---------

def _edit_on_disk(path):
    d = json.loads(path.read_text())
    d["reports"]["edited"] = 0.5                        # someone else's change
    d["camera"]["vendor_note"] = {"lens": "A"}          # nested unknown fields
    d["projection_area"]["report"]["by_hand"] = True
    d["other_tool"] = [1, 2, 3]
    _write_json(path, d)
    return d


def test_the_api_robot_frame_save_keeps_an_edit_made_on_disk(tmp_path):
    path = save_calibration(_cal(), tmp_path / "cal.json")
    cal = load_calibration(path)
    edited = _edit_on_disk(path)
    target = ProjectionTarget(pipeline=SimpleNamespace(cal=cal), calib_path=path)
    T = _T(-20, (5.0, 6.0, 7.0))
    target.save_robot_frame(robot_frame_record(T, None, 0))
    after = json.loads(path.read_text())
    assert np.allclose(after["robot_frame"]["T_plane_robot"], T, atol=1e-12)
    assert {k: v for k, v in after.items() if k != "robot_frame"} == \
        {k: v for k, v in edited.items() if k != "robot_frame"}              # the edit, untouched
    # the copy in memory is stale now: a full save of it is refused, the file kept
    with pytest.raises(CalibrationFileError, match="changed on disk since it was loaded"):
        save_calibration(cal, path)
    assert json.loads(path.read_text()) == after
    path.write_text("{broken")                          # not a calibration now: kept, and an OSError (a 409)
    with pytest.raises(OSError, match="not valid JSON"):
        target.save_robot_frame(robot_frame_record(T, None, 0))
    assert path.read_text() == "{broken"


def test_a_stale_full_save_is_refused_and_a_touch_is_not_a_change(tmp_path):
    path = save_calibration(_cal(), tmp_path / "cal.json")
    cal = load_calibration(path)
    cal.reports = {"mine": 1}
    os.utime(path, ns=(1, 1))                            # the same bytes, another time: still the same file
    save_calibration(cal, path)
    assert load_calibration(path).reports == {"mine": 1}
    _edit_on_disk(path)
    edited = path.read_bytes()
    n = len(backups(path))
    with pytest.raises(CalibrationFileError) as e:
        save_calibration(cal, path)
    assert str(path) in str(e.value) and "changed on disk since it was loaded" in str(e.value)
    assert isinstance(e.value, OSError)                 # whoever handles a failed write handles it
    assert path.read_bytes() == edited and len(backups(path)) == n
    save_calibration(cal, tmp_path / "elsewhere.json")   # saving under another name still works


# --- 4. unknown fields nested in known objects survive a load and a save ---------------------

def test_nested_unknown_fields_survive(tmp_path, good_json):
    d = json.loads(json.dumps(good_json))
    extras = {("camera",): "c", ("projector",): "p", ("depth",): "d", ("reports",): "r", ("observations",): "o",
              ("device",): "v", ("projection_area",): "a", ("projection_area", "report"): "ar",
              ("robot_frame",): "rf", ("reports", "camera"): "rc"}
    for keys, tag in extras.items():
        obj = d
        for k in keys:
            obj = obj[k]
        obj["x_unknown"] = {"tag": tag, "list": [1, {"deep": tag}]}
    d["x_top"] = {"keep": True}
    src = tmp_path / "in.json"
    _write_json(src, d)
    out = save_calibration(load_calibration(src), tmp_path / "out.json")
    back = json.loads(out.read_text())
    for keys, tag in extras.items():
        obj = back
        for k in keys:
            obj = obj[k]
        assert obj["x_unknown"] == {"tag": tag, "list": [1, {"deep": tag}]}, keys
    assert back["x_top"] == {"keep": True}
    assert back == {**d, "created": back["created"]}


# --- 5. every field range-checked, the field named ------------------------------------------

def _set(*keys):
    def mutate(d, v):
        obj = d
        for k in keys[:-1]:
            obj = obj[k]
        obj[keys[-1]] = v
    return mutate


BAD = [  # (where, value, field named, words in the message)
    (_set("version"), -5, "version", "expected 1"),
    (_set("version"), True, "version", "integer 1"),
    (_set("version"), 2, "version", "made by a newer app version 2; this app reads version 1"),
    (_set("camera", "size"), [0, 180], "camera.size", "1 to 16384"),
    (_set("camera", "size"), [20000, 180], "camera.size", "1 to 16384"),
    (_set("camera", "size"), [True, 180], "camera.size", "integers"),
    (_set("camera", "K", 0, 0), 1e9, "camera.K", "focal lengths"),
    (_set("depth", "K", 1, 1), 0.0, "depth.K", "positive"),
    (_set("projector", "K", 0, 2), 1e9, "projector.K", "principal point"),
    (_set("projector", "K", 1, 2), -200.0, "projector.K", "principal point"),
    (_set("camera", "dist", 0), 5e3, "camera.dist", "not plausible"),
    (_set("camera", "name"), 7, "camera.name", "string"),
    (_set("T_proj_color", 0, 3), 1e12, "T_proj_color", "translation"),
    (_set("T_color_depth", 2, 3), -2e5, "T_color_depth", "translation"),
    (_set("depth_unit_mm"), 0.001, "depth_unit_mm", "between 0.01 and 10"),
    (_set("depth_unit_mm"), 100.0, "depth_unit_mm", "between 0.01 and 10"),
    (_set("depth_unit_mm"), True, "depth_unit_mm", "positive number"),
    (_set("depth_scale"), 3.0, "depth_scale", "between 0.5 and 2"),
    (_set("device"), ["x"], "device", "object"),
    (_set("device", "serial"), 123, "device.serial", "string"),
    (_set("reports"), [1, 2], "reports", "object"),
    (_set("observations"), "x", "observations", "object"),
    (_set("projection_area", "size_mm"), [1e7, 1e7], "projection_area.size_mm", "below 10000"),
    (_set("projection_area", "size_mm"), [0, 250], "projection_area.size_mm", "above 0"),
    (_set("projection_area", "version"), 2, "projection_area.version", "newer"),
    (_set("projection_area", "T_color_plane", 0, 0), 2.0, "projection_area.T_color_plane", "orthonormal"),
    (_set("projection_area", "footprint_px"), [[1, 2]], "projection_area.footprint_px", "shape"),
    (_set("projection_area", "footprint_plane_mm", 0, 0), float("nan"), "projection_area.footprint_plane_mm",
     "NaN"),
    (_set("projection_area", "cross_check_mm"), [1, 2, -3, 4], "projection_area.cross_check_mm", "distances"),
    (_set("projection_area"), [], "projection_area", "object"),
    (_set("robot_frame", "T_plane_robot", 1, 1), 3.0, "robot_frame.T_plane_robot", "orthonormal"),
    (_set("robot_frame", "T_plane_robot", 0, 3), 1e12, "robot_frame.T_plane_robot", "translation"),
    (_set("robot_frame", "version"), True, "robot_frame.version", "integer 1"),
    (_set("robot_frame", "rms_mm"), -1.0, "robot_frame.rms_mm", "distance"),
]


@pytest.mark.parametrize("mutate, value, fieldname, words", BAD,
                         ids=[f"{b[2]}={b[1]!r}"[:40] for b in BAD])
def test_each_range_check_names_its_field(good_json, mutate, value, fieldname, words):
    d = json.loads(json.dumps(good_json))
    calibration_from_json(d, "cal.json")                # the unchanged file loads
    mutate(d, value)
    with pytest.raises(CalibrationFileError) as e:
        calibration_from_json(d, "cal.json")
    msg = str(e.value)
    assert msg.startswith(f"cal.json: field '{fieldname}': ") and words in msg and "\n" not in msg


def test_real_device_ranges_load(good_json):
    """A real D435 at 1280x720 (the ClearGrasp sample's intrinsics, ../shared/data), its depth
    848x480 at 0.1 mm units, an offset long-throw projector 1024x768 and a rational model."""
    d = json.loads(json.dumps(good_json))
    d["camera"].update(K=[[921.0, 0, 642], [0, 921, 359], [0, 0, 1]], size=[1280, 720],
                       dist=[1.2, -3.4, 0.001, -0.002, 20.0, 1.1, -3.0, 19.0])
    d["depth"].update(K=[[425.3, 0, 423.6], [0, 425.3, 239.4], [0, 0, 1]], size=[848, 480])
    d["projector"].update(K=[[3000.0, 0, 512], [0, 3000, 768 * 1.2], [0, 0, 1]], size=[1024, 768])
    d["depth_unit_mm"] = 0.1
    cal = calibration_from_json(d)
    assert cal.camera.size == (1280, 720) and cal.projector.cy == pytest.approx(921.6)
    # the real D435 recording in ../shared/data (its streams' intrinsics and extrinsics, float32)
    d["camera"].update(K=[[613.2036743164062, 0, 319.9388427734375], [0, 613.4193115234375, 239.18299865722656],
                          [0, 0, 1]], size=[640, 480], dist=[0.0] * 5)
    d["depth"].update(K=[[390.43145751953125, 0, 331.38787841796875], [0, 390.43145751953125, 242.18734741210938],
                         [0, 0, 1]], size=[640, 480])
    d["T_color_depth"] = [[0.99986332654953, -0.010310042649507523, 0.012925871647894382, 14.311314560472965],
                          [0.01030866801738739, 0.9999468326568604, 0.00017303005733992904, 0.602306448854506],
                          [-0.01292696874588728, -3.9757887861924246e-05, 0.9999164342880249, 0.610804243478924],
                          [0.0, 0.0, 0.0, 1.0]]
    d["depth_unit_mm"] = 1.0
    assert calibration_from_json(d).depth.size == (640, 480)


# --- 6. files that are no calibrations: refused at once with one line -----------------------

def _refused_quickly(path) -> str:
    out = {}

    def go():
        try:
            load_calibration(path)
        except CalibrationFileError as exc:
            out["msg"] = str(exc)
    t0 = time.monotonic()
    th = threading.Thread(target=go, daemon=True)
    th.start()
    th.join(1.0)
    assert not th.is_alive(), f"loading {path} still runs after 1 s"
    assert time.monotonic() - t0 < 1.0 and "msg" in out
    assert "\n" not in out["msg"] and out["msg"].startswith(str(path))
    return out["msg"]


def test_a_fifo_a_device_a_folder_binary_and_deep_nesting_are_refused(tmp_path):
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    assert "not a regular file" in _refused_quickly(fifo)
    assert "not a regular file" in _refused_quickly("/dev/zero")
    assert "is a folder" in _refused_quickly(tmp_path)
    (tmp_path / "bin.json").write_bytes(bytes(range(256)) * 4)
    assert "binary" in _refused_quickly(tmp_path / "bin.json")
    (tmp_path / "latin1.json").write_bytes('{"format": "caf\xe9"}'.encode("latin-1"))
    assert "not UTF-8" in _refused_quickly(tmp_path / "latin1.json")
    (tmp_path / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    assert "nested deeper than 64" in _refused_quickly(tmp_path / "deep.json")
    (tmp_path / "deep65.json").write_text('{"format": ' + "[" * 65 + "]" * 65 + "}")   # below Python's limit
    assert "nested deeper than 64" in _refused_quickly(tmp_path / "deep65.json")
    (tmp_path / "digits.json").write_text('{"version": ' + "9" * 5000 + "}")
    assert "not valid JSON" in _refused_quickly(tmp_path / "digits.json")
    big = tmp_path / "big.json"
    with open(big, "wb") as f:
        f.truncate(65 * 1024 * 1024)                  # sparse: no 65 MB written
    assert "at most 64 MB" in _refused_quickly(big)


def test_a_save_onto_a_fifo_is_refused_and_leaves_it(tmp_path):
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    out = {}
    th = threading.Thread(target=lambda: out.update(e=pytest.raises(OSError, save_calibration, _cal(), fifo)),
                          daemon=True)
    th.start()
    th.join(1.0)
    assert not th.is_alive() and "not a regular file" in str(out["e"].value)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and backups(fifo) == []


# --- 7. a depth model of another size than the depth stream, named at open time ---------------

def test_a_depth_model_of_another_size_is_named_with_both_sizes():
    cal = _cal()
    src = SimpleNamespace(identity=None, color_model=cal.camera,
                          depth_model=CameraModel(K=cal.depth.K, dist=cal.depth.dist, size=(424, 240)))
    why = calibration_mismatch(cal, src)
    assert "the calibration's depth model is 212x120 px, the camera's depth stream 424x240 px" in why
    assert "colour model" not in why
    src.depth_model = cal.depth
    assert calibration_mismatch(cal, src) is None


def test_a_nearly_rigid_robot_frame_is_stored_exactly_rigid(tmp_path):
    T = _T(25, (10.0, 20.0, 30.0))
    T[:3, :3] += 3e-5 * np.array([[1, -2, 0.5], [0.3, 1, -1], [2, 0, 1]])   # within the API's 1e-4
    path = save_calibration(_cal(), tmp_path / "cal.json")
    target = ProjectionTarget(pipeline=SimpleNamespace(cal=load_calibration(path)), calib_path=path)
    target.save_robot_frame(robot_frame_record(check_rigid(T)))
    R = np.array(load_calibration(path).robot_frame["T_plane_robot"])[:3, :3]   # the loader's 1e-6 holds
    assert np.abs(R @ R.T - np.eye(3)).max() < 1e-12 and np.abs(R - T[:3, :3]).max() < 2e-4
