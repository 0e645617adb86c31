"""Device seams and their implementations (virtual rig, RealSense, recordings)."""

from app.devices.base import DeviceIdentity, FrameSet, FrameSource, ProjectorOutput

__all__ = ["DeviceIdentity", "FrameSet", "FrameSource", "ProjectorOutput"]
