"""Does a calibration belong to the connected device? Its ``device`` record against the
device's identity, by serial, in words that name both."""

from __future__ import annotations


def describe_device(d: dict) -> str:
    """``name serial S`` of a calibration's ``device`` record (or a DeviceIdentity's to_json)."""
    name = str(d.get("name") or d.get("kind") or "unknown device")
    serial = str(d.get("serial") or "")
    return f"{name}, serial {serial}" if serial else f"{name}, no serial recorded"


def device_mismatch(cal_device: dict, identity) -> str:
    """Why a calibration does not belong to the connected device ("" when it does: the
    serials are equal and not empty). The message names both devices."""
    cal_device = cal_device or {}
    if identity is None:
        return f"the connected device does not say which it is (the calibration is for {describe_device(cal_device)})"
    here = identity.to_json() if hasattr(identity, "to_json") else dict(identity)
    serial = str(cal_device.get("serial") or "")
    if not serial:
        return (f"the calibration does not record which device it was made with; the connected device is "
                f"{describe_device(here)}")
    if serial != str(here.get("serial") or ""):
        return (f"it was made with {describe_device(cal_device)} and the connected device is "
                f"{describe_device(here)}")
    return ""
