"""Does a calibration belong to the connected device? Its ``device`` record against the
device's identity, by serial (:func:`compare_device`, the one rule), in words that name
both: :func:`device_mismatch` for the GUI's questions, :func:`calibration_device_warning`
for the headless service's warning."""

from __future__ import annotations


def describe_device(d: dict) -> str:
    """``name serial S`` of a calibration's ``device`` record (or a DeviceIdentity's to_json)."""
    name = str(d.get("name") or d.get("kind") or "unknown device")
    serial = str(d.get("serial") or "")
    return f"{name}, serial {serial}" if serial else f"{name}, no serial recorded"


def _as_record(identity) -> dict:
    return identity.to_json() if hasattr(identity, "to_json") else dict(identity)


def compare_device(cal_device: dict | None, identity) -> str:
    """``"same"`` (equal, non-empty serials), ``"unknown_here"`` (the connected device does
    not say which it is: ``identity`` is None), ``"unrecorded"`` (the calibration records
    no serial) or ``"other"`` (another serial)."""
    if identity is None:
        return "unknown_here"
    serial = str((cal_device or {}).get("serial") or "")
    if not serial:
        return "unrecorded"
    return "same" if serial == str(_as_record(identity).get("serial") or "") else "other"


def device_mismatch(cal_device: dict, identity) -> str:
    """Why a calibration does not belong to the connected device ("" when it does: the
    serials are equal and not empty). The message names both devices."""
    cal_device = cal_device or {}
    verdict = compare_device(cal_device, identity)
    if verdict == "unknown_here":
        return f"the connected device does not say which it is (the calibration is for {describe_device(cal_device)})"
    here = _as_record(identity)
    if verdict == "unrecorded":
        return (f"the calibration does not record which device it was made with; the connected device is "
                f"{describe_device(here)}")
    if verdict == "other":
        return (f"it was made with {describe_device(cal_device)} and the connected device is "
                f"{describe_device(here)}")
    return ""


def calibration_device_warning(calibration, identity) -> str | None:
    """A warning when ``calibration`` was made with another camera than ``identity``
    (a :class:`~app.devices.base.DeviceIdentity`; by serial), else None. A virtual-rig
    calibration used with a real camera (or the reverse) is warned about too."""
    dev = getattr(calibration, "device", None) or {}
    verdict = compare_device(dev, identity)
    if verdict == "unrecorded":
        return (f"the calibration does not say which camera it was made with; check that it belongs to "
                f"{identity.name} {identity.serial}")
    if verdict == "other":
        made = f"{dev.get('name', '') or str(dev.get('kind', '') or '')} {dev.get('serial')}".strip()
        return (f"the calibration was made with {made}, not with {identity.name} {identity.serial}: "
                "recalibrate, or open the camera it belongs to")
    return None
