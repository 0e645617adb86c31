"""The two seams the core talks to: a frame source and a projector output.

Everything above these seams (calibration capture, surface refinement, warp,
live pipeline, GUI) is written against them, so the virtual rig, a RealSense
camera and a recording are interchangeable, and so are the virtual projector
and the Qt projector window.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from calibration.models import CameraModel


class DeviceDisconnected(RuntimeError):
    """The device went away (unplugged, recording ended); ``read`` raises it."""


@dataclass(frozen=True)
class DeviceIdentity:
    """Who produced the frames: ``kind`` is ``virtual``, ``realsense`` or ``recording``."""

    kind: str
    name: str
    serial: str
    firmware: str = ""

    def to_json(self) -> dict:
        return {"kind": self.kind, "name": self.name, "serial": self.serial, "firmware": self.firmware}


@dataclass(frozen=True)
class FrameSet:
    """One colour frame and one depth frame from the same moment.

    Attributes:
        color: (H, W, 3) uint8, BGR.
        depth_raw: (h, w) uint16 in device units (0 = invalid), as the sensor delivers it.
        depth_unit_mm: millimetres per depth unit.
        depth_mm: (h, w) float32 depth (Z along the depth camera's optical axis) in mm, 0 = invalid.
        timestamp_ms: device timestamps of the colour and the depth frame.
        frame_number: device frame counters of the colour and the depth frame.
        host_time_s: when the depth frame was captured, on this host's ``time.perf_counter()``
            clock, where the device says so (a live D435 in librealsense's global time
            domain); None where it does not (the virtual rig, a recording): the app takes
            the moment it read the frame (:mod:`app.live.latency`).
    """

    color: np.ndarray
    depth_raw: np.ndarray
    depth_unit_mm: float
    color_timestamp_ms: float
    depth_timestamp_ms: float
    color_frame_number: int
    depth_frame_number: int
    host_time_s: float | None = None

    @property
    def depth_mm(self) -> np.ndarray:
        return self.depth_raw.astype(np.float32) * np.float32(self.depth_unit_mm)


@runtime_checkable
class FrameSource(Protocol):
    """A colour + depth camera (virtual rig, RealSense, or a recording)."""

    identity: DeviceIdentity
    color_model: CameraModel
    depth_model: CameraModel
    #: 4x4 rigid transform, depth frame -> colour frame, translation in mm.
    T_color_depth: np.ndarray
    depth_unit_mm: float

    def read(self, timeout_s: float = 1.0) -> FrameSet:
        """The next frame set; raises ``TimeoutError`` if none arrives in time and
        :class:`DeviceDisconnected` if the device is gone."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class ProjectorOutput(Protocol):
    """A projector: shows one image at a time, fullscreen, pixel for pixel."""

    #: (width, height) in projector pixels.
    size: tuple[int, int]

    def show(self, image: np.ndarray) -> None:
        """Show ``image`` ((H, W) grey or (H, W, 3) BGR uint8, exactly ``size``) from now on."""
        ...


def check_projector_frame(image, size: tuple[int, int]) -> np.ndarray:
    """``image`` as an array, if it is what :meth:`ProjectorOutput.show` takes: (H, W) grey
    or (H, W, 3) BGR, uint8, exactly ``size`` = (width, height); else ``ValueError``."""
    img = np.asarray(image)
    w, h = size
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or img.shape[:2] != (h, w) or (
            img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(f"projector image must be uint8 of shape ({h}, {w}) or ({h}, {w}, 3), "
                         f"got {img.dtype} {img.shape}")
    return img
