"""Device seams and their implementations (virtual rig, RealSense, recordings)."""

from app.devices.base import DeviceDisconnected, DeviceIdentity, FrameSet, FrameSource, ProjectorOutput

__all__ = ["DeviceDisconnected", "DeviceIdentity", "FrameSet", "FrameSource", "ProjectorOutput"]
