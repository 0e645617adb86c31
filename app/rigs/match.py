"""Does a calibration belong to the connected device? Its ``device`` record against the
device's identity, by serial (:func:`compare_device`, the one rule), in words that name
both: :func:`device_mismatch` for the GUI's questions, :func:`calibration_device_warning`
for the headless service's warning, :func:`calibration_mismatch` (serial and the depth
and colour resolutions) for refusing a recording or camera the calibration does not fit."""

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


def _size(model) -> str:
    return f"{model.size[0]}x{model.size[1]}" if model is not None else "none"


def _streams(depth, color) -> str:
    return f"depth {_size(depth)}, colour {_size(color)}"


def calibration_mismatch(calibration, source) -> str | None:
    """Why ``calibration`` cannot be used with ``source`` (a frame source: a camera or a
    recording), or None when it fits: it was made with another device (both serials
    known and different) or for another depth or colour resolution than the source
    delivers. The message names both devices and both resolutions (each stream whose
    size differs once more on its own: the depth model's size against the depth stream's,
    the colour model's against the colour stream's). A depth-only source
    (``color_model`` None) is checked on its depth alone."""
    dev = dict(getattr(calibration, "device", None) or {})
    ident = getattr(source, "identity", None)
    cal_depth, cal_color = getattr(calibration, "depth", None), getattr(calibration, "camera", None)
    src_depth, src_color = getattr(source, "depth_model", None), getattr(source, "color_model", None)
    other_device = ident is not None and compare_device(dev, ident) == "other"
    other_depth = cal_depth is not None and src_depth is not None and tuple(cal_depth.size) != tuple(src_depth.size)
    other_color = cal_color is not None and src_color is not None and tuple(cal_color.size) != tuple(src_color.size)
    if not (other_device or other_depth or other_color):
        return None
    kind = getattr(ident, "kind", "")
    what = "the recording" if kind == "recording" else "the virtual rig" if kind == "virtual" else "the camera"
    here = describe_device(_as_record(ident)) if ident is not None else "an unknown device"
    reasons = [r for r, on in (("another device", other_device), ("another resolution", other_depth or other_color))
               if on]
    sizes = "".join(f"; the calibration's {name} model is {_size(c)} px, {what}'s {name} stream {_size(s)} px"
                    for name, c, s, on in (("depth", cal_depth, src_depth, other_depth),
                                           ("colour", cal_color, src_color, other_color)) if on)
    return (f"the calibration does not fit {what} ({' and '.join(reasons)}): it was made with "
            f"{describe_device(dev)} ({_streams(cal_depth, cal_color)}), {what} is {here} "
            f"({_streams(src_depth, src_color)}){sizes}; recalibrate with this device, or use its own calibration")
