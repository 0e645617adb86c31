"""Opening the camera the operator chose (no Qt here; the pages call it from a worker).

The virtual rig is always there. RealSense cameras and recordings come from
``app.devices.realsense`` (issue 5); where that backend or pyrealsense2 is
missing, the functions say so instead of failing with a traceback.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from app.session import DeviceChoice


@dataclass
class OpenDevice:
    """A connected camera: the frame ``source``, and for the virtual rig the ``rig``
    itself (its ``projector`` receives what the projector window shows)."""

    choice: DeviceChoice
    source: object
    rig: object | None = None
    message: str = ""

    def close(self) -> None:
        self.source.close()


def list_realsense() -> tuple[list[tuple[str, str]], str]:
    """([(serial, name), ...], why-empty). Never raises."""
    try:
        src = importlib.import_module("app.devices.realsense.source")
    except ImportError as exc:
        return [], f"the RealSense backend is not available ({exc})"
    try:
        devices = src.list_devices()
    except Exception as exc:  # RealSenseUnavailable, USB errors: the operator sees the reason
        return [], f"cannot list RealSense cameras: {exc}"
    if not devices:
        return [], "no RealSense camera connected"
    return [(d.serial, d.name) for d in devices], ""


def open_device(choice: DeviceChoice, sim_scale: float = 1.0, seed: int = 0) -> OpenDevice:
    """Open ``choice`` (through ``app.devices.open.open_rig``); raises ``RuntimeError``
    with an operator-readable message."""
    if choice.kind == "sim":
        from app.sim import RigConfig, VirtualRig, load_surface

        try:
            surface = load_surface(choice.surface)
        except ValueError as exc:
            raise RuntimeError(str(exc)) from None
        cfg = RigConfig(seed=seed)
        if sim_scale != 1.0:
            cfg = cfg.scaled(sim_scale)
        rig = VirtualRig(surface, cfg)
        return OpenDevice(choice, rig.camera, rig, "the virtual rig")
    try:
        opener = importlib.import_module("app.devices.open")
    except ImportError as exc:
        raise RuntimeError(f"the RealSense backend is not available ({exc})") from None
    if choice.kind == "bag" and not choice.path:
        raise RuntimeError("choose a recording file first")
    try:
        opened = opener.open_rig(choice.spec(), fallback=False, loop=True)
    except Exception as exc:  # RealSense errors, unreadable recordings: the operator sees why
        raise RuntimeError(str(exc)) from None
    return OpenDevice(choice, opened.source, None, opened.message)
