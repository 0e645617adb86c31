"""The RealSense backend: the only package that imports pyrealsense2 (lazily, via
:func:`load_pyrealsense2`), so everything else works where it is missing."""

from app.devices.realsense._loader import RealSenseUnavailable, load_pyrealsense2

__all__ = ["RealSenseUnavailable", "load_pyrealsense2"]
