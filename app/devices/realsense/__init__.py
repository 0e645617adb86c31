"""The RealSense backend: the only package that imports pyrealsense2 (lazily, via
:func:`load_pyrealsense2`), so everything else works where it is missing.

Importing this package does not import pyrealsense2; the frame source, the
recorder and the device list load it when first used."""

from app.devices.realsense._loader import RealSenseUnavailable, load_pyrealsense2

__all__ = ["RealSenseUnavailable", "load_pyrealsense2"]
