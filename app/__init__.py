"""Omnisurface core: devices, virtual rig, surface, warp, live pipeline, CLI.

Qt-free by design: imports ``calibration`` but never Qt or ``ui``.
"""

__version__ = "0.1.0"
