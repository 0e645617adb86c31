"""The Qt-free session model: fields, notifications, step gates."""

import pytest

from app.session import STEP_KEYS, DeviceChoice, Session, StepStatus
from calibration.calfile import Calibration
from calibration.models import CameraModel


def recorder(session):
    events = []
    session.subscribe(lambda ev: events.append((ev.field, ev.value)))
    return events


def test_device_spec_round_trip_and_bad_specs():
    assert DeviceChoice.parse("sim", surface="boxes") == DeviceChoice("sim", surface="boxes")
    assert DeviceChoice.parse("realsense:0123") == DeviceChoice("realsense", serial="0123")
    assert DeviceChoice.parse("bag:rec/a.bag").path == "rec/a.bag"
    for spec in ("sim", "realsense", "realsense:42", "bag:x.db3"):
        assert DeviceChoice.parse(spec).spec() == spec
    for bad in ("kinect", "bag:", "sim:3", ""):
        with pytest.raises(ValueError, match="--rig must be"):
            DeviceChoice.parse(bad)
    with pytest.raises(ValueError, match="device kind"):
        DeviceChoice("webcam")


def test_changes_notify_once_and_equal_values_do_not():
    s = Session()
    ev = recorder(s)
    s.set_projector_screen("HDMI-1")
    s.set_projector_screen("HDMI-1")
    assert ev == [("projector_screen", "HDMI-1")]
    ev.clear()
    s.update_device(surface="boxes")
    assert ev[0] == ("device", DeviceChoice("sim", surface="boxes"))
    assert [f for f, _ in ev] == ["device", "steps"]  # a new device puts Devices back to 'active'
    assert s.steps["devices"].state == "active"


def test_unsubscribe():
    s = Session()
    ev = []
    off = s.subscribe(lambda e: ev.append(e.field))
    off()
    s.set_projector_screen("x")
    assert ev == []


def test_calibration_dirty_flag():
    s = Session()
    ev = recorder(s)
    cam = CameraModel(K=[[500, 0, 320], [0, 500, 240], [0, 0, 1]], dist=[0, 0, 0, 0, 0], size=(640, 480))
    cal = Calibration(camera=cam, projector=cam, T_proj_color=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    s.set_calibration(cal)  # from a solve: unsaved
    assert s.dirty and s.calibration is cal and ("dirty", True) in ev
    s.mark_saved("a.json")
    assert not s.dirty and s.calibration_path == "a.json"
    s.set_calibration(cal, path="b.json", dirty=False)  # loaded from a file
    assert not s.dirty and s.calibration_path == "b.json"
    with pytest.raises(TypeError, match="Calibration"):
        s.set_calibration("cal.json")


def test_steps_gate_and_override():
    s = Session()
    assert s.can_enter("devices") and not s.can_enter("camera")
    s.set_step("devices", StepStatus("failed", "no depth"))
    assert not s.can_enter("camera")
    s.override_step("devices")
    assert s.steps["devices"].overridden and s.can_enter("camera") and not s.can_enter("projector")
    s.set_step("devices", StepStatus("ok"))
    assert s.can_enter("camera")
    with pytest.raises(KeyError, match="unknown step"):
        s.set_step("warp", StepStatus())
    with pytest.raises(ValueError, match="step state"):
        StepStatus("great")
    assert tuple(s.steps) == STEP_KEYS
