"""Lazy, explained loading of pyrealsense2 (with libusb from the libusb-package wheel)."""

from __future__ import annotations

import ctypes
import ctypes.util
import importlib


class RealSenseUnavailable(RuntimeError):
    """pyrealsense2 or libusb cannot be loaded; the message says how to fix it."""


_rs = None


def load_pyrealsense2():
    """Import pyrealsense2 once. Where the system has no libusb-1.0, the one shipped
    by the ``libusb-package`` wheel is preloaded first."""
    global _rs
    if _rs is not None:
        return _rs
    if ctypes.util.find_library("usb-1.0") is None:
        try:
            import libusb_package

            path = libusb_package.get_library_path()
            if path is not None:
                ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
        except ImportError:
            pass
        except OSError as exc:
            raise RealSenseUnavailable(f"libusb could not be loaded ({exc}); fix: pip install libusb-package, "
                                       "or install your system's libusb-1.0") from None
    try:
        _rs = importlib.import_module("pyrealsense2")
    except ImportError as exc:
        if "libusb" in str(exc):
            raise RealSenseUnavailable("pyrealsense2 needs libusb-1.0, which was not found; fix: "
                                       "pip install libusb-package (or apt install libusb-1.0-0)") from None
        raise RealSenseUnavailable(f"pyrealsense2 is not installed ({exc}); fix: pip install pyrealsense2") from None
    return _rs
