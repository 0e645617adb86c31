"""What an opened camera contributes to a calibration record: its identity and its
depth camera (factory model, ``T_color_depth`` in mm, mm per depth unit), as the
keyword arguments of :meth:`calibration.calfile.Calibration.for_procam`."""

from __future__ import annotations

import numpy as np

from calibration.calfile import device_record


def source_fields(source) -> dict:
    """``device``, ``depth``, ``T_color_depth`` (4x4, mm) and ``depth_unit_mm`` of a
    frame source (a RealSense, a bag, the virtual rig's camera); what it does not
    report is left at "unknown" / None / identity / 1 mm."""
    identity = getattr(source, "identity", None)
    return {"device": identity.to_json() if identity is not None else device_record(),
            "depth": getattr(source, "depth_model", None),
            "T_color_depth": np.array(getattr(source, "T_color_depth", np.eye(4)), np.float64),
            "depth_unit_mm": float(getattr(source, "depth_unit_mm", 1.0))}
